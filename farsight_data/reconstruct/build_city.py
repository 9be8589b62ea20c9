"""`farsight build-city`: a video, an image folder or an existing mesh + seeds (or an Earth Studio
camera export instead of seeds), or a 3D Tiles tileset -> a metric city directory.

Stages, each in its own folder under the output with a manifest; a rerun skips a stage whose inputs
and settings are unchanged (`resume`), `overwrite` starts again:

1. frames/   PyAV decoding at --fps (video), or the image folder listed in place; frames.csv with GPS
2. sfm/      pycolmap (database.db, sparse/ in COLMAP format, undistorted/ for external densifiers);
             with an Earth Studio export, points triangulated at its poses instead of mapping
3. align     seeds located in the model (model, frame centre, triangulated pixels) -> similarity to ENU;
             per-frame GPS when fewer than two seeds can be placed; the identity with an export
4. mesh      --mesh (in the reconstruction's frame); else dense: per-view depth maps in
             sfm/undistorted/stereo (SGBM on the CPU, PatchMatch with CUDA), fused, Poisson-meshed
             and cleaned (dense.py), textured from the frames (texture.py); frames too few or too
             close for stereo: Poisson of the sparse points (coarse), with a warning; with a
             water level, the plane where the frames see water (water.py), class ground
5. city      mesh.glb (one geometry per semantic class) + city.json, written last

A tileset (build_city_from_tiles) skips all of that: tiles.py reads the meshes in ENU metres.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from .. import semantics as sem
from ..city import City, Seed, load_city, write_city
from ..config import to_dict
from ..errors import FarsightError
from ..executors import BuildExecution
from ..fileio import content_key, package_versions, read_json, sha256_file, write_json_atomic
from ..geo.align import (
    IMAGE_AXES_MIN_SPREAD,
    AlignConfig,
    align,
    collinearity,
    find_ground,
    plane_support,
    roll_deg,
    up_from_cameras,
    up_from_ground,
    up_from_image_axes,
    up_from_line_and_axes,
)
from ..geo.geodesy import GeoPoint, ecef_to_enu, enu_to_geodetic, geodetic_to_enu
from ..geo.locate import locate_seed
from ..geo.seeds import SeedsFile, load_seeds
from .dense import DenseConfig
from .frames import FramesConfig, extract_video_frames, list_image_folder
from .sfm import SfmConfig, load_views, run_sfm
from .texture import TextureConfig

log = logging.getLogger(__name__)

ASSUMED_CAMERA_HEIGHT_M = 1.7  # eye height of street footage, when the road did not reconstruct


@dataclass(frozen=True)
class BuildCityConfig:
    frames: FramesConfig = field(default_factory=FramesConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    up: Literal["auto", "image-axes", "cameras", "ground"] = "auto"
    """the reconstruction's up: perpendicular to the image x-axes of upright footage (image-axes),
    the cameras' mean down vector (cameras), the best-supported plane under the cameras within 60
    degrees of it (ground: aerial footage), or auto (image-axes when the cameras turn enough to fix
    it, else the ground plane within 5 degrees of the axes' estimate, else that estimate)"""
    labels: Literal["heuristic", "none", "file"] = "heuristic"
    """face labels of the mesh: the per-surface heuristic (labels.py), none (255 = unknown), or the
    user's own from labels_file"""
    labels_file: Path | None = None
    """with labels "file" and --mesh: class ids per face (.npy / text) or per mesh part (JSON)"""
    export_undistorted: bool = True
    """write sfm/undistorted (images + sparse model) for external densification (always written
    when dense reconstruction runs)"""
    dense: DenseConfig = field(default_factory=DenseConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    water_level_m: float | None = None
    """height of still water the frames see (a coast, a river, a lake), metres in the seeds' height
    datum (their `alt`; with an Earth Studio export, its ellipsoidal heights): a plane at that height
    fills what the frames see of it, as class ground (water.py); None: no water plane"""

    def __post_init__(self) -> None:
        if self.water_level_m is not None and not np.isfinite(self.water_level_m):
            raise FarsightError(f"water level must be a finite height in metres, not {self.water_level_m}")


@dataclass
class BuildSummary:
    """What build-city made: the city and what each stage reported on the way."""

    city: City
    notes: list[str]

    def lines(self) -> list[str]:
        return [*self.notes, f"city {self.city.name} -> {self.city.directory}"]


def _stage_done(manifest: Path, key: str) -> bool:
    if not manifest.exists():
        return False
    try:
        return read_json(manifest, "stage manifest").get("key") == key
    except FarsightError:
        return False


@dataclass(frozen=True)
class BuildSources:
    """What a city is built from: footage (a video or an image folder) and/or a mesh, the seeds that
    fix its scale, and optionally GPS for the video, an Earth Studio camera export of the footage
    (its poses and intrinsics become the reconstruction's, so seeds are optional: given, they are
    checks) and the origin of a local export. An invalid combination cannot be made."""

    seeds: Path | None = None
    video: Path | None = None
    images: Path | None = None
    mesh: Path | None = None
    gps_csv: Path | None = None
    earth_studio: Path | None = None
    origin: GeoPoint | None = None

    def __post_init__(self) -> None:
        footage = self.video is not None or self.images is not None
        if self.video is not None and self.images is not None:
            raise FarsightError("give one of --video and --images")
        if not footage and self.mesh is None:
            raise FarsightError("give --video, --images or --mesh")
        if self.earth_studio is not None and (self.mesh is not None or not footage):
            raise FarsightError(
                "--earth-studio gives the cameras of --video or --images footage (not --mesh)"
            )
        if self.seeds is None and self.earth_studio is None:
            raise FarsightError(
                "--seeds is needed to fix the scale (an --earth-studio export makes it optional)"
            )


def build_city(
    out_dir: Path,
    sources: BuildSources,
    config: BuildCityConfig = BuildCityConfig(),
    overwrite: bool = False,
    execution: BuildExecution = BuildExecution(),
) -> BuildSummary:
    """Build the city directory `out_dir` from `sources` (stages reused while their inputs and
    settings are unchanged, unless `overwrite`)."""
    from .earth_studio import load_export

    out_dir = Path(out_dir)
    seeds_path, video, images, mesh = sources.seeds, sources.video, sources.images, sources.mesh
    gps_csv, earth_studio, origin = sources.gps_csv, sources.earth_studio, sources.origin
    export = load_export(earth_studio, origin) if earth_studio is not None else None
    world_origin = export.enu_origin() if export is not None else None
    seeds = load_seeds(seeds_path) if seeds_path is not None else None
    if out_dir.exists() and not out_dir.is_dir():
        raise FarsightError(f"output {out_dir} exists and is not a directory")
    if out_dir.exists() and any(out_dir.iterdir()) and not (out_dir / "build.json").exists():
        raise FarsightError(
            f"output {out_dir} exists and is not a city build (no build.json); choose another"
        )
    if overwrite and out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds_record = None if seeds_path is None else str(Path(seeds_path).resolve())
    write_json_atomic(out_dir / "build.json", {"seeds": seeds_record, "complete": False})
    (out_dir / "city.json").unlink(missing_ok=True)  # rebuilt last: never a stale "finished" city
    lines: list[str] = []
    inputs = {"seeds": None if seeds_path is None else sha256_file(seeds_path)}
    if export is not None:
        inputs["earth_studio"] = sha256_file(earth_studio)

    views = rec = frame_set = sfm_report = None
    if video is not None or images is not None:
        frames_dir = out_dir / "frames"
        if video is not None:
            key = content_key(
                {
                    "video": sha256_file(video) if Path(video).is_file() else str(video),
                    "gps": sha256_file(gps_csv) if gps_csv else None,
                    "config": to_dict(config.frames),
                }
            )
            inputs["video"] = key
            if not _stage_done(frames_dir / "stage.json", key):
                frame_set = extract_video_frames(video, frames_dir, config.frames, gps_csv)
                write_json_atomic(frames_dir / "stage.json", {"key": key})
            else:
                frame_set = _reload_frames(frames_dir)
                lines.append("frames: unchanged, reused")
        else:
            frame_set = list_image_folder(images, frames_dir)
        lines.append(
            f"frames: {len(frame_set.frames)} ({frame_set.source}, {frame_set.size[0]}x{frame_set.size[1]})"
        )
        requested = config.dense.sweep.max_size
        if mesh is None and config.dense.method != "sparse" and requested is not None:
            if requested > max(frame_set.size):
                raise FarsightError(
                    f"stereo working size {requested} px is larger than the frames "
                    f"({frame_set.size[0]}x{frame_set.size[1]}): give at most {max(frame_set.size)}"
                )
        names = set(frame_set.names)
        for s in seeds.seeds.values() if seeds is not None else ():
            needed = [s.frame] if s.frame else [p.frame for p in s.pixels] if s.pixels else []
            missing = [f for f in needed if f not in names]
            if missing:
                raise FarsightError(
                    f"{seeds.path}: seed '{s.name}' names frame(s) {', '.join(missing)} that "
                    f"the {frame_set.source} does not have (frames: {frame_set.names[0]} ...)"
                )
        sfm_dir = out_dir / "sfm"
        key = content_key(
            {
                "frames": [(f.file, f.time_s) for f in frame_set.frames],
                "dir": str(frame_set.image_dir),
                "sizes": sha256_file(frames_dir / "frames.csv"),
                "config": to_dict(config.sfm),
                "earth_studio": inputs.get("earth_studio"),
                "origin": None if world_origin is None else to_dict(world_origin),
            }
        )
        if _stage_done(sfm_dir / "stage.json", key):
            lines.append("sfm: unchanged, reused")
        elif export is not None:
            from .sfm import run_sfm_fixed_poses

            times = [f.time_s for f in frame_set.frames] if frame_set.source == "video" else None
            index = export.frame_for(frame_set.names, times, f"{frame_set.source} {frame_set.image_dir}")
            poses = export.cam_to_world(world_origin)
            by_name = {n: poses[i] for n, i in zip(frame_set.names, index, strict=True)}
            result = run_sfm_fixed_poses(
                frame_set.image_dir,
                frame_set.names,
                sfm_dir,
                frame_set.source,
                config.sfm,
                export.intrinsics(),
                by_name,
            )
            write_json_atomic(sfm_dir / "stage.json", {"key": key})
            lines.append(
                f"sfm: {result.registered}/{result.total} frames at the Earth Studio export's poses "
                f"({export.kind} export, fy {export.fy:.1f} px), {result.points} points triangulated, "
                f"reprojection error {result.mean_reprojection_error_px:.2f} px "
                f"({', '.join(f'{k} {v:.1f} s' for k, v in result.seconds.items())})"
            )
        else:
            result = run_sfm(
                frame_set.image_dir,
                frame_set.names,
                sfm_dir,
                frame_set.source,
                config.sfm,
                frame_set.size,
                execution,
            )
            write_json_atomic(sfm_dir / "stage.json", {"key": key})
            lines.append(
                f"sfm: {result.registered}/{result.total} frames registered, {result.points} points, "
                f"reprojection error {result.mean_reprojection_error_px:.2f} px "
                f"({', '.join(f'{k} {v:.1f} s' for k, v in result.seconds.items())})"
            )
            if result.chunks:
                lines.append(f"  chunks: {result.chunks}")
        sfm_report = read_json(sfm_dir / "manifest.json", "sfm manifest")
        sfm_gaps = _chunk_gaps(sfm_report)
        if sfm_gaps:
            lines.append(f"  warning: chunked SfM left frames out of the model: {'; '.join(sfm_gaps)}")
        sfm_key = key
        views, rec = load_views(sfm_dir / "sparse")
        if export is None and not config.sfm.known_focal:
            lines += _focal_warning(rec, views)
        wants_dense = mesh is None and config.dense.method != "sparse"
        wants_water = mesh is None and config.water_level_m is not None
        undistort = config.export_undistorted or wants_dense or wants_water
        if undistort and not (sfm_dir / "undistorted").exists():
            _export_undistorted(sfm_dir, frame_set.image_dir)

    from .mesh import face_labels, labelled_scene, load_mesh_file

    imported = load_mesh_file(mesh) if mesh is not None else None
    user_labels = None
    if config.labels == "file":
        from .labels import user_labels as read_user_labels

        if imported is None or config.labels_file is None:
            raise FarsightError("--labels FILE labels the faces of your own mesh: give it with --mesh")
        user_labels = read_user_labels(config.labels_file, dict(imported.metadata["parts"]))
        inputs["labels"] = sha256_file(config.labels_file)
    try:
        located = locate_seeds(seeds, views) if seeds is not None else {}
    except FarsightError as exc:
        gaps = _chunk_gaps(sfm_report)
        if gaps:
            raise FarsightError(f"{exc}: chunked SfM left it out ({'; '.join(gaps)})") from None
        raise
    if export is not None:
        similarity, report, up = _earth_studio_alignment(export, seeds, located, world_origin)
    else:
        similarity, report, up = _align(seeds, located, views, rec, frame_set, config, imported)
    lines.append(
        f"align: {report.method}; scale {report.scale_m_per_unit:.6g} m/unit, "
        f"residual RMS {report.residual_rms_m:.3f} m over {report.n_points} points"
    )
    if report.up_roll_deg is not None:
        lines.append(f"  up: {report.up_method}; median camera roll {report.up_roll_deg:.2f} degrees")
    lines += [f"  warning: {w}" for w in report.warnings]

    origin = world_origin if export is not None else seeds.origin
    water = None
    if config.water_level_m is not None:
        water = _water_plane(config.water_level_m, origin, similarity, views, imported)
    shading = "lit"
    water_faces = 0
    if imported is not None:
        model_mesh = imported
        inputs["mesh"] = sha256_file(mesh)
        mesh_source = f"imported {Path(mesh).name}"
    elif rec is not None:
        # the reconstruction's up, from the alignment: the sweep's ground and side plane families
        up_model = np.linalg.inv(similarity.matrix[:3, :3]) @ np.array([0.0, 0.0, 1.0])
        model_mesh, mesh_source, shading, water_faces = _reconstructed_mesh(
            out_dir,
            rec,
            sfm_key,
            config,
            execution,
            lines,
            up_model / np.linalg.norm(up_model),
            report.scale_m_per_unit,
            water,
        )
    else:
        raise FarsightError("no mesh: give --mesh, or --video/--images to reconstruct one")
    world_mesh = model_mesh.copy()
    world_mesh.apply_transform(similarity.matrix)
    labels = face_labels(world_mesh, config.labels, user_labels)
    if water_faces:
        labels[len(labels) - water_faces :] = sem.GROUND  # the water plane, appended last
    scene, classes = labelled_scene(model_mesh, labels)
    mesh_path = out_dir / "mesh.glb"
    tmp_mesh = out_dir / ".mesh.glb.tmp"
    scene.export(tmp_mesh, file_type="glb")
    tmp_mesh.replace(mesh_path)
    lines.append(
        f"mesh: {mesh_source}, {len(model_mesh.faces)} triangles, classes "
        + ", ".join(f"{k} {int((labels == v).sum())}" for k, v in classes.items())
    )

    ground_plane = None
    if rec is not None:
        pts = similarity.apply(np.array([p.xyz for p in rec.points3D.values()]))
        cams = similarity.apply(np.array([v.centre for v in views.values()]))
        ground_plane = fit_ground_plane(pts, cams, seed=config.sfm.seed)
        if ground_plane is not None:
            a, b, c = ground_plane
            lines.append(
                f"ground plane: z = {a:.4f} x + {b:.4f} y + {c:.2f} (used where the mesh has no ground)"
            )
        elif shading == "unlit":
            lines.append("ground plane: none in the sparse points (the dense mesh carries the ground)")
        elif export is not None:
            lines.append("ground plane: none in the sparse points (aerial footage: no eye height to assume)")
        else:
            # no road in the sparse points: assume the footage was filmed at eye height over level ground
            ground_plane = (0.0, 0.0, float(np.median(cams[:, 2]) - ASSUMED_CAMERA_HEIGHT_M))
            lines.append(
                f"  warning: no ground plane in the sparse points; assuming level ground "
                f"{ASSUMED_CAMERA_HEIGHT_M} m below the median camera (z = {ground_plane[2]:.2f})"
            )
    from ..render.trajectory import GroundProbe

    # the probe render-trajectory stands its cameras with: seeds on the same ground
    probe = GroundProbe.of_mesh(world_mesh, labels == sem.GROUND, ground_plane)
    if export is not None:
        city_seeds, trajectories = _earth_studio_seeds(export, seeds, located, probe, origin)
    else:
        city_seeds, trajectories = _city_seeds(seeds, located, similarity, probe, origin), seeds.trajectories
    city = City(
        directory=out_dir,
        name=seeds.city if seeds is not None else Path(earth_studio).stem.replace(".", "_"),
        mesh_path=mesh_path,
        model_to_world=similarity.matrix,
        scale_m_per_unit=similarity.scale,
        geo_origin=None if origin is None else {"lat": origin.lat, "lon": origin.lon, "alt": origin.alt},
        seeds=city_seeds,
        trajectories=trajectories,
        alignment=report.to_json() | {"up_model": up.tolist()},
        reconstruction=None
        if sfm_report is None
        else {k: sfm_report[k] for k in ("registered", "total", "points", "mean_reprojection_error_px")},
        semantics={"source": "geometry-names", "method": config.labels, "geometry_classes": classes},
        ground_plane=ground_plane,
        shading=shading,
        provenance={
            "generator": "farsight build-city",
            "inputs": inputs,
            "config": to_dict(config),
            "seeds_file": seeds_record,
            "earth_studio": None
            if export is None
            else {
                "file": str(Path(earth_studio).resolve()),
                "kind": export.kind,
                "frames": export.num_frames + 1,
            },
            "versions": package_versions(),
        },
    )
    write_city(city)
    write_json_atomic(out_dir / "build.json", {"seeds": seeds_record, "complete": True})
    return BuildSummary(city, lines)


def _earth_studio_alignment(export, seeds: SeedsFile | None, located, origin: GeoPoint):
    """The identity (the model is built in ENU metres at `origin`) and a report whose residuals
    are the seeds' distances from where their lat/lon/alt put them (seeds are checks here)."""
    from ..geo.align import AlignmentReport, Similarity

    residuals = {}
    for name, loc in located.items():
        s = seeds.seeds[name]
        if s.lat is None:
            continue
        truth = geodetic_to_enu(s.lat, s.lon, s.alt if s.alt is not None else 0.0, origin)[0]
        d = np.asarray(loc.model, dtype=np.float64) - truth
        residuals[name] = float(np.linalg.norm(d if s.alt is not None else d[:2]))
    rms = float(np.sqrt(np.mean(np.square(list(residuals.values()))))) if residuals else 0.0
    report = AlignmentReport(
        method=f"earth-studio ({export.kind} export: poses and intrinsics fixed)",
        n_points=len(residuals),
        residual_rms_m=rms,
        per_seed_residual_m=residuals,
        scale_m_per_unit=1.0,
    )
    return Similarity(1.0, np.eye(3), np.zeros(3)), report, np.array([0.0, 0.0, 1.0])


EARTH_STUDIO_STEPS = 20
"""frames of the default trajectory between the first two track points"""


def _earth_studio_seeds(export, seeds: SeedsFile | None, located, probe, origin: GeoPoint):
    """(seeds, trajectories): the export's track points (at their own positions) and the seeds
    file's seeds (where they were located, else on the ground at their lat/lon); the seeds file's
    trajectories, else one between the first two track points."""
    from ..city import TrajectorySpec

    out = {}
    for name, ecef in export.track_points.items():
        world = ecef_to_enu(ecef[None], origin)[0]
        lat, lon, _ = enu_to_geodetic(world[None], origin)[0]
        out[name] = Seed(name, tuple(map(float, world)), tuple(map(float, world)), float(lat), float(lon))
    for s in seeds.seeds.values() if seeds is not None else ():
        if s.name in located:
            world = np.asarray(located[s.name].model, dtype=np.float64)
        elif s.lat is not None:
            world = geodetic_to_enu(s.lat, s.lon, s.alt if s.alt is not None else 0.0, origin)[0]
            if s.alt is None:
                world[2] = _ground_height(probe, world[:2], s.name)
        else:
            raise FarsightError(
                f"{seeds.path}: seed '{s.name}' has no lat/lon to place it by (with --earth-studio)"
            )
        lat, lon, _ = enu_to_geodetic(world[None], origin)[0]
        out[s.name] = Seed(s.name, tuple(map(float, world)), tuple(map(float, world)), float(lat), float(lon))
    if seeds is not None and seeds.trajectories:
        return out, seeds.trajectories
    names = list(export.track_points)
    trajectories = (TrajectorySpec(names[0], names[1], EARTH_STUDIO_STEPS),) if len(names) >= 2 else ()
    return out, trajectories


def _water_plane(level_m: float, origin: GeoPoint | None, similarity, views, imported):
    """The model-frame plane of the water at `level_m` (the seeds' height datum), checked against
    the cameras: water above every camera is a mistake, not a sea."""
    from .water import WaterPlane

    if imported is not None or views is None:
        raise FarsightError("a water level fills the water the frames see: give --video or --images footage")
    z_world = level_m - (origin.alt if origin is not None else 0.0)
    cams = similarity.apply(np.array([v.centre for v in views.values()]))
    if z_world >= cams[:, 2].max():
        raise FarsightError(
            f"water level {level_m:g} m is above every camera (the highest is at "
            f"{cams[:, 2].max() + level_m - z_world:.1f} m in the same datum): give the water's height"
        )
    return WaterPlane.of_world_height(similarity.matrix, z_world)


def _add_water(model_mesh, water, workspace: Path, max_range: float, lines: list[str], min_views: int):
    """`model_mesh` with the water plane's faces appended last, and their count."""
    import trimesh
    from PIL import Image

    from .colmap_io import map_name, read_map
    from .dense import load_workspace
    from .water import water_surface

    views = load_workspace(workspace)[0]
    names = sorted(views)
    images = []
    for n in names:
        with Image.open(workspace / "images" / n) as im:
            images.append(np.asarray(im.convert("RGB")))
    maps = None
    if min_views:  # the dense route: faces over water need as many views as a fused point
        depth_dir = workspace / "stereo" / "depth_maps"
        maps = [
            read_map(depth_dir / map_name(n)) if (depth_dir / map_name(n)).exists() else None for n in names
        ]
    model_mesh, surface, report = water_surface(
        model_mesh, [views[n] for n in names], images, water, max_range, maps, min_views
    )
    if surface is None:
        lines.append("  warning: a water level was given, but no frame sees water at that height")
        return model_mesh, 0
    lines.append(
        f"water: {report.faces} faces on the plane at the given level "
        f"({report.seen_share:.0%} of the frames' pixels see it); {report.dropped} faces in front "
        "of the water that too few depth maps confirm dropped"
    )
    return trimesh.util.concatenate([model_mesh, surface]), report.faces


def _reconstructed_mesh(
    out_dir, rec, sfm_key, config, execution, lines, up_model, scale_m_per_unit, water=None
):
    """(mesh in the model frame, description, shading, water faces appended last) from the
    reconstruction: dense and textured when the frames allow stereo, else the sparse Poisson mesh;
    the water plane added where one is given. Reused when its key is unchanged."""
    import trimesh

    from .dense import TooLittleStereo, dense_mesh_cpu, load_workspace
    from .mesh import dense_mesh, sparse_poisson_mesh
    from .texture import texture_mesh

    work = out_dir / "mesh_work"
    workspace = out_dir / "sfm" / "undistorted"
    method = config.dense.method
    if method == "auto":
        method = "patchmatch" if _has_cuda() else "sweep"
    elif method == "patchmatch" and not _has_cuda():
        raise FarsightError(
            "dense method patchmatch needs pycolmap built with CUDA (this one has none); use sweep"
        )
    identity = {
        "sfm": sfm_key,
        "dense": to_dict(config.dense),
        "texture": to_dict(config.texture),
        "method": method,
    }
    if method == "sweep" and set(config.dense.sweep.families) != {"fronto"}:
        identity["up"] = [round(float(x), 9) for x in up_model]
    if method in ("sweep", "sgbm"):  # the far cut is in metres
        identity["scale_m_per_unit"] = round(float(scale_m_per_unit), 9)
    if water is not None:
        identity["water"] = [round(float(x), 9) for x in (*water.normal, water.offset, scale_m_per_unit)]
    key = content_key(identity)
    cached = work / "reconstructed.glb"
    if _stage_done(work / "stage.json", key) and cached.exists():
        meta = read_json(work / "stage.json", "mesh stage")
        lines.append("mesh: unchanged, reused")
        loaded = trimesh.load(cached, force="mesh", process=False)
        return loaded, meta["source"], meta["shading"], int(meta.get("water_faces", 0))
    (work / "stage.json").unlink(missing_ok=True)
    dense_model = None
    if method in ("sweep", "sgbm"):
        try:
            dense_model, report = dense_mesh_cpu(
                workspace,
                work,
                replace(config.dense, method=method),
                execution.backend,
                execution.workers,
                execution.ray_address,
                execution.progress,
                config.sfm.reproducible,
                up_model,
                scale_m_per_unit,
                water,
            )
            s = report.seconds
            lines.append(
                f"dense: {report.with_partner}/{report.views} views with depth maps "
                f"({report.computed} computed, {report.reused} reused), {report.fused_points} fused points, "
                f"{report.faces} faces (depth {s['depth']:.1f} s, fusion {s['fusion']:.1f} s, "
                f"mesh {s['mesh']:.1f} s)"
            )
            if report.reach:
                reach = np.array(list(report.reach.values())) * scale_m_per_unit
                lines.append(
                    f"  depth maps good to 5% at one pixel of parallax out to {np.median(reach):.0f} m "
                    f"(median over views; {reach.min():.0f}-{reach.max():.0f} m); "
                    f"{report.beyond_range} fused points beyond {config.dense.max_range_m:g} m dropped"
                    + (f", {report.under_water} under the water" if water is not None else "")
                )
            if report.without_partner:
                shown = ", ".join(report.without_partner[:8])
                more = len(report.without_partner) - 8
                lines.append(
                    f"  note: no depth map for {len(report.without_partner)} views without a stereo partner: "
                    + shown
                    + (f" and {more} more" if more > 0 else "")
                )
            what = "plane-sweep MVS" if method == "sweep" else "SGBM"
            source = f"dense: {what} depth maps (CPU) + COLMAP fusion + Poisson, cleaned"
        except TooLittleStereo as exc:
            lines.append(f"  warning: no dense reconstruction ({exc}); using the sparse route")
            log.warning("no dense reconstruction: %s", exc)
    elif method == "patchmatch":
        dense_model = dense_mesh(workspace, work)
        source = "dense: pycolmap PatchMatch stereo + fusion + Poisson (CUDA)"
    water_faces = 0
    max_range = config.dense.max_range_m / scale_m_per_unit
    if dense_model is None:
        model_mesh = sparse_poisson_mesh(rec, work, reproducible=config.sfm.reproducible)
        source = "Poisson of the sparse points (coarse; vertex colours)"
        shading = "lit"
        if water is not None:
            model_mesh, water_faces = _add_water(model_mesh, water, workspace, max_range, lines, 0)
    else:
        if water is not None:
            dense_model, water_faces = _add_water(
                dense_model, water, workspace, max_range, lines, config.dense.fusion_min_pixels
            )
        views = load_workspace(workspace)[0]
        depth_dir = workspace / "stereo" / "depth_maps"
        model_mesh, info = texture_mesh(dense_model, views, workspace / "images", config.texture, depth_dir)
        lines.append(
            f"texture: {info['faces_seen']}/{info['faces']} faces from {info['views']} frames, "
            f"{info['atlas_px'][0]}x{info['atlas_px'][1]} atlas, exposure levelled across frames "
            f"(gains spread x{info['exposure_spread']:.2f})"
        )
        source += ", textured from the frames"
        shading = "unlit"
    scene = trimesh.Scene()
    scene.add_geometry(model_mesh, geom_name="mesh", node_name="mesh")
    tmp = work / ".reconstructed.glb.tmp"
    scene.export(tmp, file_type="glb")
    tmp.replace(cached)
    if water_faces:
        source += ", with a water plane"
    meta = {"key": key, "source": source, "shading": shading, "water_faces": water_faces}
    write_json_atomic(work / "stage.json", meta)
    return model_mesh, source, shading, water_faces


def _chunk_gaps(sfm_report: dict | None) -> list[str]:
    """The gaps a chunked SfM run named in its manifest (none for one model)."""
    chunks = (sfm_report or {}).get("chunks")
    gaps = chunks.get("gaps") if isinstance(chunks, dict) else None
    return [str(g) for g in gaps] if isinstance(gaps, list) else []


def _has_cuda() -> bool:
    import pycolmap

    return bool(getattr(pycolmap, "has_cuda", False))


def _reload_frames(frames_dir: Path):
    import csv

    from PIL import Image

    from .frames import Frame, FrameSet

    frames = []
    with open(frames_dir / "frames.csv", newline="") as f:
        for row in csv.DictReader(f):
            gps = (float(row["lat"]), float(row["lon"]), float(row["alt"])) if row.get("lat") else None
            frames.append(Frame(int(row["index"]), float(row["time_s"]), row["file"], gps))
    with Image.open(frames_dir / frames[0].file) as im:
        size = im.size
    return FrameSet(frames_dir, tuple(frames), "video", size)


def _export_undistorted(sfm_dir: Path, image_dir: Path) -> None:
    import pycolmap

    tmp = sfm_dir / ".undistorted.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    pycolmap.undistort_images(tmp, sfm_dir / "sparse", image_dir)
    tmp.rename(sfm_dir / "undistorted")


def _focal_warning(rec, views) -> list[str]:
    """A warning when the cameras all face one way (their x-axes parallel): straight forward
    motion leaves the focal length weakly determined (a rendered drone flight self-calibrated to
    696 px for a true 420), so the estimate is named with the options that fix it."""
    rotations = np.array([v.world_to_cam[:, :3] for v in views.values()])
    _, spread = up_from_image_axes(rotations)
    if spread >= IMAGE_AXES_MIN_SPREAD or not rec.cameras:
        return []
    cam = next(iter(rec.cameras.values()))
    focal = float(cam.focal_length) if hasattr(cam, "focal_length") else float(cam.params[0])
    fov = float(np.degrees(2 * np.arctan(cam.width / 2 / focal)))
    return [
        f"  warning: the cameras face one way on a straight path, which leaves the focal length weakly "
        f"determined: estimated {focal:.1f} px ({fov:.1f} degrees horizontal field of view); give "
        "--focal-px or --fov-deg if you know it"
    ]


def _up(rec, views, mode: str) -> tuple[np.ndarray, str]:
    """The reconstruction's up and how it was found: the image x-axes of upright footage (auto, when
    the cameras turn enough for the axes to fix it; image-axes), the ground plane under the cameras
    (auto otherwise, or ground), or minus the cameras' mean down vector (cameras, and the last
    resort of auto)."""
    rotations = np.array([v.world_to_cam[:, :3] for v in views.values()])
    cams = up_from_cameras(rotations)
    if mode == "cameras":
        return cams, "cameras' mean down vector"
    axes, spread = up_from_image_axes(rotations)
    if mode == "image-axes" or (mode == "auto" and spread >= IMAGE_AXES_MIN_SPREAD):
        return axes, f"image x-axes (spread {spread:.2f})"
    cams = axes  # the pitch-free estimate where the axes fix only the roll
    points = np.array([p.xyz for p in rec.points3D.values()])
    centres = np.array([v.centre for v in views.values()])
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0))) or float(np.ptp(points, axis=0).max())
    tol, radius = 0.002 * extent, 0.3 * extent
    # auto: street footage is held within a few degrees of level, so the road may correct the cameras
    # by at most 5 degrees (a narrow strip of road along a straight path cannot fix the roll better
    # than that); --up ground allows 60 degrees, for aerial footage pitched towards the ground
    max_angle = 60.0 if mode == "ground" else 5.0
    found = find_ground(points, centres, cams, tol=tol, radius=radius, max_angle_deg=max_angle)
    if found is not None and found[2] > 1.5 * plane_support(points, centres, cams, tol, radius):
        return found[0], "ground plane under the cameras"
    if mode == "ground":
        raise FarsightError("--up ground: no ground plane found under the cameras; use --up cameras")
    return cams, f"image x-axes, cameras' mean up in their plane (spread {spread:.2f})"


def _mesh_up(mesh) -> np.ndarray:
    """Up of a mesh without cameras: the normal of its dominant plane (the ground), turned so that
    most of the mesh lies above it (buildings rise from the ground)."""
    rng = np.random.default_rng(0)
    pts = mesh.sample(20000, seed=0) if len(mesh.faces) else mesh.vertices
    normal = up_from_ground(pts, pts.mean(0, keepdims=True), seed=int(rng.integers(1 << 30)))
    base = np.percentile(pts @ normal, 50)
    if np.mean(pts @ normal > base + 1e-9) < np.mean(pts @ normal < base - 1e-9):
        normal = -normal
    return normal


def locate_seeds(seeds: SeedsFile, views) -> dict[str, object]:
    """Model positions of the seeds that can be placed in the reconstruction (by name, file order)."""
    located = {}
    for s in seeds.seeds.values():
        loc = locate_seed(s, views)
        if loc is not None:
            located[s.name] = loc
    return located


def _align(seeds: SeedsFile, located_seeds, views, rec, frame_set, config: BuildCityConfig, mesh=None):
    up_method, roll = "mesh's dominant plane", None
    if views is not None:
        up, up_method = _up(rec, views, config.up)
        if config.up in ("auto", "image-axes") and seeds is not None:
            on_line = _up_from_seed_line(seeds, located_seeds, views, config)
            if on_line is not None:
                up, up_method = on_line, "image x-axes and the seeds' line with its heights (a straight path)"
        roll = roll_deg(np.array([v.world_to_cam[:, :3] for v in views.values()]), up)
    elif mesh is not None:
        up = _mesh_up(mesh)
    else:
        up, up_method = np.array([0.0, 0.0, 1.0]), "none"
    sim, report = _fit(seeds, located_seeds, views, frame_set, config, up)
    report.up_method, report.up_roll_deg = up_method, roll
    return sim, report, up


def _up_from_seed_line(seeds: SeedsFile, located_seeds, views, config: BuildCityConfig):
    """Up of a straight path (cameras facing one way: their x-axes fix only the roll) from seeds
    with heights that lie on a line, which the alignment would otherwise level with a tilted up
    (align.up_from_line_and_axes); None where it does not apply."""
    rotations = np.array([v.world_to_cam[:, :3] for v in views.values()])
    _, spread = up_from_image_axes(rotations)
    names = [n for n in located_seeds if seeds.has_height(n)]
    if spread >= IMAGE_AXES_MIN_SPREAD or len(names) < 2:
        return None
    world = np.array([seeds.world(n) for n in names])
    if len(names) > 2 and collinearity(world) >= config.align.collinear_below:
        return None  # seeds off the line fix the whole rotation in the fit itself
    model = np.array([located_seeds[n].model for n in names])
    x_axis = np.linalg.svd(rotations[:, 0, :], full_matrices=False)[2][0]
    return up_from_line_and_axes(model, world, x_axis, up_from_cameras(rotations))


def _fit(seeds: SeedsFile, located_seeds, views, frame_set, config: BuildCityConfig, up: np.ndarray):
    located = list(located_seeds.items())
    if len(located) >= 2:
        names = [n for n, _ in located]
        model = np.array([loc.model for _, loc in located])
        world = np.array([seeds.world(n) for n in names])
        known = np.array([seeds.has_height(n) for n in names])
        return align(names, model, world, up, known, config.align)
    if frame_set is not None and views is not None:
        fixes = [(f.file, f.gps) for f in frame_set.frames if f.gps is not None and f.file in views]
        if len(fixes) >= 3:
            origin = seeds.origin or GeoPoint(*fixes[0][1])
            geo = np.array([g for _, g in fixes])
            world = geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], origin)
            model = np.array([views[n].centre for n, _ in fixes])
            cfg = AlignConfig(**{**to_dict(config.align), "robust": "ransac"})
            sim, report = align([n for n, _ in fixes], model, world, up, None, cfg, what="GPS fixes")
            report.method = "per-frame GPS: " + report.method
            return sim, report
    raise FarsightError(
        f"{seeds.path}: need two seeds located in the model (model, frame or pixels) or "
        f"per-frame GPS to fix the scale; {len(located)} seed(s) could be located"
    )


def _city_seeds(seeds: SeedsFile, located, sim, probe, origin) -> dict[str, Seed]:
    """Every seed with model and world positions; lat/lon-only seeds are placed on the ground."""
    out = {}
    inv = np.linalg.inv(sim.matrix)
    for s in seeds.seeds.values():
        loc = located.get(s.name)
        if loc is not None:
            model = loc.model
            world = sim.apply(model[None])[0]
        else:
            world = seeds.world(s.name)
            world[2] = _ground_height(probe, world[:2], s.name)
            model = (inv @ np.append(world, 1.0))[:3]
        lat, lon = s.lat, s.lon
        if lat is None and origin is not None:
            lat, lon, _ = enu_to_geodetic(world[None], origin)[0]
        out[s.name] = Seed(
            s.name,
            tuple(map(float, world)),
            tuple(map(float, model)),
            None if lat is None else float(lat),
            None if lon is None else float(lon),
        )
    return out


def fit_ground_plane(points_world: np.ndarray, cameras_world: np.ndarray, seed: int = 0, tol_m: float = 0.3):
    """(a, b, c) of the ground z = a x + b y + c in the world frame (see geo.align.find_ground), or None."""
    found = find_ground(
        points_world,
        cameras_world,
        np.array([0.0, 0.0, 1.0]),
        tol_m,
        clearance=0.5,
        seed=seed,
        radius=30.0,
        max_angle_deg=5.0,
    )
    if found is None:
        return None
    n, centre, _ = found
    a, b = -n[0] / n[2], -n[1] / n[2]
    return (float(a), float(b), float(centre[2] - a * centre[0] - b * centre[1]))


def _ground_height(probe, xy: np.ndarray, name: str) -> float:
    """The ground under a lat/lon seed, by render-trajectory's GroundProbe (topmost ground-class
    hit, then topmost hit, then the fitted plane or the ground around a hole)."""
    z = float(probe.heights(np.asarray(xy, dtype=np.float64)[None, :2])[0])
    if np.isnan(z):
        raise FarsightError(f"seed '{name}' is outside the mesh: no ground under it")
    return z


DEFAULT_TILES_STEPS = 20
"""frames of the default trajectory of a tiles city (west to east across the radius)"""


def build_city_from_tiles(
    out_dir: Path,
    tileset: Path,
    config,
    seeds_path: Path | None = None,
    labels: Literal["heuristic", "none"] = "heuristic",
    overwrite: bool = False,
    progress: bool | None = None,
) -> BuildSummary:
    """A city directory from an OGC 3D Tiles tileset (tiles.py): the mesh in ENU metres at the
    centre (model_to_world = identity, alignment "3d-tiles"), seeds from `seeds_path` (lat/lon,
    placed on the mesh) or a default pair across the radius, labels by the heuristic."""
    import trimesh

    from ..fileio import atomic_dir
    from .mesh import CLASS_GEOMETRY, face_colours
    from .tiles import load_tiles

    out_dir, tileset = Path(out_dir), Path(tileset)
    if not tileset.is_file():
        raise FarsightError(f"--tiles: {tileset} does not exist")
    seeds = load_seeds(seeds_path) if seeds_path is not None else None
    if seeds is not None:
        placed = [n for n, s in seeds.seeds.items() if s.lat is None or s.location is not None]
        if placed:
            raise FarsightError(
                f"{seeds_path}: with --tiles every seed is a lat/lon point (the tileset is already "
                f"metric); seed(s) {', '.join(placed)} give model, frame, pixels or enu"
            )
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FarsightError(f"output {out_dir} exists and is not empty; use --overwrite or another --out")
    lat, lon = config.center[:2]
    probe = GeoPoint(lat, lon, 0.0)
    if seeds is not None:
        viewpoints = [(s.lat, s.lon) for s in seeds.seeds.values()]
    else:
        ends = enu_to_geodetic(
            np.array([[-0.5 * config.radius_m, 0, 0], [0.5 * config.radius_m, 0, 0]]), probe
        )
        viewpoints = [tuple(e[:2]) for e in ends]
    lines = []
    loaded = load_tiles(tileset, config, _along(viewpoints), progress=progress)
    origin = loaded.origin
    plan = loaded.plan
    lines.append(
        f"tiles: {len(plan.contents)} contents from {plan.tilesets} tileset file(s), "
        f"{plan.tiles_visited} tiles visited, {loaded.triangles} triangles"
        + (f", {plan.skipped_point_clouds} point cloud tile(s) skipped" if plan.skipped_point_clouds else "")
    )
    lines += [f"  warning: {w}" for w in plan.warnings]
    combined = trimesh.Trimesh(
        np.concatenate([m.vertices for _, m in loaded.meshes]),
        np.concatenate(
            [m.faces + off for (_, m), off in zip(loaded.meshes, _offsets(loaded.meshes), strict=True)]
        ),
        process=False,
    )
    given = loaded.face_classes
    if labels == "heuristic" and (given is None or (given == 255).any()):
        from .labels import heuristic_labels

        colours = np.concatenate([face_colours(m) for _, m in loaded.meshes])
        face_class = heuristic_labels(combined, colours)
    else:
        face_class = np.full(len(combined.faces), 255, np.uint8)
    if given is not None:  # --classes-from wins where its value names a class
        face_class = np.where(given != 255, given, face_class).astype(np.uint8)
        lines.append(
            f"classes from {config.classes_from!r}: {int((given != 255).sum())} of {len(given)} faces"
        )
    scene, classes, start = trimesh.Scene(), {}, 0
    for i, (_name, mesh) in enumerate(loaded.meshes):
        part = face_class[start : start + len(mesh.faces)]
        start += len(mesh.faces)
        for c in sorted(set(part.tolist())):
            geom = f"t{i:05d}-{CLASS_GEOMETRY.get(c, 'mesh')}"
            scene.add_geometry(
                mesh.submesh([np.flatnonzero(part == c)], append=True), geom_name=geom, node_name=geom
            )
            classes[geom] = int(c)
    counts = np.bincount(face_class, minlength=256)
    lines.append(
        "labels: "
        + ", ".join(f"{CLASS_GEOMETRY.get(c, 'unknown')} {counts[c]}" for c in np.flatnonzero(counts))
    )
    from ..render.trajectory import GroundProbe

    probe = GroundProbe.of_mesh(combined, face_class == sem.GROUND)
    city_seeds, trajectories = _tiles_seeds(seeds, probe, origin, config.radius_m)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        scene.export(tmp / "mesh.glb", file_type="glb")
        city = City(
            directory=tmp,
            name=seeds.city if seeds is not None else tileset.parent.name or "tiles",
            mesh_path=tmp / "mesh.glb",
            model_to_world=np.eye(4),
            scale_m_per_unit=1.0,
            geo_origin={"lat": origin.lat, "lon": origin.lon, "alt": origin.alt},
            seeds=city_seeds,
            trajectories=trajectories,
            alignment={
                "method": "3d-tiles",
                "n_points": 0,
                "residual_rms_m": 0.0,
                "per_seed_residual_m": {},
                "crs": config.crs or "EPSG:4978",
            },
            semantics={
                "source": "geometry-names",
                "method": labels if config.classes_from is None else f"{config.classes_from} + {labels}",
                "geometry_classes": classes,
            },
            provenance={
                "generator": "farsight build-city --tiles",
                "tileset": {
                    "path": str(tileset.resolve()),
                    "sha256": sha256_file(tileset),
                    "contents": len(plan.contents),
                    "files": sorted({c.path.relative_to(tileset.parent).as_posix() for c in plan.contents}),
                    "copyright": plan.copyright,
                    "warnings": plan.warnings,
                },
                "config": to_dict(config),
                "seeds_file": None if seeds_path is None else str(Path(seeds_path).resolve()),
                "versions": package_versions(),
            },
        )
        write_city(city)
    city = load_city(out_dir)
    lines.append(
        f"city: origin {origin.lat:.6f}, {origin.lon:.6f}, {origin.alt:.2f} m; seeds "
        + ", ".join(city.seeds)
        + (f"; (c) {'; '.join(plan.copyright)}" if plan.copyright else "")
    )
    return BuildSummary(city, lines)


def _offsets(meshes) -> list[int]:
    sizes = [len(m.vertices) for _, m in meshes]
    return list(np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int))


def _along(points: list[tuple[float, float]], n: int = 10) -> list[tuple[float, float]]:
    """Points along the path through `points` (lat/lon), for the level-of-detail distances."""
    out = list(points)
    for a, b in zip(points[:-1], points[1:], strict=True):
        for t in np.linspace(0, 1, n)[1:-1]:
            out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
    return out


def _tiles_seeds(seeds: SeedsFile | None, probe, origin: GeoPoint, radius_m: float):
    """(seeds, trajectories) of a tiles city: the seeds file's lat/lon points, or a west-east pair
    across the radius (within the mesh's extent; pulled in until there is ground under both)."""
    from ..city import TrajectorySpec

    out = {}
    if seeds is not None:
        for s in seeds.seeds.values():
            world = geodetic_to_enu(s.lat, s.lon, s.alt if s.alt is not None else origin.alt, origin)[0]
            if s.alt is None:
                world[2] = _ground_height(probe, world[:2], s.name)
            out[s.name] = Seed(s.name, tuple(map(float, world)), tuple(map(float, world)), s.lat, s.lon)
        return out, seeds.trajectories
    lo, hi = probe.mesh.bounds[0][0], probe.mesh.bounds[1][0]
    west, east = max(-0.5 * radius_m, 0.8 * min(lo, 0.0)), min(0.5 * radius_m, 0.8 * max(hi, 0.0))
    for fraction in (1.0, 0.7, 0.4, 0.2):
        try:
            for name, x in (("west", fraction * west), ("east", fraction * east)):
                world = np.array([x, 0.0, 0.0])
                world[2] = _ground_height(probe, world[:2], name)
                lat, lon, _ = enu_to_geodetic(world[None], origin)[0]
                out[name] = Seed(
                    name, tuple(map(float, world)), tuple(map(float, world)), float(lat), float(lon)
                )
            return out, (TrajectorySpec("west", "east", DEFAULT_TILES_STEPS),)
        except FarsightError:
            out = {}
    raise FarsightError("no ground under a west-east pair of seeds near the centre; give --seeds")
