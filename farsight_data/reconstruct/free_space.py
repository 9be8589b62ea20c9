"""Free-space consistency: what the depth maps saw through cannot be there.

A depth map that records a surface at depth d along a pixel's ray says the ray is empty up to d.
A fused point, or a mesh face, that sits on that ray well in front of d contradicts the map: it
is a floater that fusion kept (several maps wrong the same way: a repeated window grid, the
sky's edge) or a surface Poisson invented across a gap (the bulge past a building's silhouette,
a hull closed around the cameras of a close fly-by).

Only map pixels that another view's map agrees with, from a direction at least `min_angle_deg`
away, vote (consistent_maps; the views asked are the nearest and, for what those cannot see from
that angle, views farther along the path: voting_neighbours): a wrong match, or a depth that
forward motion leaves unconstrained, would carve real surfaces. A map votes for every point that
lands on it: "seen through" where the nearest depth over the 3x3 map pixels around the point's
projection is beyond the point by more than `tolerance` of its depth (the 3x3 minimum keeps edges
and thin things, a pole or a tree, from being voted away by the background beside them),
"confirmed" where the map's depth is within the tolerance; where the point's own pixel has no
depth (a hole: no match, not necessarily empty) the map says nothing, whatever lies beside it. An
item seen through by at least `min_views` maps and by more maps than confirm it is removed. (The
visibility rule of volumetric fusion, e.g. Merrell et al. 2007, "Real-time visibility-based
fusion of depth maps", applied as a filter.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..render.camera import PosedCamera


@dataclass(frozen=True)
class FreeSpaceConfig:
    tolerance: float = 0.05
    """a map sees past a point where its nearest depth around it is beyond the point by more
    than this fraction of the point's depth; 0 turns the filter off"""
    min_views: int = 2
    """a point or face is removed only where at least this many maps see past it (and more maps
    see past it than confirm it)"""
    min_angle_deg: float = 2.0
    """a map pixel votes only where another view's map agrees with it from at least this angle
    (its depth is triangulated, not guessed)"""

    def __post_init__(self) -> None:
        from ..config import check_range

        check_range("free_space.tolerance", self.tolerance, 0.0, 1.0)
        check_range("free_space.min_views", self.min_views, 1, 1000, integer=True)
        check_range("free_space.min_angle_deg", self.min_angle_deg, 0.0, 45.0)


def _nearest_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32: the smallest depth over each pixel's 3x3 neighbourhood (holes left out), 0
    where the pixel itself has none (a hole may hide a nearer surface: a road seen at a grazing
    angle, matched in patches, with the facades far behind it in the gaps)."""
    import cv2

    d = np.where(depth > 0, depth, np.inf).astype(np.float32)
    d = cv2.erode(d, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    return np.where(depth > 0, d, 0.0).astype(np.float32)


def on_map(view: PosedCamera, points: np.ndarray, shape: tuple[int, int]):
    """(index of the points in front of `view` that land on its map grid, their map rows and
    columns, their depths). COLMAP's map grid: map[r, c] is the depth at the image point (c, r),
    K scaled to the map's size."""
    h, w = shape
    p = (points - view.centre) @ view.R.T
    z = p[:, 2]
    front = np.flatnonzero(z > 0)
    uv = p[front] @ view.K.T
    c = np.rint(uv[:, 0] / uv[:, 2] * (w / view.width))
    r = np.rint(uv[:, 1] / uv[:, 2] * (h / view.height))
    inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    idx = front[inside]
    return idx, r[inside].astype(np.int64), c[inside].astype(np.int64), z[idx]


def voting_neighbours(
    i: int, centres: np.ndarray, axes: np.ndarray, neighbours: int
) -> tuple[list[int], list[int]]:
    """(near, far): the views that may confirm view i's map (consistent_maps). Of those facing
    roughly its way, near: the `neighbours` nearest; far: up to as many more at doubling
    distances (the first view at least twice as far as the nearest, the next twice as far as
    that, ...). The far ones give the angle that the surface far ahead of a forward-moving camera
    needs (60 m ahead, a neighbour 2 m behind sees it from under half a degree)."""
    distance = np.linalg.norm(centres - centres[i], axis=1)
    order = [int(j) for j in np.argsort(distance, kind="stable") if j != i and axes[j] @ axes[i] > 0.3]
    near, far = order[:neighbours], []
    if not near:
        return near, far
    reach = 2.0 * max(float(distance[near[0]]), 1e-12)
    for j in order[neighbours:]:
        if len(far) >= neighbours:
            break
        if distance[j] >= reach:
            far.append(j)
            reach = 2.0 * float(distance[j])
    return near, far


def consistent_maps(
    maps: list[tuple[PosedCamera, Path]], tolerance: float, min_angle_deg: float, neighbours: int = 4
) -> list[tuple[PosedCamera, np.ndarray]]:
    """Each view's depth map keeping only the pixels that another view's map agrees with (its
    point, seen from one of its near voting_neighbours, lands where that view's own depth is within
    `tolerance`) from a direction at least `min_angle_deg` away: a wrong match in one map must not
    vote, nor a depth the views barely constrain (near the epipole of forward motion, where any far
    depth reprojects about where it should). A pixel that no near view sees from that angle (the
    surface far ahead of a camera moving forward) may be confirmed by a far one instead."""
    from .colmap_io import read_map

    depths = [read_map(path) for _, path in maps]
    views = [v for v, _ in maps]
    centres = np.array([v.centre for v in views])
    axes = np.array([v.axis for v in views])
    out = []
    for i, (view, depth) in enumerate(zip(views, depths, strict=True)):
        h, w = depth.shape
        rows, cols = np.nonzero(depth > 0)
        d = depth[rows, cols].astype(np.float64)
        rays = np.column_stack([cols * view.width / w, rows * view.height / h, np.ones(len(d))])
        X = view.centre + (rays @ np.linalg.inv(view.K).T * d[:, None]) @ view.R
        agreed = np.zeros(len(d), bool)
        near, far = voting_neighbours(i, centres, axes, neighbours)
        checkable = np.zeros(len(d), bool)  # some near view sees the point from a wide angle
        min_cos = np.cos(np.radians(min_angle_deg))
        a = X - view.centre
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        for j in near + far:
            idx, r, c, z = on_map(views[j], X, depths[j].shape)
            other = depths[j][r, c]
            b = X[idx] - views[j].centre
            wide = np.einsum("ij,ij->i", a[idx], b) <= min_cos * np.linalg.norm(b, axis=1)
            if j in near:
                checkable[idx[wide]] = True
            else:  # a far view checks only what no near one could
                wide &= ~checkable[idx]
            agreed[idx[(other > 0) & (np.abs(other - z) <= tolerance * z) & wide]] = True
        kept = np.zeros_like(depth)
        kept[rows[agreed], cols[agreed]] = depth[rows[agreed], cols[agreed]]
        out.append((view, kept))
    return out


def free_space_votes(
    points: np.ndarray, maps: list[tuple[PosedCamera, np.ndarray]], tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """(seen through, confirmed): per point of (N, 3) model-frame `points`, how many of the depth
    maps (each a view and its (h, w) depth at the view's size or a working size under it) see past
    it, and how many put a surface at it."""
    through = np.zeros(len(points), np.int32)
    confirmed = np.zeros(len(points), np.int32)
    for view, depth in maps:
        nearest = _nearest_depth(depth)
        idx, r, c, z = on_map(view, points, depth.shape)
        beyond = nearest[r, c]
        through[idx[beyond > z * (1.0 + tolerance)]] += 1  # 0: no depth at its pixel, no vote
        own = depth[r, c]
        confirmed[idx[(own > 0) & (np.abs(own - z) <= tolerance * z)]] += 1
    return through, confirmed


def seen_through(
    points: np.ndarray, maps: list[tuple[PosedCamera, np.ndarray]], config: FreeSpaceConfig
) -> np.ndarray:
    """(N,) bool: the points the maps see through (removed by the dense stage)."""
    if config.tolerance <= 0 or not len(points):
        return np.zeros(len(points), bool)
    through, confirmed = free_space_votes(points, maps, config.tolerance)
    return (through >= config.min_views) & (through > confirmed)


def carve_mesh(mesh, maps: list[tuple[PosedCamera, np.ndarray]], config: FreeSpaceConfig):
    """(mesh without the faces the maps see through, faces removed): a face goes where its centre
    or any of its corners is seen through (a large face Poisson spans across a gap near the
    cameras can have its centre outside every view). The pieces this leaves are the caller's to
    prune."""
    F = len(mesh.faces)
    both = seen_through(np.concatenate([mesh.triangles_center, mesh.vertices]), maps, config)
    gone = both[:F] | both[F:][mesh.faces].any(axis=1)
    if not gone.any():
        return mesh, 0
    return mesh.submesh([np.flatnonzero(~gone)], append=True, repair=False), int(gone.sum())
