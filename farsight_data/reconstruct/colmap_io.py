"""COLMAP's dense-workspace files: depth and normal maps (mvs/mat.cc) and the fusion image list.

A map file is the ASCII header "W&H&C&" followed by little-endian float32 values laid out as a
numpy (C, H, W) array. Depth <= 0 marks an invalid pixel; normals are unit vectors in the camera
frame (OpenCV axes) facing the camera. COLMAP's fusion back-projects map[row, col] along the ray
through the point (col, row) of the camera's K, half a pixel off the pixel centre (col + 0.5,
row + 0.5) of the same K: our maps are computed on that grid (stereo.py), so fusion places every
point where the depth was measured. To read a map at a continuous image point (x, y) in our
convention, take map[round(y), round(x)].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FarsightError
from ..fileio import atomic_path

DEPTH_DIR = "stereo/depth_maps"
NORMAL_DIR = "stereo/normal_maps"
FUSION_CFG = "stereo/fusion.cfg"


def registered_cameras(rec) -> dict:
    """{image name: render.camera.PosedCamera} of every registered image of a pycolmap
    Reconstruction, in its own frame: the one place COLMAP images become cameras."""
    from ..render.camera import PosedCamera

    return {im.name: PosedCamera.from_colmap(rec, im) for im in rec.images.values() if im.has_pose}


def map_name(image_name: str, kind: str = "geometric") -> str:
    return f"{image_name}.{kind}.bin"


def write_map(path: Path, array: np.ndarray) -> None:
    """(H, W) or (H, W, C) float32 -> COLMAP map file, written atomically."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[:, :, None]
    h, w, c = a.shape
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as f:
        f.write(f"{w}&{h}&{c}&".encode())
        f.write(np.ascontiguousarray(a.transpose(2, 0, 1)).tobytes())


def read_map(path: Path) -> np.ndarray:
    """COLMAP map file -> (H, W) float32 (one channel) or (H, W, C)."""
    data = Path(path).read_bytes()
    parts = data.split(b"&", 3)
    try:
        w, h, c = (int(p) for p in parts[:3])
    except ValueError:
        raise FarsightError(f"{path}: not a COLMAP map file (no W&H&C& header)") from None
    body = parts[3]
    if len(body) != 4 * w * h * c:
        raise FarsightError(f"{path}: {len(body)} bytes of data for a {w}x{h}x{c} map")
    a = np.frombuffer(body, dtype="<f4").reshape(c, h, w).transpose(1, 2, 0)
    return np.ascontiguousarray(a[:, :, 0] if c == 1 else a)


def write_fusion_cfg(workspace: Path, image_names: list[str]) -> None:
    path = Path(workspace) / FUSION_CFG
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text("".join(f"{n}\n" for n in image_names))
