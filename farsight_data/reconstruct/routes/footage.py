"""The footage route: a video (PyAV frames at --fps, optional GPS) or an image folder, posed by
pycolmap structure from motion.

Two stages under the build folder, each skipped while its key (in its stage.json) is unchanged:
frames/ (a video's decoded frames; an image folder is listed in place) and sfm/ (sfm.py: the
database, the sparse model, the undistorted export for densifiers). The SfM key holds every frame's
bytes, so new pixels under old file names map again.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...config import to_dict
from ...errors import FarsightError
from ...fileio import content_key, read_json, sha256_file, write_json_atomic
from ...geo.align import IMAGE_AXES_MIN_SPREAD, up_from_image_axes
from . import PosedFrames

if TYPE_CHECKING:
    from ...executors import Execution
    from ...geo.seeds import ReferencePoints
    from ..build_city import BuildCityConfig, BuildSources
    from ..frames import FrameSet


def stage_done(manifest: Path, key: str) -> bool:
    """True when the stage manifest at `manifest` holds `key`: the one rule by which a build stage
    skips its finished work."""
    if not manifest.exists():
        return False
    try:
        return read_json(manifest, "stage manifest").get("key") == key
    except FarsightError:
        return False


class FootageRoute:
    name = "footage"
    default_name = "city"  # footage needs a seeds file, which names the city

    def __init__(self, sources: BuildSources, config: BuildCityConfig):
        self.video = None if sources.video is None else Path(sources.video)
        self.images = None if sources.images is None else Path(sources.images)
        self.gps_csv = sources.gps_csv
        self.config = config
        self.wants_dense = config.dense.method != "sparse"
        self._inputs: dict[str, str | None] = {}

    def inputs(self) -> dict[str, str | None]:
        return dict(self._inputs)

    def check_seeds(self, seeds: ReferencePoints | None) -> None:
        """Nothing before the frames exist (their names are checked once listed)."""

    def provenance(self) -> dict[str, Any]:
        return {}

    def run(self, out_dir: Path, seeds: ReferencePoints | None, lines: list[str], execution: Execution):
        self._frames_dir = out_dir / "frames"
        frame_set = self.frames(self._frames_dir, lines)
        self._check_working_size(frame_set)
        _check_seed_frames(seeds, frame_set)
        sfm_dir = out_dir / "sfm"
        identity = self._sfm_identity(frame_set)
        if self.images is not None:
            self._inputs["images"] = content_key(identity["images"])
        key = content_key(identity)
        if stage_done(sfm_dir / "stage.json", key):
            lines.append("sfm: unchanged, reused")
        else:
            hashes = dict(zip(frame_set.names, identity["images"], strict=True))
            self._sfm(frame_set, sfm_dir, lines, execution, hashes)
            write_json_atomic(sfm_dir / "stage.json", {"key": key})
        from ..sfm import load_views

        report = read_json(sfm_dir / "manifest.json", "sfm manifest")
        gaps = chunk_gaps(report)
        if gaps:
            lines.append(f"  warning: chunked SfM left frames out of the model: {'; '.join(gaps)}")
        views, rec = load_views(sfm_dir / "sparse")
        lines += self._pose_warnings(rec, views)
        if self.config.export_undistorted or self.wants_dense or self.config.water_level_m is not None:
            if not (sfm_dir / "undistorted").exists():
                _export_undistorted(sfm_dir, frame_set.image_dir)
        return PosedFrames(frame_set, views, rec, sfm_dir, key, report, self.fixed_frame())

    def fixed_frame(self):
        return None  # footage has no world frame of its own: the seeds (or GPS) fix it

    def frames(self, frames_dir: Path, lines: list[str]) -> FrameSet:
        from ..frames import extract_video_frames, list_image_folder

        if self.video is not None:
            key = content_key(
                {
                    "video": sha256_file(self.video) if self.video.is_file() else str(self.video),
                    "gps": sha256_file(self.gps_csv) if self.gps_csv else None,
                    "config": to_dict(self.config.frames),
                }
            )
            self._inputs["video"] = key
            if not stage_done(frames_dir / "stage.json", key):
                frame_set = extract_video_frames(self.video, frames_dir, self.config.frames, self.gps_csv)
                write_json_atomic(frames_dir / "stage.json", {"key": key})
            else:
                frame_set = _reload_frames(frames_dir)
                lines.append("frames: unchanged, reused")
        else:
            frame_set = list_image_folder(self.images, frames_dir)
        width, height = frame_set.size
        lines.append(f"frames: {len(frame_set.frames)} ({frame_set.footage}, {width}x{height})")
        return frame_set

    def _sfm_identity(self, frame_set: FrameSet) -> dict[str, Any]:
        """What the SfM stage depends on: the frames (names, times, every one's sha256 in
        "images", in frame order), their folder and sizes, and the SfM settings."""
        images = [sha256_file(frame_set.image_dir / f.file) for f in frame_set.frames]
        return {
            "frames": [(f.file, f.time_s) for f in frame_set.frames],
            "images": images,
            "dir": str(frame_set.image_dir),
            "sizes": sha256_file(self._frames_dir / "frames.csv"),
            "config": to_dict(self.config.sfm),
        }

    def _sfm(
        self,
        frame_set: FrameSet,
        sfm_dir: Path,
        lines: list[str],
        execution: Execution,
        image_hashes: dict[str, str],
    ) -> None:
        from ..sfm import run_sfm

        result = run_sfm(
            frame_set.image_dir,
            frame_set.names,
            sfm_dir,
            frame_set.footage,
            self.config.sfm,
            frame_set.size,
            execution,
            image_hashes,
        )
        lines.append(
            f"sfm: {result.registered}/{result.total} frames registered, {result.points} points, "
            f"reprojection error {result.mean_reprojection_error_px:.2f} px "
            f"({', '.join(f'{k} {v:.1f} s' for k, v in result.seconds.items())})"
        )
        if result.chunks:
            lines.append(f"  chunks: {result.chunks}")

    def _pose_warnings(self, rec, views) -> list[str]:
        return [] if self.config.sfm.known_focal else focal_warning(rec, views)

    def _check_working_size(self, frame_set: FrameSet) -> None:
        requested = self.config.dense.sweep.max_size
        if self.wants_dense and requested is not None and requested > max(frame_set.size):
            raise FarsightError(
                f"stereo working size {requested} px is larger than the frames "
                f"({frame_set.size[0]}x{frame_set.size[1]}): give at most {max(frame_set.size)}"
            )


def _check_seed_frames(seeds: ReferencePoints | None, frame_set: FrameSet) -> None:
    """Every frame a seed names is one of the footage's."""
    names = set(frame_set.names)
    for s in seeds.seeds.values() if seeds is not None else ():
        needed = [s.frame] if s.frame else [p.frame for p in s.pixels] if s.pixels else []
        missing = [f for f in needed if f not in names]
        if missing:
            raise FarsightError(
                f"{seeds.path}: seed '{s.name}' names frame(s) {', '.join(missing)} that "
                f"the {frame_set.footage} does not have (frames: {frame_set.names[0]} ...)"
            )


def chunk_gaps(sfm_report: dict | None) -> list[str]:
    """The gaps a chunked SfM run named in its manifest (none for one model)."""
    chunks = (sfm_report or {}).get("chunks")
    gaps = chunks.get("gaps") if isinstance(chunks, dict) else None
    return [str(g) for g in gaps] if isinstance(gaps, list) else []


def focal_warning(rec, views) -> list[str]:
    """A warning when the cameras all face one way (their x-axes parallel): straight forward
    motion leaves the focal length weakly determined (a rendered drone flight self-calibrated to
    696 px for a true 420), so the estimate is named with the options that fix it."""
    rotations = np.array([v.world_to_cam[:, :3] for v in views.values()])
    _, spread = up_from_image_axes(rotations)
    if spread >= IMAGE_AXES_MIN_SPREAD or not rec.cameras:
        return []
    cam = next(iter(rec.cameras.values()))
    focal = float(cam.focal_length) if hasattr(cam, "focal_length") else float(cam.params[0])
    fov = float(np.degrees(2 * np.arctan(cam.width / 2 / focal)))
    return [
        f"  warning: the cameras face one way on a straight path, which leaves the focal length weakly "
        f"determined: estimated {focal:.1f} px ({fov:.1f} degrees horizontal field of view); give "
        "--focal-px or --fov-deg if you know it"
    ]


def _reload_frames(frames_dir: Path):
    import csv

    from PIL import Image

    from ..frames import FootageFrame, FrameSet

    frames = []
    with open(frames_dir / "frames.csv", newline="") as f:
        for row in csv.DictReader(f):
            gps = (float(row["lat"]), float(row["lon"]), float(row["alt"])) if row.get("lat") else None
            frames.append(FootageFrame(int(row["index"]), float(row["time_s"]), row["file"], gps))
    with Image.open(frames_dir / frames[0].file) as im:
        size = im.size
    return FrameSet(frames_dir, tuple(frames), "video", size)


def _export_undistorted(sfm_dir: Path, image_dir: Path) -> None:
    import pycolmap

    tmp = sfm_dir / ".undistorted.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    pycolmap.undistort_images(tmp, sfm_dir / "sparse", image_dir)
    tmp.rename(sfm_dir / "undistorted")
