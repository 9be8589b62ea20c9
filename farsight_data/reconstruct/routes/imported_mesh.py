"""The mesh route: a mesh file the user made (photogrammetry, a CAD model), placed by the seeds.

Alone, the seeds give the model positions (`model = [...]`) and the mesh's dominant plane its up;
with --video/--images footage beside it, the mesh is in that reconstruction's frame and the seeds
may be located in the frames as well (the footage route runs first, without dense stereo). Labels
are the heuristic's, none, or the user's own per face or per part (--labels FILE)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...errors import FarsightError
from ...fileio import sha256_file
from . import PlacedMesh

if TYPE_CHECKING:
    from ...executors import Execution
    from ...geo.seeds import ReferencePoints
    from ..build_city import BuildCityConfig, BuildSources


class ImportedMeshRoute:
    name = "mesh"

    def __init__(self, sources: BuildSources, config: BuildCityConfig):
        self.path = Path(sources.mesh)
        self.default_name = self.path.stem
        self.config = config
        self.footage = None
        if sources.video is not None or sources.images is not None:
            from .footage import FootageRoute

            self.footage = FootageRoute(sources, config)
            self.footage.wants_dense = False
        if config.water_level_m is not None:
            raise FarsightError(
                "a water level fills the water the frames see: give --video or --images footage"
            )
        if config.labels == "file" and config.labels_file is None:
            raise FarsightError("--labels FILE labels the faces of your own mesh: give the file")

    def inputs(self) -> dict[str, str | None]:
        out = {} if self.footage is None else self.footage.inputs()
        out["mesh"] = sha256_file(self.path)
        if self.config.labels == "file":
            out["labels"] = sha256_file(self.config.labels_file)
        return out

    def check_seeds(self, seeds: ReferencePoints | None) -> None:
        """Any seed kind: model positions, or frames and pixels with footage."""

    def provenance(self) -> dict[str, Any]:
        return {}

    def run(self, out_dir: Path, seeds: ReferencePoints | None, lines: list[str], execution: Execution):
        from ..mesh import load_mesh_file

        frames = None if self.footage is None else self.footage.run(out_dir, seeds, lines, execution)
        mesh = load_mesh_file(self.path)
        classes = None
        if self.config.labels == "file":
            from ..labels import user_labels
            from ..mesh import face_labels

            parts = dict(mesh.metadata["parts"])
            classes = face_labels(mesh, "file", user_labels(self.config.labels_file, parts))
        return PlacedMesh(mesh, classes, describe=f"imported {self.path.name}", frames=frames)
