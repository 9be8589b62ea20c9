"""float32 single-channel EXR (channel `Z`, ZIP compression: lossless) with the OpenEXR 3 API.

PXR24 would be lossy (1.5e-5 relative) and is never used for ground truth.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np


def _file(depth_m: np.ndarray, channel: str):
    import OpenEXR

    data = np.ascontiguousarray(depth_m, dtype=np.float32)
    if data.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {data.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    return OpenEXR.File(header, {channel: data})


def encode_depth_exr(depth_m: np.ndarray, channel: str = "Z") -> bytes:
    """EXR file bytes of (H, W) float32 metres."""
    buf = io.BytesIO()
    with _file(depth_m, channel) as f:
        f.write(buf)
    return buf.getvalue()


def write_depth_exr(path: Path, depth_m: np.ndarray, channel: str = "Z") -> None:
    with _file(depth_m, channel) as f:
        f.write(str(path))


def _channel(f, channel: str, where: str) -> np.ndarray:
    channels = f.channels()
    if channel not in channels:
        raise KeyError(f"{where}: no channel {channel!r} (has {', '.join(channels)})")
    return np.array(channels[channel].pixels, dtype=np.float32)


def decode_depth_exr(data: bytes, channel: str = "Z") -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(io.BytesIO(data), separate_channels=True) as f:
        return _channel(f, channel, "EXR bytes")


def read_depth_exr(path: Path, channel: str = "Z") -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        return _channel(f, channel, str(path))
