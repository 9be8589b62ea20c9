"""Face labels of reconstructed meshes: one class per surface region, or the user's own labels.

Heuristic (`labels="heuristic"`), in the world frame (metres, z up):

1. Regions: faces (vertices merged) are grouped by orientation (up-facing: |n_z| > 0.85;
   vertical: |n_z| < 0.35; sloped otherwise) and joined across shared edges while they keep it
   (region growing on the mesh's face adjacency), so a label is decided once per surface.
2. Each face votes: ground when up-facing within `ground_height_m` of the local ground (5th
   percentile of face heights per 25 m cell), building when vertical or higher than
   `roof_height_m`, object otherwise; a region takes its area-weighted majority.
3. Terrain (`terrain`): a sloped region (32-70 degrees) of at least `max_object_m2` that is not
   man-made-flat (under `planar_share` of its area facing one of its four main directions, normals
   binned by 30 degrees of azimuth and 15 of elevation) is ground: hillsides, embankments; walls
   (steeper than 70 degrees) and flat pitched roofs stay building.
4. Green regions (G > 1.1 R and G > 1.1 B, area-weighted) that are not man-made-flat: vegetation.
5. Faces of small regions (under `min_facade_m2`: the pieces a noisy surface breaks into) take the
   area-weighted majority class of their neighbours. `tops` (off by default) also turns raised
   up-facing surfaces bordered mostly by ground into ground (hill tops), at a cost on cities.

Water (flat, low, featureless) is ground by rule 2: DESIGN's classes have no water. Measured once by
hand on a 24-frame version of the orbit of tests/test_dense.py (labels of the built city against the
true city's, pixels of every 4th source camera): 85.2% agree (88.1% without the terrain rule, which
takes Poisson-rounded building corners for slopes; 77.4% for the per-face rule this replaced; 83.3%
with `tops`).

User labels (`labels_file`): a `.npy` or text file of one class id per face of the mesh given with
--mesh (in its face order; for a file of several parts, parts in order of their node names), or a
JSON object {node name: class id} for a mesh file whose named parts carry the classes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import semantics as sem
from ..errors import FarsightError


@dataclass(frozen=True)
class LabelConfig:
    ground_height_m: float = 0.6
    """up-facing faces this close to the local ground vote ground"""
    roof_height_m: float = 2.5
    """faces higher than this above the local ground (or vertical) vote building"""
    planar_share: float = 0.6
    """a surface with at least this share of its area facing one of its four main directions
    (normals binned by 30 degrees of azimuth and 15 of elevation) is man-made-flat"""
    min_facade_m2: float = 15.0
    """regions smaller than this are fragments: they take their neighbours' class"""
    max_object_m2: float = 40.0
    """sloped regions smaller than this are never terrain"""
    terrain: bool = True
    """rough sloped surfaces (32-70 degrees, not man-made-flat) are ground: hillsides"""
    tops: bool = False
    """raised up-facing surfaces bordered mostly by ground are hill tops (ground)"""
    cell_m: float = 25.0
    """cell of the local ground estimate"""


def surface_regions(mesh) -> np.ndarray:
    """(F,) region id per face: connected faces of one orientation class (see the module docstring)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nz = np.abs(mesh.face_normals[:, 2])
    orient = np.where(nz > 0.85, 0, np.where(nz < 0.35, 1, 2))
    pairs = mesh.face_adjacency
    same = orient[pairs[:, 0]] == orient[pairs[:, 1]]
    p = pairs[same]
    n = len(mesh.faces)
    graph = coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _local_ground(centres: np.ndarray, cell_m: float) -> np.ndarray:
    cells = np.floor(centres[:, :2] / cell_m).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(inverse.max() + 2))
    ground = np.empty(inverse.max() + 1)
    for k in range(len(ground)):
        ground[k] = np.percentile(centres[order[bounds[k] : bounds[k + 1]], 2], 5)
    return ground[inverse]


AZIMUTH_BIN_DEG = 30.0
ELEVATION_BIN_DEG = 15.0


def _dominant_normal_share(normals, regions, area, count, top: int = 4) -> np.ndarray:
    """(R,) share of each region's area whose normal falls in the region's `top` fullest direction
    bins: near 1 for walls and roofs (a few planes, rounded corners aside), low for rough terrain."""
    azimuth = np.degrees(np.arctan2(normals[:, 1], normals[:, 0])) % 360.0
    elevation = np.degrees(np.arcsin(np.clip(normals[:, 2], -1, 1))) + 90.0
    n_el = int(np.ceil(180.0 / ELEVATION_BIN_DEG))
    n_bins = int(np.ceil(360.0 / AZIMUTH_BIN_DEG)) * n_el
    el_bin = np.minimum(n_el - 1, (elevation / ELEVATION_BIN_DEG).astype(np.int64))
    bins = np.floor(azimuth / AZIMUTH_BIN_DEG).astype(np.int64) * n_el + el_bin
    key = regions.astype(np.int64) * n_bins + bins
    uniq, inverse = np.unique(key, return_inverse=True)
    sums = np.bincount(inverse.ravel(), area)
    region_of = uniq // n_bins
    order = np.lexsort((-sums, region_of))
    first = np.searchsorted(region_of[order], region_of[order])
    rank = np.arange(len(order)) - first
    keep = order[rank < top]
    dominant = np.bincount(region_of[keep], sums[keep], count)
    return dominant / np.maximum(np.bincount(regions, area, count), 1e-12)


def _components(mesh, member: np.ndarray) -> np.ndarray:
    """(F,) id of the connected piece of `member` faces each face is in (-1 for the others)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pairs = mesh.face_adjacency
    p = pairs[member[pairs[:, 0]] & member[pairs[:, 1]]]
    n = len(mesh.faces)
    graph = coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(n, n))
    ids = connected_components(graph, directed=False)[1]
    return np.where(member, ids, -1)


def heuristic_labels(mesh_world, colours: np.ndarray, config: LabelConfig = LabelConfig()) -> np.ndarray:
    """(F,) uint8 class per face of a mesh in world metres; colours: (F, 3) face colours."""
    import trimesh

    n = len(mesh_world.faces)
    if n == 0:
        return np.zeros(0, np.uint8)
    # geometry only, vertices merged: a textured mesh has its own vertices per face (per-face UVs),
    # which would leave no face adjacent to another (merge_vertices keeps the faces' order)
    mesh_world = trimesh.Trimesh(mesh_world.vertices, mesh_world.faces, process=False)
    mesh_world.merge_vertices()
    regions = surface_regions(mesh_world)
    centres = mesh_world.triangles_center
    area = mesh_world.area_faces
    height = centres[:, 2] - _local_ground(centres, config.cell_m)
    nz = np.abs(mesh_world.face_normals[:, 2])
    count = regions.max() + 1
    r_area = np.bincount(regions, area, count)
    w = np.maximum(r_area, 1e-12)

    def mean(values):
        return np.bincount(regions, values * area, count) / w

    r_colour = np.stack([mean(colours[:, i].astype(np.float64)) for i in range(3)], 1)
    r_flat = _dominant_normal_share(mesh_world.face_normals, regions, area, count) >= config.planar_share
    red, green_, blue = r_colour.T
    r_green = (green_ > 1.1 * red) & (green_ > 1.1 * blue)
    # per face first (height above the local ground and orientation), then one class per region:
    # the area-weighted majority of its faces
    up = nz > 0.85
    face = np.full(n, sem.OBJECT, np.uint8)
    face[(height > config.roof_height_m) | (nz < 0.35)] = sem.BUILDING
    face[up & (height < config.ground_height_m)] = sem.GROUND
    votes = np.zeros((count, 5))
    np.add.at(votes, (regions, face), np.maximum(area, 1e-12))  # degenerate faces still vote
    labels = (np.argmax(votes[:, 1:], axis=1) + 1).astype(np.uint8)
    # rough steep surfaces are terrain, man-made-flat ones walls and pitched roofs
    r_nz = mean(nz)
    sloped = (r_nz >= 0.35) & (r_nz < 0.85)  # 32-70 degrees: hillsides, pitched roofs, not walls
    if config.terrain:
        labels[sloped & ~r_flat & (r_area >= config.max_object_m2)] = sem.GROUND
    labels[r_green & ~r_flat] = sem.VEGETATION
    out = labels[regions]
    roofs = (out == sem.BUILDING) & (nz >= 0.35)
    out = _absorb_fragments(mesh_world, out, r_area[regions] < config.min_facade_m2, area)
    if config.tops:
        out = _tops_of_terrain(mesh_world, out, regions, roofs, area)
    return out


def _tops_of_terrain(mesh, labels, regions, candidate, area, rounds: int = 10) -> np.ndarray:
    """Raised up-facing or sloped "roofs" whose border is mostly ground are terrain: ground. Repeated,
    since a slope's pieces turn to ground from the foot of the hill upwards."""
    a, b = mesh.face_adjacency.T
    a, b = np.concatenate([a, b]), np.concatenate([b, a])
    count = regions.max() + 1
    labels = labels.copy()
    for _ in range(rounds):
        open_ = candidate & (labels == sem.BUILDING)
        border = open_[a] & (regions[a] != regions[b])
        rb, wb = regions[a[border]], area[b[border]]
        ground = np.bincount(rb, wb * (labels[b[border]] == sem.GROUND), count)
        building = np.bincount(rb, wb * (labels[b[border]] == sem.BUILDING), count)
        hill = open_ & (ground[regions] > building[regions])
        if not hill.any():
            break
        labels[hill] = sem.GROUND
    return labels


def _absorb_fragments(mesh, labels: np.ndarray, fragment: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Faces of small regions (the pieces a noisy surface breaks into) take the area-weighted
    majority class of their neighbours in larger regions, growing inwards; vegetation stays."""
    labels = labels.copy()
    open_ = fragment & (labels != sem.VEGETATION)
    a, b = mesh.face_adjacency.T
    a, b = np.concatenate([a, b]), np.concatenate([b, a])
    for _ in range(50):
        vote = open_[a] & ~open_[b]
        if not vote.any():
            break
        votes = np.zeros((len(labels), 5))  # classes 0..4 (the heuristic never gives 255)
        np.add.at(votes, (a[vote], labels[b[vote]]), area[b[vote]])
        decided = open_ & (votes.sum(axis=1) > 0)
        labels[decided] = np.argmax(votes[decided], axis=1)
        open_ &= ~decided
    return labels


def user_labels(path: Path, mesh_parts: dict[str, int]) -> np.ndarray | dict[str, int]:
    """The labels in `path`: (F,) class ids (npy or text, one per face) or {part name: class id} (JSON).
    mesh_parts: part name -> face count of the mesh the labels are for (to check them)."""
    from ..untrusted import check_regular_file

    path = Path(path)
    check_regular_file(path, "labels file")
    valid = set(sem.CLASS_NAMES) | {sem.UNKNOWN}
    if path.suffix.lower() == ".json":
        from ..untrusted import parse_json, read_text

        data = parse_json(read_text(path, "labels file"), f"labels file {path}")
        if not isinstance(data, dict) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in data.values()
        ):
            raise FarsightError(f"{path}: must map mesh part names to class ids")
        unknown = sorted(set(data) - set(mesh_parts))
        if unknown:
            raise FarsightError(
                f"{path}: the mesh has no part(s) {', '.join(unknown)}; it has: "
                f"{', '.join(sorted(mesh_parts))}"
            )
        bad = {k: v for k, v in data.items() if v not in valid}
        if bad:
            raise FarsightError(f"{path}: unknown class ids {bad}; classes: {sem.CLASS_NAMES}")
        return data
    try:
        ids = np.load(path) if path.suffix.lower() == ".npy" else np.loadtxt(path, dtype=np.int64, ndmin=1)
    except Exception as exc:
        raise FarsightError(f"labels file {path} does not load: {exc}") from None
    ids = np.asarray(ids).ravel()
    faces = sum(mesh_parts.values())
    if len(ids) != faces:
        raise FarsightError(f"{path}: {len(ids)} labels for a mesh of {faces} faces")
    bad = sorted(set(np.unique(ids).tolist()) - valid)
    if bad:
        raise FarsightError(f"{path}: unknown class ids {bad}; classes: {sem.CLASS_NAMES}")
    return ids.astype(np.uint8)
