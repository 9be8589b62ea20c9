"""The dense stage on the CPU: per-view depth maps -> fused points -> a mesh cleaned of floaters.

Works in COLMAP's dense workspace `sfm/undistorted` (images/, sparse/ with a PINHOLE camera), so
every intermediate is readable by COLMAP and pycolmap:

1. per-view depth, with normals from the depth, written as `stereo/depth_maps/<image>.geometric.bin`
   and `stereo/normal_maps/<image>.geometric.bin`: `sweep.py` (the default: plane-sweep multi-view
   stereo over a few source views, any camera motion) or `stereo.py` (SGBM on pose-rectified pairs,
   sideways baselines only). Every view with usable partners gets a map; views without any are
   named in the report, and only a reconstruction where fewer than two views have partners falls
   back to the sparse route. Views are independent jobs run by `executors.map_jobs` (this process,
   `workers` processes or Ray tasks); a rerun recomputes no finished view (`stereo/dense.json` keeps
   each view's key: its partners and the settings).
2. fusion: pycolmap's `stereo_fusion` on those maps (a point needs `fusion_min_pixels` views that
   agree on it: the cross-view consistency filter), `stereo/fused.ply` with normals and colours;
   points farther than `max_range_m` from every camera are dropped (the horizon of aerial footage),
   so are those a much nearer camera passes within `camera_clearance` times their depth
   uncertainty (a tower filmed from 1 km and then flown past), and the points the depth maps see
   through (free_space.py).
3. meshing: pycolmap's Poisson reconstruction (an adaptive octree: fine where points are dense
   near the cameras, coarse far out, which is how the mesh spans 1000 m), then cleaning: faces far
   from every fused point (relative to the local point spacing), faces the depth maps see
   through and small components removed.

On CUDA builds of pycolmap, `method="auto"` uses COLMAP's PatchMatch stereo for step 1 instead.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..config import to_dict
from ..errors import FarsightError
from ..executors import Execution
from ..fileio import atomic_path, content_key, read_json, write_json_atomic
from ..memory import release
from ..render.camera import PosedCamera
from .colmap_io import DEPTH_DIR, NORMAL_DIR, map_name, write_fusion_cfg, write_map
from .free_space import FreeSpaceConfig, carve_mesh, consistent_maps, seen_through
from .stereo import StereoConfig, choose_neighbours, depth_normals, view_depth
from .sweep import (
    SweepConfig,
    ground_heights,
    shared_ground_heights,
    source_plan,
    sweep_depth,
    working_scale,
)

log = logging.getLogger(__name__)

MANIFEST = "stereo/dense.json"
FUSED = "stereo/fused.ply"


@dataclass(frozen=True)
class DenseConfig:
    method: Literal["auto", "sweep", "sgbm", "patchmatch", "sparse"] = "auto"
    """auto: PatchMatch where pycolmap has CUDA, else the plane sweep; sweep: plane-sweep
    multi-view stereo on the CPU (any camera motion); sgbm: semi-global matching on rectified pairs
    (sideways baselines only: orbits); sparse: skip dense (Poisson of the SfM points, coarse)"""
    sweep: SweepConfig = field(default_factory=SweepConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    """the sgbm method's settings"""
    fusion_max_depth_error: float = 0.02
    """relative depth difference under which fusion merges pixels of different views"""
    fusion_min_pixels: int = 3
    """a fused point needs this many agreeing pixels (from different views)"""
    poisson_depth: int = 11
    """Poisson octree depth (its finest cells: the scene's extent / 2^depth)"""
    poisson_trim: float = 7.0
    """Poisson density trim (COLMAP's): higher cuts more of the weakly supported surface"""
    clean_spacing: float = 4.0
    """faces farther than this many local point spacings from every fused point are removed"""
    min_component_faces: int = 200
    """connected pieces with fewer faces are removed (floaters)"""
    free_space: FreeSpaceConfig = field(default_factory=FreeSpaceConfig)
    """the visibility filter (free_space.py): fused points and mesh faces that the depth maps see
    through are removed (floaters, and surfaces Poisson closes across gaps and around cameras)"""
    max_range_m: float = 1100.0
    """fused points farther than this from every camera are dropped before meshing: past the
    1000 m the renders reach, the horizon (Earth Studio frames see 5 km and more) only turns into
    floaters and walls that Poisson closes around the city"""
    camera_clearance: float = 10.0
    """a fused point is dropped where a camera at least CLOSER times nearer to it than the view
    that measured it passes nearer than this many times its depth uncertainty (one pixel of
    parallax in the most precise map that measured it: z^2 / (f b)): seen from that camera, a
    point measured only from far away is off by more than a tenth of its distance, and a tour
    that flies past what it filmed from afar gets Poisson's surface closed around its cameras
    from such points; 0 keeps every point"""

    def __post_init__(self) -> None:
        from ..config import check_range

        check_range("dense.camera_clearance", self.camera_clearance, 0.0, 1000.0)


@dataclass
class DenseReport:
    views: int
    computed: int
    reused: int
    with_partner: int
    fused_points: int
    faces: int
    seconds: dict[str, float]
    without_partner: list[str] = field(default_factory=list)
    """views that got no depth map (no source view at a usable angle and distance)"""
    reach: dict[str, float] = field(default_factory=dict)
    """per view with a map: the depth (model units) at which one pixel of parallax over its widest
    source baseline is 5% of the depth, 0.05 f b (f in the map's pixels, at the working size):
    how far its depth is good to 5% at pixel precision (sub-pixel refinement reaches further,
    texture permitting)"""
    beyond_range: int = 0
    """fused points dropped beyond max_range_m"""
    under_water: int = 0
    """fused points dropped under the water plane"""
    seen_through_points: int = 0
    """fused points dropped because the depth maps see past them (free_space.py)"""
    seen_through_faces: int = 0
    """mesh faces removed because the depth maps see past them"""
    imprecise_points: int = 0
    """fused points dropped as measured too coarsely for a camera that near (camera_clearance)"""


@dataclass
class DepthMaps:
    """What depth_maps wrote."""

    names: list[str]
    """views with a depth map"""
    without_partner: list[str]
    computed: int
    reused: int
    reach: dict[str, float]
    """per view with a map: DenseReport.reach"""


class TooLittleStereo(FarsightError):
    """The frames are too few or too close together for stereo."""


@dataclass(frozen=True)
class ViewJob:
    workspace: str
    view: PosedCamera
    neighbours: tuple[PosedCamera, ...]
    depth_range: tuple[float, float]
    config: StereoConfig | SweepConfig
    key: str
    points: np.ndarray | None = None
    """(P, 3) the sparse points the view sees (sweep: where its plane families lie)"""
    up: tuple[float, float, float] | None = None
    """the reconstruction's up in the model frame (sweep's ground and side planes)"""
    ground: tuple[float, float] | None = None
    """the heights under the view its ground planes span (sweep.shared_ground_heights)"""
    near_field: bool = False
    """the view's near field took sources of its own (sweep.source_plan): its ground family is
    swept whatever its reach"""


def load_workspace(workspace: Path):
    """(views by name, (P, 3) sparse points, name -> indices of the points it sees) of a COLMAP
    dense workspace (undistorted PINHOLE model in workspace/sparse)."""
    import pycolmap

    from .colmap_io import registered_cameras

    rec = pycolmap.Reconstruction(str(Path(workspace) / "sparse"))
    ids = {pid: i for i, pid in enumerate(rec.points3D)}
    points = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    views, visible = registered_cameras(rec), {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        seen = [ids[p.point3D_id] for p in image.points2D if p.has_point3D()]
        visible[image.name] = np.array(sorted(set(seen)), dtype=np.int64)
    return views, points, visible


def _depth_range(view: PosedCamera, points: np.ndarray, seen: np.ndarray) -> tuple[float, float]:
    """(near, far) of a view: half the 1st percentile and twice the 99th of its sparse points'
    depths; the near bound comes in further to half the 1st percentile of every sparse point in
    its frustum (seen by other views), where those lie nearer: a surface SIFT found little on in
    this view (a glass tower passed close by) is still in range if the other views have points
    on it."""
    z = (points[seen] - view.centre) @ view.axis
    z = z[z > 0]
    near, far = float(np.percentile(z, 1)) * 0.5, float(np.percentile(z, 99)) * 2.0
    p = (points - view.centre) @ view.R.T
    ahead = p[p[:, 2] > 0]
    uv = ahead @ view.K.T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    framed = ahead[(u >= 0) & (u < view.width) & (v >= 0) & (v < view.height), 2]
    if len(framed):
        near = min(near, float(np.percentile(framed, 1)) * 0.5)
    return near, far


def plan_views(
    workspace: Path, config: DenseConfig, up: np.ndarray | None = None
) -> tuple[list[ViewJob], list[str]]:
    """The per-view jobs (views with a usable partner) and the names of the views without one.
    config.method: "sweep" or "sgbm"; up: the reconstruction's up (model frame), if known."""
    views, points, visible = load_workspace(workspace)
    method = "sgbm" if config.method == "sgbm" else "sweep"
    settings = config.stereo if method == "sgbm" else config.sweep
    near_field: set[str] = set()
    if method == "sgbm":
        partners = choose_neighbours(views, points, visible, settings)
    else:
        partners, near_field = source_plan(views, points, visible, settings)
    up_t = None if up is None else tuple(float(x) for x in np.asarray(up) / np.linalg.norm(up))
    heights = {}
    if method == "sweep" and "ground" in settings.families and up_t is not None:
        down = -np.asarray(up_t)
        heights = {n: ground_heights(points[visible[n]] - v.centre, down) for n, v in views.items()}
    jobs, alone = [], []
    for name in sorted(views):
        nbrs = partners.get(name, [])
        if not nbrs:
            alone.append(name)
            continue
        view = views[name]
        depth_range = _depth_range(view, points, visible[name])
        identity = {method: to_dict(settings), "view": name, "neighbours": nbrs}
        identity["depth_range"] = [round(x, 9) for x in depth_range]
        ground = None
        if heights:
            ground = shared_ground_heights(heights[name], [heights[n] for n in nbrs])
        if method == "sweep" and set(settings.families) != {"fronto"}:
            identity["up"] = up_t
            identity["ground"] = None if ground is None else [round(x, 9) for x in ground]
            if name in near_field:
                identity["near_field"] = True
        jobs.append(
            ViewJob(
                str(workspace),
                view,
                tuple(views[n] for n in nbrs),
                depth_range,
                settings,
                content_key(identity),
                points[visible[name]] if method == "sweep" else None,
                up_t,
                ground,
                name in near_field,
            )
        )
    return jobs, alone


def _read_rgb(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def compute_view(job: ViewJob) -> tuple[str, np.ndarray, np.ndarray]:
    """(name, depth (H, W), normals (H, W, 3)) of one view; runs in any executor."""
    images = Path(job.workspace) / "images"
    ref_image = _read_rgb(images / job.view.name)
    neighbours = [(v, _read_rgb(images / v.name)) for v in job.neighbours]
    if isinstance(job.config, SweepConfig):
        depth, _ = sweep_depth(
            job.view,
            ref_image,
            neighbours,
            job.depth_range,
            job.config,
            job.points,
            job.up,
            job.ground,
            job.near_field,
        )
    else:
        depth = view_depth(job.view, ref_image, neighbours, job.depth_range, job.config)
    # a map at a working size smaller than the frame: K scaled to it (as COLMAP's fusion does)
    h, w = depth.shape
    K = np.diag([w / job.view.width, h / job.view.height, 1.0]) @ job.view.K
    return job.view.name, depth, depth_normals(depth, K)


def depth_maps(
    workspace: Path,
    config: DenseConfig,
    execution: Execution = Execution(),
    up: np.ndarray | None = None,
) -> DepthMaps:
    """Write the depth and normal map of every view that has a stereo partner, the views as
    `execution`'s jobs (the same maps however they run). Raises
    TooLittleStereo when fewer than two views have one (no parallax: a camera that only turns, or
    frames too close together)."""
    from tqdm import tqdm

    from ..executors import map_jobs

    workspace = Path(workspace)
    jobs, alone = plan_views(workspace, config, up)
    if len(jobs) < 2:
        total = len(jobs) + len(alone)
        if config.method == "sgbm":
            rule = (
                f"baseline between {config.stereo.min_baseline_ratio:g} and "
                f"{config.stereo.max_baseline_ratio:g} of the scene depth, at least "
                f"{config.stereo.min_side_angle_deg:g} degrees off the view direction"
            )
        else:
            rule = (
                f"triangulation angle {config.sweep.min_triangulation_deg:g}-"
                f"{config.sweep.max_triangulation_deg:g} degrees over shared points"
            )
        raise TooLittleStereo(
            f"only {len(jobs)} of {total} views have a partner for stereo ({rule}): the frames have "
            "too little parallax (a camera that only turns, or frames too close together)"
        )
    manifest_path = workspace / MANIFEST
    done: dict[str, str] = {}
    if manifest_path.exists():
        try:
            done = read_json(manifest_path, "dense manifest").get("views", {})
        except FarsightError:
            done = {}

    def finished(job: ViewJob) -> bool:
        return (
            done.get(job.view.name) == job.key
            and (workspace / DEPTH_DIR / map_name(job.view.name)).exists()
            and (workspace / NORMAL_DIR / map_name(job.view.name)).exists()
        )

    todo = [j for j in jobs if not finished(j)]
    kept = {j.view.name: j.key for j in jobs if finished(j)}
    bar = tqdm(
        total=len(jobs),
        initial=len(jobs) - len(todo),
        unit="view",
        desc="dense depth",
        disable=execution.progress is False if execution.progress is not None else None,
    )
    keys = {j.view.name: j.key for j in todo}
    e = execution
    for name, depth, normals in map_jobs(
        compute_view, todo, e.backend, e.workers, e.ray_address, "dense depth"
    ):
        write_map(workspace / DEPTH_DIR / map_name(name), depth)
        write_map(workspace / NORMAL_DIR / map_name(name), normals)
        kept[name] = keys[name]
        write_json_atomic(manifest_path, {"views": dict(sorted(kept.items()))})
        bar.update(1)
    bar.close()
    names = sorted(kept)
    write_fusion_cfg(workspace, names)
    reach = {j.view.name: _reach(j.view, list(j.neighbours), _map_scale(j)) for j in jobs}
    return DepthMaps(names, alone, len(todo), len(jobs) - len(todo), reach)


def fuse(workspace: Path, config: DenseConfig, reproducible: bool = True) -> Path:
    """pycolmap stereo fusion of the workspace's geometric maps -> stereo/fused.ply. Reproducible:
    on one thread (on several, the points fused differ run to run: 13464-13480 of one coast's
    points fell under its water in three runs)."""
    import pycolmap

    out = Path(workspace) / FUSED
    tmp = out.with_name(".fused.ply.tmp")
    options = pycolmap.StereoFusionOptions()
    options.max_depth_error = config.fusion_max_depth_error
    options.max_normal_error = 180.0  # normals from depth differences are too noisy to gate on
    options.min_num_pixels = config.fusion_min_pixels
    if reproducible:
        options.num_threads = 1
    # output_type "ply" writes one file (the default "bin" wants a directory and fails after fusing)
    pycolmap.stereo_fusion(
        tmp, workspace, workspace_format="COLMAP", input_type="geometric", options=options, output_type="ply"
    )
    if not tmp.exists():
        raise FarsightError("stereo fusion wrote no points")
    tmp.replace(out)
    return out


def _map_scale(job: ViewJob) -> float:
    """The factor from a view's frame size to its depth map's (the sweep's working size; SGBM
    maps are at the frame's size)."""
    return working_scale(job.view, job.config.max_size) if isinstance(job.config, SweepConfig) else 1.0


def _reach(view: PosedCamera, sources: list[PosedCamera], map_scale: float = 1.0) -> float:
    """0.05 f b: the depth (model units) where one pixel of parallax over the widest baseline b is
    5% of the depth; f in pixels of the depth map (the frame's focal length x map_scale)."""
    if not sources:
        return 0.0
    b = max(float(np.linalg.norm(s.centre - view.centre)) for s in sources)
    return 0.05 * float(view.K[0, 0]) * map_scale * b


def point_uncertainty(
    points: np.ndarray, maps: list[tuple[PosedCamera, Path, float]], agree: float
) -> tuple[np.ndarray, np.ndarray]:
    """(sigma, depth), (N,) each, per point (model frame): the uncertainty of its depth at one
    pixel of parallax in the most precise depth map that measured it, sigma = z^2 / (f b) =
    0.05 z^2 / reach (f b as in DenseReport.reach), and its depth z in that map's view; both inf
    where no map measured it. A map measured a point where its own depth at the point's pixel is
    within `agree` (relative) of the point's depth (fusion's tolerance). maps: each map's view,
    its file and its reach (model units)."""
    from .colmap_io import read_map
    from .free_space import on_map

    sigma = np.full(len(points), np.inf)
    depth_at = np.full(len(points), np.inf)
    for view, path, reach in maps:
        if reach <= 0:
            continue
        depth = read_map(path)
        idx, r, c, z = on_map(view, points, depth.shape)
        own = depth[r, c]
        measured = (own > 0) & (np.abs(own - z) <= agree * z)
        idx, z = idx[measured], z[measured]
        s = 0.05 * z**2 / reach
        better = s < sigma[idx]
        # a point lands on one pixel of a map: no index repeats within one map
        sigma[idx[better]], depth_at[idx[better]] = s[better], z[better]
    return sigma, depth_at


CLOSER = 2.0
"""camera_clearance counts only the cameras this many times nearer to a point than the view whose
map measured it: far from every camera (a street's far end that no later frame comes much nearer
to) a point is as good as its map makes it, which the summary's reach says"""


@dataclass(frozen=True)
class FusedPoints:
    """What `filter_fused_points` kept of the fused cloud, and what it dropped."""

    xyz: np.ndarray
    """(N, 3) float64 positions of the points kept"""
    beyond: int
    """farther than the range from every camera"""
    under_water: int
    seen_through: int
    """of the points left after the others, those the depth maps see through"""
    imprecise: int = 0
    """of the points left after the first two, those measured too coarsely for a camera as near
    as one is (`camera_clearance`)"""


def filter_fused_points(
    ply: Path,
    centres: np.ndarray,
    max_range: float = np.inf,
    below=None,
    maps: list[tuple[PosedCamera, np.ndarray]] = (),
    free_space: FreeSpaceConfig | None = None,
    measured: list[tuple[PosedCamera, Path, float]] = (),
    camera_clearance: float = 0.0,
    agree: float = 0.02,
) -> FusedPoints:
    """Rewrite a binary PLY point cloud (stereo fusion's), read once and written once (atomically;
    untouched when every point stays), without: the points farther than `max_range` (model units)
    from every camera centre; those under the plane `below` (water.WaterPlane: moving water
    matched by chance puts points deep under it, which Poisson closes into a bubble whose top
    hangs over the water); and of the rest, those a camera centre at least CLOSER times nearer
    than the view that measured them passes within `camera_clearance` times their depth
    uncertainty in the `measured` maps (point_uncertainty, with `agree`;
    DenseConfig.camera_clearance), then those the depth `maps` see through (`free_space`)."""
    from scipy.spatial import cKDTree

    header, points, xyz = _read_points_ply(ply)
    clearance = camera_clearance > 0 and len(measured)
    # one query serves both rules that need each point's nearest camera
    nearest = cKDTree(centres).query(xyz, k=1)[0] if np.isfinite(max_range) or clearance else None
    near = np.ones(len(xyz), bool) if not np.isfinite(max_range) else nearest <= max_range
    above = np.ones(len(xyz), bool) if below is None else below.height(xyz) >= 0
    left = near & above
    imprecise = np.zeros(len(xyz), bool)
    if clearance:
        sigma, depth = point_uncertainty(xyz[left], list(measured), agree)
        imprecise[left] = (nearest[left] < camera_clearance * sigma) & (nearest[left] < depth / CLOSER)
    through = np.zeros(len(xyz), bool)
    if free_space is not None and len(maps):
        voted = left & ~imprecise  # each point's votes are its own: the rest need none
        through[voted] = seen_through(xyz[voted], list(maps), free_space)
    keep = left & ~through & ~imprecise
    _keep_points(ply, header, points, keep)
    return FusedPoints(
        xyz[keep],
        int((~near).sum()),
        int((near & ~above).sum()),
        int(through.sum()),
        int(imprecise.sum()),
    )


def _read_points_ply(ply: Path):
    """(header lines, structured vertex array, (N, 3) float64 positions) of a binary PLY."""
    data = Path(ply).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise FarsightError(f"{ply}: not a binary little-endian PLY")
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1", "int": "<i4", "uint": "<u4"}
    fields, count = [], 0
    for line in header:
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            count = int(words[2])
        elif words[:1] == ["property"] and len(words) == 3:
            fields.append((words[2], types[words[1]]))
    points = np.frombuffer(data, np.dtype(fields), count=count, offset=end)
    xyz = np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64)
    return header, points, xyz


def _keep_points(ply: Path, header: list[str], points: np.ndarray, keep: np.ndarray) -> None:
    """Rewrite `ply` (atomically) with only the points where `keep`; untouched when all are kept."""
    if keep.all():
        return
    kept = points[keep]
    lines = [f"element vertex {len(kept)}" if ln.startswith("element vertex") else ln for ln in header]
    with atomic_path(Path(ply)) as tmp:
        tmp.write_bytes(("\n".join(lines) + "\n").encode("ascii") + kept.tobytes())


def poisson_mesh(points_ply: Path, out_ply: Path, depth: int, trim: float, reproducible: bool = True):
    """pycolmap Poisson meshing of an oriented point cloud -> trimesh.Trimesh. Reproducible: on one
    thread (its multi-threaded solve gives a different mesh from the same points each run)."""
    import pycolmap

    options = pycolmap.PoissonMeshingOptions()
    options.depth = depth
    options.trim = trim
    if reproducible:
        options.num_threads = 1
    tmp = out_ply.with_name(f".{out_ply.name}.tmp.ply")
    pycolmap.poisson_meshing(points_ply, tmp, options)
    if not tmp.exists() or tmp.stat().st_size < 200:
        tmp.unlink(missing_ok=True)
        raise FarsightError(f"Poisson meshing of {points_ply.name} produced an empty mesh")
    tmp.replace(out_ply)
    return load_mesh_ply(out_ply, f"Poisson meshing of {points_ply.name}")


def load_mesh_ply(path: Path, what: str):
    """A triangle mesh from a PLY that a mesher wrote; one that holds no triangle (trimesh returns
    an empty Scene or a point cloud for it) is a FarsightError naming `what`, never a crash later."""
    import trimesh

    mesh = trimesh.load(path, process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FarsightError(f"{what} produced an empty mesh")
    return mesh


def clean_mesh(mesh, points: np.ndarray, spacing_factor: float, min_component_faces: int):
    """Remove faces farther than `spacing_factor` local point spacings from every point (the
    surfaces Poisson invents into the sky and across holes), then pieces of few faces."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    # local spacing: distance from each point to its 8th neighbour
    spacing = tree.query(points, k=min(9, len(points)))[0][:, -1]
    dist, nearest = tree.query(mesh.triangles_center, k=1)
    keep = dist <= spacing_factor * np.maximum(spacing[nearest], 1e-9)
    mesh = mesh.submesh([np.flatnonzero(keep)], append=True, repair=False)
    return drop_small_pieces(mesh, min_component_faces)


def drop_small_pieces(mesh, min_faces: int):
    """`mesh` without its connected pieces of fewer than `min_faces` faces."""
    import trimesh

    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    big = np.bincount(labels)[labels] >= min_faces
    mesh = mesh.submesh([np.flatnonzero(big)], append=True, repair=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def dense_mesh_cpu(
    workspace: Path,
    work_dir: Path,
    config: DenseConfig,
    execution: Execution = Execution(),
    reproducible: bool = True,
    up: np.ndarray | None = None,
    scale_m_per_unit: float | None = None,
    water=None,
):
    """Steps 1-3 of the module docstring -> (trimesh.Trimesh in the model frame, DenseReport).
    up: the reconstruction's up in the model frame (the sweep's ground and side planes), if known;
    scale_m_per_unit: the alignment's scale, for max_range_m (no cut without it); water: the
    water.WaterPlane the user gave, under which no fused point is kept."""
    seconds = {}
    t0 = time.perf_counter()
    maps = depth_maps(workspace, config, execution, up)
    seconds["depth"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fused = fuse(workspace, config, reproducible)
    release()  # each step below starts without the last one's freed arrays (memory.py)
    views = load_workspace(workspace)[0]
    centres = np.array([views[n].centre for n in maps.names])
    max_range = np.inf if scale_m_per_unit is None else config.max_range_m / scale_m_per_unit
    seen_maps = []
    if config.free_space.tolerance > 0:
        files = [(views[n], Path(workspace) / DEPTH_DIR / map_name(n)) for n in maps.names]
        seen_maps = consistent_maps(files, config.fusion_max_depth_error, config.free_space.min_angle_deg)
        release()
    measured = [
        (views[n], Path(workspace) / DEPTH_DIR / map_name(n), maps.reach.get(n, 0.0)) for n in maps.names
    ]
    kept = filter_fused_points(
        fused,
        centres,
        max_range,
        water,
        seen_maps,
        config.free_space,
        measured,
        config.camera_clearance,
        config.fusion_max_depth_error,
    )
    xyz = kept.xyz
    release()
    seconds["fusion"] = time.perf_counter() - t0
    if len(xyz) < 100:
        raise TooLittleStereo(f"stereo fusion kept only {len(xyz)} points")
    t0 = time.perf_counter()
    work_dir.mkdir(parents=True, exist_ok=True)
    try:
        mesh = poisson_mesh(
            fused, work_dir / "dense_poisson.ply", config.poisson_depth, config.poisson_trim, reproducible
        )
    except FarsightError as exc:  # too few or too scattered points for a surface: the sparse route
        raise TooLittleStereo(str(exc)) from None
    release()
    mesh = clean_mesh(mesh, xyz, config.clean_spacing, config.min_component_faces)
    release()
    mesh, through_faces = carve_mesh(mesh, seen_maps, config.free_space)
    if through_faces:
        mesh = drop_small_pieces(mesh, config.min_component_faces)
    del seen_maps
    release()
    seconds["mesh"] = time.perf_counter() - t0
    if len(mesh.faces) == 0:
        raise TooLittleStereo("the dense mesh is empty after removing floaters")
    report = DenseReport(
        len(maps.names) + len(maps.without_partner),
        maps.computed,
        maps.reused,
        len(maps.names),
        len(xyz),
        len(mesh.faces),
        seconds,
        maps.without_partner,
        maps.reach,
        kept.beyond,
        kept.under_water,
        kept.seen_through,
        through_faces,
        kept.imprecise,
    )
    return mesh, report
