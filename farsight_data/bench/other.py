"""Benchmark group other: the precise depth pass's cost, training and inference throughput of
every registered model, and build-city's sparse route on a rendered video against the bare
pycolmap calls."""

from __future__ import annotations

import json
import time
from pathlib import Path

from .common import case, group, interleaved, peak_rss_mb, run_one


@case("depth-cost")
def _case_depth_cost(name: str, work: Path) -> dict:
    """Cost of the precise depth: RGB pass + precise depth pass vs. pyrender's plain RGB+depth pass,
    per frame, interleaved (each moves the camera itself: microseconds)."""

    def plain(renderer, pose, _i):
        renderer.set_camera(pose)
        renderer.plain_pass()

    def precise(renderer, pose, _i):
        renderer.eye_depth_pass(renderer.set_camera(pose))

    plain_ms, depth_ms, n, triangles = interleaved(work / f"city-{name}", plain, precise)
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

    from ..city import load_city
    from ..geo.geodesy import GeoPoint, enu_to_geodetic
    from ..reconstruct.frames import encode_video
    from ..render.camera import look_pose
    from ..render.renderer import CityRenderer, RenderConfig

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


@case("build")
def _case_build(name: str, work: Path) -> dict:
    """build-city on the 60-frame video (frames, SfM, align, mesh, city), per stage."""
    import shutil

    from ..reconstruct.build_city import BuildCityConfig, BuildSources, build_city
    from ..reconstruct.dense import DenseConfig
    from ..reconstruct.frames import FramesConfig
    from ..reconstruct.sfm import SfmConfig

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
        "peak_rss_mb": peak_rss_mb(),
    }


@case("bare-sfm")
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


@case("train")
def _case_train(name: str, work: Path) -> dict:
    """Training samples/s of one model at two resolutions, and the data path alone."""
    import shutil

    import numpy as np
    import torch

    from ..learn.data import DepthFrames
    from ..learn.train import TrainConfig, read_log, train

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


@case("mae-latency")
def _case_mae_latency(name: str, work: Path) -> dict:
    """Batch-1 CPU inference time of mae-full (RGB in, depth and semantics out)."""
    import numpy as np
    import torch

    from .. import models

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


@group("other")
def _other_rows(work: Path) -> list[dict]:
    rows = []
    cost = run_one("depth-cost", "full", work)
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
    from .. import models

    for model in models.names():
        t = run_one("train", model, work)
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
    lat = run_one("mae-latency", "-", work)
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
    build = run_one("build", "tiny", work)
    bare_sfm = run_one("bare-sfm", "tiny", work)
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
