"""What the benchmark cases share: the case and group registry (`case`, `group`), the subprocess
runner (`run_one`: each case in a fresh process, so peak RSS is its own, printing one JSON line),
the procedural cities the render cases use, and the interleaved timing of two per-frame steps."""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

CASE_FUNCTIONS: dict[str, Callable[[str, Path], dict]] = {}
"""kind -> fn(name, work) -> figures (a JSON object): what `--one KIND NAME` runs"""
GROUP_ROWS: dict[str, Callable[[Path], list[dict]]] = {}
"""group -> fn(work) -> report rows (each case it needs run through run_one)"""


def case(kind: str):
    """Register a benchmark case: fn(name, work) -> a JSON object of figures."""

    def register(fn):
        if kind in CASE_FUNCTIONS:
            raise ValueError(f"benchmark case {kind!r} registered twice")
        CASE_FUNCTIONS[kind] = fn
        return fn

    return register


def group(name: str):
    """Register a group's rows: fn(work) -> rows of docs/benchmarks.md."""

    def register(fn):
        if name in GROUP_ROWS:
            raise ValueError(f"benchmark group {name!r} registered twice")
        GROUP_ROWS[name] = fn
        return fn

    return register


CASES = {
    # name: (style, size_m, frames per trajectory)
    "tiny": ("highrise", 300.0, 10),
    "full": ("highrise", 2400.0, 10),
    # the scaling curve: the full city's mesh, 4 trajectories x 30 frames (worker start-up amortised)
    "scale": ("highrise", 2400.0, 30),
}


RENDER_CASES = ("tiny", "full")


STYLES = ("highrise", "sprawl", "garden", "oldtown")
"""the variety group: every style's full city (2.4 km, 10 frames per trajectory)"""


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_city(name: str, work: Path) -> Path:
    from ..render.procedural import ProceduralCityConfig, generate_city

    style, size, frames = CASES[name]
    city_dir = work / f"city-{name}"
    if not (city_dir / "city.json").exists():
        generate_city(ProceduralCityConfig(style=style, size_m=size, seed=0, frames=frames), city_dir)
    return city_dir


def run_one(kind: str, name: str, work: Path, cores: int | None = None) -> dict:
    pin = ["--cores", str(cores)] if cores else []
    out = subprocess.run(
        [sys.executable, "-m", "farsight_data.bench", "--one", kind, name, "--work", str(work), *pin],
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"benchmark {kind} {name} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def machine() -> str:
    cores, arch, py = os.cpu_count(), platform.machine(), platform.python_version()
    return f"{platform.node()} ({cores} cores, {arch}, Python {py})"


def interleaved(city_dir: Path, first, second, jitter=None) -> tuple[float, float, int, int]:
    """(ms of first, ms of second, frames, triangles): first(renderer, pose, i) and
    second(renderer, pose, i) timed in turn at every pose i of the city's trajectories (with
    `jitter`, a trajectory.JitterConfig, if given), twice over, so that both see the same machine
    load. The scene is uploaded before the clock starts."""
    from ..city import load_city
    from ..render.renderer import CityRenderer, RenderConfig, load_city_meshes
    from ..render.trajectory import GroundProbe, JitterConfig, trajectory_poses

    city = load_city(city_dir)
    meshes = load_city_meshes(city)
    renderer = CityRenderer(city, RenderConfig(), meshes)
    probe = GroundProbe(city, meshes)
    jitter = jitter or JitterConfig()
    poses = [p for t in city.trajectories for p in trajectory_poses(city, t, probe, 0, jitter)]
    renderer.render(poses[0])
    spent = [0.0, 0.0]
    for _ in range(2):
        for i, pose in enumerate(poses):
            for k, step in enumerate((first, second)):
                t0 = time.perf_counter()
                step(renderer, pose, i)
                spent[k] += time.perf_counter() - t0
    n = 2 * len(poses)
    return 1000 * spent[0] / n, 1000 * spent[1] / n, n, renderer.triangles
