"""Where render-trajectory's cameras come from: trajectories between seeds, the registered cameras of
a reconstructed city (source frames), or a poses file made elsewhere. Each gives a `PoseSet`: the
cameras of one run of sample keys `<city>-<set name>-<key part>`, rendered by the one render stage.

Poses file (JSON): {"poses": [{"name": "p000", "cam_to_world": 4x4 (OpenCV, world ENU metres),
"K": 3x3 (optional), "width": W, "height": H (optional)}, ...]}; a name becomes its sample key's last
part (default: the pose's index, 5 digits).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..city import City
from ..dataset.shards import check_key_part
from ..errors import FarsightError
from ..fileio import sha256_file
from .camera import Intrinsics, PosedCamera, intrinsics_from_K

SOURCE_FRAMES = "frames"
POSES = "poses"
OUTSIDE_MARGIN_M = 100.0  # a pose may stand this far beyond the mesh's footprint (x, y)


@dataclass(frozen=True)
class PoseSet:
    name: str
    """the sample keys' middle part and the shards' name (a trajectory `<from>-<to>`, `frames`, `poses`)"""
    cameras: tuple[PosedCamera, ...]
    """one per sample, in world metres: its pose and its intrinsics (its own, or the render
    config's where the source gives none)"""
    key_parts: tuple[str, ...]
    """each sample key's last part"""
    photos: tuple[str | None, ...]
    """per sample: the image whose pixels are the sample's RGB (source frames), or None (render)"""
    identity: dict[str, Any]
    """what these poses depend on (for the dataset's identity)"""

    def __len__(self) -> int:
        return len(self.cameras)


def trajectory_set(name: str, poses: np.ndarray, intrinsics: Intrinsics, identity: dict[str, Any]) -> PoseSet:
    """Cameras at `poses` (OpenCV cam_to_world, world metres), all with `intrinsics`."""
    n = len(poses)
    cameras = tuple(
        PosedCamera.from_cam_to_world(intrinsics, p, f"{name} {i:05d}") for i, p in enumerate(poses)
    )
    return PoseSet(name, cameras, tuple(f"{i:05d}" for i in range(n)), (None,) * n, identity)


def source_frame_set(city: City) -> PoseSet:
    """Every registered camera of the city's undistorted reconstruction (sfm/undistorted), in world
    metres, with its own K; RGB from the undistorted frame."""
    import pycolmap

    workspace = city.directory / "sfm" / "undistorted"
    if not (workspace / "sparse").is_dir():
        raise FarsightError(
            f"city {city.directory} has no reconstruction (no sfm/undistorted): --source-frames needs a "
            "city built from a video or images"
        )
    from ..reconstruct.colmap_io import registered_cameras

    registered = registered_cameras(pycolmap.Reconstruction(str(workspace / "sparse")))
    images = sorted(registered)
    if not images:
        raise FarsightError(f"city {city.directory}: the reconstruction has no registered frames")
    cameras, photos = [], []
    for name in images:
        cameras.append(registered[name].transformed(city.model_to_world))  # model frame -> world metres
        photo = workspace / "images" / name
        if not photo.exists():
            raise FarsightError(f"{photo}: undistorted frame missing from the city's reconstruction")
        photos.append(str(photo))
    files = sorted((workspace / "sparse").iterdir())
    identity = {
        "source": "frames",
        "sparse": {p.name: sha256_file(p) for p in files if p.is_file()},
        "frames": [Path(p).name for p in photos],
    }
    key_parts = tuple(f"{i:05d}" for i in range(len(images)))
    return PoseSet(SOURCE_FRAMES, tuple(cameras), key_parts, tuple(photos), identity)


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FarsightError(f"{where} must be a {shape[0]}x{shape[1]} matrix of numbers") from None
    if a.shape != shape or not np.isfinite(a).all():
        raise FarsightError(f"{where} must be a {shape[0]}x{shape[1]} matrix of finite numbers")
    return a


def poses_file_set(path: Path, default: Intrinsics) -> PoseSet:
    """A validated poses file (module docstring); `check_inside` checks it against the city."""
    path = Path(path)
    from ..untrusted import parse_json, read_text

    data = parse_json(read_text(path, "poses file"), f"poses file {path}")
    entries = data.get("poses") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not entries:
        raise FarsightError(f"{path}: needs a non-empty list 'poses'")
    key_parts, cameras = [], []
    for i, e in enumerate(entries):
        where = f"{path}: pose {i}"
        if not isinstance(e, dict) or "cam_to_world" not in e:
            raise FarsightError(f"{where} needs 'cam_to_world'")
        name = str(e.get("name", f"{i:05d}"))
        check_key_part(name, f"{where} name")
        where = f"{path}: pose {name!r}"
        c2w = _matrix(e["cam_to_world"], (4, 4), f"{where} cam_to_world")
        R = c2w[:3, :3]
        if not np.allclose(c2w[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-5):
            raise FarsightError(
                f"{where}: cam_to_world is not rigid (rotation not orthonormal, or last row not 0 0 0 1)"
            )
        if np.linalg.det(R) < 0:
            raise FarsightError(f"{where}: cam_to_world has a reflection (determinant -1)")
        camera = default
        if "K" in e or "width" in e or "height" in e:
            K = _matrix(e["K"], (3, 3), f"{where} K") if "K" in e else default.K
            if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[0, 1] != 0:
                raise FarsightError(
                    f"{where}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
                )
            w, h = e.get("width", default.width), e.get("height", default.height)
            if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
                raise FarsightError(f"{where}: width and height must be positive integers")
            camera = intrinsics_from_K(K, w, h)
        key_parts.append(name)
        cameras.append(PosedCamera.from_cam_to_world(camera, c2w, name))
    if len(set(key_parts)) != len(key_parts):
        raise FarsightError(f"{path}: pose names must be unique")
    identity = {"source": "poses", "file": path.name, "sha256": sha256_file(path)}
    return PoseSet(POSES, tuple(cameras), tuple(key_parts), (None,) * len(cameras), identity)


def check_inside(poses: PoseSet, bounds_xy: tuple[np.ndarray, np.ndarray], path: Path) -> None:
    """Refuse a camera farther than OUTSIDE_MARGIN_M beyond the mesh's world footprint (min, max x, y)."""
    lo, hi = bounds_xy[0] - OUTSIDE_MARGIN_M, bounds_xy[1] + OUTSIDE_MARGIN_M
    for name, camera in zip(poses.key_parts, poses.cameras, strict=True):
        x, y = camera.centre[:2]
        if not ((camera.centre[:2] >= lo) & (camera.centre[:2] <= hi)).all():
            raise FarsightError(
                f"{path}: pose {name!r}: camera at ({x:.1f}, {y:.1f}) is outside the city "
                f"(its mesh spans x {bounds_xy[0][0]:.0f}..{bounds_xy[1][0]:.0f}, "
                f"y {bounds_xy[0][1]:.0f}..{bounds_xy[1][1]:.0f} m)"
            )


def camera_config(render, intrinsics: Intrinsics):
    """The render config for one sample's camera."""
    if intrinsics == render.intrinsics:
        return render
    return replace(render, intrinsics=intrinsics)
