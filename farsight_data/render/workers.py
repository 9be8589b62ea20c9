"""Where render-trajectory's frames are rendered: in this process, in worker processes, or on Ray.

Every executor runs the same `ShardRenderer`: it holds one city's scene (the mesh is loaded and
uploaded once per worker) and turns a `ShardJob` (one shard's poses) into that shard's tar bytes,
encoding PNG/EXR on a thread while the next frame renders. Workers never write files: the parent
process writes, hashes and records every shard, so the output is the same bytes whichever executor
rendered it, and a worker needs no access to the output directory (on a cluster, only to the city).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..city import City, load_city
from ..dataset.shards import encode_sample, sample_key, shard_bytes
from ..errors import FarsightError
from ..semantics import CLASS_NAMES
from .renderer import CityRenderer, LabelledMesh, RenderConfig, load_city_meshes


@dataclass(frozen=True)
class ShardJob:
    """One shard's worth of frames: a run of consecutive steps of one trajectory."""

    name: str
    """shard file name (`<city>-<trajectory>-<index>.tar`)"""
    trajectory: str
    steps: tuple[int, ...]
    poses: tuple[np.ndarray, ...]
    """OpenCV cam_to_world (4, 4) in world metres, one per step"""


@dataclass(frozen=True)
class ShardResult:
    name: str
    data: bytes
    """the finished tar"""
    samples: int
    gl_info: dict[str, str]
    pid: int
    """the process that rendered it"""


def sample_meta(city: City, trajectory: str, step: int, pose: np.ndarray, rc: RenderConfig) -> dict[str, Any]:
    return {
        "K": rc.intrinsics.K.tolist(),
        "cam_to_world": np.asarray(pose).tolist(),
        "width": rc.width,
        "height": rc.height,
        "near": rc.near_m,
        "far": rc.far_m,
        "city": city.name,
        "trajectory": trajectory,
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


class ShardRenderer:
    """One city's scene, ready to render shards (one per worker process or Ray actor)."""

    def __init__(
        self,
        city: City,
        render: RenderConfig,
        write_range: bool,
        meshes: list[LabelledMesh] | None = None,
    ) -> None:
        self.city, self.render_config = city, render
        self.renderer = CityRenderer(city, render, meshes if meshes is not None else load_city_meshes(city))
        self.rays = render.intrinsics.pixel_rays() if write_range else None
        self._encoder = ThreadPoolExecutor(max_workers=1)

    def render(self, job: ShardJob, on_frame=None) -> ShardResult:
        futures = []
        for step, pose in zip(job.steps, job.poses, strict=True):
            frame = self.renderer.render(pose)
            meta = sample_meta(self.city, job.trajectory, step, pose, self.render_config)
            rng = range_from_depth(frame.depth_m, self.rays) if self.rays is not None else None
            future = self._encoder.submit(encode_sample, frame.rgb, frame.depth_m, frame.semantics, meta, rng)
            futures.append((sample_key(self.city.name, job.trajectory, step), future))
            if on_frame is not None:
                on_frame()
        samples = [(key, f.result()) for key, f in futures]
        return ShardResult(job.name, shard_bytes(samples), len(samples), self.renderer.gl_info, os.getpid())

    def close(self) -> None:
        self._encoder.shutdown()
        self.renderer.close()


def cores_available() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def render_serial(
    city: City, meshes: list[LabelledMesh], render: RenderConfig, write_range: bool, jobs, on_frame
) -> Iterator[ShardResult]:
    """In this process, reusing the meshes the caller already loaded."""
    worker = ShardRenderer(city, render, write_range, meshes)
    try:
        for job in jobs:
            yield worker.render(job, on_frame)
    finally:
        worker.close()


# --- worker processes ---------------------------------------------------------------------------

_WORKER: ShardRenderer | None = None


def _init_worker(city_dir: str, render: RenderConfig, write_range: bool, lp_threads: int) -> None:
    # llvmpipe starts one raster thread per core in every process; with one process per core they
    # would fight over the cores, so each worker gets its share (a user's LP_NUM_THREADS wins).
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))
    global _WORKER
    _WORKER = ShardRenderer(load_city(Path(city_dir)), render, write_range)


def _render_in_worker(job: ShardJob) -> ShardResult:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.render(job)


def render_processes(
    city_dir: Path, render: RenderConfig, write_range: bool, jobs: Sequence[ShardJob], workers: int
) -> Iterator[ShardResult]:
    """In `workers` fresh processes (spawned: a forked OpenGL context is not safe), each loading the
    city once; results come back as shards finish, in any order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    lp_threads = max(1, cores_available() // workers)
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(str(city_dir), render, write_range, lp_threads),
    )
    try:
        futures = [pool.submit(_render_in_worker, job) for job in jobs]
        for future in as_completed(futures):
            try:
                yield future.result()
            except BrokenProcessPool:
                raise FarsightError(
                    "a render worker process died (out of memory, or no OpenGL context in a fresh "
                    "process); rerun with --workers 1 to see its error"
                ) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


# --- Ray --------------------------------------------------------------------------------------------


class _RayShardActor:
    """A Ray actor holding one city's scene (wrapped with ray.remote in render_ray)."""

    def __init__(self, city_dir: str, render: RenderConfig, write_range: bool) -> None:
        os.environ.setdefault("LP_NUM_THREADS", "1")  # one actor per CPU
        self.worker = ShardRenderer(load_city(Path(city_dir)), render, write_range)

    def render(self, job: ShardJob) -> ShardResult:
        return self.worker.render(job)


def render_ray(
    city_dir: Path,
    render: RenderConfig,
    write_range: bool,
    jobs: Sequence[ShardJob],
    workers: int | None,
    address: str | None,
) -> Iterator[ShardResult]:
    """On a Ray cluster: `workers` actors (default: one per CPU of the cluster, at most one per shard),
    each keeping the city's mesh loaded. Uses the Ray session this process already has, else
    connects to `address` (or $RAY_ADDRESS), else starts a local one. The city directory must be
    readable at the same path on every node; shards come back through Ray's object store."""
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise FarsightError(
            "--backend ray needs Ray: pip install 'farsight-data[ray]' (or pip install ray)"
        ) from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        n_actors = max(1, min(workers, len(jobs)))
        actor_cls = ray.remote(num_cpus=1)(_RayShardActor)
        # "auto" is resolved on each node: a GPU node may have EGL where this one has only OSMesa
        actors = [
            actor_cls.remote(str(Path(city_dir).resolve()), render, write_range) for _ in range(n_actors)
        ]
        pool = ActorPool(actors)
        try:
            yield from pool.map_unordered(lambda actor, job: actor.render.remote(job), list(jobs))
        except ray.exceptions.RayActorError as exc:
            raise FarsightError(f"a Ray render actor failed: {exc}") from None
        finally:
            for actor in actors:
                ray.kill(actor)
    finally:
        if started_here:
            ray.shutdown()


def resolve_gl(render: RenderConfig) -> RenderConfig:
    """The render config with its OpenGL platform decided here (once, for local worker processes)."""
    from .backend import select_platform

    return replace(render, gl=select_platform(render.gl))
