"""The texture stage: the footage's own appearance on the mesh, one texture atlas.

1. Visibility: every registered view casts a ray through each pixel (Embree, through trimesh);
   a face is visible in a view where its centre projects onto a pixel whose ray hits at the
   face's depth (within `visibility_tol`). Its score there is its projected area in pixels.
2. View choice per face (best view with photo-consistency, after Waechter et al. 2014): the face's
   colour in each of its `candidates` best views is compared with their per-channel median; views
   that differ by more than `consistency` grey levels (a car that drove by, a person, a reflection)
   are dropped; the highest-scoring remaining view textures the face.
3. Atlas: each face gets its own square cell of `texels_per_face`^2 texels; the triangle spans the
   cell's lower-left half, inset by half a texel, and every texel of the cell (outside the triangle
   too) takes the colour of the point of the face's plane under it, so bilinear filtering at the
   triangle's edges reads colours of the same surface. Cells follow the faces' 3D Morton order in a
   2D Morton layout, so the coarser mipmap levels average neighbouring surface, not random faces.

Rendered unlit (city.json "shading": "unlit"), the mesh shows each frame's pixels where that frame
was chosen.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import FarsightError
from ..memory import release
from ..render.camera import PosedCamera, pixel_rays
from .mesh import face_colours

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TextureConfig:
    method: Literal["atlas", "vertex"] = "atlas"
    """atlas: per-face texture from the best consistent view; vertex: the fused points' colours on
    the mesh vertices (coarse)"""
    texels_per_face: int = 4
    """side of each face's texture cell, texels"""
    candidates: int = 5
    """views per face kept for the photo-consistency vote"""
    consistency: float = 40.0
    """a view whose face colour differs from the candidates' median by more (grey levels, any
    channel) is not used for that face"""
    visibility_tol: float = 0.01
    """a face is visible where the pixel's ray hits within this fraction of the face's depth"""
    max_atlas_px: int = 16384
    """largest atlas side; more faces than fit are an error (raise texels_per_face's cost instead)"""
    level_exposure: bool = True
    """divide each view's colours by its exposure gain (view_gains), so faces textured from
    different frames agree and the render matches every frame, not only the one a face came from"""


def _morton(ints: np.ndarray, bits: int) -> np.ndarray:
    """Interleave the bits of (N, D) non-negative ints -> (N,) uint64 Morton codes."""
    n, d = ints.shape
    code = np.zeros(n, np.uint64)
    for b in range(bits):
        for k in range(d):
            code |= ((ints[:, k].astype(np.uint64) >> np.uint64(b)) & np.uint64(1)) << np.uint64(b * d + k)
    return code


def _demorton2(k: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.zeros(len(k), np.int64)
    y = np.zeros(len(k), np.int64)
    k = k.astype(np.uint64)
    for b in range(bits):
        x |= ((k >> np.uint64(2 * b)) & np.uint64(1)).astype(np.int64) << b
        y |= ((k >> np.uint64(2 * b + 1)) & np.uint64(1)).astype(np.int64) << b
    return x, y


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W, 3) uint8 at continuous coordinates (pixel centres at +0.5) -> (N, 3) float32."""
    h, w = image.shape[:2]
    fx = np.clip(x - 0.5, 0, w - 1.001)
    fy = np.clip(y - 0.5, 0, h - 1.001)
    x0, y0 = fx.astype(np.int64), fy.astype(np.int64)
    ax, ay = (fx - x0)[:, None], (fy - y0)[:, None]
    im = image.astype(np.float32)
    top = im[y0, x0] * (1 - ax) + im[y0, x0 + 1] * ax
    bottom = im[y0 + 1, x0] * (1 - ax) + im[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bottom * ay


def _project(view: PosedCamera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) continuous pixel coordinates and (N,) depth of model-frame points in `view`."""
    p = (points - view.centre) @ view.R.T
    z = p[:, 2]
    uv = p @ view.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return uv[:, :2] / uv[:, 2:3], z


def face_visibility(
    mesh,
    views: list[PosedCamera],
    images: list[np.ndarray],
    config: TextureConfig,
    depth_maps: list[np.ndarray | None] | None = None,
):
    """Per face, its `candidates` best views: (F, k) view index (-1 none), score, and (F, k, 3) colour.
    With the views' dense depth maps, a view whose own depth at the face disagrees with it (the mesh
    bulges past a silhouette there, so the pixel shows what lies behind) scores 1% of its area."""
    from tqdm import tqdm

    F, k = len(mesh.faces), config.candidates
    best_view = np.full((F, k), -1, np.int32)
    best_score = np.zeros((F, k), np.float32)
    best_colour = np.zeros((F, k, 3), np.float32)
    centres = mesh.triangles_center
    tri = mesh.triangles
    intersector = mesh.ray
    for vi, (view, image) in enumerate(
        tqdm(list(zip(views, images, strict=True)), desc="texture views", unit="view", disable=None)
    ):
        own_map = depth_maps[vi] if depth_maps is not None else None
        seen = _faces_seen(mesh, intersector, centres, tri, view, image, config, own_map)
        release()  # one view's ray and projection arrays (hundreds of MB at 1920x1080) before the next
        if seen is None:
            continue
        idx, area, colour = seen
        # insert into the face's top-k by score
        worst = np.argmin(best_score[idx], axis=1)
        better = area > best_score[idx, worst]
        sel, w = idx[better], worst[better]
        best_view[sel, w] = vi
        best_score[sel, w] = area[better]
        best_colour[sel, w] = colour[better]
    return best_view, best_score, best_colour


def _faces_seen(mesh, intersector, centres, tri, view: PosedCamera, image, config, own_map):
    """The faces `view` sees (their centres land on a pixel whose ray hits them): (face indices,
    projected area in pixels, x 0.01 where the view's own depth map disagrees, colour), or None."""
    # one ray per pixel centre: the hit distance along each ray, in model units
    rays_cam = pixel_rays(view.K, view.width, view.height).reshape(-1, 3)
    dirs = rays_cam @ view.R  # camera -> model frame
    origins = np.broadcast_to(view.centre, dirs.shape)
    hit_face = intersector.intersects_first(origins, dirs)
    hit_z = np.zeros(len(dirs))
    ok = hit_face >= 0
    # z-depth of the hit: intersect the ray with the hit face's plane
    n = mesh.face_normals[hit_face[ok]]
    p0 = tri[hit_face[ok], 0]
    t = np.einsum("ij,ij->i", p0 - view.centre, n) / np.einsum("ij,ij->i", dirs[ok], n)
    hit_z[ok] = t  # rays_cam has z = 1, so the ray parameter is the z-depth
    depth = hit_z.reshape(view.height, view.width)
    uvf, z = _project(view, centres)
    col = np.floor(uvf[:, 0])
    row = np.floor(uvf[:, 1])
    inside = (z > 0) & (col >= 0) & (col < view.width) & (row >= 0) & (row < view.height)
    idx = np.flatnonzero(inside)
    d = depth[row[idx].astype(np.int64), col[idx].astype(np.int64)]
    vis = (d > 0) & (np.abs(d - z[idx]) <= config.visibility_tol * z[idx])
    idx = idx[vis]
    if not len(idx):
        return None
    # projected area in pixels
    puv = np.stack([_project(view, tri[idx, j])[0] for j in range(3)], 1)
    e1, e2 = puv[:, 1] - puv[:, 0], puv[:, 2] - puv[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    if own_map is not None:
        # COLMAP's map grid: map[r, c] is the depth at the image point (c, r) (colmap_io)
        # (a map at a working size smaller than the frame: K scaled to it, as COLMAP's fusion does)
        dm = own_map
        sy, sx = dm.shape[0] / view.height, dm.shape[1] / view.width
        mr = np.clip(np.rint(uvf[idx, 1] * sy).astype(np.int64), 0, dm.shape[0] - 1)
        mc = np.clip(np.rint(uvf[idx, 0] * sx).astype(np.int64), 0, dm.shape[1] - 1)
        own = dm[mr, mc]
        confirmed = (own > 0) & (np.abs(own - z[idx]) <= 0.05 * z[idx])
        area = np.where(confirmed, area, 0.01 * area)
    colour = _bilinear(image, uvf[idx, 0], uvf[idx, 1])
    return idx, area, colour


def choose_views(best_view, best_score, best_colour, consistency: float) -> np.ndarray:
    """(F,) the view that textures each face (-1: none sees it)."""
    valid = best_view >= 0
    masked = np.where(valid[..., None], best_colour, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # faces no view sees: all-NaN rows
        median = np.nanmedian(masked, axis=1, keepdims=True)
        deviation = np.nanmax(np.abs(masked - median), axis=2)
    consistent = valid & (deviation <= consistency)
    # faces whose views all disagree (e.g. seen twice, once with a car on it): keep the best anyway
    none = ~consistent.any(axis=1) & valid.any(axis=1)
    consistent[none] = valid[none]
    score = np.where(consistent, best_score, -1.0)
    pick = np.argmax(score, axis=1)
    chosen = best_view[np.arange(len(pick)), pick]
    chosen[~valid.any(axis=1)] = -1
    return chosen


def texture_mesh(
    mesh,
    views: dict[str, PosedCamera],
    image_dir: Path,
    config: TextureConfig,
    depth_dir: Path | None = None,
):
    """A copy of `mesh` (model frame) with UVs and a texture atlas from the views' images (and
    their COLMAP depth maps in `depth_dir`, where dense stereo ran)."""
    from .colmap_io import map_name, read_map

    if config.method == "vertex":
        return mesh, {"faces": len(mesh.faces), "faces_seen": len(mesh.faces), "atlas_px": [0, 0], "views": 0}

    import trimesh
    from PIL import Image

    names = sorted(views)
    view_list = [views[n] for n in names]
    images = []
    for n in names:
        with Image.open(Path(image_dir) / n) as im:
            images.append(np.asarray(im.convert("RGB")))
    depth_maps = None
    if depth_dir is not None:
        depth_maps = [
            read_map(Path(depth_dir) / map_name(n)) if (Path(depth_dir) / map_name(n)).exists() else None
            for n in names
        ]
    best_view, best_score, best_colour = face_visibility(mesh, view_list, images, config, depth_maps)
    del depth_maps
    release()
    gains = np.ones((len(names), 3), np.float32)
    if config.level_exposure:
        gains = view_gains(best_view, best_colour, len(names))
        best_colour = best_colour / gains[np.maximum(best_view, 0)]
    chosen = choose_views(best_view, best_score, best_colour, config.consistency)
    F, s = len(mesh.faces), config.texels_per_face
    cell_x, cell_y, W, H = _atlas_cells(mesh, config)
    atlas = np.zeros((H, W, 3), np.uint8)
    # texel grid of a cell: parameters (a, b) of the face plane, V0 + a (V1 - V0) + b (V2 - V0)
    ta, tb = np.meshgrid(np.arange(s), np.arange(s), indexing="xy")
    pa = (ta.ravel() / (s - 1)).astype(np.float64)
    pb = (tb.ravel() / (s - 1)).astype(np.float64)
    tri = mesh.triangles
    fx, fy = cell_x * s, cell_y * s  # cell origin, texels (x right, y down in the image)
    chunk = 100_000
    fallback = np.asarray(face_colours(mesh), np.float32)  # faces no view sees
    for start in range(0, F, chunk):
        sl = slice(start, min(F, start + chunk))
        t = tri[sl]
        pts = (
            t[:, None, 0]
            + pa[None, :, None] * (t[:, None, 1] - t[:, None, 0])
            + pb[None, :, None] * (t[:, None, 2] - t[:, None, 0])
        )  # (n, s*s, 3)
        colours = np.repeat(fallback[sl][:, None, :], s * s, axis=1)
        fv = chosen[sl]
        for vi in np.unique(fv[fv >= 0]):
            m = fv == vi
            p = pts[m].reshape(-1, 3)
            uv, _ = _project(view_list[vi], p)
            colours[m] = _bilinear(images[vi], uv[:, 0], uv[:, 1]).reshape(-1, s * s, 3) / gains[vi]
        xs = (fx[sl][:, None] + ta.ravel()[None, :]).ravel()
        ys = (fy[sl][:, None] + tb.ravel()[None, :]).ravel()
        atlas[ys, xs] = np.clip(np.rint(colours.reshape(-1, 3)), 0, 255).astype(np.uint8)
    # per-face vertices: the triangle's corners at texel centres of its cell
    corner_uv = np.array([[0.5, 0.5], [s - 0.5, 0.5], [0.5, s - 0.5]])
    ux = fx[:, None] + corner_uv[None, :, 0]
    uy = fy[:, None] + corner_uv[None, :, 1]
    uv = np.stack([ux / W, 1.0 - uy / H], -1).reshape(-1, 2)  # trimesh/OpenGL: v = 0 at the bottom
    vertices = tri.reshape(-1, 3)
    faces = np.arange(3 * F).reshape(F, 3)
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(atlas), metallicFactor=0.0, roughnessFactor=1.0
    )
    out = trimesh.Trimesh(
        vertices=vertices,
        faces=faces,
        visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
        process=False,
    )
    seen = int((chosen >= 0).sum())
    log.info("textured %d of %d faces from %d views (%dx%d atlas)", seen, F, len(names), W, H)
    spread = float(np.exp(np.ptp(np.log(gains.mean(1))))) if len(names) else 1.0
    return out, {
        "faces": F,
        "faces_seen": seen,
        "atlas_px": [W, H],
        "views": len(names),
        "exposure_spread": spread,
    }


def _atlas_cells(mesh, config: TextureConfig):
    """(cell x, cell y per face, atlas width, height in texels): one square cell of
    texels_per_face per face, faces in 3D Morton order of their centres laid out in 2D Morton order
    of the cells (neighbours in space stay neighbours in the atlas)."""
    F, s = len(mesh.faces), config.texels_per_face
    # a power-of-two square of cells in Morton order; the first half of the indices fills its top
    # half, so a face count under half the square needs only half the rows
    side_cells = 1 << int(np.ceil(np.log2(max(1.0, np.sqrt(F)))))
    rows_cells = side_cells // 2 if F <= side_cells * side_cells // 2 else side_cells
    if side_cells * s > config.max_atlas_px:
        raise FarsightError(
            f"{F} faces need a {side_cells * s} px atlas, over max_atlas_px {config.max_atlas_px}; "
            "lower texels_per_face"
        )
    bits = int(np.log2(side_cells))
    # spatially coherent order: faces by 3D Morton code of their centres, cells by 2D Morton index
    c = mesh.triangles_center
    q = ((c - c.min(0)) / max(float(np.ptp(c, axis=0).max()), 1e-9) * ((1 << 20) - 1)).astype(np.int64)
    order = np.argsort(_morton(q, 20), kind="stable")
    rank = np.empty(F, np.uint64)
    rank[order] = np.arange(F, dtype=np.uint64)
    cell_x, cell_y = _demorton2(rank, bits)  # faces keep their order (labels index them)
    W, H = side_cells * s, rows_cells * s
    return cell_x, cell_y, W, H


GAIN_FACES = 200_000
"""the exposure gains (three numbers a view) are solved over at most this many of the faces seen
by two or more views, a regular subsample (every n-th): on millions of faces the medians over all
of them held more memory than the rest of the texture stage"""


def view_gains(best_view: np.ndarray, best_colour: np.ndarray, n_views: int, iterations: int = 10):
    """(V, 3) exposure gain of each view and channel, from the faces seen by two or more of their
    candidate views: log c_fv = log a_f + log g_v (a_f the face's levelled colour), solved in log
    space by alternating medians (a face's over its views, a view's over its faces: a face placed
    wrongly, or occluded in one view, differs by far more than an exposure and must not pull the
    gains; means gave a x1.5 spread on fixed-exposure footage of an approach), with the median log
    gain 0 (the footage's typical exposure kept). A global levelling per view: Waechter et al.
    (2014) also level seams locally with per-vertex offsets, which is not done here.

    best_view: (F, k) view index per candidate (-1 none); best_colour: (F, k, 3) the face's colour
    in that view. Over at most GAIN_FACES faces."""
    valid = best_view >= 0
    multi = np.flatnonzero(valid.sum(1) >= 2)
    gains = np.zeros((n_views, 3))
    if not len(multi):
        return np.ones((n_views, 3), np.float32)
    if len(multi) > GAIN_FACES:
        multi = multi[:: -(-len(multi) // GAIN_FACES)]
    ok = valid[multi]
    vi = np.where(ok, best_view[multi], 0)
    logc = np.log(np.maximum(best_colour[multi], 1.0))  # (F', k, 3); 1 grey level floor
    seen = [np.flatnonzero((vi == v) & ok) for v in range(n_views)]  # flat (face, slot) indices
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(iterations):
            face = np.nanmedian(np.where(ok[..., None], logc - gains[vi], np.nan), axis=1)  # (F', 3)
            resid = (logc - face[:, None, :]).reshape(-1, 3)
            for v, idx in enumerate(seen):
                gains[v] = np.median(resid[idx], axis=0) if len(idx) else 0.0
            used = np.array([len(idx) > 0 for idx in seen])
            gains[used] -= np.median(gains[used], axis=0)
    return np.exp(gains).astype(np.float32)
