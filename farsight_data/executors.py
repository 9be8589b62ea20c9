"""Where independent jobs run: this process, spawned worker processes, or Ray tasks.

One mechanism, and one setting (`Execution`), for the stages whose work splits into independent
pieces (render-trajectory's shards, build-city's SfM chunks and per-view depth maps). Results come
back as jobs finish, in any order; the caller writes and records them, so outputs never depend on
the executor.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

from .errors import FarsightError

Backend = Literal["local", "ray"]


@dataclass(frozen=True)
class Execution:
    """How a stage's independent work runs (render-trajectory's shards, build-city's SfM chunks and
    per-view depth maps): the one execution setting of the project; never changes the output."""

    backend: Backend = "local"
    workers: int | None = None
    """local: processes (None: all cores; 1: this process); ray: actors or tasks (None: one per
    cluster CPU)"""
    ray_address: str | None = None
    """Ray cluster to connect to (None: $RAY_ADDRESS, else a new local cluster)"""
    progress: bool | None = None
    """progress bars (None: when the output is a terminal)"""

    def __post_init__(self) -> None:
        if self.backend not in ("local", "ray"):
            raise FarsightError(f"unknown execution backend {self.backend!r}; use local or ray")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise FarsightError.about("workers", f"workers must be >= 1, got {self.workers}")


def cores_available() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def map_processes(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    initializer: Callable[..., None] | None = None,
    initargs: tuple = (),
    what: str = "worker",
) -> Iterator[Any]:
    """fn(job) for every job in `workers` fresh (spawned) processes, yielded as they finish.
    `fn` and `initializer` must be module-level functions (they are pickled by name)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),  # a forked OpenGL context is not safe
        initializer=initializer,
        initargs=initargs,
    )
    try:
        futures = [pool.submit(fn, job) for job in jobs]
        for future in as_completed(futures):
            try:
                yield future.result()
            except BrokenProcessPool:
                raise FarsightError(
                    f"a {what} process died (out of memory, or a library that cannot start in a "
                    "fresh process); rerun with --workers 1 to see its error"
                ) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def import_ray(option: str = "--backend ray"):
    try:
        import ray
    except ImportError:
        raise FarsightError(
            f"{option} needs Ray: pip install 'farsight-data[ray]' (or pip install ray)"
        ) from None
    return ray


@contextmanager
def ray_session(address: str | None):
    """The Ray module, connected: this process's Ray session if it has one, else `address` (or
    $RAY_ADDRESS), else a new local cluster, which is shut down on exit."""
    ray = import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()


def map_ray_tasks(fn: Callable[[Any], Any], jobs: Iterable[Any], address: str | None) -> Iterator[Any]:
    """fn(job) as one Ray task per job (one CPU each), yielded as they finish (see ray_session)."""
    with ray_session(address) as ray:
        task = ray.remote(num_cpus=1)(fn)
        pending = [task.remote(job) for job in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                yield ray.get(done[0])
            except ray.exceptions.RayError as exc:
                raise FarsightError(f"a Ray task failed: {exc}") from None


def map_jobs(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    backend: Backend = "local",
    workers: int | None = None,
    ray_address: str | None = None,
    what: str = "worker",
) -> Iterator[Any]:
    """fn(job) for every job: in this process (workers 1), in worker processes (None: all cores), or
    as Ray tasks."""
    if backend == "ray":
        yield from map_ray_tasks(fn, jobs, ray_address)
        return
    n = min(workers if workers is not None else cores_available(), len(jobs))
    if n <= 1:
        for job in jobs:
            yield fn(job)
        return
    yield from map_processes(fn, jobs, n, what=what)
