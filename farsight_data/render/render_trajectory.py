"""`farsight render-trajectory`: a city and its trajectories -> a dataset directory of WebDataset shards.

Work is cut into shards (a trajectory's frames, `samples_per_shard` at a time), rendered by an
executor (this process, `--workers N` processes, or Ray actors: see `workers.py`). This process
writes each shard under a temporary name, renames it when complete and records it with its sha256 in
`progress.json`. A rerun with the same settings keeps every recorded shard whose bytes still match
and renders the rest; since poses and pixels depend only on the inputs and the seed, the result is
byte-identical to an uninterrupted serial run however the work was split. `dataset.json` is written
last: a directory without it is unfinished.

`--part I --parts K` renders only every K-th trajectory (from the I-th), so that K jobs of
any scheduler can share one output directory on a shared filesystem: each records its progress in
`parts/`, and whichever part finishes last writes `dataset.json` (the same bytes a single run writes).
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..city import DEFAULT_MAX_FRAMES, MAX_FRAMES, City, TrajectorySpec, load_city
from ..config import INLINE, to_dict
from ..dataset.exr import DEPTH_CHANNEL
from ..dataset.shards import DATASET_FORMAT, check_key_part, shard_name
from ..errors import FarsightError
from ..executors import Execution
from ..fileio import (
    atomic_path,
    check_writable_dir,
    machine_info,
    package_versions,
    read_json,
    sha256_file,
    write_json_atomic,
)
from .look import LookConfig, draw_look
from .pose_sources import trajectory_set
from .renderer import RenderConfig, load_city_meshes, world_mesh
from .trajectory import GroundProbe, JitterConfig, trajectory_poses, trajectory_seed
from .workers import (
    ShardJob,
    cores_available,
    render_processes,
    render_ray,
    render_serial,
    resolve_gl,
)

log = logging.getLogger(__name__)

PROGRESS = "progress.json"
DATASET_JSON = "dataset.json"
PARTS = "parts"


@dataclass(frozen=True)
class RenderTrajectoryConfig:
    """What the dataset's bytes depend on (besides the city)."""

    render: RenderConfig = field(default_factory=RenderConfig, metadata=INLINE)
    """in a recipe, its keys (tile_m, depth, near_m, far_m, gl, [render.intrinsics]) sit in [render]"""
    jitter: JitterConfig = field(default_factory=JitterConfig)
    look: LookConfig = field(default_factory=LookConfig)
    """sun, sky and haze per trajectory (default: the one clear-day look)"""
    seed: int = 0
    """seed of every random choice (pose jitter, camera heights, looks)"""
    samples_per_shard: int = 100
    """samples per tar shard (a shard never spans two trajectories)"""
    write_range: bool = False
    """also write `<key>.range.exr`: distance from the camera centre along each pixel's ray"""

    def __post_init__(self) -> None:
        if self.samples_per_shard < 1:
            raise FarsightError(f"samples per shard must be >= 1, got {self.samples_per_shard}")


@dataclass(frozen=True)
class Partition:
    """Which share of the render this run takes (an array job's task: the trajectories i with
    i % parts == part) and the most frames it may plan; never changes the output."""

    part: int = 0
    """this run's part, 0..parts - 1"""
    parts: int = 1
    """the number of parts sharing one output folder; the last to finish writes dataset.json"""
    max_frames: int = DEFAULT_MAX_FRAMES
    """most frames this run plans, over all its trajectories: a guard before any pose is
    allocated (raise it for a longer render)"""

    def __post_init__(self) -> None:
        if not (isinstance(self.max_frames, int) and 1 <= self.max_frames <= MAX_FRAMES):
            raise FarsightError.about(
                "max_frames", f"max_frames must be an integer in [1, {MAX_FRAMES}], got {self.max_frames!r}"
            )
        if self.parts < 1:
            raise FarsightError.about("parts", f"parts must be >= 1, got {self.parts}")
        if not 0 <= self.part < self.parts:
            raise FarsightError.about(
                ("part", "parts"),
                f"part must be in 0..{self.parts - 1} for parts {self.parts}, got {self.part}",
            )

    @property
    def partitioned(self) -> bool:
        return self.parts > 1

    @property
    def part_name(self) -> str:
        return part_name(self.part, self.parts)

    def mine(self, units: tuple) -> tuple:
        """The units (trajectories or pose sets: each with a frame `count`) this part renders,
        refused where they are more than max_frames."""
        mine = partition(units, self.part, self.parts)
        planned = sum(u.count for u in mine)
        if planned > self.max_frames:
            raise FarsightError.about(
                "max_frames",
                f"{planned:,} frames to render, more than max_frames {self.max_frames:,} (a guard "
                "before any pose is made: raise max_frames to render them, or render fewer frames)",
            )
        return mine


def part_name(index: int, count: int) -> str:
    return f"part-{index:05d}-of-{count:05d}"


def partition(trajectories: tuple, part: int, parts: int):
    """The trajectories (or pose sets) part `part` of `parts` renders: every parts-th, from part."""
    return tuple(t for i, t in enumerate(trajectories) if i % parts == part)


@dataclass
class RenderSummary:
    out_dir: Path
    frames_rendered: int
    frames_total: int
    shards_total: int
    shards_reused: int
    seconds: float
    already_complete: bool = False
    part: str | None = None
    """the part rendered (`part-I-of-K`) when the work was split with --parts"""
    parts_waiting: int = 0
    """parts not finished yet (dataset.json is written by the last one)"""
    render_pids: tuple[int, ...] = ()
    """the processes that rendered this run's shards"""
    frames_seconds: float = 0.0
    """of `seconds`, the frames' part: from starting the renderers (scene upload included) to the
    last shard recorded; the rest is set-up (city and mesh load, ground probe, planning) and
    writing dataset.json"""

    def lines(self) -> list[str]:
        if self.already_complete:
            return [
                f"{self.out_dir}: already complete ({self.frames_total} frames in {self.shards_total} shards)"
            ]
        fps = self.frames_rendered / self.seconds if self.seconds > 0 else float("nan")
        text = (
            f"{self.out_dir}{' ' + self.part if self.part else ''}: "
            f"{self.frames_total} frames in {self.shards_total} shards "
            f"({self.frames_rendered} rendered, {self.shards_reused} shards resumed) "
            f"in {self.seconds:.1f} s, "
            f"{fps:.2f} frames/s"
        )
        if len(self.render_pids) > 1:
            text += f" in {len(self.render_pids)} processes"
        if self.frames_rendered and self.frames_seconds > 0:
            text += (
                f" ({self.frames_rendered / self.frames_seconds:.2f} frames/s after "
                f"{self.seconds - self.frames_seconds:.1f} s of set-up)"
            )
        if self.part:
            text += (
                f"; waiting for {self.parts_waiting} other part(s) to finish"
                if self.parts_waiting
                else "; all parts done, dataset.json written"
            )
        return [text]


def resolve_trajectories(
    city: City,
    start: str | None,
    end: str | None,
    frames: int | None,
    height_m: float | None,
    all_: bool,
    via: tuple[str, ...] = (),
) -> tuple[TrajectorySpec, ...]:
    """The trajectories a request names: one (--from [--via ...] --to) or all of the city's, with
    overrides."""
    if all_ == (start is not None or end is not None):
        raise FarsightError("give either --from and --to, or --all")
    if all_ and via:
        raise FarsightError("--via goes with --from and --to, not --all")
    if frames is not None and frames < 1:
        raise FarsightError(f"--frames must be >= 1, got {frames}")
    if all_:
        specs = list(city.trajectories)
        if not specs:
            raise FarsightError(f"city {city.name} lists no trajectories; use --from and --to")
    else:
        if start is None or end is None:
            raise FarsightError("--from and --to go together")
        path = (start, *via, end)
        if any(a == b for a, b in zip(path, path[1:], strict=False)):
            raise FarsightError(f"trajectory {'-'.join(path)}: two consecutive seeds are the same")
        for name in path:
            if name not in city.seeds:
                raise FarsightError(
                    f"unknown seed {name!r}; city {city.name} has: {', '.join(sorted(city.seeds))}"
                )
        known = {t.seeds: t for t in city.trajectories}
        specs = [known.get(path, TrajectorySpec(start, end, via=tuple(via)))]
    out = []
    for t in specs:
        out.append(
            replace(
                t,
                frames=frames if frames is not None else t.frames,
                height_m=height_m if height_m is not None else t.height_m,
            )
        )
    return tuple(out)


@dataclass(frozen=True)
class _Unit:
    """A run of samples planned into shards: a trajectory, or a pose source's set."""

    name: str
    count: int


def _plan(units, per_shard: int) -> list[tuple[_Unit, int, range]]:
    jobs = []
    for t in units:
        for i, first in enumerate(range(0, t.count, per_shard)):
            jobs.append((t, i, range(first, min(first + per_shard, t.count))))
    return jobs


def _identity(city: City, trajectories, config: RenderTrajectoryConfig, source=None) -> dict[str, Any]:
    """What the dataset's bytes depend on; a rerun may resume only when this is unchanged."""
    identity = {
        "city": {
            "name": city.name,
            "city_json_sha256": sha256_file(city.directory / "city.json"),
            "mesh_sha256": sha256_file(city.mesh_path),
        },
        "trajectories": [t.to_json() for t in trajectories],
        "config": to_dict(config),
        "depth_channel": DEPTH_CHANNEL,
    }
    if source is not None:
        identity["poses"] = source.identity
    return identity


def _progress_path(out_dir: Path, partition: Partition) -> Path:
    if partition.partitioned:
        return out_dir / PARTS / f"{partition.part_name}.progress.json"
    return out_dir / PROGRESS


def _done_part_path(out_dir: Path, part_name: str) -> Path:
    return out_dir / PARTS / f"{part_name}.done.json"


def _recorded_shards(out_dir: Path, identity: dict[str, Any]) -> dict[str, Any]:
    """Shard records of every unfinished run in `out_dir` (progress.json and every part's records)."""
    records: dict[str, Any] = {}
    parts = sorted((out_dir / PARTS).glob("*.json")) if (out_dir / PARTS).is_dir() else []
    for path in [out_dir / PROGRESS, *parts]:
        if not path.exists():
            continue
        data = read_json(path, "dataset progress")
        if data.get("identity") != identity:
            raise FarsightError(
                f"{out_dir} holds an unfinished dataset made with other settings ({path.name}); "
                "use --overwrite to restart"
            )
        records.update(data.get("shards", {}))
    return records


def _prepare_out_dir(
    out_dir: Path, identity: dict[str, Any], overwrite: bool, partition: Partition
) -> tuple[dict[str, Any], bool]:
    """Check the output directory; returns (recorded finished shards, already complete)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FarsightError(f"output {out_dir} exists and is not a directory")
    done_path = out_dir / DATASET_JSON
    if out_dir.exists() and any(out_dir.iterdir()):
        is_dataset = done_path.exists() or (out_dir / PROGRESS).exists() or (out_dir / PARTS).is_dir()
        if not is_dataset:
            raise FarsightError(
                f"output {out_dir} exists and is not a dataset (no dataset.json or progress.json)"
            )
        if overwrite:
            if partition.partitioned:
                raise FarsightError(
                    "--overwrite with --parts would delete the other parts' work; "
                    f"empty {out_dir} once, before starting the parts"
                )
            done_path.unlink(missing_ok=True)
            (out_dir / PROGRESS).unlink(missing_ok=True)
            shutil.rmtree(out_dir / PARTS, ignore_errors=True)
            shutil.rmtree(out_dir / "shards", ignore_errors=True)
        elif done_path.exists():
            done = read_json(done_path, "dataset")
            if done.get("identity") == identity:
                return {}, True
            raise FarsightError(
                f"{out_dir} holds a finished dataset made with other settings; use --overwrite"
            )
        else:
            records = _recorded_shards(out_dir, identity)
            if not _progress_path(out_dir, partition).exists():
                write_json_atomic(_progress_path(out_dir, partition), {"identity": identity, "shards": {}})
            return records, False
    check_writable_dir(out_dir, "output")
    (out_dir / "shards").mkdir(exist_ok=True)
    if partition.partitioned:
        (out_dir / PARTS).mkdir(exist_ok=True)
    # mark the directory as ours (an unfinished dataset) before any shard exists
    write_json_atomic(_progress_path(out_dir, partition), {"identity": identity, "shards": {}})
    return {}, False


def _write_shard_file(path: Path, data: bytes) -> None:
    path.write_bytes(data)


@dataclass(frozen=True)
class PoseSource:
    """Cameras other than the city's trajectories: the reconstruction's registered frames, or a
    poses file (see pose_sources.py)."""

    source_frames: bool = False
    poses_file: Path | None = None


def render_trajectories(
    city_dir: Path,
    out_dir: Path,
    trajectories: tuple[TrajectorySpec, ...] | None,
    config: RenderTrajectoryConfig = RenderTrajectoryConfig(),
    overwrite: bool = False,
    progress: bool | None = None,
    execution: Execution = Execution(),
    source: PoseSource | None = None,
    partition: Partition = Partition(),
) -> RenderSummary:
    """Render `trajectories` (default: all of the city's), or the cameras of `source`, of the city at
    `city_dir` into `out_dir`. Plan (what to render, the shards, the identity), then execute (the
    shards not already finished), then assemble (dataset.json, by the last part to finish)."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    city = load_city(city_dir)
    check_key_part(city.name, "city name")
    trajectories, pose_set = _what_to_render(city, trajectories, config, source)
    units = (
        [_Unit(t.name, t.frames) for t in trajectories]
        if pose_set is None
        else [_Unit(pose_set.name, len(pose_set))]
    )
    mine = partition.mine(tuple(units))
    identity = _identity(city, trajectories, config, pose_set)
    all_jobs = _plan(units, config.samples_per_shard)
    jobs = _plan(mine, config.samples_per_shard)
    total = sum(len(r) for _, _, r in jobs)
    part = partition.part_name if partition.partitioned else None

    def already_complete() -> RenderSummary:
        n = sum(len(r) for _, _, r in all_jobs)
        return RenderSummary(
            out_dir, 0, n, len(all_jobs), len(all_jobs), time.perf_counter() - t0, already_complete=True
        )

    done_path = out_dir / DATASET_JSON
    if not overwrite and done_path.exists() and read_json(done_path, "dataset").get("identity") == identity:
        return already_complete()  # before loading the mesh and casting rays for poses

    # everything that can fail on bad input happens before the output directory is touched
    meshes = load_city_meshes(city)
    sets = _pose_sets(city, meshes, trajectories, mine, pose_set, config, source)
    recorded, complete = _prepare_out_dir(out_dir, identity, overwrite, partition)
    if complete:
        return already_complete()

    finished, todo = _shard_jobs(city, out_dir, jobs, recorded, sets, config)
    reused = len(finished)
    rendered, pids, frames_seconds = 0, set(), 0.0

    def summary(parts_waiting: int = 0) -> RenderSummary:
        seconds = time.perf_counter() - t0
        pid_list = tuple(sorted(pids))
        return RenderSummary(
            out_dir,
            rendered,
            total,
            len(jobs),
            reused,
            seconds,
            part=part,
            parts_waiting=parts_waiting,
            render_pids=pid_list,
            frames_seconds=frames_seconds,
        )

    progress_path = _progress_path(out_dir, partition)
    if todo:
        bar = _progress_bar(
            todo,
            total,
            f"render {city.name}" + (f" {part}" if part else ""),
            execution.progress if progress is None else progress,
        )
        t_frames = time.perf_counter()
        results, per_frame = _executor(city, Path(city_dir), meshes, config, execution, todo, bar)
        del meshes  # worker processes load their own copy
        rendered, pids = _record_shards(
            results, per_frame, todo, out_dir, progress_path, identity, finished, bar
        )
        frames_seconds = time.perf_counter() - t_frames

    if partition.partitioned:
        write_json_atomic(
            _done_part_path(out_dir, part), {"identity": identity, "part": part, "shards": finished}
        )
        progress_path.unlink(missing_ok=True)
        count = partition.parts
        waiting = [k for k in range(count) if not _done_part_path(out_dir, part_name(k, count)).exists()]
        if waiting:  # the last part to finish writes dataset.json
            return summary(parts_waiting=len(waiting))
        finished = _recorded_shards(out_dir, identity)
    _write_dataset(
        out_dir, city, Path(city_dir), config, trajectories, pose_set, identity, all_jobs, finished
    )
    return summary()


def _what_to_render(city: City, trajectories, config: RenderTrajectoryConfig, source: PoseSource | None):
    """Plan: (trajectories, pose set) to render. A pose source (the city's source frames or a poses
    file) renders its own cameras and no trajectories; otherwise the trajectories given, or the city's."""
    from .pose_sources import poses_file_set, source_frame_set

    pose_set = None
    if source is not None and (source.source_frames or source.poses_file is not None):
        if source.source_frames and source.poses_file is not None:
            raise FarsightError("give one of --source-frames and --poses")
        if trajectories:
            raise FarsightError("--source-frames and --poses render their own cameras, not trajectories")
        trajectories = ()
        if source.source_frames:
            pose_set = source_frame_set(city)
        else:
            pose_set = poses_file_set(source.poses_file, config.render.intrinsics)
    trajectories = trajectories if trajectories is not None else city.trajectories
    for t in trajectories:
        for seed in t.seeds:
            check_key_part(seed, "seed name")
    return trajectories, pose_set


def _pose_sets(city: City, meshes, trajectories, mine, pose_set, config, source) -> dict[str, Any]:
    """The cameras of each unit this part renders: trajectory poses on the city's ground, or the
    pose source's (a poses file checked to lie over the mesh)."""
    from .pose_sources import check_inside

    if pose_set is not None:
        if source.poses_file is not None:
            bounds = world_mesh(city, meshes).bounds
            check_inside(pose_set, (bounds[0][:2], bounds[1][:2]), source.poses_file)
        return {pose_set.name: pose_set}
    probe = GroundProbe(city, meshes)
    specs = {t.name: t for t in trajectories}
    return {
        u.name: trajectory_set(
            u.name,
            trajectory_poses(city, specs[u.name], probe, config.seed, config.jitter),
            config.render.intrinsics,
            {},
        )
        for u in mine
    }


def _shard_jobs(city: City, out_dir: Path, jobs, recorded, sets, config) -> tuple[dict, list[ShardJob]]:
    """(records of shards already finished and intact, the jobs still to render)."""
    finished: dict[str, dict[str, Any]] = {}
    todo: list[ShardJob] = []
    for spec, index, frames in jobs:
        name = shard_name(city.name, spec.name, index)
        rec = recorded.get(name)
        path = out_dir / "shards" / name
        if rec and path.exists() and rec["samples"] == len(frames) and sha256_file(path) == rec["sha256"]:
            finished[name] = rec
            continue
        ps = sets[spec.name]
        look_rng = np.random.default_rng(trajectory_seed(config.seed, city.name, spec.name).spawn(1)[0])
        todo.append(
            ShardJob(
                name,
                spec.name,
                tuple(frames),
                tuple(ps.cameras[f] for f in frames),
                tuple(ps.key_parts[f] for f in frames),
                tuple(ps.photos[f] for f in frames),
                draw_look(config.look, look_rng),
            )
        )
    return finished, todo


def _progress_bar(todo: list[ShardJob], total: int, desc: str, progress: bool | None):
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=total - sum(len(j.frames) for j in todo),
        unit="frame",
        desc=desc,
        disable=progress is False if progress is not None else None,
    )


def _record_shards(results, per_frame: bool, todo, out_dir: Path, progress_path, identity, finished, bar):
    """Execute: write each shard as it arrives (under a temporary name, then renamed) and record it
    in `finished` and the progress file at once, so an interruption loses only the shards in
    flight. Returns (frames rendered, the processes that rendered them)."""
    spec_of = {j.name: j.pose_set for j in todo}
    rendered, pids = 0, set()
    for result in results:
        final = out_dir / "shards" / result.name
        with atomic_path(final) as tmp:
            _write_shard_file(tmp, result.data)
        finished[result.name] = {
            "file": f"shards/{result.name}",
            "trajectory": spec_of[result.name],
            "samples": result.samples,
            "sha256": hashlib.sha256(result.data).hexdigest(),
            "opengl": result.gl_info,
        }
        rendered += result.samples
        pids.add(result.pid)
        if not per_frame:
            bar.update(result.samples)
        write_json_atomic(progress_path, {"identity": identity, "shards": finished})
    bar.close()
    return rendered, pids


def _write_dataset(
    out_dir: Path, city: City, city_dir: Path, config, trajectories, pose_set, identity, all_jobs, finished
) -> None:
    """Assemble: dataset.json once every shard (of every part) is recorded, in plan order; then the
    progress and part records go."""
    missing = [n for n in (shard_name(city.name, s.name, i) for s, i, _ in all_jobs) if n not in finished]
    if missing:
        raise FarsightError(
            f"{out_dir}: no record of shards {', '.join(missing[:3])}...; rerun to finish them"
        )
    shards = [finished[shard_name(city.name, spec.name, index)] for spec, index, _ in all_jobs]
    dataset = {
        "format": DATASET_FORMAT,
        "depth_channel": DEPTH_CHANNEL,
        "city": city.name,
        "n_samples": sum(len(r) for _, _, r in all_jobs),
        "shards": shards,
        "trajectories": [t.to_json() for t in trajectories],
        "poses": None if pose_set is None else pose_set.identity,
        "identity": identity,
        "provenance": {
            "city_dir": str(city_dir.resolve()),
            "city_provenance": city.provenance,
            "seed": config.seed,
            "versions": package_versions(),
            "machine": machine_info(),
        },
    }
    write_json_atomic(out_dir / DATASET_JSON, dataset)
    (out_dir / PROGRESS).unlink(missing_ok=True)
    shutil.rmtree(out_dir / PARTS, ignore_errors=True)


def _executor(city: City, city_dir: Path, meshes, config, execution: Execution, todo, bar):
    """(shard results in the order they finish, whether the bar advances per frame) from the
    executor `execution` asks for."""
    if execution.backend == "ray":
        results = render_ray(
            city_dir, config.render, config.write_range, todo, execution.workers, execution.ray_address
        )
        return results, False
    workers = execution.workers if execution.workers is not None else cores_available()
    workers = min(workers, len(todo))
    if workers <= 1:
        on_frame = lambda: bar.update(1)  # noqa: E731
        return render_serial(city, meshes, config.render, config.write_range, todo, on_frame), True
    return render_processes(city_dir, resolve_gl(config.render), config.write_range, todo, workers), False
