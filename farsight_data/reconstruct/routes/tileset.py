"""The tiles route: an OGC 3D Tiles tileset (tiles.py) read near a centre into ENU metres at that
centre: the mesh is already metric and placed (model_to_world = identity), its classes from a
b3dm batch-table property or node names where --classes-from names one, else the heuristic; seeds
are lat/lon points placed on the mesh, or a west-east pair across the radius."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import FarsightError
from ...fileio import sha256_file
from ...geo.geodesy import GeoPoint, enu_to_geodetic
from . import FixedAlignment, PlacedMesh

if TYPE_CHECKING:
    from ...executors import Execution
    from ...geo.seeds import ReferencePoints
    from ..build_city import BuildCityConfig, BuildSources

DEFAULT_TILES_STEPS = 20
"""frames of the default trajectory of a tiles city (west to east across the radius)"""


class TilesetRoute:
    name = "tiles"

    def __init__(self, sources: BuildSources, config: BuildCityConfig):
        self.path = Path(sources.tiles)
        self.default_name = self.path.parent.name or "tiles"
        if config.tiles is None:
            raise FarsightError("a tileset needs its tiles settings: the centre and the radius")
        if not self.path.is_file():
            raise FarsightError(f"tileset {self.path} does not exist")
        if config.labels == "file":
            raise FarsightError(
                "a tileset's faces are labelled by the heuristic or none "
                "(a labels file is for a mesh of your own)"
            )
        if config.water_level_m is not None:
            raise FarsightError("a water level fills the water that footage sees: not with a tileset")
        self.config = config
        self.tiles = config.tiles
        self._plan = None

    def inputs(self) -> dict[str, str | None]:
        return {"tileset": sha256_file(self.path)}

    def check_seeds(self, seeds: ReferencePoints | None) -> None:
        if seeds is None:
            return
        placed = [n for n, s in seeds.seeds.items() if s.lat is None or s.location is not None]
        if placed:
            raise FarsightError(
                f"{seeds.path}: with a tileset every seed is a lat/lon point (the tileset is already "
                f"metric); seed(s) {', '.join(placed)} give model, frame, pixels or enu"
            )

    def provenance(self) -> dict[str, Any]:
        plan = self._plan
        return {
            "tileset": {
                "path": str(self.path.resolve()),
                "sha256": sha256_file(self.path),
                "contents": len(plan.contents),
                "triangles": self._triangles,
                "files": sorted({c.path.relative_to(self.path.parent).as_posix() for c in plan.contents}),
                "copyright": plan.copyright,
                "warnings": plan.warnings,
            }
        }

    def run(self, out_dir: Path, seeds: ReferencePoints | None, lines: list[str], execution: Execution):
        import trimesh

        from ..tiles import load_tiles

        loaded = load_tiles(
            self.path, self.tiles, _along(self._viewpoints(seeds)), progress=execution.progress
        )
        plan = self._plan = loaded.plan
        self._triangles = int(loaded.triangles)
        lines.append(
            f"tiles: {len(plan.contents)} contents from {plan.tilesets} tileset file(s), "
            f"{plan.tiles_visited} tiles visited, {loaded.triangles} triangles"
            + (
                f", {plan.skipped_point_clouds} point cloud tile(s) skipped"
                if plan.skipped_point_clouds
                else ""
            )
        )
        if plan.copyright:
            lines.append(f"  (c) {'; '.join(plan.copyright)}")
        lines += [f"  warning: {w}" for w in plan.warnings]
        meshes = [m for _, m in loaded.meshes]
        offsets = np.concatenate([[0], np.cumsum([len(m.vertices) for m in meshes])[:-1]]).astype(int)
        combined = trimesh.Trimesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.faces + off for m, off in zip(meshes, offsets, strict=True)]),
            process=False,
        )
        classes = self._classes(combined, meshes, loaded.face_classes, lines)
        method = self.config.labels
        if self.tiles.classes_from is not None:
            method = f"{self.tiles.classes_from} + {method}"
        fixed = FixedAlignment(
            "3d-tiles",
            loaded.origin,
            default_steps=DEFAULT_TILES_STEPS,
            default_pair_m=self.tiles.radius_m,
            extra={"crs": self.tiles.crs or "EPSG:4978"},
        )
        return PlacedMesh(
            combined,
            classes,
            fixed=fixed,
            describe=f"3D Tiles {self.path.name}",
            labels_method=method,
            part_meshes=meshes,
        )

    def _viewpoints(self, seeds: ReferencePoints | None) -> list[tuple[float, float]]:
        if seeds is not None:
            return [(s.lat, s.lon) for s in seeds.seeds.values()]
        radius = self.tiles.radius_m
        centre = GeoPoint(self.tiles.center[0], self.tiles.center[1], 0.0)
        ends = enu_to_geodetic(np.array([[-0.5 * radius, 0, 0], [0.5 * radius, 0, 0]]), centre)
        return [tuple(e[:2]) for e in ends]

    def _classes(self, combined, meshes, given, lines: list[str]) -> np.ndarray:
        from ..mesh import CLASS_GEOMETRY, face_colours

        if self.config.labels == "heuristic" and (given is None or (given == 255).any()):
            from ..labels import heuristic_labels

            face_class = heuristic_labels(combined, np.concatenate([face_colours(m) for m in meshes]))
        else:
            face_class = np.full(len(combined.faces), 255, np.uint8)
        if given is not None:  # classes_from wins where its value names a class
            face_class = np.where(given != 255, given, face_class).astype(np.uint8)
            lines.append(
                f"classes from {self.tiles.classes_from!r}: {int((given != 255).sum())} of {len(given)} faces"
            )
        counts = np.bincount(face_class, minlength=256)
        lines.append(
            "labels: "
            + ", ".join(f"{CLASS_GEOMETRY.get(c, 'unknown')} {counts[c]}" for c in np.flatnonzero(counts))
        )
        return face_class


def _along(points: list[tuple[float, float]], n: int = 10) -> list[tuple[float, float]]:
    """Points along the path through `points` (lat/lon), for the level-of-detail distances."""
    out = list(points)
    for a, b in zip(points[:-1], points[1:], strict=True):
        for t in np.linspace(0, 1, n)[1:-1]:
            out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
    return out
