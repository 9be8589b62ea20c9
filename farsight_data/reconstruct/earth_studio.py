"""Google Earth Studio "3D camera export" (JSON) -> the cameras of the footage, exact and metric.

An export has `width`, `height`, `frameRate`, `numFrames`, `cameraFrames[]` (`position{x,y,z}`,
`rotation{x,y,z}`, `fovVertical`, optionally `coordinate`) and `trackPoints[]` (`name`,
`position`). There are numFrames + 1 camera frames (frame 0 to numFrames inclusive); frame k is
the k-th rendered image. The conventions (checked on real Earth Studio footage):

- `position` is ECEF metres (EPSG:4978) in a "global" export. A "local" export is ECEF minus the
  ECEF of its origin track point (axes still ECEF); the file does not hold that origin, so the
  user gives it (`--origin LAT,LON,ALT`). Positions much smaller than the Earth's radius mark a
  local export.
- `rotation` is in degrees; cam_to_ECEF = Rx(x) Ry(y) Rz(z) for an OpenCV camera (x right,
  y down, z forward).
- `fovVertical` is the FULL vertical field of view: fy = (height / 2) / tan(fov / 2); square
  pixels, principal point at the centre. (Reading it as the half angle lands on the wrong
  building.)

The world frame of the city is ENU at `--origin`, else at the first track point, else on the
ellipsoid under the first camera; the reconstruction is built in that frame directly (sfm.py's
fixed-pose triangulation), so model_to_world is the identity and no seeds are needed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FarsightError
from ..fileio import atomic_path
from ..geo.geodesy import (
    GeoPoint,
    ecef_to_enu,
    ecef_to_geodetic,
    enu_rotation,
    enu_to_ecef,
    geodetic_to_ecef,
)
from ..render.camera import Intrinsics, PosedCamera

LOCAL_EXPORT_MAX_M = 1.0e6
"""positions all nearer the origin than this: a "local" export (the Earth's radius is 6.37e6 m)"""


def rotation_from_degrees(x: float, y: float, z: float) -> np.ndarray:
    """cam_to_ECEF rotation of an Earth Studio camera: Rx(x) Ry(y) Rz(z), degrees."""
    a, b, c = (math.radians(v) for v in (x, y, z))
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rx @ ry @ rz


def degrees_from_rotation(r: np.ndarray) -> tuple[float, float, float]:
    """(x, y, z) degrees with Rx(x) Ry(y) Rz(z) = r (the inverse of rotation_from_degrees)."""
    r = np.asarray(r, dtype=np.float64)
    b = math.asin(max(-1.0, min(1.0, r[0, 2])))
    a = math.atan2(-r[1, 2], r[2, 2])
    c = math.atan2(-r[0, 1], r[0, 0])
    return math.degrees(a), math.degrees(b), math.degrees(c)


@dataclass
class EarthStudioExport:
    path: Path
    width: int
    height: int
    frame_rate: float
    num_frames: int
    cam_to_ecef: np.ndarray
    """(numFrames + 1, 4, 4) float64"""
    fov_vertical_deg: np.ndarray
    track_points: dict[str, np.ndarray] = field(default_factory=dict)
    """name -> ECEF"""
    kind: str = "global"
    origin: GeoPoint | None = None
    """as given: the local export's origin, or the city's chosen ENU origin for a global one"""

    @property
    def fy(self) -> float:
        """The focal length in pixels of the median field of view (the lens of a tour without zoom)."""
        return self._fy(float(np.median(self.fov_vertical_deg)))

    def _fy(self, fov_deg: float) -> float:
        return (self.height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)

    def intrinsics(self, frame: int | None = None) -> Intrinsics:
        """Camera frame `frame`'s pinhole intrinsics (its own fovVertical), or the median field of
        view's where no frame is named: square pixels, principal point at the centre."""
        fy = self.fy if frame is None else self._fy(float(self.fov_vertical_deg[frame]))
        return Intrinsics(int(self.width), int(self.height), fy, fy, self.width / 2.0, self.height / 2.0)

    def enu_origin(self) -> GeoPoint:
        """The city's ENU origin: the local export's origin, else the first track point, else the
        ellipsoid under the first camera."""
        if self.origin is not None:
            return self.origin
        if self.track_points:
            lat, lon, alt = ecef_to_geodetic(next(iter(self.track_points.values()))[None])[0]
            return GeoPoint(float(lat), float(lon), float(alt))
        lat, lon, _ = ecef_to_geodetic(self.cam_to_ecef[0, :3, 3][None])[0]
        return GeoPoint(float(lat), float(lon), 0.0)

    def cam_to_world(self, origin: GeoPoint) -> np.ndarray:
        """(numFrames + 1, 4, 4) OpenCV cam_to_world in the ENU frame at `origin`, float64."""
        r = enu_rotation(origin)  # rows: east, north, up in ECEF
        out = np.repeat(np.eye(4)[None], len(self.cam_to_ecef), axis=0)
        out[:, :3, :3] = r @ self.cam_to_ecef[:, :3, :3]
        out[:, :3, 3] = ecef_to_enu(self.cam_to_ecef[:, :3, 3], origin)
        return out

    def cameras(self, origin: GeoPoint) -> tuple[PosedCamera, ...]:
        """Every camera frame as a camera in the ENU frame at `origin`, each with its own field of
        view (a tour that zooms has as many lenses as fields of view)."""
        return tuple(
            PosedCamera.from_cam_to_world(self.intrinsics(k), pose, f"cameraFrames[{k}]")
            for k, pose in enumerate(self.cam_to_world(origin))
        )

    def frame_for(self, names: list[str], times_s: list[float | None] | None, what: str) -> list[int]:
        """The camera frame index of each of the footage's frames: by timestamp at frameRate
        (video), or by sorted name (an image folder, which must hold numFrames + 1 or numFrames
        images)."""
        n_cameras = len(self.cam_to_ecef)
        if times_s is not None and all(t is not None for t in times_s):
            index = [int(round(t * self.frame_rate)) for t in times_s]
            beyond = [i for i in index if i >= n_cameras]
            if beyond:
                raise FarsightError(
                    f"{self.path}: the video runs to frame {max(beyond)} but the export has camera frames "
                    f"0..{n_cameras - 1}"
                )
            return index
        if len(names) not in (self.num_frames + 1, self.num_frames):
            raise FarsightError(
                f"{self.path}: {what} has {len(names)} images but the export has numFrames = "
                f"{self.num_frames} ({self.num_frames + 1} camera frames): they must match one to one"
            )
        order = sorted(range(len(names)), key=lambda i: names[i])
        index = [0] * len(names)
        for k, i in enumerate(order):
            index[i] = k
        return index


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FarsightError(f"{where} must be a number, got {value!r}")
    return float(value)


def _xyz(table, where: str) -> np.ndarray:
    if not isinstance(table, dict) or any(k not in table for k in "xyz"):
        raise FarsightError(f"{where} must have x, y and z")
    return np.array([_number(table[k], f"{where}.{k}") for k in "xyz"])


def load_export(path: Path, origin: GeoPoint | None = None) -> EarthStudioExport:
    """Read and check an Earth Studio camera export (`origin`: a local export's origin)."""
    path = Path(path)
    from ..untrusted import parse_json, read_text

    doc = parse_json(read_text(path, "Earth Studio export"), f"{path}: not an Earth Studio export:")
    if not isinstance(doc, dict):
        raise FarsightError(f"{path}: not an Earth Studio export (not a JSON object)")
    missing = [k for k in ("width", "height", "numFrames", "cameraFrames") if k not in doc]
    if missing:
        raise FarsightError(f"{path}: not an Earth Studio camera export (no {', '.join(missing)})")
    from ..untrusted import integer

    width = integer(doc["width"], f"{path}: width", 1, 16384)
    height = integer(doc["height"], f"{path}: height", 1, 16384)
    num_frames = integer(doc["numFrames"], f"{path}: numFrames", 0, 1_000_000)
    frames = doc["cameraFrames"]
    if not isinstance(frames, list) or len(frames) != num_frames + 1:
        raise FarsightError(
            f"{path}: {len(frames) if isinstance(frames, list) else 'no'} camera frames for numFrames = "
            f"{num_frames} (an export has numFrames + 1: frames 0 to numFrames)"
        )
    poses, fov = [], []
    for k, f in enumerate(frames):
        where = f"{path}: cameraFrames[{k}]"
        if not isinstance(f, dict):
            raise FarsightError(f"{where} is not an object")
        for key in ("position", "rotation"):
            if key not in f:
                raise FarsightError(f"{where}: no {key} (export with 'Include rotation' and positions)")
        m = np.eye(4)
        m[:3, :3] = rotation_from_degrees(*_xyz(f["rotation"], f"{where}.rotation"))
        m[:3, 3] = _xyz(f["position"], f"{where}.position")
        poses.append(m)
        if "fovVertical" not in f:
            raise FarsightError(f"{where}: no fovVertical")
        v = _number(f["fovVertical"], f"{where}.fovVertical")
        if not 0.1 < v < 179.0:
            raise FarsightError(f"{where}: fovVertical {v} is not a field of view in degrees")
        fov.append(v)
    poses = np.array(poses)
    tracks = {}
    for k, t in enumerate(doc.get("trackPoints") or []):
        if isinstance(t, dict) and "position" in t:
            tracks[str(t.get("name") or f"track{k}")] = _xyz(
                t["position"], f"{path}: trackPoints[{k}].position"
            )
    with np.errstate(over="ignore"):  # 1e308 squared: inf, which the check below refuses
        reach = np.linalg.norm(poses[:, :3, 3], axis=1)
    local = bool(np.all(reach < LOCAL_EXPORT_MAX_M))
    # a camera is within reach of the Earth: a global export's positions are ECEF metres, a local
    # one's metres from its origin; past 1e8 m (a quarter of the way to the Moon) it is no tour
    far = ~(reach <= 1e8)
    if far.any():
        k = int(np.argmax(far))
        raise FarsightError(
            f"{path}: cameraFrames[{k}].position is {poses[k, :3, 3].tolist()}: no camera over the Earth"
        )
    if local:
        if origin is None:
            raise FarsightError(
                f"{path}: a local export (positions relative to its origin track point, which the file "
                "does not contain): give --origin LAT,LON,ALT of that track point"
            )
        o = geodetic_to_ecef(origin.lat, origin.lon, origin.alt)[0]
        poses[:, :3, 3] += o
        tracks = {n: p + o for n, p in tracks.items()}
    rate = _number(doc.get("frameRate", 30), f"{path}: frameRate")
    if not 0 < rate <= 1000:
        raise FarsightError(f"{path}: frameRate must be in (0, 1000] frames per second, got {rate}")
    return EarthStudioExport(
        path,
        width,
        height,
        rate,
        num_frames,
        poses,
        np.array(fov),
        tracks,
        "local" if local else "global",
        origin,
    )


def write_export(
    path: Path,
    cameras: Sequence[PosedCamera],
    origin: GeoPoint,
    local: bool = False,
    track_points: dict[str, np.ndarray] | None = None,
    frame_rate: float = 30.0,
) -> Path:
    """Write cameras (in the ENU frame at `origin`) as an Earth Studio camera export, the exact
    inverse of load_export: ECEF positions (minus the origin's ECEF when `local`), rotations in
    degrees, each camera's full vertical field of view. Earth Studio's cameras share one image size
    and have square pixels and the principal point at the centre; other cameras are refused. Used
    by the tests and `make bench` to film exports of their own, and to take our camera paths into
    Earth Studio."""
    if not cameras:
        raise FarsightError("an Earth Studio export needs at least one camera")
    size = (cameras[0].width, cameras[0].height)
    for c in cameras:
        i = c.intrinsics
        if (i.width, i.height) != size or i.fx != i.fy or (i.cx, i.cy) != (i.width / 2, i.height / 2):
            raise FarsightError(
                f"camera {c.name!r}: an Earth Studio camera is {size[0]}x{size[1]} like the first, with "
                f"square pixels and the principal point at the centre; got {i}"
            )
    fov_vertical_deg = [2 * math.degrees(math.atan((c.height / 2) / c.intrinsics.fy)) for c in cameras]
    r = enu_rotation(origin).T  # ENU axes -> ECEF
    shift = geodetic_to_ecef(origin.lat, origin.lon, origin.alt)[0] if local else np.zeros(3)
    centres = enu_to_ecef(np.array([c.centre for c in cameras]), origin)
    geo = ecef_to_geodetic(centres)
    frames = []
    for camera, fov, centre, (lat, lon, alt) in zip(cameras, fov_vertical_deg, centres, geo, strict=True):
        x, y, z = degrees_from_rotation(r @ camera.R.T)
        frames.append(
            {
                "position": dict(zip("xyz", map(float, centre - shift), strict=True)),
                "rotation": {"x": x, "y": y, "z": z},
                "fovVertical": float(fov),
                "coordinate": {"latitude": float(lat), "longitude": float(lon), "altitude": float(alt)},
            }
        )
    tracks = [
        {"name": n, "position": dict(zip("xyz", map(float, enu_to_ecef(p, origin)[0] - shift), strict=True))}
        for n, p in (track_points or {}).items()
    ]
    doc = {
        "width": size[0],
        "height": size[1],
        "frameRate": frame_rate,
        "numFrames": len(frames) - 1,
        "cameraFrames": frames,
        "trackPoints": tracks,
    }
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(doc))
    return Path(path)
