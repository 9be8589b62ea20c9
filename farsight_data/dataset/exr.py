"""float32 single-channel EXR depth (ZIP compression: lossless) with the OpenEXR 3 API.

The channel is named `Y`, EXR's name for a lone luminance channel, because that is the only name
OpenCV reads a one-channel file by: with `Z`, `cv2.imread(path, cv2.IMREAD_UNCHANGED)` returns
zeros and no warning (measured with OpenCV 4.12; `Y` is also what FFmpeg, hence imageio's pyav
plugin, decodes to float32). Datasets written before this layout have one channel `Z`; readers here
take the channel a sample's json names (`depth_channel`) and, given none, whichever of the two the
file has. PXR24 would be lossy (1.5e-5 relative) and is never used for ground truth.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..errors import FarsightError

DEPTH_CHANNEL = "Y"
"""the channel every depth and range EXR is written with"""
LEGACY_DEPTH_CHANNEL = "Z"
"""the channel of datasets written before `depth_channel` was recorded; still read"""


def _file(depth_m: np.ndarray, channel: str):
    import OpenEXR

    data = np.ascontiguousarray(depth_m, dtype=np.float32)
    if data.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {data.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    return OpenEXR.File(header, {channel: data})


def encode_depth_exr(depth_m: np.ndarray, channel: str = DEPTH_CHANNEL) -> bytes:
    """EXR file bytes of (H, W) float32 metres."""
    buf = io.BytesIO()
    with _file(depth_m, channel) as f:
        f.write(buf)
    return buf.getvalue()


def write_depth_exr(path: Path, depth_m: np.ndarray, channel: str = DEPTH_CHANNEL) -> None:
    with _file(depth_m, channel) as f:
        f.write(str(path))


def _channel(f, channel: str | None, where: str) -> np.ndarray:
    channels = f.channels()
    if channel is None:
        found = [c for c in (DEPTH_CHANNEL, LEGACY_DEPTH_CHANNEL) if c in channels]
        if not found and len(channels) == 1:
            found = list(channels)
        if not found:
            raise FarsightError(
                f"{where}: no depth channel {DEPTH_CHANNEL!r} or {LEGACY_DEPTH_CHANNEL!r} "
                f"(has {', '.join(channels)})"
            )
        channel = found[0]
    if channel not in channels:
        raise FarsightError(f"{where}: no channel {channel!r} (has {', '.join(channels)})")
    pixels = np.array(channels[channel].pixels, dtype=np.float32)
    if pixels.ndim != 2:
        raise FarsightError(f"{where}: channel {channel!r} is not one value per pixel")
    return pixels


def _check_size(source, where: str) -> None:
    """Refuse a data window too large to decode before any pixel is read (a ZIP-compressed EXR of
    a few kB can declare gigabytes of pixels)."""
    import OpenEXR

    from ..untrusted import check_image_size

    try:
        with OpenEXR.File(source, header_only=True) as f:
            lo, hi = f.header()["dataWindow"]
    except Exception as exc:  # the binding raises bare Exceptions for unreadable files
        raise FarsightError(f"{where}: not a readable EXR file ({exc})") from None
    check_image_size(int(hi[0]) - int(lo[0]) + 1, int(hi[1]) - int(lo[1]) + 1, where)


def decode_depth_exr(data: bytes, channel: str | None = None) -> np.ndarray:
    """(H, W) float32 metres from EXR bytes; `channel` None takes `Y`, else `Z`, else a lone channel."""
    import OpenEXR

    _check_size(io.BytesIO(data), "EXR bytes")
    try:
        with OpenEXR.File(io.BytesIO(data), separate_channels=True) as f:
            return _channel(f, channel, "EXR bytes")
    except FarsightError:
        raise
    except Exception as exc:  # the binding raises bare Exceptions for truncated pixel data
        raise FarsightError(f"EXR bytes: not a readable EXR ({exc})") from None


def read_depth_exr(path: Path, channel: str | None = None) -> np.ndarray:
    """(H, W) float32 metres from an EXR file; `channel` as in `decode_depth_exr`."""
    import OpenEXR

    from ..untrusted import check_regular_file

    check_regular_file(path, "EXR file")
    _check_size(str(path), str(path))
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            return _channel(f, channel, str(path))
    except FarsightError:
        raise
    except Exception as exc:
        raise FarsightError(f"{path}: not a readable EXR ({exc})") from None
