"""Seed files (`city_seeds/<city>.toml`): named reference points with known geography, and the
trajectories between them. Loaded into typed objects and validated; a bad file raises one
FarsightError naming the file, the seed and the field.

Format (see docs/architecture.md):

    city = "chicago"
    [origin]                     # optional: the ENU frame's origin; default: the first seed
    lat = 41.88
    lon = -87.63
    alt = 180.0                  # ellipsoidal height, metres
    [[seeds]]
    name = "point2"
    lat = 41.0                   # WGS84 degrees, required unless enu is given
    lon = -87.0
    alt = 180.0                  # optional ellipsoidal height; without it the seed lies on the ground
    model = [1.0, 2.0, 0.5]      # where it is in the reconstruction: model, frame or pixels (one of)
    [[trajectories]]
    from = "point2"
    to = "point3"
    frames = 100
    height_m = 1.7

A seed with latitude/longitude and no location in the model is allowed: it can be placed only when
per-frame GPS georeferences the reconstruction (build-city checks that).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..city import MAX_FRAMES, MAX_HEIGHT_M, TrajectorySpec
from ..errors import FarsightError
from ..fileio import read_toml
from ..untrusted import check_relative_name
from .geodesy import GeoPoint, geodetic_to_enu

SEED_KEYS = {"name", "lat", "lon", "alt", "enu", "model", "frame", "pixels"}
TRAJECTORY_KEYS = {"from", "to", "via", "frames", "steps", "height_m"}
"""steps: the old name of frames, read with a FutureWarning until the next release"""
MAX_COORD = 1e9
"""largest model or ENU coordinate accepted (units or metres): beyond it, arithmetic loses metres"""
MAX_ALT_M = 1e7
"""largest height above or below the ellipsoid, metres (GeoPoint's bound)"""
TOP_KEYS = {"city", "origin", "seeds", "trajectories"}


@dataclass(frozen=True)
class PixelObservation:
    frame: str
    uv: tuple[float, float]
    """continuous pixel coordinates: the centre of the top-left pixel is (0.5, 0.5)"""


@dataclass(frozen=True)
class ReferencePointSpec:
    name: str
    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    """ellipsoidal height in metres; None: the seed lies on the ground"""
    enu: tuple[float, float, float] | None = None
    """surveyed local-frame position in metres, instead of lat/lon"""
    model: tuple[float, float, float] | None = None
    frame: str | None = None
    pixels: tuple[PixelObservation, ...] | None = None

    @property
    def location(self) -> str | None:
        """How the seed is found in the reconstruction: 'model', 'frame', 'pixels', or None (GPS only)."""
        for kind in ("model", "frame", "pixels"):
            if getattr(self, kind) is not None:
                return kind
        return None


@dataclass(frozen=True)
class ReferencePoints:
    path: Path
    city: str
    seeds: dict[str, ReferencePointSpec]
    trajectories: tuple[TrajectorySpec, ...]
    origin: GeoPoint | None
    """the ENU origin; None when the seeds are given in `enu` only"""

    def world(self, name: str) -> np.ndarray:
        """(3,) ENU metres of a seed (z = 0 at the origin's height when the seed has no alt)."""
        s = self.seeds[name]
        if s.enu is not None:
            return np.asarray(s.enu, dtype=np.float64)
        enu = geodetic_to_enu(s.lat, s.lon, s.alt if s.alt is not None else self.origin.alt, self.origin)[0]
        if s.alt is None:
            enu[2] = 0.0
        return enu

    def has_height(self, name: str) -> bool:
        s = self.seeds[name]
        return s.enu is not None or s.alt is not None


class _Checker:
    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, what: str, message: str):
        raise FarsightError(f"{self.path}: {what}: {message}")

    def keys(self, table: Any, allowed: set[str], what: str) -> dict:
        if not isinstance(table, dict):
            self.fail(what, f"expected a table, got {type(table).__name__}")
        unknown = sorted(set(table) - allowed)
        if unknown:
            self.fail(what, f"unknown field(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")
        return table

    def number(
        self, value: Any, what: str, field: str, lo: float = -MAX_COORD, hi: float = MAX_COORD
    ) -> float:
        """A finite number in [lo, hi] (written so that NaN fails: every comparison with it is false)."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(what, f"field '{field}' must be a number, got {value!r}")
        if not (lo <= value <= hi):
            self.fail(what, f"field '{field}' must be a finite number in [{lo:g}, {hi:g}], got {value!r}")
        return float(value)

    def vec3(self, value: Any, what: str, field: str) -> tuple[float, float, float]:
        if not isinstance(value, list) or len(value) != 3:
            self.fail(what, f"field '{field}' must be a list of 3 numbers, got {value!r}")
        return tuple(self.number(v, what, field) for v in value)

    def name(self, value: Any, what: str, field: str, names: set[str]) -> str:
        if not isinstance(value, str) or value not in names:
            self.fail(
                what, f"field '{field}' names unknown seed {value!r}; seeds are {', '.join(sorted(names))}"
            )
        return value

    def text(self, value: Any, what: str, field: str) -> str:
        if not isinstance(value, str) or not value:
            self.fail(what, f"field '{field}' must be a non-empty string, got {value!r}")
        return value

    def frame_name(self, value: Any, what: str, field: str) -> str:
        """A frame's file name, relative to the frames folder and inside it."""
        check_relative_name(self.text(value, what, field), f"{self.path}: {what}: field '{field}'")
        return value


def _seed(c: _Checker, raw: Any, index: int) -> ReferencePointSpec:
    what = f"seed {index}"
    if not isinstance(raw, dict):
        c.fail(what, f"expected a table, got {type(raw).__name__}")
    if "name" not in raw:
        c.fail(what, "missing field 'name'")
    name = c.text(raw["name"], what, "name")
    what = f"seed '{name}'"
    c.keys(raw, SEED_KEYS, what)
    lat = lon = alt = enu = None
    if "enu" in raw:
        enu = c.vec3(raw["enu"], what, "enu")
    if ("lat" in raw) != ("lon" in raw):
        c.fail(what, f"field '{'lon' if 'lat' in raw else 'lat'}' is missing (lat and lon go together)")
    if "lat" in raw:
        lat = c.number(raw["lat"], what, "lat", -90.0, 90.0)
        lon = c.number(raw["lon"], what, "lon", -180.0, 180.0)
    elif enu is None:
        c.fail(what, "field 'lat' is missing (give lat and lon, or enu)")
    if "alt" in raw:
        alt = c.number(raw["alt"], what, "alt", -MAX_ALT_M, MAX_ALT_M)
    located = [k for k in ("model", "frame", "pixels") if k in raw]
    if len(located) > 1:
        c.fail(what, f"fields {' and '.join(located)} both locate the seed; give exactly one")
    model = frame = pixels = None
    if "model" in raw:
        model = c.vec3(raw["model"], what, "model")
    if "frame" in raw:
        frame = c.frame_name(raw["frame"], what, "frame")
    if "pixels" in raw:
        obs = raw["pixels"]
        if not isinstance(obs, list) or len(obs) < 2:
            c.fail(what, "field 'pixels' needs at least two observations ({ frame = ..., uv = [u, v] })")
        pixels = []
        for k, o in enumerate(obs):
            c.keys(o, {"frame", "uv"}, f"{what} pixels[{k}]")
            if "frame" not in o or "uv" not in o:
                c.fail(what, f"field 'pixels' observation {k} needs frame and uv")
            uv = o["uv"]
            if not isinstance(uv, list) or len(uv) != 2:
                c.fail(what, f"field 'pixels' observation {k}: uv must be [u, v]")
            pixels.append(
                PixelObservation(
                    c.frame_name(o["frame"], what, "pixels.frame"),
                    (c.number(uv[0], what, "pixels.uv"), c.number(uv[1], what, "pixels.uv")),
                )
            )
        if len({p.frame for p in pixels}) < 2:
            c.fail(what, "field 'pixels' must observe the seed in two different frames")
        pixels = tuple(pixels)
    if not located and lat is None:
        c.fail(
            what, "has no location in the model (model, frame or pixels) and no lat/lon to place it by GPS"
        )
    return ReferencePointSpec(name, lat, lon, alt, enu, model, frame, pixels)


def _trajectory(c: _Checker, raw: Any, index: int, names: set[str]) -> TrajectorySpec:
    what = f"trajectory {index}"
    c.keys(raw, TRAJECTORY_KEYS, what)
    for key in ("from", "to"):
        if key not in raw:
            c.fail(what, f"missing field '{key}'")
        c.name(raw[key], what, key, names)
    via = raw.get("via", [])
    if not isinstance(via, list) or any(not isinstance(v, str) or v not in names for v in via):
        c.fail(what, f"field 'via' must be a list of known seeds, got {via!r}")
    path = [raw["from"], *via, raw["to"]]
    if any(a == b for a, b in zip(path, path[1:], strict=False)):
        c.fail(what, "two consecutive seeds of the path are the same seed")
    if "steps" in raw:
        if "frames" in raw:
            c.fail(what, "give frames only (steps is its old name)")
        warnings.warn(
            f"{c.path}: {what}: steps is deprecated and goes in the next release; use frames",
            FutureWarning,
            stacklevel=2,
        )
    frames = raw.get("frames", raw.get("steps", 100))
    if isinstance(frames, bool) or not isinstance(frames, int) or not (1 <= frames <= MAX_FRAMES):
        c.fail(what, f"field 'frames' must be an integer in [1, {MAX_FRAMES}], got {frames!r}")
    height = c.number(raw.get("height_m", 1.7), what, "height_m", 0.0, MAX_HEIGHT_M)
    if height <= 0:
        c.fail(what, f"field 'height_m' must be positive, got {height}")
    return TrajectorySpec(raw["from"], raw["to"], frames, height, tuple(via))


def load_seeds(path: Path) -> ReferencePoints:
    path = Path(path)
    c = _Checker(path)
    data = read_toml(path, "seeds file")
    c.keys(data, TOP_KEYS, "file")
    if "city" not in data:
        c.fail("file", "missing field 'city'")
    city = c.text(data["city"], "file", "city")
    raw_seeds = data.get("seeds", [])
    if not isinstance(raw_seeds, list) or len(raw_seeds) < 2:
        c.fail("file", "needs at least two [[seeds]]")
    seeds: dict[str, ReferencePointSpec] = {}
    for i, raw in enumerate(raw_seeds):
        s = _seed(c, raw, i)
        if s.name in seeds:
            c.fail(f"seed '{s.name}'", "field 'name' is not unique")
        seeds[s.name] = s
    raw_trajectories = data.get("trajectories", [])
    if not isinstance(raw_trajectories, list):
        c.fail("file", f"trajectories must be a list of [[trajectories]] tables, got {raw_trajectories!r}")
    trajectories = tuple(_trajectory(c, t, i, set(seeds)) for i, t in enumerate(raw_trajectories))
    origin = None
    if "origin" in data:
        o = c.keys(data["origin"], {"lat", "lon", "alt"}, "origin")
        for key in ("lat", "lon"):
            if key not in o:
                c.fail("origin", f"missing field '{key}'")
        origin = GeoPoint(
            c.number(o["lat"], "origin", "lat", -90, 90),
            c.number(o["lon"], "origin", "lon", -180, 180),
            c.number(o.get("alt", 0.0), "origin", "alt", -MAX_ALT_M, MAX_ALT_M),
        )
    else:
        first = next((s for s in seeds.values() if s.lat is not None), None)
        if first is not None:
            origin = GeoPoint(first.lat, first.lon, first.alt if first.alt is not None else 0.0)
    if any(s.lat is not None for s in seeds.values()) and any(
        s.enu is not None and s.lat is None for s in seeds.values()
    ):
        c.fail("file", "mixes seeds given by lat/lon and by enu only; use one kind (or give both on each)")
    return ReferencePoints(path, city, seeds, trajectories, origin)
