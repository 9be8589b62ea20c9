"""Benchmark group dense: build-city's dense route on closed loops the bench films itself (an
aerial orbit, a forward drone flight, a street drive): depth-map time per view, end to end time
and memory, and the built city against the true one and against the frames."""

from __future__ import annotations

import json
import time
from pathlib import Path

from .common import case, group, peak_rss_mb, run_one
from .tiles import ES_ORIGIN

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

    from ..render.camera import look_pose
    from ..render.trajectory import orbit_poses

    if motion == "street":
        from ..city import TrajectorySpec, load_city
        from ..render.renderer import load_city_meshes
        from ..render.trajectory import GroundProbe, trajectory_poses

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


def _timed_build(out: Path, sources, config) -> tuple[object, float, float]:
    """(build_city's summary, its seconds, its peak resident MB) with one worker: what
    _build_alone runs in its process. The peak is this process's, or that of a process the build
    started, whichever is larger."""
    import resource

    from ..reconstruct.build_city import Execution, build_city

    t0 = time.perf_counter()
    summary = build_city(out, sources, config, execution=Execution(workers=1))
    seconds = time.perf_counter() - t0
    usage = (resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return summary, seconds, max(usage) / 1024.0


def _build_alone(out: Path, sources, config) -> tuple[object, float, float]:
    """(summary, seconds, peak resident MB) of build_city with one worker in a fresh process, as
    `farsight build-city` runs: its peak is the build's own, not the filming's (the true city, its
    renderer and the true depth maps this process holds: the Earth Studio approach's build peaked
    at 4223 MB in this process on 2026-12-22, at 3617 MB alone on 2026-12-24). The seconds are the
    build's, without the process's start."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(_timed_build, out, sources, config).result()


def _built_city_figures(
    city_dir: Path, summary, seconds: float, build_peak_mb: float, frames: int, agreement, psnr
) -> dict:
    """The figures a dense closed-loop case reports: build time, the summary's lines, the mesh
    stage's dense record, depth agreement with the truth, texture PSNR, peak memory (the build's
    own, _build_alone; and this process's, which filmed and checked the city: its renders of the
    true and the built city)."""
    import numpy as np

    mesh_stage = json.loads((city_dir / "mesh_work" / "stage.json").read_text())
    return {
        "seconds": seconds,
        "frames": frames,
        "lines": summary.notes,
        "dense": next((line for line in summary.notes if line.startswith("dense:")), ""),
        "dense_figures": mesh_stage.get("dense"),
        "coverage": float(agreement.coverage.mean()),
        "coverage_min": float(agreement.coverage.min()),
        "median_rel": agreement.median_rel,
        "within5": agreement.within5,
        "spurious": agreement.spurious,
        "psnr_db": float(np.mean(psnr)),
        "psnr_min_db": float(np.min(psnr)),
        "peak_rss_mb": build_peak_mb,
        "peak_rss_with_checks_mb": peak_rss_mb(),
    }


@case("dense")
def _case_dense(name: str, work: Path) -> dict:
    """build-city, dense route, on a filmed closed loop (`name`: aerial orbit, forward flight or
    street drive, _dense_poses): stage times, peak memory, and the built city's depth and colour
    against the truth."""
    import shutil

    from ..city import load_city
    from ..reconstruct.build_city import BuildCityConfig, BuildSources
    from ..reconstruct.frames import FramesConfig, encode_video
    from ..reconstruct.quality import depth_agreement, source_frame_psnr
    from ..reconstruct.sfm import SfmConfig
    from ..render.procedural import ProceduralCityConfig, generate_city
    from ..render.renderer import CityRenderer, RenderConfig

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
    summary, seconds, build_peak_mb = _build_alone(root / "city", BuildSources(seeds, video=video), config)
    city = load_city(root / "city")
    with CityRenderer(city, RenderConfig()) as r:
        built = [r.render(poses[k]).depth_m for k in range(0, DENSE_FRAMES, 3)]
    agreement = depth_agreement([frames[k].depth_m for k in range(0, DENSE_FRAMES, 3)], built)
    psnr = source_frame_psnr(city, every=3)
    return _built_city_figures(root / "city", summary, seconds, build_peak_mb, DENSE_FRAMES, agreement, psnr)


ES_APPROACH_FRAMES = 61
"""the Earth Studio-like approach: as many frames as the real export issue 28 was measured on"""
ES_APPROACH_SIZE = (1920, 1080)
ES_APPROACH_FOV_DEG = 35.0
"""vertical field of view of the approach's export (Earth Studio's default lens is close)"""
ES_APPROACH_FAR_M = 5000.0
"""the frames see the whole city to its far edge, as Earth Studio's do (and the truth's depth)"""


def earth_studio_approach_poses(n: int):
    """(n, 4, 4) cameras of an Earth Studio-style tour of a 1.6 km city centred on the origin: it
    starts 1.5 km out at 400 m, descends to 200 m as it approaches, and flies past the centre 300 m
    to its side, always looking at the centre (so the view turns by about 150 degrees near the end,
    the way a tour's camera follows its target)."""
    import numpy as np

    from ..render.camera import look_pose

    out = []
    for t in np.linspace(0.0, 1.0, n):
        centre = np.array([-1500.0 + 1700.0 * t, -300.0, 400.0 - 200.0 * t])
        look = np.array([0.0, 0.0, 20.0]) - centre
        yaw = float(np.arctan2(look[1], look[0]))
        pitch = float(np.arctan2(look[2], np.linalg.norm(look[:2])))
        out.append(look_pose(centre, yaw, pitch))
    return np.array(out)


@case("dense-earth-studio")
def _case_dense_earth_studio(name: str, work: Path) -> dict:
    """build-city --images --earth-studio (dense route) on an Earth Studio-style approach and fly-by
    of the highrise city (earth_studio_approach_poses), ES_APPROACH_FRAMES JPEG frames at
    1920x1080 and the export `earth_studio.write_export` writes for them: end to end time, peak
    memory, the built city against the true one and against the frames at the export's cameras."""
    import math
    import shutil

    import numpy as np
    from PIL import Image

    from ..city import load_city
    from ..geo.geodesy import GeoPoint
    from ..reconstruct.build_city import BuildCityConfig, BuildSources
    from ..reconstruct.earth_studio import write_export
    from ..reconstruct.quality import depth_agreement, source_frame_psnr
    from ..render.camera import Intrinsics, PosedCamera
    from ..render.procedural import ProceduralCityConfig, generate_city
    from ..render.renderer import CityRenderer, RenderConfig

    root = work / "dense-earth-studio"
    shutil.rmtree(root, ignore_errors=True)
    (root / "images").mkdir(parents=True)
    generate_city(ProceduralCityConfig(style="highrise", size_m=1600.0, seed=3, frames=4), root / "truth")
    truth = load_city(root / "truth")
    w, h = ES_APPROACH_SIZE
    f = (h / 2) / math.tan(math.radians(ES_APPROACH_FOV_DEG) / 2)
    render = RenderConfig(Intrinsics(w, h, f, f, w / 2, h / 2), far_m=ES_APPROACH_FAR_M)
    poses = earth_studio_approach_poses(ES_APPROACH_FRAMES)
    checked = range(0, ES_APPROACH_FRAMES, 3)
    true_depths = []
    with CityRenderer(truth, render) as r:
        for k, pose in enumerate(poses):
            frame = r.render(pose)
            Image.fromarray(frame.rgb).save(root / "images" / f"tour_{k:04d}.jpeg", quality=95)
            if k in checked:
                true_depths.append(frame.depth_m.copy())
    tracks = {s: np.asarray(truth.seeds[s].world) for s in sorted(truth.seeds)[:2]}
    cameras = [PosedCamera.from_cam_to_world(render.intrinsics, p) for p in poses]
    export = write_export(root / "export.json", cameras, GeoPoint(*ES_ORIGIN), track_points=tracks)
    sources = BuildSources(images=root / "images", earth_studio=export)
    summary, seconds, build_peak_mb = _build_alone(root / "city", sources, BuildCityConfig())
    city = load_city(root / "city")
    with CityRenderer(city, render) as r:
        built = [r.render(poses[k]).depth_m for k in checked]
    agreement = depth_agreement(true_depths, built)
    psnr = source_frame_psnr(city, every=3)
    return _built_city_figures(
        root / "city", summary, seconds, build_peak_mb, ES_APPROACH_FRAMES, agreement, psnr
    )


@case("bare-sgbm")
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
    from ..geo.geodesy import GeoPoint, enu_to_geodetic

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


def _dense_motion_rows(d: dict, scene: str) -> list[dict]:
    """The rows of one dense closed loop: depth maps per view against the 3 s target, and the built
    city against the truth and the frames."""
    per_view = d["dense_figures"]["seconds"]["depth"] / d["frames"] if d.get("dense_figures") else 0.0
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


@group("dense")
def _dense_rows(work: Path) -> list[dict]:
    forward = run_one("dense", "forward", work)
    rows = _dense_motion_rows(
        forward, "forward drone flight (garden city, 60 m up, 35 deg down, 5 m a frame)"
    )
    street = run_one("dense", "street", work)
    rows += _dense_motion_rows(street, "street drive (highrise city, 2 m up, looking ahead, 2 m a frame)")
    d = run_one("dense", "aerial", work)
    bare = run_one("bare-sgbm", "aerial", work)
    per_view = d["dense_figures"]["seconds"]["depth"] / d["frames"] if d.get("dense_figures") else 0.0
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


@group("dense-earth-studio")
def _dense_earth_studio_rows(work: Path) -> list[dict]:
    d = run_one("dense-earth-studio", "highrise", work)
    w, h = ES_APPROACH_SIZE
    scene = (
        f"Earth Studio-style approach and fly-by ({d['frames']} frames, {w}x{h}, highrise city 1.6 km, "
        "from 1.5 km out at 400 m down to 200 m)"
    )
    return [
        {
            "what": f"build-city --images --earth-studio, {scene}, end to end (frames, SIFT, fixed-pose "
            "triangulation, plane-sweep depth maps, texture, city), one worker",
            "figure": f"{d['seconds']:.0f} s, peak RSS {d['peak_rss_mb']:.0f} MB ({d['dense']})",
            "reference": "the target: 61 frames at 1920x1080 in 15 minutes",
            "ratio": d["seconds"] / 900.0,
            "target": "<= 1",
            "pipeline": d,
            "bare": {},
        },
        {
            "what": "Earth Studio-style approach: built city at the export's cameras vs the true city (every "
            "3rd frame, true depth to 5 km)",
            "figure": f"coverage {d['coverage']:.3f} (min {d['coverage_min']:.3f}), median rel. error "
            f"{d['median_rel'] * 100:.2f}%, within 5% {d['within5']:.3f}, depth where the truth is sky "
            f"{d['spurious'] * 100:.1f}% of pixels, texture {d['psnr_db']:.1f} dB "
            f"(min {d['psnr_min_db']:.1f})",
            "reference": "targets: coverage 0.90, median 2%, within 5% 0.90, 24 dB",
            "ratio": d["coverage"] / 0.90,
            "target": ">= 1 (coverage); see the figure for the others",
            "pipeline": d,
            "bare": {},
        },
    ]
