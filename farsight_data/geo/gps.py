"""Per-frame GPS: EXIF GPS of photos, and a `time_s,lat,lon,alt` CSV for a video (interpolated).

EXIF GPSAltitude is "above sea level" (a geoid height, not ellipsoidal). Converting it needs a geoid
grid that this tool does not download; since a city spans a few km, a constant geoid offset shifts
the whole local frame up or down and changes neither distances nor directions, so EXIF altitudes are
used as they are and marked as such in the outputs.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..errors import FarsightError
from .geodesy import GeoPoint

_GPS_IFD = 0x8825


def _degrees(dms, ref: str) -> float:
    d, m, s = (float(x) for x in dms)
    value = d + m / 60.0 + s / 3600.0
    return -value if ref in ("S", "W") else value


def read_exif_gps(path: Path) -> GeoPoint | None:
    """Latitude, longitude and altitude from a photo's EXIF, or None if it has no GPS."""
    from PIL import Image

    with Image.open(path) as im:
        gps = im.getexif().get_ifd(_GPS_IFD)
    if not gps or 2 not in gps or 4 not in gps:
        return None
    lat = _degrees(gps[2], gps.get(1, "N"))
    lon = _degrees(gps[4], gps.get(3, "E"))
    alt = float(gps.get(6, 0.0))
    if gps.get(5, 0) in (1, b"\x01"):
        alt = -alt
    return GeoPoint(lat, lon, alt)


def read_gps_csv(path: Path) -> np.ndarray:
    """(N, 4) rows of time_s, lat, lon, alt sorted by time, from a CSV with that header."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            need = {"time_s", "lat", "lon", "alt"}
            if reader.fieldnames is None or not need <= set(reader.fieldnames):
                raise FarsightError(f"{path}: GPS CSV needs the columns time_s,lat,lon,alt")
            rows = []
            for i, row in enumerate(reader, start=2):
                try:
                    rows.append([float(row[k]) for k in ("time_s", "lat", "lon", "alt")])
                except (TypeError, ValueError):
                    raise FarsightError(
                        f"{path}: line {i}: time_s, lat, lon and alt must be numbers"
                    ) from None
    except FileNotFoundError:
        raise FarsightError(f"GPS file {path} does not exist") from None
    if len(rows) < 2:
        raise FarsightError(f"{path}: needs at least two GPS rows")
    data = np.array(rows)
    if np.any(np.abs(data[:, 1]) > 90) or np.any(np.abs(data[:, 2]) > 180):
        raise FarsightError(f"{path}: latitude must be in [-90, 90] and longitude in [-180, 180]")
    return data[np.argsort(data[:, 0], kind="stable")]


def interpolate_gps(track: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """(M, 3) lat, lon, alt at the given times (linear; NaN outside the track's time span)."""
    t = np.asarray(times_s, np.float64)
    out = np.column_stack([np.interp(t, track[:, 0], track[:, k]) for k in (1, 2, 3)])
    out[(t < track[0, 0]) | (t > track[-1, 0])] = np.nan
    return out
