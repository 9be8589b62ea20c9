"""`farsight render-trajectory`: a city and its trajectories -> a dataset directory of WebDataset shards.

Work is cut into shards (a trajectory's steps, `samples_per_shard` at a time). Each shard is written
under a temporary name and renamed when complete, then recorded with its sha256 in `progress.json`.
A rerun with the same settings keeps every recorded shard whose bytes still match and renders the
rest; since poses and pixels depend only on the inputs and the seed, the result is byte-identical to
an uninterrupted run. `dataset.json` is written last: a directory without it is unfinished.
"""

from __future__ import annotations

import logging
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..city import City, TrajectorySpec, load_city
from ..config import to_dict
from ..dataset.shards import (
    DATASET_FORMAT,
    check_key_part,
    encode_sample,
    sample_key,
    shard_name,
    write_shard,
)
from ..errors import FarsightError
from ..fileio import (
    atomic_path,
    check_writable_dir,
    package_versions,
    read_json,
    sha256_file,
    write_json_atomic,
)
from ..semantics import CLASS_NAMES
from .renderer import CityRenderer, RenderConfig, load_city_meshes
from .trajectory import GroundProbe, JitterConfig, trajectory_poses

log = logging.getLogger(__name__)

PROGRESS = "progress.json"
DATASET_JSON = "dataset.json"


@dataclass(frozen=True)
class RenderTrajectoryConfig:
    render: RenderConfig = field(default_factory=RenderConfig)
    jitter: JitterConfig = field(default_factory=JitterConfig)
    seed: int = 0
    """seed of every random choice (pose jitter)"""
    samples_per_shard: int = 100
    """samples per tar shard (a shard never spans two trajectories)"""
    write_range: bool = False
    """also write `<key>.range.exr`: distance from the camera centre along each pixel's ray"""


@dataclass
class RenderSummary:
    out_dir: Path
    frames_rendered: int
    frames_total: int
    shards_total: int
    shards_reused: int
    seconds: float
    already_complete: bool = False

    def line(self) -> str:
        if self.already_complete:
            return (
                f"{self.out_dir}: already complete ({self.frames_total} frames in {self.shards_total} shards)"
            )
        fps = self.frames_rendered / self.seconds if self.seconds > 0 else float("nan")
        return (
            f"{self.out_dir}: {self.frames_total} frames in {self.shards_total} shards "
            f"({self.frames_rendered} rendered, {self.shards_reused} shards resumed) "
            f"in {self.seconds:.1f} s, "
            f"{fps:.2f} frames/s"
        )


def resolve_trajectories(
    city: City, start: str | None, end: str | None, steps: int | None, height_m: float | None, all_: bool
) -> tuple[TrajectorySpec, ...]:
    """The trajectories a request names: one (--from/--to) or all of the city's, with overrides."""
    if all_ == (start is not None or end is not None):
        raise FarsightError("give either --from and --to, or --all")
    if steps is not None and steps < 1:
        raise FarsightError(f"--steps must be >= 1, got {steps}")
    if all_:
        specs = list(city.trajectories)
        if not specs:
            raise FarsightError(f"city {city.name} lists no trajectories; use --from and --to")
    else:
        if start is None or end is None:
            raise FarsightError("--from and --to go together")
        for name in (start, end):
            if name not in city.seeds:
                raise FarsightError(
                    f"unknown seed {name!r}; city {city.name} has: {', '.join(sorted(city.seeds))}"
                )
        known = {(t.start, t.end): t for t in city.trajectories}
        specs = [known.get((start, end), TrajectorySpec(start, end))]
    out = []
    for t in specs:
        out.append(
            TrajectorySpec(
                t.start,
                t.end,
                steps if steps is not None else t.steps,
                height_m if height_m is not None else t.height_m,
            )
        )
    return tuple(out)


def _plan(
    trajectories: tuple[TrajectorySpec, ...], per_shard: int
) -> list[tuple[TrajectorySpec, int, range]]:
    jobs = []
    for t in trajectories:
        for i, first in enumerate(range(0, t.steps, per_shard)):
            jobs.append((t, i, range(first, min(first + per_shard, t.steps))))
    return jobs


def _identity(city: City, trajectories, config: RenderTrajectoryConfig) -> dict[str, Any]:
    """What the dataset's bytes depend on; a rerun may resume only when this is unchanged."""
    return {
        "city": {
            "name": city.name,
            "city_json_sha256": sha256_file(city.directory / "city.json"),
            "mesh_sha256": sha256_file(city.mesh_path),
        },
        "trajectories": [t.to_json() for t in trajectories],
        "config": to_dict(config),
    }


def _prepare_out_dir(out_dir: Path, identity: dict[str, Any], overwrite: bool) -> tuple[dict[str, Any], bool]:
    """Check the output directory; returns (recorded finished shards, already complete)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FarsightError(f"output {out_dir} exists and is not a directory")
    done_path, progress_path = out_dir / DATASET_JSON, out_dir / PROGRESS
    if out_dir.exists() and any(out_dir.iterdir()):
        is_dataset = done_path.exists() or progress_path.exists()
        if not is_dataset:
            raise FarsightError(
                f"output {out_dir} exists and is not a dataset (no dataset.json or progress.json)"
            )
        if overwrite:
            for p in (done_path, progress_path):
                p.unlink(missing_ok=True)
            shutil.rmtree(out_dir / "shards", ignore_errors=True)
        elif done_path.exists():
            done = read_json(done_path, "dataset")
            if done.get("identity") == identity:
                return {}, True
            raise FarsightError(
                f"{out_dir} holds a finished dataset made with other settings; use --overwrite"
            )
        else:
            progress = read_json(progress_path, "dataset progress")
            if progress.get("identity") != identity:
                raise FarsightError(
                    f"{out_dir} holds an unfinished dataset made with other settings; "
                    "use --overwrite to restart"
                )
            return progress.get("shards", {}), False
    check_writable_dir(out_dir, "output")
    (out_dir / "shards").mkdir(exist_ok=True)
    # mark the directory as ours (an unfinished dataset) before any shard exists
    write_json_atomic(out_dir / PROGRESS, {"identity": identity, "shards": {}})
    return {}, False


def sample_meta(
    city: City, spec: TrajectorySpec, step: int, pose: np.ndarray, rc: RenderConfig
) -> dict[str, Any]:
    return {
        "K": rc.intrinsics.K.tolist(),
        "cam_to_world": np.asarray(pose).tolist(),
        "width": rc.width,
        "height": rc.height,
        "near": rc.near_m,
        "far": rc.far_m,
        "city": city.name,
        "trajectory": spec.name,
        "step": step,
        "depth_type": "z",
        "depth_units": "m",
        "camera_convention": "opencv",
        "semantics_classes": {str(k): v for k, v in CLASS_NAMES.items()},
        "scale_m_per_unit": city.scale_m_per_unit,
        "alignment_residual_m": city.alignment_residual_m,
    }


def range_from_depth(depth_m: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """(H, W) distance from the camera centre along each pixel's ray; rays are (H, W, 3) with z = 1."""
    return (depth_m * np.linalg.norm(rays, axis=-1)).astype(np.float32)


def render_trajectories(
    city_dir: Path,
    out_dir: Path,
    trajectories: tuple[TrajectorySpec, ...] | None,
    config: RenderTrajectoryConfig = RenderTrajectoryConfig(),
    overwrite: bool = False,
    progress: bool | None = None,
) -> RenderSummary:
    """Render `trajectories` (default: all of the city's) of the city at `city_dir` into `out_dir`."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    city = load_city(city_dir)
    trajectories = trajectories if trajectories is not None else city.trajectories
    if config.samples_per_shard < 1:
        raise FarsightError(f"samples per shard must be >= 1, got {config.samples_per_shard}")
    config.render.validate()
    check_key_part(city.name, "city name")
    for t in trajectories:
        check_key_part(t.start, "seed name")
        check_key_part(t.end, "seed name")
    # everything that can fail on bad input happens before the output directory is touched
    meshes = load_city_meshes(city)
    probe = GroundProbe(city, meshes)
    poses = {t.name: trajectory_poses(city, t, probe, config.seed, config.jitter) for t in trajectories}
    identity = _identity(city, trajectories, config)
    recorded, complete = _prepare_out_dir(out_dir, identity, overwrite)
    jobs = _plan(trajectories, config.samples_per_shard)
    total = sum(len(r) for _, _, r in jobs)
    if complete:
        return RenderSummary(
            out_dir, 0, total, len(jobs), len(jobs), time.perf_counter() - t0, already_complete=True
        )

    finished: dict[str, dict[str, Any]] = {}
    todo = []
    for spec, index, steps in jobs:
        name = shard_name(city.name, spec.name, index)
        rec = recorded.get(name)
        path = out_dir / "shards" / name
        if rec and path.exists() and rec["samples"] == len(steps) and sha256_file(path) == rec["sha256"]:
            finished[name] = rec
        else:
            todo.append((spec, index, steps, name))
    reused = len(finished)
    rendered = 0
    if todo:
        renderer = CityRenderer(city, config.render, meshes)
        rays = config.render.intrinsics.pixel_rays() if config.write_range else None
        bar = tqdm(
            total=total,
            initial=total - sum(len(s) for _, _, s, _ in todo),
            unit="frame",
            desc=f"render {city.name}",
            disable=progress is False if progress is not None else None,
        )
        # PNG/EXR encoding runs on a worker thread while the next frame renders
        with renderer, ThreadPoolExecutor(max_workers=1) as encoder:
            for spec, _index, steps, name in todo:
                futures = []
                for step in steps:
                    pose = poses[spec.name][step]
                    frame = renderer.render(pose)
                    meta = sample_meta(city, spec, step, pose, config.render)
                    rng_m = range_from_depth(frame.depth_m, rays) if rays is not None else None
                    futures.append(
                        (
                            sample_key(city.name, spec.name, step),
                            encoder.submit(
                                encode_sample, frame.rgb, frame.depth_m, frame.semantics, meta, rng_m
                            ),
                        )
                    )
                    rendered += 1
                    bar.update(1)
                samples = [(key, f.result()) for key, f in futures]
                final = out_dir / "shards" / name
                with atomic_path(final) as tmp:
                    write_shard(tmp, samples)
                finished[name] = {
                    "file": f"shards/{name}",
                    "trajectory": spec.name,
                    "samples": len(samples),
                    "sha256": sha256_file(final),
                    "opengl": renderer.gl_info,
                }
                write_json_atomic(out_dir / PROGRESS, {"identity": identity, "shards": finished})
        bar.close()

    shards = [finished[shard_name(city.name, spec.name, index)] for spec, index, _ in jobs]
    dataset = {
        "format": DATASET_FORMAT,
        "city": city.name,
        "n_samples": total,
        "shards": shards,
        "trajectories": [t.to_json() for t in trajectories],
        "identity": identity,
        "provenance": {
            "city_dir": str(Path(city_dir).resolve()),
            "city_provenance": city.provenance,
            "seed": config.seed,
            "versions": package_versions(),
        },
    }
    write_json_atomic(out_dir / DATASET_JSON, dataset)
    (out_dir / PROGRESS).unlink(missing_ok=True)
    return RenderSummary(out_dir, rendered, total, len(jobs), reused, time.perf_counter() - t0)
