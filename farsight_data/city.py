"""The city directory contract ("farsight-city/1"): a mesh in its model frame plus the similarity that
maps it to the local East-North-Up world frame (metres), named reference points and trajectories.

Written by the procedural generator (and later by `farsight build-city`); read by the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FarsightError
from .fileio import read_json, write_json_atomic
from .semantics import UNKNOWN
from .untrusted import array, integer, matrix, number, resolve_inside, table, text, vector

CITY_FORMAT = "farsight-city/1"
MAX_FRAMES = 100_000_000
"""most frames a trajectory may name anywhere (a city.json, a seeds file, --frames): a bound on
what a file can ask for. What one render may allocate is lower, and the user's to raise:
render-trajectory --max-frames (DEFAULT_MAX_FRAMES)."""
DEFAULT_MAX_FRAMES = 100_000
"""most frames one render-trajectory run plans by default (a render of that many is days; a
city.json asking for 1e9 once ran out of memory building their poses)"""
MAX_HEIGHT_M = 10_000.0
"""highest camera above the ground, metres"""
SHADINGS = ("lit", "unlit")


@dataclass(frozen=True)
class ReferencePoint:
    """A named reference point (a street intersection)."""

    name: str
    world: tuple[float, float, float]
    """ENU position in metres"""
    model: tuple[float, float, float] | None = None
    """position in the mesh's model frame"""
    lat: float | None = None
    lon: float | None = None


@dataclass(frozen=True)
class TrajectorySpec:
    """A camera path from one seed to another in a fixed number of frames, straight, or through the
    `via` seeds in order (turning at each: the frames spread over the path's length)."""

    start: str
    end: str
    frames: int = 100
    height_m: float = 1.7
    via: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        # NaN-proof: `not (lo <= x <= hi)`; a height of 1e308 m overflows the renderer's float32
        if (
            isinstance(self.frames, bool)
            or not isinstance(self.frames, int)
            or not (1 <= self.frames <= MAX_FRAMES)
        ):
            raise FarsightError(
                f"trajectory {self.name}: frames must be an integer in [1, {MAX_FRAMES}], got {self.frames!r}"
            )
        if not (0 < self.height_m <= MAX_HEIGHT_M):
            raise FarsightError(
                f"trajectory {self.name}: camera height must be in (0, {MAX_HEIGHT_M:g}] m, "
                f"got {self.height_m!r}"
            )

    @property
    def seeds(self) -> tuple[str, ...]:
        return (self.start, *self.via, self.end)

    @property
    def name(self) -> str:
        return "-".join(self.seeds)

    def to_json(self) -> dict[str, Any]:
        out = {"from": self.start, "to": self.end, "frames": self.frames, "height_m": self.height_m}
        return out | ({"via": list(self.via)} if self.via else {})


@dataclass(frozen=True)
class City:
    directory: Path
    name: str
    mesh_path: Path
    model_to_world: np.ndarray
    """(4, 4) similarity (rotation * scale, translation) from model units to ENU metres"""
    scale_m_per_unit: float
    geo_origin: dict[str, float] | None
    seeds: dict[str, ReferencePoint]
    trajectories: tuple[TrajectorySpec, ...]
    alignment: dict[str, Any] | None = None
    reconstruction: dict[str, Any] | None = None
    semantics: dict[str, Any] | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    ground_plane: tuple[float, float, float] | None = None
    """(a, b, c) of z = a x + b y + c in the world frame: the ground where the mesh has none
    (reconstructed cities); None for complete meshes"""
    shading: str = "lit"
    """how the RGB pass colours the mesh: lit (sun and fill lights on the materials: procedural and
    imported meshes) or unlit (the texture as it is: textures taken from footage already hold its
    light)"""

    @property
    def alignment_residual_m(self) -> float | None:
        return None if not self.alignment else self.alignment.get("residual_rms_m")

    def geometry_class(self, geometry_name: str) -> int:
        """Semantic class of a named geometry in the mesh file, 255 when the city has no labels for it."""
        if not self.semantics:
            return UNKNOWN
        return int(self.semantics.get("geometry_classes", {}).get(geometry_name, UNKNOWN))


def load_city(directory: Path) -> City:
    """Read and validate `directory/city.json`; errors name the file and the field."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FarsightError(f"city directory {directory} does not exist")
    path = directory / "city.json"
    if not path.exists():
        raise FarsightError(f"{directory} is not a city directory: city.json is missing")
    data = table(read_json(path, "city"), str(path))
    where = str(path)
    if data.get("format") != CITY_FORMAT:
        raise FarsightError(f"{where}: format must be {CITY_FORMAT!r}, got {data.get('format')!r}")
    for key in ("name", "mesh", "model_to_world", "scale_m_per_unit", "seeds", "trajectories"):
        if key not in data:
            raise FarsightError(f"{where}: missing field '{key}'")
    m2w = matrix(data["model_to_world"], 4, 4, f"{where}: field 'model_to_world'")
    if not np.allclose(m2w[3], [0, 0, 0, 1]) or not abs(np.linalg.det(m2w[:3, :3])) > 1e-30:
        raise FarsightError(f"{where}: field 'model_to_world' must be an invertible 4x4 affine matrix")
    scale = number(data["scale_m_per_unit"], f"{where}: field 'scale_m_per_unit'", 1e-12, 1e12)
    if scale <= 0:
        raise FarsightError(f"{where}: field 'scale_m_per_unit' must be positive, got {scale}")
    mesh_path = resolve_inside(
        directory, text(data["mesh"], f"{where}: field 'mesh'"), f"{where}: field 'mesh'"
    )
    if not mesh_path.exists():
        raise FarsightError(f"{where}: mesh file {mesh_path} does not exist")
    seeds = {}
    for name, s in table(data["seeds"], f"{where}: field 'seeds'").items():
        at = f"{where}: seed '{name}'"
        s = table(s, at)
        if "world" not in s:
            raise FarsightError(f"{at} has no field 'world'")
        lat, lon = s.get("lat"), s.get("lon")
        seeds[name] = ReferencePoint(
            name=text(name, f"{where}: a seed's name"),
            world=vector(s["world"], 3, f"{at} field 'world'"),
            model=None if s.get("model") is None else vector(s["model"], 3, f"{at} field 'model'"),
            lat=None if lat is None else number(lat, f"{at} field 'lat'", -90.0, 90.0),
            lon=None if lon is None else number(lon, f"{at} field 'lon'", -180.0, 180.0),
        )
    trajectories = []
    for i, t in enumerate(array(data["trajectories"], f"{where}: field 'trajectories'")):
        at = f"{where}: trajectory {i}"
        t = table(t, at)
        for key in ("from", "to"):
            if not isinstance(t.get(key), str) or t.get(key) not in seeds:
                raise FarsightError(f"{at} field '{key}' names unknown seed {t.get(key)!r}")
        via = t.get("via", [])
        if not isinstance(via, list) or any(not isinstance(v, str) or v not in seeds for v in via):
            raise FarsightError(f"{at} field 'via' must list known seeds, got {via!r}")
        # "steps": a city.json of the last release
        frames = integer(t.get("frames", t.get("steps", 100)), f"{at} field 'frames'", 1, MAX_FRAMES)
        height = number(t.get("height_m", 1.7), f"{at} field 'height_m'", 0.0, 10_000.0)
        trajectories.append(TrajectorySpec(t["from"], t["to"], frames, height, tuple(via)))
    origin = data.get("geo_origin")
    if origin is not None:
        o = table(origin, f"{where}: field 'geo_origin'")
        origin = {
            "lat": number(o.get("lat"), f"{where}: geo_origin lat", -90.0, 90.0),
            "lon": number(o.get("lon"), f"{where}: geo_origin lon", -180.0, 180.0),
            "alt": number(o.get("alt", 0.0), f"{where}: geo_origin alt", -1e7, 1e7),
        }
    ground = data.get("ground_plane")
    optional = {}
    for key in ("alignment", "reconstruction", "semantics", "provenance"):
        if data.get(key) is not None:
            optional[key] = table(data[key], f"{where}: field '{key}'")
    classes = (optional.get("semantics") or {}).get("geometry_classes", {})
    for geometry, c in table(classes, f"{where}: semantics.geometry_classes").items():
        integer(c, f"{where}: semantics.geometry_classes.{geometry}", 0, 255)
    return City(
        directory=directory,
        name=text(data["name"], f"{where}: field 'name'"),
        mesh_path=mesh_path,
        model_to_world=m2w,
        scale_m_per_unit=scale,
        geo_origin=origin,
        seeds=seeds,
        trajectories=tuple(trajectories),
        alignment=optional.get("alignment"),
        reconstruction=optional.get("reconstruction"),
        semantics=optional.get("semantics"),
        provenance=optional.get("provenance", {}),
        ground_plane=None if ground is None else vector(ground, 3, f"{where}: field 'ground_plane'"),
        shading=_shading(data.get("shading", "lit"), where),
    )


def _shading(value: Any, where: str) -> str:
    if value not in SHADINGS:
        raise FarsightError(f"{where}: field 'shading' must be one of {', '.join(SHADINGS)}, got {value!r}")
    return value


def city_json(city: City) -> dict[str, Any]:
    """The contract's JSON form of `city` (mesh path relative to the directory)."""
    return {
        "format": CITY_FORMAT,
        "name": city.name,
        "mesh": str(city.mesh_path.relative_to(city.directory)),
        "model_to_world": np.asarray(city.model_to_world).tolist(),
        "scale_m_per_unit": city.scale_m_per_unit,
        "geo_origin": city.geo_origin,
        "seeds": {
            s.name: {
                "model": None if s.model is None else list(s.model),
                "world": list(s.world),
                "lat": s.lat,
                "lon": s.lon,
            }
            for s in city.seeds.values()
        },
        "trajectories": [t.to_json() for t in city.trajectories],
        "alignment": city.alignment,
        "reconstruction": city.reconstruction,
        "semantics": city.semantics,
        "ground_plane": None if city.ground_plane is None else list(city.ground_plane),
        "shading": city.shading,
        "provenance": city.provenance,
    }


def write_city(city: City) -> Path:
    """Write city.json (atomically, last: the mesh must already be in place)."""
    path = city.directory / "city.json"
    write_json_atomic(path, city_json(city))
    return path
