"""`farsight build-city`: a metric city directory from one of the ways a city comes in
(routes/: footage, Earth Studio footage, a mesh, a 3D Tiles tileset), as one short chain:

1. the route   frames/ and sfm/ for footage (routes/footage.py: PyAV frames or an image folder,
               pycolmap SfM; with an Earth Studio export, points triangulated at its poses), or
               the mesh as it came (a mesh file, a tileset in ENU metres)
2. alignment   alignment.py: the seeds (or per-frame GPS) fix scale and orientation; the identity
               where the source carries its frame
3. mesh        city_mesh.py for posed frames: dense stereo, fused, Poisson-meshed, textured, or
               the sparse points' Poisson mesh; a water plane where a level is given
4. labels      one class per face (the heuristic, none, or the user's own / the tileset's)
5. placement   placement.py: the ground plane and every seed, once
6. city        mesh.glb (one geometry per class) + city.json, written last

Each stage under the output skips its own finished work by one rule, a key of its inputs' content
and settings in its stage.json (routes.footage.stage_done); build.json names the route and whether
the build completed, and city.json is removed until the new one is written.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .. import semantics as sem
from ..city import City, write_city
from ..config import to_dict
from ..errors import FarsightError
from ..executors import Execution
from ..fileio import machine_info, package_versions, read_json, sha256_file, write_json_atomic
from ..geo.align import AlignConfig
from ..geo.geodesy import GeoPoint
from ..geo.seeds import load_seeds
from ..memory import release
from .dense import DenseConfig
from .frames import FramesConfig
from .routes import PlacedMesh, PosedFrames, route_for
from .sfm import SfmConfig
from .texture import TextureConfig
from .tiles import TilesConfig

__all__ = ["BuildCityConfig", "BuildSources", "BuildSummary", "Execution", "build_city"]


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
    tiles: TilesConfig | None = None
    """with a tileset source: the centre, radius and level of detail to read it at (tiles.py)"""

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


@dataclass(frozen=True)
class BuildSources:
    """What a city is built from: footage (a video or an image folder) and/or a mesh, the seeds that
    fix its scale, and optionally GPS for the video, an Earth Studio camera export of the footage
    (its poses and intrinsics become the reconstruction's, so seeds are optional: given, they are
    checks) and the origin of a local export; or a 3D Tiles tileset (metric and placed: seeds
    optional). An invalid combination cannot be made."""

    seeds: Path | None = None
    video: Path | None = None
    images: Path | None = None
    mesh: Path | None = None
    gps_csv: Path | None = None
    earth_studio: Path | None = None
    origin: GeoPoint | None = None
    tiles: Path | None = None

    def __post_init__(self) -> None:
        footage = self.video is not None or self.images is not None
        if self.video is not None and self.images is not None:
            raise FarsightError("give one of --video and --images")
        if self.tiles is not None:
            if footage or self.mesh is not None or self.earth_studio is not None:
                raise FarsightError(
                    "--tiles is a city of its own: give it without --video, --images or --mesh"
                )
            return
        if not footage and self.mesh is None:
            raise FarsightError("give --video, --images or --mesh (or --tiles)")
        if self.earth_studio is not None and (self.mesh is not None or not footage):
            raise FarsightError(
                "--earth-studio gives the cameras of --video or --images footage (not --mesh)"
            )
        if self.origin is not None and self.earth_studio is None:
            raise FarsightError("--origin goes with --earth-studio (the origin of a local export)")
        if self.seeds is None and self.earth_studio is None:
            raise FarsightError(
                "--seeds is needed to fix the scale (--tiles and --earth-studio are metric without)"
            )


def build_city(
    out_dir: Path,
    sources: BuildSources,
    config: BuildCityConfig = BuildCityConfig(),
    overwrite: bool = False,
    execution: Execution = Execution(),
) -> BuildSummary:
    """Build the city directory `out_dir` from `sources` (stages reused while their inputs and
    settings are unchanged, unless `overwrite`)."""
    import trimesh

    from ..render.trajectory import GroundProbe
    from .alignment import align_city, locate_points
    from .city_mesh import reconstructed_mesh
    from .placement import city_ground_plane, place_seeds

    out_dir = Path(out_dir)
    if config.labels == "file" and sources.mesh is None:
        raise FarsightError("--labels FILE labels the faces of your own mesh: give it with --mesh")
    route = route_for(sources, config)
    seeds = load_seeds(sources.seeds) if sources.seeds is not None else None
    route.check_seeds(seeds)
    seeds_record = None if sources.seeds is None else str(Path(sources.seeds).resolve())
    _open_build(out_dir, route.name, seeds_record, overwrite)
    lines: list[str] = []
    got = route.run(out_dir, seeds, lines, execution)
    frames = got if isinstance(got, PosedFrames) else got.frames
    located = _located(seeds, frames, locate_points)
    similarity, report, up = align_city(got, seeds, located, config)
    lines += _alignment_lines(report)
    origin = got.fixed.origin if got.fixed is not None else seeds.origin
    if isinstance(got, PlacedMesh):
        model_mesh, source, shading, water_faces = got.mesh, got.describe, "lit", 0
    else:
        model_mesh, source, shading, water_faces = reconstructed_mesh(
            out_dir, got, config, execution, lines, similarity, report.scale_m_per_unit, origin
        )
    release()  # the mesh stage's freed arrays (memory.py)
    # the geometry in world metres (labels, the ground probe); the texture stays with model_mesh
    world_mesh = trimesh.Trimesh(
        trimesh.transform_points(model_mesh.vertices, similarity.matrix),
        model_mesh.faces,
        process=False,
        metadata=dict(model_mesh.metadata),
    )
    labels = _face_classes(got, world_mesh, model_mesh, config.labels, water_faces)
    parts = got.part_meshes if isinstance(got, PlacedMesh) else None
    classes = _write_mesh(out_dir / "mesh.glb", model_mesh, labels, parts)
    release()
    lines.append(
        f"mesh: {source}, {len(model_mesh.faces)} triangles, classes "
        + ", ".join(f"{k} {int((labels == v).sum())}" for k, v in classes.items())
    )
    ground_plane = None
    if frames is not None:
        ground_plane = city_ground_plane(frames, similarity, shading, lines, config.sfm.seed)
    # the probe render-trajectory stands its cameras with: seeds on the same ground
    probe = GroundProbe.of_mesh(world_mesh, labels == sem.GROUND, ground_plane)
    city_seeds, trajectories = place_seeds(seeds, located, similarity, probe, origin, got.fixed)
    inputs = {"seeds": None if sources.seeds is None else sha256_file(sources.seeds), **route.inputs()}
    city = City(
        directory=out_dir,
        name=seeds.city if seeds is not None else route.default_name,
        mesh_path=out_dir / "mesh.glb",
        model_to_world=similarity.matrix,
        scale_m_per_unit=similarity.scale,
        geo_origin=None if origin is None else {"lat": origin.lat, "lon": origin.lon, "alt": origin.alt},
        seeds=city_seeds,
        trajectories=trajectories,
        alignment=report.to_json() | {"up_model": up.tolist()} | (got.fixed.extra if got.fixed else {}),
        reconstruction=None
        if frames is None
        else {k: frames.report[k] for k in ("registered", "total", "points", "mean_reprojection_error_px")},
        semantics={
            "source": "geometry-names",
            "method": (got.labels_method if isinstance(got, PlacedMesh) else None) or config.labels,
            "geometry_classes": classes,
        },
        ground_plane=ground_plane,
        shading=shading,
        provenance={
            "generator": "farsight build-city",
            "route": route.name,
            "inputs": inputs,
            "config": to_dict(config),
            "seeds_file": seeds_record,
            **route.provenance(),
            "versions": package_versions(),
            "machine": machine_info(),
        },
    )
    write_city(city)
    write_json_atomic(out_dir / "build.json", {"seeds": seeds_record, "route": route.name, "complete": True})
    return BuildSummary(city, lines)


def _alignment_lines(report) -> list[str]:
    """build-city's summary lines of the alignment report."""
    lines = [
        f"align: {report.method}; scale {report.scale_m_per_unit:.6g} m/unit, "
        f"residual RMS {report.residual_rms_m:.3f} m over {report.n_points} points"
    ]
    if report.up_roll_deg is not None:
        lines.append(f"  up: {report.up_method}; median camera roll {report.up_roll_deg:.2f} degrees")
    return lines + [f"  warning: {w}" for w in report.warnings]


def _face_classes(got, world_mesh, model_mesh, labels: str, water_faces: int) -> np.ndarray:
    """(F,) uint8 class per face: the source's own where it gives them, else the `labels` method on
    the world mesh (with the textured mesh's face colours); the water plane, appended last, ground."""
    from .mesh import face_colours, face_labels

    given = got.face_classes if isinstance(got, PlacedMesh) else None
    if given is None:
        given = face_labels(world_mesh, labels, colours=face_colours(model_mesh))
    if water_faces:
        given[len(given) - water_faces :] = sem.GROUND
    return given


REUSABLE_STAGES = ("frames", "sfm", "sfm.chunks")
"""stage folders whose own keys decide their reuse whatever the route that made them (frames/ and
sfm/ by stage.json, sfm.chunks/ chunk by chunk): a build folder of another route keeps them and
clears the rest, so footage mapped once is not mapped again when a mesh joins it"""


def _open_build(out_dir: Path, route: str, seeds_record: str | None, overwrite: bool) -> None:
    """Make `out_dir` a build folder of `route` marked unfinished, with no city.json: an empty or
    new folder, or one of our own builds (build.json), cleared when `overwrite`; a build of another
    route keeps only its REUSABLE_STAGES."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FarsightError(f"output {out_dir} exists and is not a directory")
    marker = out_dir / "build.json"
    if out_dir.exists() and any(out_dir.iterdir()) and not marker.exists():
        raise FarsightError(
            f"output {out_dir} exists and is not a city build (no build.json); choose another"
        )
    if marker.exists() and not overwrite:
        try:
            previous = read_json(marker, "build record")
        except FarsightError:
            previous = {}  # ours (its name says so), cut short: the stages' own keys decide
        if isinstance(previous, dict) and previous.get("route", route) != route:
            for entry in out_dir.iterdir():
                if entry.name in REUSABLE_STAGES:
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
    if overwrite and out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker, {"seeds": seeds_record, "route": route, "complete": False})
    (out_dir / "city.json").unlink(missing_ok=True)  # rebuilt last: never a stale "finished" city


def _located(seeds, frames, locate_points) -> dict:
    """The seeds that can be placed in the model, by name; a seed in a frame that chunked SfM left
    out is one error naming the gap."""
    from .routes.footage import chunk_gaps

    if seeds is None:
        return {}
    try:
        return locate_points(seeds, None if frames is None else frames.views)
    except FarsightError as exc:
        gaps = chunk_gaps(None if frames is None else frames.report)
        if gaps:
            raise FarsightError(f"{exc}: chunked SfM left it out ({'; '.join(gaps)})") from None
        raise


def _write_mesh(path: Path, model_mesh, labels: np.ndarray, parts=None) -> dict[str, int]:
    """mesh.glb (written under a temporary name, then renamed): one geometry per class, or per part
    and class where the source keeps its parts (a tileset's contents, each with its texture)."""
    import trimesh

    from .mesh import CLASS_GEOMETRY, labelled_scene

    if parts is None:
        scene, classes = labelled_scene(model_mesh, labels)
    else:
        scene, classes, start = trimesh.Scene(), {}, 0
        for i, mesh in enumerate(parts):
            part = labels[start : start + len(mesh.faces)]
            start += len(mesh.faces)
            for c in sorted(set(part.tolist())):
                geom = f"t{i:05d}-{CLASS_GEOMETRY.get(c, 'mesh')}"
                piece = mesh.submesh([np.flatnonzero(part == c)], append=True, copy_material=False)
                scene.add_geometry(piece, geom_name=geom, node_name=geom)
                classes[geom] = int(c)
    tmp = path.with_name(f".{path.name}.tmp")
    scene.export(tmp, file_type="glb")
    tmp.replace(path)
    return classes
