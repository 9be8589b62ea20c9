"""The frames stage: a video (PyAV) or an image folder -> frames and frames.csv, with per-frame GPS.

Video frames are chosen by timestamp: frame k is the first decoded frame at or after k / fps (within
half a source frame), so with `--fps 3` frame_000003.jpg is the frame at 1.0 s, and names are
predictable before the first run. An image folder keeps its own file names (sorted), with EXIF GPS.
The stage writes into a temporary directory and renames it when complete.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FarsightError
from ..fileio import atomic_dir, write_json_atomic
from ..geo.gps import interpolate_gps, read_exif_gps, read_gps_csv

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class FramesConfig:
    fps: float = 2.0
    """frames per second taken from a video"""
    max_frames: int | None = None
    """stop after this many frames"""
    jpeg_quality: int = 95


@dataclass(frozen=True)
class FootageFrame:
    index: int
    time_s: float | None
    file: str
    gps: tuple[float, float, float] | None = None
    """lat, lon, alt"""


@dataclass(frozen=True)
class FrameSet:
    image_dir: Path
    """where the image files are (frames/ for a video, the folder itself for images)"""
    frames: tuple[FootageFrame, ...]
    footage: str
    """what the frames came from: 'video' (decoded into image_dir) or 'images' (a folder)"""
    size: tuple[int, int]
    """(width, height)"""

    @property
    def names(self) -> list[str]:
        return [f.file for f in self.frames]


def frame_name(index: int) -> str:
    return f"frame_{index:06d}.jpg"


def _write_csv(path: Path, frames: list[FootageFrame]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        gps = any(fr.gps is not None for fr in frames)
        w.writerow(["index", "time_s", "file"] + (["lat", "lon", "alt"] if gps else []))
        for fr in frames:
            row = [fr.index, "" if fr.time_s is None else f"{fr.time_s:.6f}", fr.file]
            if gps:
                row += list(fr.gps) if fr.gps is not None else ["", "", ""]
            w.writerow(row)


def extract_video_frames(
    video: Path, out_dir: Path, config: FramesConfig, gps_csv: Path | None = None
) -> FrameSet:
    """Decode `video` at `config.fps` into out_dir/frame_<index>.jpg and out_dir/frames.csv."""
    import av
    from tqdm import tqdm

    if config.fps <= 0:
        raise FarsightError.about("fps", f"fps must be positive, got {config.fps}")
    video = Path(video)
    if not video.is_file():
        raise FarsightError(f"video {video} does not exist or is not a file")
    track = read_gps_csv(gps_csv) if gps_csv is not None else None
    try:
        container = av.open(str(video))
    except (av.error.FFmpegError, OSError) as exc:
        raise FarsightError(f"video {video} cannot be read: {exc}") from None
    out_dir = Path(out_dir)
    frames: list[FootageFrame] = []
    size = None
    with atomic_dir(out_dir, overwrite=True) as tmp:
        with container:
            if not container.streams.video:
                raise FarsightError(f"video {video} has no video stream")
            stream = container.streams.video[0]
            rate = float(stream.average_rate or stream.guessed_rate or 30)
            half = 0.5 / rate
            k = 0
            duration = float(stream.duration * stream.time_base) if stream.duration else None
            expected = int(duration * config.fps) + 1 if duration else None
            if config.max_frames is not None and expected is not None:
                expected = min(expected, config.max_frames)
            bar = tqdm(total=expected, unit="frame", desc="frames", disable=None)
            for frame in container.decode(stream):
                t = float(frame.time) if frame.time is not None else len(frames) / rate
                if t + half < k / config.fps:
                    continue
                # targets that fell between two source frames take this one; skip them
                while (k + 1) / config.fps <= t + half:
                    k += 1
                img = frame.to_image()
                size = size or img.size
                name = frame_name(k)
                img.save(tmp / name, quality=config.jpeg_quality)
                frames.append(FootageFrame(k, k / config.fps, name))
                bar.update(1)
                k += 1
                if config.max_frames is not None and len(frames) >= config.max_frames:
                    break
            bar.close()
        if not frames:
            raise FarsightError(f"video {video} decoded to no frames")
        if track is not None:
            geo = interpolate_gps(track, np.array([f.time_s for f in frames]))
            frames = [
                FootageFrame(f.index, f.time_s, f.file, None if np.isnan(g).any() else tuple(map(float, g)))
                for f, g in zip(frames, geo, strict=True)
            ]
        _write_csv(tmp / "frames.csv", frames)
        write_json_atomic(
            tmp / "manifest.json",
            {"source": "video", "video": str(video.resolve()), "frames": len(frames), "size": list(size)},
        )
    return FrameSet(out_dir, tuple(frames), "video", size)


def list_image_folder(folder: Path, out_dir: Path) -> FrameSet:
    """Use an image folder in place: sorted image names, EXIF GPS; writes out_dir/frames.csv."""
    from ..untrusted import open_image

    folder = Path(folder)
    if not folder.is_dir():
        raise FarsightError(f"image folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise FarsightError(f"image folder {folder} has no .jpg/.jpeg/.png images")
    sizes = {}
    frames = []
    for i, p in enumerate(files):
        with open_image(p, f"image {p}") as im:  # size checked before pycolmap decodes it
            sizes.setdefault(im.size, []).append(p.name)
        g = read_exif_gps(p)
        frames.append(FootageFrame(i, None, p.name, None if g is None else (g.lat, g.lon, g.alt)))
    if len(sizes) > 1:
        desc = "; ".join(f"{w}x{h}: {len(n)} (e.g. {n[0]})" for (w, h), n in sizes.items())
        raise FarsightError(
            f"image folder {folder} mixes image sizes ({desc}); use images of one camera and size"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_csv(out_dir / "frames.csv", frames)
    return FrameSet(folder, tuple(frames), "images", next(iter(sizes)))


ENCODE_X264_PARAMS = "threads=1:mbtree=0"
"""libx264 settings of encode_video: one thread (the same bytes on any number of cores) and no
macroblock-tree rate control. With mbtree on, the same 24 frames (a 320x240 street drive) encoded
in one process came out differently from one encoding to the next, decoding up to 36 levels
apart, so two runs of a closed-loop test filmed two videos and their SfM and dense results
differed (1062 or 1125 sparse points; within 5% 0.62 to 0.73). Measured: 18 encodings in three
processes, one decoded result with these settings."""


def encode_video(frames: list[np.ndarray], path: Path, fps: int, crf: int = 18) -> Path:
    """Write (H, W, 3) uint8 RGB frames as an H.264 video (for films of our own scenes: closed-loop
    tests and benchmarks); the same frames give the same bytes (ENCODE_X264_PARAMS)."""
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        stream.options = {"crf": str(crf), "x264-params": ENCODE_X264_PARAMS}
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path
