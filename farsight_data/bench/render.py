"""Benchmark groups render, tiling and variety: render-trajectory end to end against the bare
pyrender loop over the same scene and poses, a frame's cost (the look, two passes against one),
and huge meshes in world tiles against untiled."""

from __future__ import annotations

import os
import time
from pathlib import Path

from .common import RENDER_CASES, STYLES, bench_city, case, group, interleaved, peak_rss_mb, run_one


@case("pipeline")
def _case_pipeline(name: str, work: Path) -> dict:
    """render-trajectory end to end (load, upload, ground probe, render, encode, write, hash).
    name: CASE or CASE:WORKERS (default 1: this process)."""
    from ..executors import Execution
    from ..render.render_trajectory import RenderTrajectoryConfig, render_trajectories

    case, _, workers = name.partition(":")
    city_dir = bench_city(case, work)
    t0 = time.perf_counter()
    summary = render_trajectories(
        city_dir,
        work / f"ds-{case}",
        None,
        RenderTrajectoryConfig(),
        overwrite=True,
        progress=False,
        execution=Execution(workers=int(workers or 1)),
    )
    seconds = time.perf_counter() - t0
    return {
        "frames": summary.frames_rendered,
        "seconds": seconds,
        "fps": summary.frames_rendered / seconds,
        "frames_seconds": summary.frames_seconds,
        "frames_fps": summary.frames_rendered / summary.frames_seconds,
        "workers": int(workers or 1),
        "peak_rss_mb": peak_rss_mb(),
    }


@case("look")
def _case_look(name: str, work: Path) -> dict:
    """render-trajectory end to end of one style's 2.4 km city (built on first use), name STYLE:
    camera heights 1.5-150 m per trajectory and a sun, sky and haze at 1/km per trajectory."""
    from ..executors import Execution
    from ..render.look import LookConfig
    from ..render.procedural import ProceduralCityConfig, generate_city
    from ..render.render_trajectory import RenderTrajectoryConfig, render_trajectories
    from ..render.trajectory import JitterConfig

    style = name
    city_dir = work / f"city-style-{style}"
    if not (city_dir / "city.json").exists():
        generate_city(ProceduralCityConfig(style=style, size_m=2400.0, seed=0, frames=10), city_dir)
    config = RenderTrajectoryConfig(
        jitter=JitterConfig(height_m=(1.5, 150.0)),
        look=LookConfig(vary_light=True, haze_per_km=(1.0, 1.0)),
    )
    t0 = time.perf_counter()
    summary = render_trajectories(
        city_dir,
        work / f"ds-style-{style}",
        None,
        config,
        overwrite=True,
        progress=False,
        execution=Execution(workers=1),
    )
    seconds = time.perf_counter() - t0
    import trimesh

    triangles = sum(
        len(g.faces) for g in trimesh.load(city_dir / "mesh.glb", force="scene").geometry.values()
    )
    return {
        "frames": summary.frames_rendered,
        "seconds": seconds,
        "fps": summary.frames_rendered / seconds,
        "triangles": triangles,
    }


@case("bare-renderer")
def _case_bare_renderer(name: str, work: Path) -> dict:
    """The bare render loop: our renderer's passes (RGB; precise depth with the labels in one pass on
    EGL, or precise depth and labels apart on OSMesa) over the same poses, nothing else (no encoding,
    no files). Setup (mesh load and upload) is timed apart."""
    from ..city import load_city
    from ..render.renderer import CityRenderer, RenderConfig, load_city_meshes
    from ..render.trajectory import GroundProbe, trajectory_poses

    city = load_city(bench_city(name, work))
    t0 = time.perf_counter()
    meshes = load_city_meshes(city)
    renderer = CityRenderer(city, RenderConfig(), meshes)
    setup = time.perf_counter() - t0
    probe = GroundProbe(city, meshes)
    poses = [p for t in city.trajectories for p in trajectory_poses(city, t, probe, 0)]
    t0 = time.perf_counter()
    for pose in poses:
        renderer.render(pose)
    seconds = time.perf_counter() - t0
    return {
        "frames": len(poses),
        "fps": len(poses) / seconds,
        "setup_seconds": setup,
        "fps_with_setup": len(poses) / (seconds + setup),
        "triangles": renderer.triangles,
        "peak_rss_mb": peak_rss_mb(),
    }


TILE_POSES = 4


@case("tiling")
def _case_tiling(name: str, work: Path) -> dict:
    """Frame time and memory of a huge mesh: the full city with every triangle subdivided K times
    (x4 triangles each), rendered with or without tiles. name: K:TILE_M."""
    from ..city import load_city
    from ..render.renderer import CityRenderer, LabelledMesh, RenderConfig, load_city_meshes
    from ..render.trajectory import GroundProbe, trajectory_poses

    k, _, tile = name.partition(":")
    city = load_city(bench_city("full", work))
    meshes = load_city_meshes(city)
    probe = GroundProbe(city, meshes)
    trajectories = city.trajectories
    poses = [trajectory_poses(city, t, probe, 0)[5] for t in trajectories][:TILE_POSES]
    del probe
    t0 = time.perf_counter()
    for _ in range(int(k)):
        meshes = [LabelledMesh(m.name, m.mesh.subdivide(), m.class_id) for m in meshes]
    subdivide = time.perf_counter() - t0
    t0 = time.perf_counter()
    renderer = CityRenderer(city, RenderConfig(tile_m=float(tile)), meshes)
    setup = time.perf_counter() - t0
    triangles = renderer.triangles
    del meshes
    renderer.render(poses[0])  # warm-up (shader compilation, first upload)
    renderer.tiles_drawn.clear()
    t0 = time.perf_counter()
    for pose in poses:
        renderer.render(pose)
    seconds = time.perf_counter() - t0
    tiles = renderer.tiles
    return {
        "triangles": triangles,
        "tile_m": float(tile),
        "tiles": tiles,
        "tiles_drawn_mean": float(sum(renderer.tiles_drawn) / len(poses)) if tiles else None,
        "frame_ms": 1000 * seconds / len(poses),
        "subdivide_seconds": subdivide,
        "setup_seconds": setup,
        "peak_rss_mb": peak_rss_mb(),
    }


@case("bare")
def _case_bare(name: str, work: Path) -> dict:
    """The bare reference: pyrender's two passes (colour+depth, labels) over the same scene and poses,
    nothing else; name CASE:rgbd, its colour+depth pass alone (what a user scripting pyrender for
    RGB-D would run). Setup (mesh load and upload) is timed apart."""
    from ..city import load_city
    from ..render.renderer import CityRenderer, RenderConfig, load_city_meshes
    from ..render.trajectory import GroundProbe, trajectory_poses

    name, _, passes = name.partition(":")
    city = load_city(work / f"city-{name}")
    t0 = time.perf_counter()
    meshes = load_city_meshes(city)
    renderer = CityRenderer(city, RenderConfig(), meshes)
    setup = time.perf_counter() - t0
    probe = GroundProbe(city, meshes)
    poses = [p for t in city.trajectories for p in trajectory_poses(city, t, probe, 0)]
    t0 = time.perf_counter()
    for pose in poses:
        renderer.set_camera(pose)
        renderer.plain_pass(labels=passes != "rgbd")
    seconds = time.perf_counter() - t0
    return {
        "frames": len(poses),
        "seconds": seconds,
        "fps": len(poses) / seconds,
        "setup_seconds": setup,
        "fps_with_setup": len(poses) / (seconds + setup),
        "triangles": renderer.triangles,
        "peak_rss_mb": peak_rss_mb(),
        "opengl": renderer.gl_info,
    }


@case("look-cost")
def _case_look_cost(name: str, work: Path) -> dict:
    """A frame with a look (sun moved and coloured, sky, haze 1/km) against the same frame without,
    interleaved at every pose of one style's city with camera heights 1.5-150 m; each frame encoded
    as a sample is. name: STYLE (its city built by the look case)."""
    import numpy as np

    from ..dataset.shards import encode_sample
    from ..render.look import (
        DEFAULT_SUN_AZIMUTH_DEG,
        DEFAULT_SUN_ELEVATION_DEG,
        DEFAULT_SUN_RGB,
        LookConfig,
        apply_look,
        draw_look,
        ray_geometry,
    )
    from ..render.renderer import RenderConfig
    from ..render.trajectory import JitterConfig
    from ..semantics import SKY

    config = RenderConfig()
    rays = ray_geometry(config.intrinsics.pixel_rays())
    looks_config, rng = LookConfig(vary_light=True, haze_per_km=(1.0, 1.0)), np.random.default_rng(0)
    looks: dict[int, object] = {}  # one per pose, drawn at its first visit (microseconds)

    def plain(renderer, pose, i):
        renderer.set_sun(DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB)
        f = renderer.render(pose)
        encode_sample(f.rgb, f.depth_m, f.semantics, {})
        if i not in looks:
            looks[i] = draw_look(looks_config, rng)

    def with_look(renderer, pose, i):
        look = looks[i]
        renderer.set_sun(look.sun_azimuth_deg, look.sun_elevation_deg, look.sun_rgb)
        f = renderer.render(pose)
        rgb = apply_look(f.rgb, f.depth_m, f.semantics == SKY, rays, pose, look, config.far_m)
        encode_sample(rgb, f.depth_m, f.semantics, {})

    city_dir = work / f"city-style-{name}"
    heights = JitterConfig(height_m=(1.5, 150.0))
    plain_ms, look_ms, n, triangles = interleaved(city_dir, plain, with_look, heights)
    return {"frames": n, "plain_ms": plain_ms, "look_ms": look_ms, "triangles": triangles}


@case("frame-cost")
def _case_frame_cost(name: str, work: Path) -> dict:
    """A frame's cost in render-trajectory's steady state against pyrender's two plain passes,
    interleaved. Ours: what a shard renderer does per frame (workers.ShardRenderer.render: the sun
    set, RGB with its depth pre-pass, precise depth and labels in one pass, the sample's PNG/EXR
    encoding) plus the frame's share of a shard (its tar entry and sha256). Set-up (imports, mesh
    load, upload) is left out of both: it is paid once per run (the pipeline rows show it)."""
    import hashlib

    from ..dataset.shards import encode_sample, shard_bytes
    from ..render.look import DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB

    def ours(renderer, pose, _i):
        renderer.set_sun(DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB)
        frame = renderer.render(pose)
        members = encode_sample(frame.rgb, frame.depth_m, frame.semantics, {"frame_index": 0})
        hashlib.sha256(shard_bytes([("k", members)])).hexdigest()

    def bare(renderer, pose, _i):
        renderer.set_camera(pose)
        renderer.plain_pass(labels=True)

    ours_ms, bare_ms, n, triangles = interleaved(bench_city(name, work), ours, bare)
    return {"frames": n, "ours_ms": ours_ms, "bare_ms": bare_ms, "triangles": triangles}


RENDER_ROUNDS = 3


def _median_run(runs: list[dict]) -> dict:
    """The run with the median frames/s (all its figures from that one run)."""
    return sorted(runs, key=lambda r: r["fps"])[len(runs) // 2]


@group("render")
def _render_rows(work: Path) -> list[dict]:
    rows = []
    for name in RENDER_CASES:
        # on one core (pinned, llvmpipe on one thread): the pipeline against the bare render loop;
        # pipeline first also builds the city; then RENDER_ROUNDS rounds of the bare loops and the
        # pipeline, each figure the median run of its rounds (one run apart from the others swung
        # by 30% on this shared machine)
        run_one("pipeline", name, work, cores=1)
        runs: dict[str, list[dict]] = {"bare-renderer": [], "bare": [], "bare-rgbd": [], "pipeline": []}
        for _ in range(RENDER_ROUNDS):
            for kind, got in runs.items():
                if kind == "bare-rgbd":
                    got.append(run_one("bare", f"{name}:rgbd", work, cores=1))
                else:
                    got.append(run_one(kind, name, work, cores=1))
        loop, bare, rgbd, pipe = (
            _median_run(runs[k]) for k in ("bare-renderer", "bare", "bare-rgbd", "pipeline")
        )
        rows.append(
            {
                "what": f"render-trajectory on one core, {name} city "
                f"({bare['triangles']} triangles, {bare['frames']} frames, --workers 1)",
                "figure": f"{pipe['fps']:.2f} frames/s, peak RSS {pipe['peak_rss_mb']:.0f} MB",
                "reference": f"bare render loop (the same passes, no encoding or files) "
                f"{loop['fps']:.2f} frames/s "
                f"({loop['fps_with_setup']:.2f} with {loop['setup_seconds']:.1f} s mesh load+upload); "
                f"pyrender's two plain passes {bare['fps']:.2f} frames/s "
                f"(pipeline / that = {pipe['fps'] / bare['fps']:.2f}; its frames' part, "
                f"{pipe['frames_fps']:.2f} frames/s after {pipe['seconds'] - pipe['frames_seconds']:.1f} s "
                f"of set-up, / that = {pipe['frames_fps'] / bare['fps']:.2f}; "
                f"bare loop / that = {loop['fps'] / bare['fps']:.2f}); "
                f"pyrender's RGB+depth pass alone {rgbd['fps']:.2f} frames/s (pipeline / that = "
                f"{pipe['fps'] / rgbd['fps']:.2f}, target >= 0.8)",
                "ratio": pipe["fps"] / loop["fps"],
                "ratio_with_setup": pipe["fps"] / loop["fps_with_setup"],
                "ratio_to_rgbd_pass": pipe["fps"] / rgbd["fps"],
                "target": ">= 0.9",
                "pipeline": pipe,
                "bare": {**bare, "renderer_loop": loop, "rgbd_pass": rgbd},
            }
        )
    for name in RENDER_CASES:
        f = run_one("frame-cost", name, work, cores=1)
        rows.append(
            {
                "what": f"a frame of render-trajectory on one core, {name} city ({f['triangles']} triangles, "
                f"{f['frames']} frames): one pass (RGB with its depth pre-pass; precise depth + "
                "labels in a second render target), PNG/EXR encoding, tar entry, sha256",
                "figure": f"{f['ours_ms']:.1f} ms/frame",
                "reference": "pyrender's two plain passes (RGB+24-bit depth, labels) "
                f"{f['bare_ms']:.1f} ms/frame, interleaved frame by frame",
                "ratio": f["bare_ms"] / f["ours_ms"],
                "target": ">= 1.3 (per-core throughput against pyrender's plain passes)",
                "pipeline": f,
                "bare": {},
            }
        )
    cores = len(os.sched_getaffinity(0))
    run_one("pipeline", "scale:1", work, cores=1)  # builds the city
    # N workers on N cores (pinned; each worker's llvmpipe on one thread)
    curve = {n: run_one("pipeline", f"scale:{n}", work, cores=n) for n in range(1, cores + 1)}
    loop = run_one("bare-renderer", "scale", work, cores=1)
    one = curve[1]["fps"]
    frames = curve[1]["frames"]
    rows.append(
        {
            "what": f"render-trajectory --workers N on N cores, full city mesh, {frames} frames "
            "(scaling curve, process start-up included)",
            "figure": ", ".join(f"N={n}: {r['fps']:.2f} frames/s" for n, r in curve.items()),
            "reference": f"N=1 {one:.2f} frames/s; ideal N x that. On one core N=1 is "
            f"{one / loop['fps']:.2f} x the bare render loop's {loop['fps']:.2f} frames/s "
            f"({one / loop['fps_with_setup']:.2f} x with its setup)",
            "ratio": curve[cores]["fps"] / one,
            "target": f"close to {cores} (the speed-up at N={cores})",
            "pipeline": {str(n): r for n, r in curve.items()},
            "bare": {"opengl": rows[0]["bare"]["opengl"], "renderer_loop": loop},
        }
    )
    return rows


TILING_SUBDIVISIONS = (1, 2, 3)  # 4x triangles each: ~1.3M, 5.1M, 20.5M from the 320k-triangle city


@group("variety")
def _variety_rows(work: Path) -> list[dict]:
    rows = []
    for style in STYLES:
        run_one("look", style, work, cores=1)  # builds the city; then it runs warm
        varied = run_one("look", style, work, cores=1)
        cost = run_one("look-cost", style, work, cores=1)
        rows.append(
            {
                "what": f"a frame with a look on one core, {style} (2.4 km, {cost['triangles']} triangles, "
                f"{cost['frames']} frames, camera heights 1.5-150 m): sun, sky, haze 1/km",
                "figure": f"{cost['look_ms']:.1f} ms/frame (render-trajectory end to end: "
                f"{varied['fps']:.2f} frames/s)",
                "reference": f"the same frames without the look {cost['plain_ms']:.1f} ms/frame, "
                "interleaved frame by frame",
                "ratio": cost["plain_ms"] / cost["look_ms"],
                "target": ">= 0.9 (the look, on the RGB array, costs little next to rendering)",
                "pipeline": {**cost, "render_trajectory": varied},
                "bare": {},
            }
        )
    return rows


@group("tiling")
def _tiling_rows(work: Path) -> list[dict]:
    rows = []
    for k in TILING_SUBDIVISIONS:
        plain = run_one("tiling", f"{k}:0", work)
        tiled = run_one("tiling", f"{k}:500", work)
        rows.append(
            {
                "what": f"huge mesh, {plain['triangles'] / 1e6:.1f}M triangles (full city subdivided {k}x), "
                f"500 m tiles, {TILE_POSES} street-level frames",
                "figure": f"{tiled['frame_ms']:.0f} ms/frame, {tiled['tiles_drawn_mean']:.0f} of "
                f"{tiled['tiles']} tiles drawn, peak RSS {tiled['peak_rss_mb']:.0f} MB, "
                f"upload {tiled['setup_seconds']:.1f} s",
                "reference": f"untiled {plain['frame_ms']:.0f} ms/frame, "
                f"peak RSS {plain['peak_rss_mb']:.0f} MB, "
                f"upload {plain['setup_seconds']:.1f} s",
                "ratio": plain["frame_ms"] / tiled["frame_ms"],
                "target": "> 1 (speed-up from tiling)",
                "pipeline": tiled,
                "bare": plain,
            }
        )
    return rows
