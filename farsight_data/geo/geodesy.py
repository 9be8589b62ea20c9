"""WGS84 geodesy with pyproj: latitude/longitude/ellipsoidal height <-> a local East-North-Up frame.

Heights are ellipsoidal (WGS84, EPSG:4979) unless a caller converts them first. The ENU frame is the
tangent frame at `origin` (x east, y north, z up, metres), reached through Earth-centred Earth-fixed
coordinates (EPSG:4978), so it is exact rather than a flat-earth approximation.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import FarsightError


@dataclass(frozen=True)
class GeoPoint:
    lat: float
    """latitude, WGS84 degrees"""
    lon: float
    """longitude, WGS84 degrees"""
    alt: float = 0.0
    """ellipsoidal height, metres"""

    def __post_init__(self) -> None:
        # written so that NaN fails too (every comparison with NaN is false)
        if not (-90.0 <= self.lat <= 90.0 and -180.0 <= self.lon <= 180.0 and abs(self.alt) <= 1e7):
            raise FarsightError(
                f"a point at lat {self.lat}, lon {self.lon}, alt {self.alt} m is not on Earth "
                "(latitude -90..90, longitude -180..180 degrees, height within 10,000 km)"
            )


@lru_cache(maxsize=2)
def _transformers():
    from pyproj import Transformer

    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    from_ecef = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    return to_ecef, from_ecef


def enu_rotation(origin: GeoPoint) -> np.ndarray:
    """(3, 3) rows are the east, north, up unit vectors in ECEF at `origin` (ECEF -> ENU axes)."""
    return _enu_rotation(origin)


def _enu_rotation(origin: GeoPoint) -> np.ndarray:
    """(3, 3) rows are the east, north, up unit vectors in ECEF at `origin`."""
    lat, lon = np.radians(origin.lat), np.radians(origin.lon)
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


def geodetic_to_enu(lat, lon, alt, origin: GeoPoint) -> np.ndarray:
    """(N, 3) ENU metres of points given as arrays (or scalars) of lat, lon (degrees) and alt (m)."""
    to_ecef, _ = _transformers()
    lat, lon, alt = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (lat, lon, alt))
    x, y, z = to_ecef.transform(lon, lat, alt)
    ox, oy, oz = to_ecef.transform(origin.lon, origin.lat, origin.alt)
    d = np.stack([x - ox, y - oy, z - oz], axis=-1)
    return d @ _enu_rotation(origin).T


def enu_to_geodetic(enu, origin: GeoPoint) -> np.ndarray:
    """(N, 3) array of lat, lon (degrees), alt (m) for (N, 3) ENU points."""
    to_ecef, from_ecef = _transformers()
    enu = np.atleast_2d(np.asarray(enu, dtype=np.float64))
    ox, oy, oz = to_ecef.transform(origin.lon, origin.lat, origin.alt)
    ecef = enu @ _enu_rotation(origin) + np.array([ox, oy, oz])
    lon, lat, alt = from_ecef.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
    return np.stack([lat, lon, alt], axis=-1)


def geodetic_to_ecef(lat, lon, alt) -> np.ndarray:
    """(N, 3) ECEF metres (EPSG:4978) of lat, lon (degrees) and ellipsoidal alt (m)."""
    to_ecef, _ = _transformers()
    lat, lon, alt = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (lat, lon, alt))
    x, y, z = to_ecef.transform(lon, lat, alt)
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(ecef) -> np.ndarray:
    """(N, 3) lat, lon (degrees), ellipsoidal alt (m) of (N, 3) ECEF points."""
    _, from_ecef = _transformers()
    ecef = np.atleast_2d(np.asarray(ecef, dtype=np.float64))
    lon, lat, alt = from_ecef.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
    return np.stack([lat, lon, alt], axis=-1)


def ecef_to_enu(ecef, origin: GeoPoint) -> np.ndarray:
    """(N, 3) ENU metres at `origin` of (N, 3) ECEF points (float64 throughout)."""
    ecef = np.atleast_2d(np.asarray(ecef, dtype=np.float64))
    return (ecef - geodetic_to_ecef(origin.lat, origin.lon, origin.alt)[0]) @ _enu_rotation(origin).T


def enu_to_ecef(enu, origin: GeoPoint) -> np.ndarray:
    """(N, 3) ECEF metres of (N, 3) ENU points at `origin`."""
    enu = np.atleast_2d(np.asarray(enu, dtype=np.float64))
    return enu @ _enu_rotation(origin) + geodetic_to_ecef(origin.lat, origin.lon, origin.alt)[0]


def geodesic_distance_m(a: GeoPoint, b: GeoPoint) -> float:
    """Distance on the WGS84 ellipsoid (pyproj Geod.inv), metres; heights are ignored."""
    from pyproj import Geod

    _, _, dist = Geod(ellps="WGS84").inv(a.lon, a.lat, b.lon, b.lat)
    return float(dist)
