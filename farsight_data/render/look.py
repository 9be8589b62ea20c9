"""The look of a trajectory: where the sun is and what colour, the sky's gradient, and haze.

A `LookConfig` says how much these vary; `draw_look` draws one `Look` per trajectory from the run's
seed (so every frame of a trajectory shares its light and air, and the draw does not depend on which
worker renders it). The default config varies nothing and draws no look: frames are rendered as
they always were (one sun from the south-east, a flat sky colour, clear air), byte for byte.

Haze is aerial perspective, the strongest monocular depth cue beyond 100 m. Each surface pixel at
distance d along its ray (the range, not the z-depth) becomes

    radiance = object * exp(-beta d) + horizon * (1 - exp(-beta d))

with beta the extinction coefficient drawn per trajectory in `haze_per_km` (1/km; 0 is clear air;
by Koschmieder's rule the visibility is about 3.9 / beta, so 0.5/km sees 8 km and 4/km 1 km) and
horizon the sky's colour at the horizon. It is applied to the RGB array after rendering (a few
array operations per frame); depth and labels are never touched. Source frames (photos) keep their
own pixels: a look applies to rendered RGB only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..errors import FarsightError

DEFAULT_SUN_AZIMUTH_DEG = 135.0
DEFAULT_SUN_ELEVATION_DEG = 50.0
DEFAULT_SUN_RGB = (1.0, 0.97, 0.9)
SKY_RGB = (0.62, 0.76, 0.92)
"""the flat sky of the default look"""


@dataclass(frozen=True)
class LookConfig:
    """How much the light and the air vary from trajectory to trajectory (drawn from the seed)."""

    vary_light: bool = False
    """draw the sun's azimuth (0-360 deg) and elevation (10-70 deg) per trajectory, its colour from
    the elevation (warmer when low), and a sky gradient from zenith to horizon to match"""
    haze_per_km: tuple[float, float] = (0.0, 0.0)
    """the extinction coefficient beta, 1/km, drawn uniformly in [low, high] per trajectory"""

    def __post_init__(self) -> None:
        lo, hi = self.haze_per_km
        if not 0 <= lo <= hi:
            raise FarsightError(
                f"haze_per_km must be [low, high] with 0 <= low <= high, got {list(self.haze_per_km)}"
            )

    @property
    def varies(self) -> bool:
        return self.vary_light or self.haze_per_km[1] > 0


@dataclass(frozen=True)
class Look:
    sun_azimuth_deg: float
    sun_elevation_deg: float
    sun_rgb: tuple[float, float, float]
    sky_zenith_rgb: tuple[float, float, float]
    sky_horizon_rgb: tuple[float, float, float]
    haze_per_km: float

    def to_json(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def draw_look(config: LookConfig, rng: np.random.Generator) -> Look | None:
    """One trajectory's look; None when the config varies nothing (the default rendering)."""
    if not config.varies:
        return None
    if config.vary_light:
        azimuth = float(rng.uniform(0.0, 360.0))
        elevation = float(rng.uniform(10.0, 70.0))
        warm = float(np.clip((40.0 - elevation) / 30.0, 0.0, 1.0))  # 0 at 40 deg and above, 1 at 10
        sun = (1.0, 0.97 - 0.17 * warm, 0.9 - 0.35 * warm)
        zenith = tuple(float(c) for c in np.array([0.30, 0.48, 0.80]) + rng.uniform(-0.06, 0.06, 3))
        horizon = tuple(float(c) for c in np.array([0.72, 0.80, 0.90]) + warm * np.array([0.15, 0.02, -0.15]))
    else:
        azimuth, elevation, sun = DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB
        zenith = horizon = SKY_RGB
    lo, hi = config.haze_per_km
    beta = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
    return Look(
        round(azimuth, 3),
        round(elevation, 3),
        _colour(sun),
        _colour(zenith),
        _colour(horizon),
        round(beta, 5),
    )


def _colour(rgb) -> tuple[float, float, float]:
    """An RGB triple in [0, 1], rounded to 4 decimals (as it is recorded in the sample json)."""
    return tuple(round(float(np.clip(x, 0.0, 1.0)), 4) for x in rgb)


def sky_colours(look: Look, up: np.ndarray) -> np.ndarray:
    """(N, 3) float sky colour of rays whose unit direction has world z component `up` (N,): the
    horizon colour at and below the horizon, blending to the zenith colour with the sine of the
    elevation (square root: a bright band near the horizon)."""
    t = np.sqrt(np.clip(up, 0.0, 1.0))[:, None]
    return np.asarray(look.sky_horizon_rgb) * (1 - t) + np.asarray(look.sky_zenith_rgb) * t


def ray_geometry(rays_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) camera-frame pixel rays with z = 1 -> unit rays (H, W, 3) and ray lengths (H, W)
    (range = depth x length), float32; computed once per camera."""
    lengths = np.linalg.norm(rays_cam, axis=-1)
    return (rays_cam / lengths[..., None]).astype(np.float32), lengths.astype(np.float32)


def apply_look(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    sky: np.ndarray,
    rays: tuple[np.ndarray, np.ndarray],
    cam_to_world: np.ndarray,
    look: Look,
    far_m: float,
) -> np.ndarray:
    """The rendered (H, W, 3) uint8 `rgb` under `look`: the (H, W) bool `sky` pixels painted with the
    look's gradient, every other pixel hazed by its range (a surface past the far plane, which has
    depth 0 but is not sky, by the far plane's). `rays` is ray_geometry(camera's pixel rays)."""
    unit, lengths = rays
    out = rgb.astype(np.float32)
    if look.haze_per_km > 0:
        # in place (a frame's arrays are 1-4 MB each): the same float32 operations, the same bytes
        keep = np.where(depth_m > 0, depth_m, np.float32(far_m))
        keep *= lengths  # the range, metres
        keep *= np.float32(-look.haze_per_km / 1000.0)
        np.exp(keep, out=keep)
        horizon = (np.asarray(look.sky_horizon_rgb) * 255.0).astype(np.float32)
        out -= horizon
        out *= keep[..., None]
        out += horizon
    sky_px = np.flatnonzero(sky)  # gathering by index is 2-4x faster than by the boolean mask
    if len(sky_px):
        # world z of each sky ray
        up = np.take(unit.reshape(-1, 3), sky_px, axis=0) @ np.asarray(cam_to_world, dtype=np.float32)[2, :3]
        out.reshape(-1, 3)[sky_px] = sky_colours(look, up) * 255.0
    np.rint(out, out=out)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)
