"""The ways a city comes in: one route per kind of source, behind one small interface.

A route is made from what the user gave (`route_for`), checks it before anything is written,
says what its inputs are (`inputs`: content keys, for the city's provenance) and, run in the
build folder, yields one of two things:

- `PosedFrames`: frames with cameras and a sparse model, the footage routes (a video or an image
  folder through pycolmap SfM: footage.py; the same frames at the poses of an Earth Studio camera
  export: earth_studio_footage.py, which also carries its world frame, a `FixedAlignment`);
- `PlacedMesh`: a mesh with what the source knows of its classes, the mesh routes (a mesh file,
  placed by the seeds: imported_mesh.py; an OGC 3D Tiles tileset, already in ENU metres at its
  origin: tileset.py).

build_city.build_city is the chain after it: the route, then the alignment (alignment.py), the
mesh (city_mesh.py for posed frames), labels, seed placement (placement.py) and the city files.
The procedural generator (render/procedural.py, `farsight procedural-city`) is not a route: it
makes whole cities, seeds, trajectories and classes from its own plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ...errors import FarsightError
from ...geo.geodesy import GeoPoint

if TYPE_CHECKING:
    from ...executors import Execution
    from ...geo.seeds import ReferencePoints
    from ..build_city import BuildCityConfig, BuildSources
    from ..frames import FrameSet


@dataclass(frozen=True)
class FixedAlignment:
    """The world frame a source carries with it: its model is already in ENU metres at `origin`
    (model_to_world is the identity; seeds are checks, not the fit)."""

    method: str
    """how the source fixes it, for the alignment report ("earth-studio (...)", "3d-tiles")"""
    origin: GeoPoint
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    """points the source itself names, in world ENU metres (an Earth Studio export's track points):
    they become seeds of the city"""
    default_steps: int = 20
    """frames of the default trajectory when the seeds file names none"""
    default_pair_m: float | None = None
    """without a seeds file or two landmarks: a west-east pair of seeds this far apart across the
    origin (pulled in until both have ground under them), None: no default seeds"""
    extra: dict[str, Any] = field(default_factory=dict)
    """more for the city's alignment record (a tileset's CRS)"""


@dataclass
class PosedFrames:
    """Frames posed by a sparse model (COLMAP layout in `sfm_dir`)."""

    frame_set: FrameSet
    views: dict
    """{image name: render.camera.PosedCamera} of the registered frames"""
    rec: Any
    """the pycolmap.Reconstruction"""
    sfm_dir: Path
    sfm_key: str
    """the SfM stage's key: what the mesh stage after it is keyed by"""
    report: dict
    """sfm/manifest.json"""
    fixed: FixedAlignment | None = None


@dataclass
class PlacedMesh:
    """A mesh that came whole: in the seeds' model frame (fixed None) or in ENU metres."""

    mesh: Any
    """trimesh.Trimesh; metadata["parts"] lists (part name, faces) in order"""
    face_classes: np.ndarray | None = None
    """(F,) uint8 classes the source gives (255: unknown there), else None"""
    part_meshes: list | None = None
    """the parts `mesh` concatenates, in order, which the city file keeps as geometries of their own
    (a tileset's contents, with their textures); None: one geometry per class of `mesh`"""
    labels_method: str | None = None
    """how face_classes were made, for the city's semantics record"""
    fixed: FixedAlignment | None = None
    describe: str = ""
    """how the city's mesh line names it"""
    frames: PosedFrames | None = None
    """footage whose reconstruction the mesh is in (seeds may be located in its frames)"""


class Route(Protocol):
    name: str
    """the route's name, recorded in build.json: a build folder of another route starts again"""
    default_name: str
    """the city's name when no seeds file names it"""

    def inputs(self) -> dict[str, str | None]: ...

    def check_seeds(self, seeds: ReferencePoints | None) -> None: ...

    def run(
        self, out_dir: Path, seeds: ReferencePoints | None, lines: list[str], execution: Execution
    ) -> PosedFrames | PlacedMesh: ...

    def provenance(self) -> dict[str, Any]: ...


def route_for(sources: BuildSources, config: BuildCityConfig) -> Route:
    """The route of `sources` (BuildSources has already refused the combinations that are none)."""
    if sources.tiles is not None:
        from .tileset import TilesetRoute

        return TilesetRoute(sources, config)
    if sources.mesh is not None:
        from .imported_mesh import ImportedMeshRoute

        return ImportedMeshRoute(sources, config)
    if sources.earth_studio is not None:
        from .earth_studio_footage import EarthStudioFootageRoute

        return EarthStudioFootageRoute(sources, config)
    if sources.video is not None or sources.images is not None:
        from .footage import FootageRoute

        return FootageRoute(sources, config)
    raise FarsightError("give --video, --images, --mesh or --tiles")
