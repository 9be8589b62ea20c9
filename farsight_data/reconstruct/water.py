"""Water at a height the user names: a plane where the frames see water, as class ground.

Moving water never matches between frames, so stereo leaves it empty (or scatters noise under it),
and the coast of a built city ends at the shore. A user who knows the water's height says so
(`--water-level-m`), and this stage fills what the frames see of that plane:

1. Per view, rays through a grid of pixels (every `step_px`) meet the plane; a ray may be water
   where it meets the plane (downwards, in front of the camera, within `max_range` of it) and the
   view's own depth map (where dense stereo ran) has no surface in front of that point.
2. Faces of the reconstructed mesh in front of such water are dropped unless `min_views` views'
   depth maps confirm them (fusion's own minimum), and at least `min_share` of the views they
   project into: Poisson spans the unmatched water between matched shores with a surface of its
   own, and water matched by chance in a few views leaves floaters over it. On a filmed coast
   (tests/test_dense_motion.py's), the sea's median depth error was 76% (0.34 within 5%) with no
   face dropped, 1.1% (0.74) with three views asked, 1.0% (0.81) adding the 30% share; the
   land's share within 5% 0.69, 0.68, 0.68. Then a ray is water where the mesh
   left is not in front of the plane (no hit, or a hit beyond or under the water).
3. A square grid on the plane, its cell as fine as the nearest camera resolves (one sample
   spacing at the lowest camera's height) and coarse enough that at most `max_cells` cover the
   water seen; a cell is water where any view that sees its centre sees water there (the lookup
   goes from the cell to the view's nearest sample, so far cells, where samples are sparse, leave
   no holes).
4. Two triangles per water cell on one shared vertex grid (no T-junctions, no cracks), facing up,
   with the median colour of the water pixels (the texture stage, where it runs, paints them
   from the frames like any other face).

Everything here is in the model frame: the plane is `normal . x = offset` with `normal` the
reconstruction's up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..render.camera import PosedCamera


@dataclass(frozen=True)
class WaterPlane:
    """The plane normal . x = offset in the model frame (normal: unit, pointing up)."""

    normal: np.ndarray
    offset: float

    @classmethod
    def of_world_height(cls, model_to_world: np.ndarray, z_world: float) -> WaterPlane:
        """The model-frame plane that the similarity `model_to_world` maps to world z = z_world."""
        m = np.asarray(model_to_world, dtype=np.float64)
        sr, t = m[:3, :3], m[:3, 3]
        # z_world = (sR x + t)_z  <=>  (sR)^T e_z . x = z_world - t_z
        row = sr[2]
        norm = float(np.linalg.norm(row))
        return cls(row / norm, float(z_world - t[2]) / norm)

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of (N, 3) model points above the plane, model units."""
        return np.asarray(points, dtype=np.float64) @ self.normal - self.offset


@dataclass(frozen=True)
class WaterReport:
    faces: int
    cell: float
    """the grid's cell side, model units"""
    seen_share: float
    """share of the sampled pixels of all views that see water"""
    dropped: int
    """faces of the reconstructed mesh dropped: in front of water, matched by no view"""


def _sample_rays(view: PosedCamera, step: int):
    """Pixel centres every `step` pixels of `view`: (rows, cols) shape and (N, 3) model-frame
    directions with camera z = 1."""
    us = np.arange(step / 2.0, view.width, step)
    vs = np.arange(step / 2.0, view.height, step)
    u, v = np.meshgrid(us, vs)
    uv1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], -1)
    rays_cam = uv1 @ np.linalg.inv(view.K).T
    return (len(vs), len(us)), rays_cam @ view.R, (u.ravel(), v.ravel())


def _map_lookup(depth_map: np.ndarray | None, view: PosedCamera, u: np.ndarray, v: np.ndarray):
    """The depth map's values at image points (u, v) of `view` (0 where there is no map): COLMAP's
    grid, map[r, c] at the point (c, r) of K scaled to the map (colmap_io)."""
    if depth_map is None:
        return np.zeros(len(u), np.float32)
    sy, sx = depth_map.shape[0] / view.height, depth_map.shape[1] / view.width
    with np.errstate(invalid="ignore"):
        r = np.clip(np.rint(v * sy), 0, depth_map.shape[0] - 1).astype(np.int64)
        c = np.clip(np.rint(u * sx), 0, depth_map.shape[1] - 1).astype(np.int64)
    return depth_map[r, c]


@dataclass
class _ViewWater:
    """One view's sampled rays: where they meet the plane and whether that point may be water."""

    shape: tuple[int, int]
    dirs: np.ndarray
    pixels: np.ndarray
    t: np.ndarray
    """z-depth of the plane along each ray (inf where the ray does not go down to it)"""
    water: np.ndarray
    """the plane is met in range and no matched surface (the view's depth map) lies in front"""


def _view_water(view, plane: WaterPlane, max_range: float, step: int, depth_map, tol: float = 0.02):
    shape, dirs, (u, v) = _sample_rays(view, step)
    height = float(plane.height(view.centre[None])[0])
    denom = dirs @ plane.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(denom < 0, -height / denom, np.inf)
    reach = t * np.linalg.norm(dirs, axis=1)
    water = (height > 0) & np.isfinite(t) & (t > 0) & (reach <= max_range)
    matched = _map_lookup(depth_map, view, u, v)
    water &= ~((matched > 0) & (matched < t * (1.0 - tol)))  # stereo saw land in front
    return _ViewWater(shape, dirs, np.stack([u, v], -1), t, water)


def unconfirmed_over_water(
    mesh,
    views,
    samples: list[_ViewWater],
    depth_maps,
    step: int,
    tol: float = 0.05,
    min_views: int = 3,
    min_share: float = 0.3,
):
    """(F,) faces of the mesh to drop: seen by some view in front of water where that view's stereo
    found nothing, and confirmed by fewer than `min_views` views' depth maps or fewer than
    `min_share` of the views it projects into. Poisson bridges the
    unmatched water between matched shores with a surface of its own, and water matched by chance
    in one or two views leaves floaters over it; land is confirmed by many views."""
    centres = mesh.triangles_center
    over_water = np.zeros(len(centres), bool)
    confirmed = np.zeros(len(centres), np.int32)
    seen = np.zeros(len(centres), np.int32)
    for view, sample, dm in zip(views, samples, depth_maps, strict=True):
        p = (centres - view.centre) @ view.R.T
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p @ view.K.T)[:, :2] / z[:, None]
            row, col = np.floor(uv[:, 1] / step), np.floor(uv[:, 0] / step)
        inside = (z > 0) & (row >= 0) & (row < sample.shape[0]) & (col >= 0) & (col < sample.shape[1])
        idx = np.flatnonzero(inside)
        seen[idx] += 1
        k = row[idx].astype(np.int64) * sample.shape[1] + col[idx].astype(np.int64)
        over_water[idx] |= sample.water[k] & (z[idx] < sample.t[k])
        own = _map_lookup(dm, view, uv[idx, 0], uv[idx, 1])
        confirmed[idx] += (own > 0) & (np.abs(own - z[idx]) <= tol * z[idx])
    return over_water & ((confirmed < min_views) | (confirmed < min_share * seen))


def water_samples(mesh, view: PosedCamera, sample: _ViewWater):
    """(mask of shape (rows, cols), (M, 3) water points, (M, 2) their pixels) of one view: its
    water rays that no face of `mesh` stops before the plane (a hit beyond or under it does not)."""
    water, t, dirs = sample.water.copy(), sample.t, sample.dirs
    if water.any() and len(mesh.faces):
        idx = np.flatnonzero(water)
        origins = np.broadcast_to(view.centre, (len(idx), 3))
        hit = mesh.ray.intersects_first(origins, dirs[idx])
        ok = hit >= 0
        n = mesh.face_normals[hit[ok]]
        p0 = mesh.triangles[hit[ok], 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_mesh = np.einsum("ij,ij->i", p0 - view.centre, n) / np.einsum("ij,ij->i", dirs[idx[ok]], n)
        blocked = np.zeros(len(idx), bool)
        blocked[ok] = t_mesh < t[idx[ok]] * (1.0 - 1e-4)
        water[idx[blocked]] = False
    points = view.centre + t[water, None] * dirs[water]
    return water.reshape(sample.shape), points, sample.pixels[water]


def _basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane, with e1 x e2 = normal (counter-clockwise faces up)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, normal)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def water_surface(
    mesh,
    views: list[PosedCamera],
    images: list[np.ndarray],
    plane: WaterPlane,
    max_range: float,
    depth_maps: list[np.ndarray | None] | None = None,
    min_views: int = 3,
    min_share: float = 0.3,
    step_px: int = 4,
    max_cells: int = 200_000,
):
    """(the mesh less its unconfirmed faces over water, the water mesh in the model frame or None
    when no view sees water, WaterReport). Without depth maps (the sparse route) no face is
    dropped and water is wherever the mesh leaves the plane visible."""
    import trimesh

    if depth_maps is None:
        depth_maps = [None] * len(views)
    samples = [_view_water(v, plane, max_range, step_px, dm) for v, dm in zip(views, depth_maps, strict=True)]
    dropped = 0
    if any(dm is not None for dm in depth_maps):
        drop = unconfirmed_over_water(
            mesh, views, samples, depth_maps, step_px, min_views=min_views, min_share=min_share
        )
        dropped = int(drop.sum())
        if dropped:
            mesh = mesh.submesh([np.flatnonzero(~drop)], append=True)
    masks, points, colours, total = [], [], [], 0
    for view, image, sample in zip(views, images, samples, strict=True):
        mask, pts, pix = water_samples(mesh, view, sample)
        masks.append(mask)
        total += mask.size
        if len(pts):
            points.append(pts)
            sy, sx = image.shape[0] / view.height, image.shape[1] / view.width
            r = np.clip((pix[:, 1] * sy).astype(np.int64), 0, image.shape[0] - 1)
            c = np.clip((pix[:, 0] * sx).astype(np.int64), 0, image.shape[1] - 1)
            colours.append(image[r, c])
    if not points:
        return mesh, None, WaterReport(0, 0.0, 0.0, dropped)
    pts = np.concatenate(points)
    e1, e2 = _basis(plane.normal)
    ab = np.stack([pts @ e1, pts @ e2], -1)
    lo, hi = ab.min(0), ab.max(0)
    # as fine as the nearest camera resolves, as coarse as max_cells needs
    heights = np.array([plane.height(v.centre[None])[0] for v in views])
    focal = np.array([v.K[0, 0] for v in views])
    above = heights > 0
    finest = float(np.min(heights[above] * step_px / focal[above]))
    area = float(np.prod(np.maximum(hi - lo, finest)))
    cell = max(finest, float(np.sqrt(area / max_cells)))
    n_a, n_b = (np.ceil((hi - lo) / cell).astype(np.int64) + 1).tolist()
    while n_a * n_b > 4 * max_cells:  # a long, thin coast: the bounding box is mostly land
        cell *= 1.25
        n_a, n_b = (np.ceil((hi - lo) / cell).astype(np.int64) + 1).tolist()
    ia, ib = np.meshgrid(np.arange(n_a), np.arange(n_b), indexing="ij")
    centres_ab = np.stack([lo[0] + (ia.ravel() + 0.5) * cell, lo[1] + (ib.ravel() + 0.5) * cell], -1)
    base = plane.normal * plane.offset
    centres = base + centres_ab[:, :1] * e1 + centres_ab[:, 1:] * e2
    is_water = np.zeros(len(centres), bool)
    for view, mask in zip(views, masks, strict=True):
        todo = np.flatnonzero(~is_water)
        if not len(todo) or not mask.any():
            continue
        p = (centres[todo] - view.centre) @ view.R.T
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p @ view.K.T)[:, :2] / z[:, None]
            row = np.floor(uv[:, 1] / step_px)
            col = np.floor(uv[:, 0] / step_px)
        inside = (z > 0) & (row >= 0) & (row < mask.shape[0]) & (col >= 0) & (col < mask.shape[1])
        inside &= np.linalg.norm(centres[todo] - view.centre, axis=1) <= max_range
        sel = todo[inside]
        is_water[sel] = mask[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    cells = np.flatnonzero(is_water)
    if not len(cells):
        return mesh, None, WaterReport(0, cell, 0.0, dropped)
    ca, cb = cells // n_b, cells % n_b
    # corners (a, b), (a+1, b), (a+1, b+1), (a, b+1) on the (n_a+1) x (n_b+1) vertex grid
    row = n_b + 1
    corner = np.stack([ca * row + cb, (ca + 1) * row + cb, (ca + 1) * row + cb + 1, ca * row + cb + 1], -1)
    used, inverse = np.unique(corner.ravel(), return_inverse=True)
    quads = inverse.reshape(-1, 4)
    va, vb = used // (n_b + 1), used % (n_b + 1)
    vertices = base + (lo[0] + va[:, None] * cell) * e1 + (lo[1] + vb[:, None] * cell) * e2
    # the two triangles of a cell side by side
    faces = np.stack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], 1).reshape(-1, 3)
    colour = np.median(np.concatenate(colours), axis=0).astype(np.uint8)
    water = trimesh.Trimesh(
        vertices=vertices,
        faces=faces,
        vertex_colors=np.tile(np.append(colour, 255), (len(vertices), 1)),
        process=False,
    )
    seen = sum(int(m.sum()) for m in masks)
    return mesh, water, WaterReport(len(faces), cell, seen / max(total, 1), dropped)
