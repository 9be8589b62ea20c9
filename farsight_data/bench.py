"""`make bench`: speed and memory of the pipeline as ratios against a bare reference in the same run.

Each case runs in a fresh subprocess (so peak RSS is its own) and prints one JSON line; the parent
collects them into bench.json and docs/benchmarks.md. These machines are shared and noisy: the
ratio between the pipeline and the bare pyrender loop over the same scene and poses, measured back
to back, is the figure that counts, not the absolute frames/s.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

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


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _city(name: str, work: Path) -> Path:
    from .render.procedural import ProceduralCityConfig, generate_city

    style, size, frames = CASES[name]
    city_dir = work / f"city-{name}"
    if not (city_dir / "city.json").exists():
        generate_city(ProceduralCityConfig(style=style, size_m=size, seed=0, frames=frames), city_dir)
    return city_dir


def _case_pipeline(name: str, work: Path) -> dict:
    """render-trajectory end to end (load, upload, ground probe, render, encode, write, hash).
    name: CASE or CASE:WORKERS (default 1: this process)."""
    from .executors import Execution
    from .render.render_trajectory import RenderTrajectoryConfig, render_trajectories

    case, _, workers = name.partition(":")
    city_dir = _city(case, work)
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
        "peak_rss_mb": _peak_rss_mb(),
    }


def _case_look(name: str, work: Path) -> dict:
    """render-trajectory end to end of one style's 2.4 km city (built on first use), name STYLE:
    camera heights 1.5-150 m per trajectory and a sun, sky and haze at 1/km per trajectory."""
    from .executors import Execution
    from .render.look import LookConfig
    from .render.procedural import ProceduralCityConfig, generate_city
    from .render.render_trajectory import RenderTrajectoryConfig, render_trajectories
    from .render.trajectory import JitterConfig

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


def _case_bare_renderer(name: str, work: Path) -> dict:
    """The bare render loop: our renderer's passes (RGB; precise depth with the labels in one pass on
    EGL, or precise depth and labels apart on OSMesa) over the same poses, nothing else (no encoding,
    no files). Setup (mesh load and upload) is timed apart."""
    from .city import load_city
    from .render.renderer import CityRenderer, RenderConfig, load_city_meshes
    from .render.trajectory import GroundProbe, trajectory_poses

    city = load_city(_city(name, work))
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
        "peak_rss_mb": _peak_rss_mb(),
    }


TILE_POSES = 4


def _case_tiling(name: str, work: Path) -> dict:
    """Frame time and memory of a huge mesh: the full city with every triangle subdivided K times
    (x4 triangles each), rendered with or without tiles. name: K:TILE_M."""
    from .city import load_city
    from .render.renderer import CityRenderer, LabelledMesh, RenderConfig, load_city_meshes
    from .render.trajectory import GroundProbe, trajectory_poses

    k, _, tile = name.partition(":")
    city = load_city(_city("full", work))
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
        "peak_rss_mb": _peak_rss_mb(),
    }


def _case_bare(name: str, work: Path) -> dict:
    """The bare reference: pyrender's two passes (colour+depth, labels) over the same scene and poses,
    nothing else; name CASE:rgbd, its colour+depth pass alone (what a user scripting pyrender for
    RGB-D would run). Setup (mesh load and upload) is timed apart."""
    from .city import load_city
    from .render.renderer import CityRenderer, RenderConfig, load_city_meshes
    from .render.trajectory import GroundProbe, trajectory_poses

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
        "peak_rss_mb": _peak_rss_mb(),
        "opengl": renderer.gl_info,
    }


def _interleaved(city_dir: Path, first, second, jitter=None) -> tuple[float, float, int, int]:
    """(ms of first, ms of second, frames, triangles): first(renderer, pose, i) and
    second(renderer, pose, i) timed in turn at every pose i of the city's trajectories (with
    `jitter`, a trajectory.JitterConfig, if given), twice over, so that both see the same machine
    load. The scene is uploaded before the clock starts."""
    from .city import load_city
    from .render.renderer import CityRenderer, RenderConfig, load_city_meshes
    from .render.trajectory import GroundProbe, JitterConfig, trajectory_poses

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


def _case_look_cost(name: str, work: Path) -> dict:
    """A frame with a look (sun moved and coloured, sky, haze 1/km) against the same frame without,
    interleaved at every pose of one style's city with camera heights 1.5-150 m; each frame encoded
    as a sample is. name: STYLE (its city built by the look case)."""
    import numpy as np

    from .dataset.shards import encode_sample
    from .render.look import (
        DEFAULT_SUN_AZIMUTH_DEG,
        DEFAULT_SUN_ELEVATION_DEG,
        DEFAULT_SUN_RGB,
        LookConfig,
        apply_look,
        draw_look,
        ray_geometry,
    )
    from .render.renderer import RenderConfig
    from .render.trajectory import JitterConfig
    from .semantics import SKY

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
    plain_ms, look_ms, n, triangles = _interleaved(city_dir, plain, with_look, heights)
    return {"frames": n, "plain_ms": plain_ms, "look_ms": look_ms, "triangles": triangles}


def _case_frame_cost(name: str, work: Path) -> dict:
    """A frame's cost in render-trajectory's steady state against pyrender's two plain passes,
    interleaved. Ours: what a shard renderer does per frame (workers.ShardRenderer.render: the sun
    set, RGB with its depth pre-pass, precise depth and labels in one pass, the sample's PNG/EXR
    encoding) plus the frame's share of a shard (its tar entry and sha256). Set-up (imports, mesh
    load, upload) is left out of both: it is paid once per run (the pipeline rows show it)."""
    import hashlib

    from .dataset.shards import encode_sample, shard_bytes
    from .render.look import DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB

    def ours(renderer, pose, _i):
        renderer.set_sun(DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB)
        frame = renderer.render(pose)
        members = encode_sample(frame.rgb, frame.depth_m, frame.semantics, {"frame_index": 0})
        hashlib.sha256(shard_bytes([("k", members)])).hexdigest()

    def bare(renderer, pose, _i):
        renderer.set_camera(pose)
        renderer.plain_pass(labels=True)

    ours_ms, bare_ms, n, triangles = _interleaved(_city(name, work), ours, bare)
    return {"frames": n, "ours_ms": ours_ms, "bare_ms": bare_ms, "triangles": triangles}


def _case_depth_cost(name: str, work: Path) -> dict:
    """Cost of the precise depth: RGB pass + precise depth pass vs. pyrender's plain RGB+depth pass,
    per frame, interleaved (each moves the camera itself: microseconds)."""

    def plain(renderer, pose, _i):
        renderer.set_camera(pose)
        renderer.plain_pass()

    def precise(renderer, pose, _i):
        renderer.eye_depth_pass(renderer.set_camera(pose))

    plain_ms, depth_ms, n, triangles = _interleaved(work / f"city-{name}", plain, precise)
    return {
        "frames": n,
        "plain_ms": plain_ms,
        "depth_pass_ms": depth_ms,
        "added": depth_ms / plain_ms,
        "triangles": triangles,
    }


BUILD_FRAMES = 60


def _fly_video(work: Path) -> tuple[Path, Path]:
    """A 60-frame street-level video of the tiny city and seeds at four of its frames."""
    import numpy as np

    from .city import load_city
    from .geo.geodesy import GeoPoint, enu_to_geodetic
    from .reconstruct.frames import encode_video
    from .render.camera import look_pose
    from .render.renderer import CityRenderer, RenderConfig

    video, seeds = work / "fly.mp4", work / "fly_seeds.toml"
    if video.exists() and seeds.exists():
        return video, seeds
    city = load_city(work / "city-tiny")
    poses = [look_pose(np.array([x, 0.0, 1.7]), 0.45) for x in np.linspace(-100, 20, BUILD_FRAMES)]
    with CityRenderer(city, RenderConfig()) as r:
        encode_video([r.render(p).rgb for p in poses], video, 10, crf=23)  # libx264's default quality
    origin = GeoPoint(*(city.geo_origin[k] for k in ("lat", "lon", "alt")))
    lines = [f'city = "{city.name}"']
    for k in (0, 20, 40, 59):
        lat, lon, alt = enu_to_geodetic(poses[k][:3, 3][None], origin)[0]
        lines += [
            "[[seeds]]",
            f'name = "f{k}"',
            f"lat = {float(lat)!r}",
            f"lon = {float(lon)!r}",
            f"alt = {float(alt)!r}",
            f'frame = "frame_{k:06d}.jpg"',
        ]
    seeds.write_text("\n".join(lines) + "\n")
    return video, seeds


def _case_build(name: str, work: Path) -> dict:
    """build-city on the 60-frame video (frames, SfM, align, mesh, city), per stage."""
    import shutil

    from .reconstruct.build_city import BuildCityConfig, BuildSources, build_city
    from .reconstruct.dense import DenseConfig
    from .reconstruct.frames import FramesConfig
    from .reconstruct.sfm import SfmConfig

    video, seeds = _fly_video(work)
    out = work / "built"
    shutil.rmtree(out, ignore_errors=True)
    # the stages up to the sparse mesh, as this row always measured (the walk took the sparse
    # route by itself before the plane sweep; the dense rows are the dense group's)
    config = BuildCityConfig(
        frames=FramesConfig(fps=10),
        sfm=SfmConfig(focal_px=420.0),
        export_undistorted=False,
        dense=DenseConfig(method="sparse"),
    )
    t0 = time.perf_counter()
    summary = build_city(out, BuildSources(seeds, video=video), config)
    seconds = time.perf_counter() - t0
    sfm = json.loads((out / "sfm" / "manifest.json").read_text())
    return {
        "seconds": seconds,
        "sfm_seconds": sfm["seconds"],
        "registered": sfm["registered"],
        "frames": BUILD_FRAMES,
        "lines": summary.notes,
        "peak_rss_mb": _peak_rss_mb(),
    }


def _case_bare_sfm(name: str, work: Path) -> dict:
    """The bare pycolmap calls on the same frames: extract, sequential match, global mapping."""
    import shutil

    import pycolmap

    frames = work / "built" / "frames"
    names = sorted(p.name for p in frames.glob("*.jpg"))
    tmp = work / "bare_sfm"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "models").mkdir(parents=True)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model, reader.camera_params = "SIMPLE_PINHOLE", "420,320,240"
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap, pairing.quadratic_overlap = 10, False
    t0 = time.perf_counter()
    pycolmap.extract_features(
        tmp / "db.db",
        frames,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
    )
    t1 = time.perf_counter()
    pycolmap.match_sequential(tmp / "db.db", pairing_options=pairing)
    t2 = time.perf_counter()
    pycolmap.global_mapping(tmp / "db.db", frames, tmp / "models")
    t3 = time.perf_counter()
    return {"seconds": t3 - t0, "extract": t1 - t0, "match": t2 - t1, "map": t3 - t2}


DENSE_FRAMES = 60


DENSE_STYLES = {"aerial": "garden", "forward": "garden", "street": "highrise"}
"""the procedural style each dense closed loop films (a street drive needs streets between tall
facades)"""


def _dense_poses(motion: str, truth_dir: Path):
    """(60, 4, 4) cameras of a dense closed loop and the build's up mode: "aerial" the orbit of
    tests/test_dense.py over 150 degrees, "forward" a drone flying straight ahead 60 m up, pitched
    35 degrees down, 5 m a frame (tests/test_dense_motion.py's flight, longer), "street" a
    car-height camera (2 m) driving along the city's first trajectory, looking ahead, a frame every
    2 m (tests/test_dense_motion.py's drive, longer)."""
    import numpy as np

    from .render.camera import look_pose
    from .render.trajectory import orbit_poses

    if motion == "street":
        from .city import TrajectorySpec, load_city
        from .render.renderer import load_city_meshes
        from .render.trajectory import GroundProbe, trajectory_poses

        city = load_city(truth_dir)
        meshes = load_city_meshes(city)
        street = city.trajectories[0]
        a, b = (np.asarray(city.seeds[s].world) for s in (street.start, street.end))
        along = max(DENSE_FRAMES, int(np.linalg.norm((b - a)[:2]) / 2.0))
        spec = TrajectorySpec(street.start, street.end, along, 2.0)
        return trajectory_poses(city, spec, GroundProbe(city, meshes), 0)[:DENSE_FRAMES], "auto"
    if motion == "forward":
        flight = [
            look_pose(np.array([-150.0 + 5.0 * k, 10.0, 60.0]), 0.0, np.radians(-35)) for k in range(60)
        ]
        return np.array(flight), "auto"
    return orbit_poses(DENSE_FRAMES, radius_m=220.0, height_m=130.0, arc_deg=150.0), "cameras"


def _case_dense(name: str, work: Path) -> dict:
    """build-city, dense route, on a filmed closed loop (`name`: aerial orbit, forward flight or
    street drive, _dense_poses): stage times, peak memory, and the built city's depth and colour
    against the truth."""
    import shutil

    import numpy as np

    from .city import load_city
    from .reconstruct.build_city import BuildCityConfig, BuildSources, Execution, build_city
    from .reconstruct.frames import FramesConfig, encode_video
    from .reconstruct.quality import depth_agreement, source_frame_psnr
    from .reconstruct.sfm import SfmConfig
    from .render.procedural import ProceduralCityConfig, generate_city
    from .render.renderer import CityRenderer, RenderConfig

    root = work / ("dense" if name == "aerial" else f"dense-{name}")
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    style = DENSE_STYLES[name]
    generate_city(ProceduralCityConfig(style=style, size_m=800.0, seed=3, frames=4), root / "truth")
    truth = load_city(root / "truth")
    poses, up = _dense_poses(name, root / "truth")
    with CityRenderer(truth, RenderConfig()) as r:
        frames = [r.render(p) for p in poses]
    video = encode_video([f.rgb for f in frames], root / "orbit.mp4", 10)
    seeds = _orbit_seeds(root / "seeds.toml", poses, (0, 20, 40, 59))
    config = BuildCityConfig(frames=FramesConfig(fps=10), sfm=SfmConfig(focal_px=420.0), up=up)
    t0 = time.perf_counter()
    summary = build_city(
        root / "city", BuildSources(seeds, video=video), config, execution=Execution(workers=1)
    )
    seconds = time.perf_counter() - t0
    city = load_city(root / "city")
    with CityRenderer(city, RenderConfig()) as r:
        built = [r.render(poses[k]).depth_m for k in range(0, DENSE_FRAMES, 3)]
    agreement = depth_agreement([frames[k].depth_m for k in range(0, DENSE_FRAMES, 3)], built)
    psnr = source_frame_psnr(city, every=3)
    dense_line = next((line for line in summary.notes if line.startswith("dense:")), "")
    return {
        "seconds": seconds,
        "frames": DENSE_FRAMES,
        "lines": summary.notes,
        "dense": dense_line,
        "coverage": float(agreement.coverage.mean()),
        "coverage_min": float(agreement.coverage.min()),
        "median_rel": agreement.median_rel,
        "within5": agreement.within5,
        "spurious": agreement.spurious,
        "psnr_db": float(np.mean(psnr)),
        "peak_rss_mb": _peak_rss_mb(),
    }


def _case_bare_sgbm(name: str, work: Path) -> dict:
    """The floor of the dense step: OpenCV SGBM alone on two 640x480 pairs per view (the dense
    stage's settings and disparity count), no warps, no I/O."""
    import cv2
    import numpy as np
    from PIL import Image

    frames = sorted((work / "dense" / "city" / "frames").glob("*.jpg"))[:12]
    grey = [np.asarray(Image.open(p).convert("L")) for p in frames]
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=128,
        blockSize=5,
        P1=200,
        P2=800,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    t0 = time.perf_counter()
    for a, b in zip(grey[:-1], grey[1:], strict=True):
        pad = np.pad(a, ((0, 0), (128, 0))), np.pad(b, ((0, 0), (128, 0)))
        sgbm.compute(*pad)
        sgbm.compute(*pad)
    per_view = (time.perf_counter() - t0) / (len(grey) - 1)
    return {"seconds_per_view": per_view}


def _orbit_seeds(path: Path, poses, picks) -> Path:
    from .geo.geodesy import GeoPoint, enu_to_geodetic

    origin = GeoPoint(47.6, -122.3, 50.0)
    lines = [
        'city = "aerial"',
        "[origin]",
        f"lat = {origin.lat}",
        f"lon = {origin.lon}",
        f"alt = {origin.alt}",
    ]
    for k in picks:
        lat, lon, alt = (float(v) for v in enu_to_geodetic(poses[k, :3, 3][None], origin)[0])
        lines += ["[[seeds]]", f'name = "f{k}"', f"lat = {lat!r}", f"lon = {lon!r}", f"alt = {alt!r}"]
        lines.append(f'frame = "frame_{k:06d}.jpg"')
    lines += [
        "[[trajectories]]",
        f'from = "f{picks[1]}"',
        f'to = "f{picks[2]}"',
        "frames = 4",
        "height_m = 110.0",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def _case_train(name: str, work: Path) -> dict:
    """Training samples/s of one model at two resolutions, and the data path alone."""
    import shutil

    import numpy as np
    import torch

    from .learn.data import DepthFrames
    from .learn.train import TrainConfig, read_log, train

    data = work / "ds-tiny"
    out = {}
    sizes = ((60, 18), (240, 72)) if name.startswith(("mae", "rgb2")) else ((64, 48), (160, 120))
    out["sizes"] = [f"{w}x{h}" for w, h in sizes]
    for w, h in sizes:
        run = work / f"train-{name}-{w}"
        shutil.rmtree(run, ignore_errors=True)
        cfg = TrainConfig(
            model=name, split="all", width=w, height=h, batch_size=4, max_steps=12, checkpoint_every=12
        )
        train([data], run, cfg, progress=False)
        rates = [r["samples_per_s"] for r in read_log(run)][2:]  # the first steps warm up
        out[f"{w}x{h}"] = float(np.median(rates))
    t0 = time.perf_counter()
    frames = DepthFrames([data], None, sizes[-1], augment=True)
    decode = len(frames) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    n = 0
    for _ in range(20):
        for i in range(0, len(frames) - 3, 4):
            torch.stack([frames[j]["rgb"] for j in range(i, i + 4)])
            n += 4
    out["loader_samples_per_s"] = n / (time.perf_counter() - t0)
    out["decode_frames_per_s"] = decode
    return out


def _case_mae_latency(name: str, work: Path) -> dict:
    """Batch-1 CPU inference time of mae-full (RGB in, depth and semantics out)."""
    import numpy as np
    import torch

    from . import models

    out = {}
    for w, h in ((60, 18), (240, 72)):
        model = models.build("mae-full", {}, (w, h)).eval()
        rgb = torch.rand(1, 3, h, w)
        times = []
        with torch.no_grad():
            for i in range(60):
                t0 = time.perf_counter()
                model.predict({"rgb": rgb})
                if i >= 10:
                    times.append(time.perf_counter() - t0)
        out[f"{w}x{h}"] = 1000 * float(np.median(times))
    return out


def _tileset(name: str, work: Path) -> Path:
    """The round-trip tileset of tests/test_tiles.py (reconstruct/tiles_writer.py) of the `name` city."""
    from .reconstruct.tiles_writer import write_tileset

    out = work / f"tiles-{name}"
    if (out / "tileset.json").exists():
        return out / "tileset.json"
    shutil.rmtree(out, ignore_errors=True)
    return write_tileset(_city(name, work), out)


def _case_tiles(name: str, work: Path) -> dict:
    """build-city --tiles on the round-trip tileset: walk, decode (b3dm, glb, Draco), place in ENU,
    label, write the city."""
    from .executors import Execution
    from .reconstruct.build_city import BuildCityConfig, BuildSources, build_city
    from .reconstruct.tiles import TilesConfig

    tileset = _tileset(name, work)
    config = TilesConfig(center=(47.3769, 8.5417, 408.0), radius_m=5000.0)  # the writer's origin
    t0 = time.perf_counter()
    summary = build_city(
        work / f"tiles-city-{name}",
        BuildSources(tiles=tileset),
        BuildCityConfig(tiles=config),
        overwrite=True,
        execution=Execution(progress=False),
    )
    seconds = time.perf_counter() - t0
    tiles = summary.city.provenance["tileset"]["contents"]
    triangles = summary.city.provenance["tileset"]["triangles"]
    from .reconstruct.tiles import load_tiles

    t0 = time.perf_counter()
    load_tiles(tileset, config, progress=False)
    load_seconds = time.perf_counter() - t0
    return {
        "tiles": tiles,
        "triangles": triangles,
        "seconds": seconds,
        "load_seconds": load_seconds,
        "peak_rss_mb": _peak_rss_mb(),
    }


def _case_bare_tiles(name: str, work: Path) -> dict:
    """The bare library calls on the same files: the glb bytes of each content handed to trimesh and
    its geometries placed by their node matrices (textures decoded), Draco decoded by DracoPy; no
    tree walk, no RTC or tile transforms, no ENU, no checks."""
    import io

    import trimesh

    from .reconstruct.tiles import _b3dm, _glb_chunks, _write_glb, decode_draco

    tileset = _tileset(name, work)
    files = sorted(
        p for p in tileset.parent.rglob("*") if p.suffix in (".b3dm", ".glb") and "coarse" not in p.name
    )
    t0 = time.perf_counter()
    triangles = 0
    for path in files:
        data = path.read_bytes()
        glb = _b3dm(data, path)[0] if path.suffix == ".b3dm" else data
        doc, binary = decode_draco(*_glb_chunks(glb, path), path)
        scene = trimesh.load(
            io.BytesIO(_write_glb(doc, binary)), file_type="glb", force="scene", process=False
        )
        triangles += sum(len(g.faces) for g in scene.dump(concatenate=False))  # node matrices applied
    return {"files": len(files), "triangles": triangles, "seconds": time.perf_counter() - t0}


ES_ORIGIN = (47.3769, 8.5417, 408.0)
ES_FRAMES = 60  # over SEQUENCE_MIN_IMAGES: matched sequentially, as the bare reference is


def _earth_studio_footage(work: Path) -> tuple[Path, Path]:
    """(images, export): an aerial orbit of the tiny city (ES_FRAMES frames) and its export."""
    import math

    from PIL import Image

    from .city import load_city
    from .geo.geodesy import GeoPoint
    from .reconstruct.earth_studio import write_export
    from .render.renderer import CityRenderer, RenderConfig
    from .render.trajectory import orbit_poses

    root = work / "earth-studio"
    images, export = root / "images", root / "export.json"
    if export.exists():
        return images, export
    images.mkdir(parents=True, exist_ok=True)
    poses = orbit_poses(ES_FRAMES, radius_m=160.0, height_m=90.0, arc_deg=120.0)
    with CityRenderer(load_city(_city("tiny", work)), RenderConfig()) as r:
        for k, pose in enumerate(poses):
            Image.fromarray(r.render(pose).rgb).save(images / f"tour_{k:04d}.jpeg", quality=95)
    fov = 2 * math.degrees(math.atan(240 / 420))
    write_export(export, poses, GeoPoint(*ES_ORIGIN), fov)
    return images, export


def _case_earth_studio(name: str, work: Path) -> dict:
    """build-city --images --earth-studio --dense sparse: frames, features, matches, fixed-pose
    triangulation, city."""
    from .reconstruct.build_city import BuildCityConfig, BuildSources, build_city
    from .reconstruct.dense import DenseConfig

    images, export = _earth_studio_footage(work)
    out = work / "earth-studio-city"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    summary = build_city(
        out,
        BuildSources(images=images, earth_studio=export),
        BuildCityConfig(dense=DenseConfig(method="sparse")),
    )
    seconds = time.perf_counter() - t0
    sfm = json.loads((out / "sfm" / "manifest.json").read_text())
    return {"seconds": seconds, "sfm": sfm, "lines": summary.notes, "peak_rss_mb": _peak_rss_mb()}


def _case_bare_earth_studio(name: str, work: Path) -> dict:
    """The bare pycolmap calls build-city makes on the same frames: extract (PINHOLE, fixed), match
    (sequential, overlap 10), triangulate at the given poses."""
    import pycolmap

    from .geo.geodesy import GeoPoint
    from .reconstruct.earth_studio import load_export

    images, export_path = _earth_studio_footage(work)
    export = load_export(export_path)
    poses = export.cam_to_world(GeoPoint(*ES_ORIGIN))
    names = sorted(p.name for p in images.iterdir())
    root = work / "earth-studio-bare"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    db = root / "database.db"
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    i = export.intrinsics()
    reader.camera_params = ",".join(str(v) for v in (i.fx, i.fy, i.cx, i.cy))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 1024
    pycolmap.extract_features(
        db,
        images,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap, pairing.quadratic_overlap = 10, False
    pycolmap.match_sequential(db, pairing_options=pairing, device=pycolmap.Device.cpu)
    from .reconstruct.sfm import reconstruction_at_poses  # pycolmap's own objects, posed

    rec = reconstruction_at_poses(db, {n: poses[k] for k, n in enumerate(names)})
    (root / "tri").mkdir()
    rec = pycolmap.triangulate_points(rec, db, images, root / "tri")
    return {"seconds": time.perf_counter() - t0, "points": rec.num_points3D()}


DEMO_RECIPE = Path(__file__).resolve().parents[1] / "pipelines" / "demo.toml"
DEMO_BUDGET_S = 15 * 60.0
"""issue 15: the demo stays under 15 minutes on a 2-core CPU"""


def _case_demo(name: str, work: Path) -> dict:
    """`make demo`'s recipe from nothing, in its own workdir under `work`: the wall time, the peak
    RSS of this process and its render workers, and the summary's test-split numbers."""
    import shutil

    from .pipeline import run_recipe

    workdir = (work / "demo").resolve()
    shutil.rmtree(workdir, ignore_errors=True)
    t0 = time.perf_counter()
    run_recipe(DEMO_RECIPE, echo=lambda line: print(line, file=sys.stderr), workdir=workdir)
    seconds = time.perf_counter() - t0
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    summary = json.loads((workdir / "reports" / "summary" / "metrics.json").read_text())
    scores = {
        method: {k: m["images"][k] for k in ("abs_rel", "rmse", "delta1")}
        for method, m in summary["methods"].items()
    }
    return {"seconds": seconds, "peak_rss_mb": max(_peak_rss_mb(), children), "scores": scores}


def _run_one(kind: str, name: str, work: Path, cores: int | None = None) -> dict:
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


GROUPS = ("render", "tiling", "other", "dense", "sfm", "tiles", "variety", "demo")


def run_all(work: Path, only: str | None = None) -> list[dict]:
    """Every benchmark (or one group of them), each row stamped with its group, machine and date."""
    rows = []
    if only in (None, "render"):
        rows += [{**r, "group": "render"} for r in _render_rows(work)]
    if only in (None, "tiling"):
        rows += [{**r, "group": "tiling"} for r in _tiling_rows(work)]
    if only in (None, "other"):
        rows += [{**r, "group": "other"} for r in _other_rows(work)]
    if only in (None, "dense"):
        rows += [{**r, "group": "dense"} for r in _dense_rows(work)]
    if only in (None, "sfm"):
        from . import bench_sfm

        rows += [{**r, "group": "sfm"} for r in bench_sfm.rows(work, _run_one)]
    if only in (None, "tiles"):
        rows += [{**r, "group": "tiles"} for r in _tiles_rows(work)]
    if only in (None, "variety"):
        rows += [{**r, "group": "variety"} for r in _variety_rows(work)]
    if only in (None, "demo"):
        rows += [{**r, "group": "demo"} for r in _demo_rows(work)]
    stamp = {"machine": machine(), "date": dt.date.today().isoformat()}
    return [{**r, **stamp} for r in rows]


RENDER_ROUNDS = 3


def _median_run(runs: list[dict]) -> dict:
    """The run with the median frames/s (all its figures from that one run)."""
    return sorted(runs, key=lambda r: r["fps"])[len(runs) // 2]


def _render_rows(work: Path) -> list[dict]:
    rows = []
    for name in RENDER_CASES:
        # on one core (pinned, llvmpipe on one thread): the pipeline against the bare render loop;
        # pipeline first also builds the city; then RENDER_ROUNDS rounds of the bare loops and the
        # pipeline, each figure the median run of its rounds (one run apart from the others swung
        # by 30% on this shared machine)
        _run_one("pipeline", name, work, cores=1)
        runs: dict[str, list[dict]] = {"bare-renderer": [], "bare": [], "bare-rgbd": [], "pipeline": []}
        for _ in range(RENDER_ROUNDS):
            for kind, got in runs.items():
                if kind == "bare-rgbd":
                    got.append(_run_one("bare", f"{name}:rgbd", work, cores=1))
                else:
                    got.append(_run_one(kind, name, work, cores=1))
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
        f = _run_one("frame-cost", name, work, cores=1)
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
    _run_one("pipeline", "scale:1", work, cores=1)  # builds the city
    # N workers on N cores (pinned; each worker's llvmpipe on one thread)
    curve = {n: _run_one("pipeline", f"scale:{n}", work, cores=n) for n in range(1, cores + 1)}
    loop = _run_one("bare-renderer", "scale", work, cores=1)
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


def _variety_rows(work: Path) -> list[dict]:
    rows = []
    for style in STYLES:
        _run_one("look", style, work, cores=1)  # builds the city; then it runs warm
        varied = _run_one("look", style, work, cores=1)
        cost = _run_one("look-cost", style, work, cores=1)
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


def _demo_rows(work: Path) -> list[dict]:
    demo = _run_one("demo", "demo", work)
    minutes, secs = divmod(demo["seconds"], 60)
    s = demo["scores"]

    def pair(method: str) -> str:
        return f"{s[method]['abs_rel']:.3f} / {s[method]['rmse']:.1f} m"

    return [
        {
            "what": "make demo from nothing (pipelines/demo.toml in a fresh workdir: four 2.4 km varied "
            "cities, renders, cnn, cgan and mae-full trained, evaluated; all cores)",
            "figure": f"{int(minutes)} min {secs:.0f} s, peak RSS {demo['peak_rss_mb']:.0f} MB; test split "
            f"abs_rel / rmse: cnn {pair('cnn: cnn (cnn)')}, cgan {pair('cgan: cgan (cgan)')}, "
            f"mae-full {pair('mae-full: mae-full (mae-full)')}",
            "reference": f"the budget, 15 min on a 2-core CPU; no-training baselines: per-pixel median "
            f"{pair('cnn: pixel-median')} (128x96), {pair('mae-full: pixel-median')} (60x18); "
            f"median {pair('cnn: median')}",
            "ratio": demo["seconds"] / DEMO_BUDGET_S,
            "target": "<= 1 (wall time / 15 min)",
            "pipeline": demo,
            "bare": {},
        }
    ]


def _tiling_rows(work: Path) -> list[dict]:
    rows = []
    for k in TILING_SUBDIVISIONS:
        plain = _run_one("tiling", f"{k}:0", work)
        tiled = _run_one("tiling", f"{k}:500", work)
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


def _other_rows(work: Path) -> list[dict]:
    rows = []
    cost = _run_one("depth-cost", "full", work)
    rows.append(
        {
            "what": f"precise depth, full city ({cost['triangles']} triangles, {cost['frames']} frames): "
            "RGB pass + precise depth pass",
            "figure": f"{cost['plain_ms'] + cost['depth_pass_ms']:.1f} ms/frame "
            f"(depth pass {cost['depth_pass_ms']:.1f} ms)",
            "reference": f"plain pyrender RGB+depth pass {cost['plain_ms']:.1f} ms/frame",
            "ratio": 1.0 + cost["added"],
            "target": "<= 1.5 (precise depth adds at most 50%)",
            "pipeline": cost,
            "bare": {},
        }
    )
    from . import models

    for model in models.names():
        t = _run_one("train", model, work)
        rows.append(
            {
                "what": f"train {model} on CPU, batch 4 (samples/s at {t['sizes'][0]} and {t['sizes'][1]})",
                "figure": f"{t[t['sizes'][0]]:.1f} / {t[t['sizes'][1]]:.1f} samples/s",
                "reference": f"data path alone: {t['loader_samples_per_s']:.0f} samples/s batching "
                "from memory "
                f"(decode + resize once: {t['decode_frames_per_s']:.0f} frames/s)",
                "ratio": t[t["sizes"][1]] / t["loader_samples_per_s"],
                "target": "well under 1: the loader does not limit training",
                "pipeline": t,
                "bare": {},
            }
        )
    lat = _run_one("mae-latency", "-", work)
    rows.append(
        {
            "what": "mae-full inference, batch 1, CPU (RGB in; depth and semantics out)",
            "figure": f"{lat['60x18']:.2f} ms at 60x18, {lat['240x72']:.2f} ms at 240x72",
            "reference": "the target: 5 ms per frame at 60x18 (the paper: 40 ms on a GPU of its time)",
            "ratio": lat["60x18"] / 5.0,
            "target": "<= 1 (under 5 ms at 60x18)",
            "pipeline": lat,
            "bare": {},
        }
    )
    build = _run_one("build", "tiny", work)
    bare_sfm = _run_one("bare-sfm", "tiny", work)
    st = build["sfm_seconds"]
    rows.append(
        {
            "what": f"build-city, {build['frames']}-frame rendered video ({build['registered']} registered)",
            "figure": f"{build['seconds']:.1f} s total, {build['seconds'] / build['frames']:.2f} s/frame "
            f"(SfM: extract "
            f"{st['extract']:.1f} s, match {st['match']:.1f} s, map {st['map']:.1f} s; the rest: frames, "
            f"align, undistortion, the stereo check (no pair: sparse route), Poisson mesh, labels, city)",
            "reference": f"bare pycolmap extract {bare_sfm['extract']:.1f} s + "
            f"match {bare_sfm['match']:.1f} s + "
            f"map {bare_sfm['map']:.1f} s = {bare_sfm['seconds']:.1f} s",
            "ratio": build["seconds"] / bare_sfm["seconds"],
            "target": "none set (overhead: time of build-city / time of the bare pycolmap calls)",
            "pipeline": build,
            "bare": bare_sfm,
        }
    )
    return rows


def _dense_motion_rows(d: dict, scene: str) -> list[dict]:
    """The rows of one dense closed loop: depth maps per view against the 3 s target, and the built
    city against the truth and the frames."""
    per_view = (
        float(d["dense"].split("(depth ")[1].split(" s")[0]) / d["frames"] if "(depth " in d["dense"] else 0.0
    )
    return [
        {
            "what": f"build-city dense, {d['frames']}-frame {scene}: plane-sweep depth maps, one core",
            "figure": f"{per_view:.2f} s/view, build-city {d['seconds']:.0f} s, "
            f"peak RSS {d['peak_rss_mb']:.0f} MB",
            "reference": "the target: 3 s per 640x480 view",
            "ratio": per_view / 3.0,
            "target": "<= 1",
            "pipeline": d,
            "bare": {},
        },
        {
            "what": f"{scene}: built city at the source cameras vs the true city (every 3rd frame)",
            "figure": f"coverage {d['coverage']:.3f} (min {d['coverage_min']:.3f}), median rel. error "
            f"{d['median_rel']:.4f}, within 5% {d['within5']:.3f}, texture {d['psnr_db']:.1f} dB",
            "reference": "targets: coverage 0.90, median 2%, within 5% 0.90, 24 dB",
            "ratio": d["within5"] / 0.90,
            "target": ">= 1 (each figure at its target)",
            "pipeline": d,
            "bare": {},
        },
    ]


def _dense_rows(work: Path) -> list[dict]:
    forward = _run_one("dense", "forward", work)
    rows = _dense_motion_rows(
        forward, "forward drone flight (garden city, 60 m up, 35 deg down, 5 m a frame)"
    )
    street = _run_one("dense", "street", work)
    rows += _dense_motion_rows(street, "street drive (highrise city, 2 m up, looking ahead, 2 m a frame)")
    d = _run_one("dense", "aerial", work)
    bare = _run_one("bare-sgbm", "aerial", work)
    per_view = (
        float(d["dense"].split("(depth ")[1].split(" s")[0]) / d["frames"] if "(depth " in d["dense"] else 0.0
    )
    return rows + [
        {
            "what": f"build-city dense, {d['frames']}-frame aerial orbit (garden city, 130 m up, H.264): "
            "depth maps per view",
            "figure": f"{per_view:.2f} s/view ({d['dense']})",
            "reference": f"bare OpenCV SGBM, 2 pairs per view: {bare['seconds_per_view']:.2f} s/view",
            "ratio": per_view / bare["seconds_per_view"],
            "target": "<= 3 s per 640x480 view",
            "pipeline": d,
            "bare": bare,
        },
        {
            "what": f"build-city dense, {d['frames']} frames end to end (frames, SfM, dense, texture, city)",
            "figure": f"{d['seconds']:.0f} s, peak RSS {d['peak_rss_mb']:.0f} MB",
            "reference": "the target: 600 s for 60 frames",
            "ratio": d["seconds"] / 600.0,
            "target": "<= 1 (under 10 minutes); peak memory <= 4 GB for 100 views",
            "pipeline": d,
            "bare": {},
        },
        {
            "what": "built city at the source cameras vs the true city (every 3rd frame)",
            "figure": f"coverage {d['coverage']:.3f} (min {d['coverage_min']:.3f}), median rel. error "
            f"{d['median_rel'] * 100:.2f}%, within 5% {d['within5']:.3f}, depth where the truth is sky "
            f"{d['spurious'] * 100:.1f}% of pixels, texture PSNR {d['psnr_db']:.1f} dB",
            "reference": "targets: coverage 0.90, median 2%, within 5% 0.90, PSNR 24 dB",
            "ratio": d["coverage"] / 0.90,
            "target": ">= 1 (coverage); see the figure for the others",
            "pipeline": d,
            "bare": {},
        },
    ]


def _tiles_rows(work: Path) -> list[dict]:
    rows = []
    for name in ("tiny", "full"):
        t = _run_one("tiles", name, work)
        bare = _run_one("bare-tiles", name, work)
        rows.append(
            {
                "what": f"build-city --tiles, round-trip tileset of the {name} city ({t['tiles']} contents, "
                f"{t['triangles']} triangles, 2 of 4 Draco)",
                "figure": f"{t['tiles'] / t['load_seconds']:.1f} tiles/s, "
                f"{t['triangles'] / t['load_seconds'] / 1e3:.0f}k triangles/s loaded into ENU; "
                f"{t['seconds']:.1f} s to a city (with labels), peak RSS {t['peak_rss_mb']:.0f} MB",
                "reference": f"bare trimesh (+DracoPy) on the same content: {bare['seconds']:.2f} s",
                "ratio": t["load_seconds"] / bare["seconds"],
                "target": "close to 1: the walk, RTC, transforms and ENU in float64 cost little",
                "pipeline": t,
                "bare": bare,
            }
        )
    es = _run_one("earth-studio", "tiny", work)
    bare = _run_one("bare-earth-studio", "tiny", work)
    rows.append(
        {
            "what": f"build-city --images --earth-studio --dense sparse, {ES_FRAMES}-frame aerial orbit of "
            "the tiny city (frames, SIFT, sequential matching, fixed-pose triangulation, city)",
            "figure": f"{es['seconds']:.1f} s, {es['sfm']['points']} points at "
            f"{es['sfm']['mean_reprojection_error_px']:.2f} px, peak RSS {es['peak_rss_mb']:.0f} MB",
            "reference": f"the bare pycolmap calls (extract, match, triangulate): {bare['seconds']:.1f} s, "
            f"{bare['points']} points",
            "ratio": es["seconds"] / bare["seconds"],
            "target": "close to 1 (the sparse mesh, labels and city files on top)",
            "pipeline": es,
            "bare": bare,
        }
    )
    return rows


def merge_rows(new: list[dict], out_json: Path) -> list[dict]:
    """The new rows, with the rows of other groups kept from an earlier bench.json (--only)."""
    groups = {r["group"] for r in new}
    old = json.loads(out_json.read_text())["results"] if out_json.exists() else []
    kept = [r for r in old if r.get("group") not in groups and "machine" in r]
    merged = kept + new
    return sorted(merged, key=lambda r: GROUPS.index(r["group"]) if r.get("group") in GROUPS else 99)


def write_reports(rows: list[dict], out_md: Path, out_json: Path) -> None:
    date = dt.date.today().isoformat()
    who = machine()
    gl = next((r["bare"]["opengl"] for r in rows if "opengl" in r.get("bare", {})), {})
    data = {"date": date, "machine": who, "opengl": gl, "results": rows}
    out_json.write_text(json.dumps(data, indent=2) + "\n")
    lines = [
        "# Benchmarks",
        "",
        "Written by `make bench` (farsight_data/bench.py); rerun it to refresh. Ratios compare the pipeline",
        "with a bare reference measured in the same run, on the same machine: these machines are shared",
        "and noisy, so the ratio is the figure, not the absolute rate.",
        "",
        f"Machine: {who}; OpenGL: {gl.get('renderer', '?')} via {gl.get('platform', '?')}; date {date}.",
        "",
        "| what | machine | date | figure | reference | ratio |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        ratio = f"{r['ratio']:.3g}"
        if "target" in r:
            ratio += f" (target {r['target']})"
        elif "ratio_with_setup" in r:
            ratio += f" ({r['ratio_with_setup']:.2f} vs. loop + setup)"
        lines.append(
            f"| {r['what']} | {r['machine']} | {r['date']} | {r['figure']} | {r['reference']} | {ratio} |"
        )
    lines += [
        "",
        "- *render-trajectory on one core*: the process pinned to one core (sched_setaffinity) and",
        "  llvmpipe to one raster thread (LP_NUM_THREADS=1). Figure: `render_trajectories` end to end",
        "  (city load, scene upload, ground ray casts, the render pass, PNG/EXR encoding on a worker",
        "  thread, tar writing, sha256, progress records). Reference: the bare render loop, our",
        "  renderer's passes (on EGL one pass: RGB with its depth pre-pass, precise depth and labels in",
        "  a second render target; on OSMesa RGB, precise depth and labels apart) over the same poses;",
        "  ratio = pipeline frames/s / loop frames/s (1.0 = no overhead), each the median of 3 rounds",
        "  of the four run in turn. pyrender's two plain passes (RGB+24-bit depth, labels) and its",
        "  RGB+depth pass alone (what a user scripting pyrender for RGB-D runs) are shown too.",
        "  The pipeline's frames' part (RenderSummary.frames_seconds: renderer start and scene upload,",
        "  frames, encoding, shards written; the set-up before it, mostly importing trimesh and",
        "  loading the mesh, apart) is its per-frame rate, the figure a long run tends to.",
        "- *scaling curve*: `--workers N` processes, unpinned, on the full city; ratio = speed-up at the",
        "  machine's core count.",
        "- *a frame of render-trajectory*: a shard renderer's work per frame (RGB with the depth",
        "  pre-pass, precise depth + labels, encoding, tar entry, sha256) against pyrender's two plain",
        "  passes, interleaved frame by frame in one pinned process: the per-core rate at steady",
        "  state, which this machine's load cannot tilt; ratio = pyrender's ms / ours.",
        "- *a frame with a look*: render, look and encoding against render and encoding at the same",
        "  pose (each with its own sun), interleaved frame by frame; ratio = without / with.",
        "- *precise depth*: (RGB pass + precise depth pass) time / plain RGB+depth pass time, interleaved",
        "  per frame.",
        "- *huge mesh*: the full city with every triangle subdivided (textures kept), rendered from",
        "  street-level poses; ratio = untiled ms/frame / tiled ms/frame. Peak RSS includes the",
        "  subdivision itself.",
        "- *build-city dense*: the filmed aerial orbit of tests/test_dense.py with 60 frames over 150",
        "  degrees (garden city, 800 m, 220 m out, 130 m up, H.264), `--workers 1` so the per-view",
        "  figure is one core's; depth against the true city at the true cameras (every 3rd), colour",
        "  against the frames at the cameras as registered. Reference for the per-view cost: OpenCV",
        "  SGBM alone on two padded 640x480 pairs (the floor: no warps, no I/O, no normals). The",
        "  forward flight and the street drive (highrise city, 800 m; its first trajectory at 2 m, a",
        "  frame every 2 m, looking ahead) are filmed the same way (`bench._dense_poses`).",
        "- *make demo from nothing*: `farsight run pipelines/demo.toml` with its workdir under `.bench`,",
        "  removed first; ratio = wall time / the 15-minute budget. Peak RSS: the largest of the run's",
        "  process and its render workers.",
        "- *SfM mapping* (group sfm, farsight_data/bench_sfm.py): a flight along a circle of 800 m",
        "  radius over the garden city (2.4 km), 120 m up, pitched 40 degrees down, a frame every 5 m",
        "  (100 frames an eighth of the circle, 1000 nearly all), 320x240; the database (features and",
        "  sequential matches) built once per length, each route mapping from a copy of it in its own",
        "  process: one global mapper, one incremental mapper (up to 300 frames), and build-city's",
        "  chunked route (50 frames a chunk, overlap 10; merge and global bundle adjustment included) at",
        "  1 worker pinned to 1 core and 2 workers pinned to 2 (each chunk's mapper on one thread), so 2",
        "  against 1 is its scaling; one mapper has every core. Centres: median distance to the true",
        "  cameras after the best similarity, as a share of the circuit's extent. Peak RSS: the largest",
        "  of the process and its workers.",
        "- `python -m farsight_data.bench --only GROUP` (render, tiling, other, dense, sfm, tiles,",
        "  variety, demo) reruns one group and keeps the",
        "  other rows (with their own machine and date).",
        "",
    ]
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", nargs=2, metavar=("KIND", "CASE"), help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, default=Path(".bench"))
    parser.add_argument("--out-md", type=Path, default=Path("docs/benchmarks.md"))
    parser.add_argument("--out-json", type=Path, default=Path("bench.json"))
    parser.add_argument("--only", choices=GROUPS, help="Run one group; keep the other rows of bench.json.")
    parser.add_argument("--cores", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if args.cores:
        # before OpenGL is loaded: llvmpipe sizes its thread pool when it starts
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: args.cores]))
        os.environ["LP_NUM_THREADS"] = str(args.cores)
    if args.one:
        kind, name = args.one
        cases = {
            "pipeline": _case_pipeline,
            "look": _case_look,
            "bare-renderer": _case_bare_renderer,
            "tiling": _case_tiling,
            "bare": _case_bare,
            "depth-cost": _case_depth_cost,
            "frame-cost": _case_frame_cost,
            "look-cost": _case_look_cost,
            "build": _case_build,
            "bare-sfm": _case_bare_sfm,
            "dense": _case_dense,
            "bare-sgbm": _case_bare_sgbm,
            "train": _case_train,
            "mae-latency": _case_mae_latency,
            "tiles": _case_tiles,
            "earth-studio": _case_earth_studio,
            "bare-earth-studio": _case_bare_earth_studio,
            "bare-tiles": _case_bare_tiles,
            "demo": _case_demo,
        }
        from . import bench_sfm

        cases |= {"sfm-footage": bench_sfm.case_footage, "sfm-map": bench_sfm.case_map}
        result = cases[kind](name, args.work)
        print(json.dumps(result))
        return
    args.work.mkdir(parents=True, exist_ok=True)
    rows = merge_rows(run_all(args.work, args.only), args.out_json)
    write_reports(rows, args.out_md, args.out_json)
    for r in rows:
        print(f"{r['what']}: {r['figure']}; {r['reference']}; ratio {r['ratio']:.2f}")
    print(f"wrote {args.out_md} and {args.out_json}")


if __name__ == "__main__":
    main()
