"""`make bench`, group sfm: chunked structure from motion against one mapper, on fly-overs the
bench films itself.

The footage: a flight along a circle of 800 m radius over the garden city (2.4 km), 120 m up,
pitched 40 degrees down, looking along the flight, a frame every STEP_M metres, at 320x240 (SIFT
and matching at 640x480 would take the 1000-frame case past an hour here). The database (features
and sequential matches, linear in the frames) is built once per length; every route then maps
from a copy of it in its own process, so the rows compare the mapping routes alone: one mapper
over every frame (global, and incremental up to INCREMENTAL_UP_TO frames), and build-city's
chunked route (`run_sfm` with chunk_frames; merge and global bundle adjustment included) at 1 and
2 workers.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from .common import case, group, run_one

SFM_LENGTHS = (100, 300, 1000)
INCREMENTAL_UP_TO = 300
"""the incremental mapper is measured up to this many frames (it grows worse than linearly)"""
CHUNK_FRAMES, CHUNK_OVERLAP = 50, 10
STEP_M, HEIGHT_M, PITCH_DEG, CIRCUIT_RADIUS_M = 5.0, 120.0, -40.0, 800.0
SIZE = (320, 240)
CORES = {"chunked:1": 1, "chunked:2": 2}
"""cores each route is pinned to (the others: unpinned)"""
FOCAL_PX = 220.0


def _circuit(n: int) -> list[np.ndarray]:
    """n cameras STEP_M metres apart along a circle of CIRCUIT_RADIUS_M, each looking along it: 100
    frames are an eighth of the circle, 1000 nearly all of it. (A tighter circle, turning 3.6
    degrees a frame, was mostly rotation: one mapper's centres came out 27% of the extent off.)"""
    from ..render.camera import look_pose

    poses = []
    for k in range(n):
        a = k * STEP_M / CIRCUIT_RADIUS_M
        position = np.array([CIRCUIT_RADIUS_M * np.cos(a), CIRCUIT_RADIUS_M * np.sin(a), HEIGHT_M])
        poses.append(look_pose(position, a + np.pi / 2, np.radians(PITCH_DEG)))
    return poses


def _footage_dir(work: Path, n: int) -> Path:
    return work / "sfm" / f"circuit{n}"


def _config(**fields):
    from ..reconstruct.sfm import SfmConfig

    return SfmConfig(**fields)


def _film(work: Path, n: int) -> tuple[Path, list[str]]:
    """The circuit of `n` frames filmed once under work/sfm/circuitN/images: (its folder, names)."""
    from PIL import Image

    from ..city import load_city
    from ..render.camera import Intrinsics
    from ..render.procedural import ProceduralCityConfig, generate_city
    from ..render.renderer import CityRenderer, RenderConfig

    root = _footage_dir(work, n)
    truth = work / "sfm" / "garden2400"
    if not (truth / "city.json").exists():
        generate_city(ProceduralCityConfig(style="garden", size_m=2400.0, seed=5, frames=4), truth)
    images = root / "images"
    poses = _circuit(n)
    if not (root / "poses.npy").exists():
        shutil.rmtree(root, ignore_errors=True)
        images.mkdir(parents=True)
        K = Intrinsics(*SIZE, FOCAL_PX, FOCAL_PX, SIZE[0] / 2, SIZE[1] / 2)
        with CityRenderer(load_city(truth), RenderConfig(K)) as r:
            for k, pose in enumerate(poses):
                Image.fromarray(r.render(pose).rgb).save(images / f"frame_{k:06d}.jpg", quality=92)
        np.save(root / "poses.npy", np.array(poses))
    return root, sorted(p.name for p in images.glob("*.jpg"))


@case("sfm-footage")
def case_footage(name: str, work: Path) -> dict:
    """Film the circuit of `name` frames (once) and build its database: images, features, matches."""
    from ..reconstruct.sfm import build_database

    n = int(name)
    root, names = _film(work, n)
    db = root / "database.db"
    db.unlink(missing_ok=True)
    seconds = build_database(db, root / "images", names, "sequential", _config())
    return {"frames": n, "seconds": seconds}


@case("sfm-map")
def case_map(name: str, work: Path) -> dict:
    """One mapping route on a prepared circuit, name N:ROUTE:WORKERS with ROUTE global,
    incremental or chunked: wall time, peak memory (with worker processes), registered frames and
    the camera centres against the true ones (median distance after the best similarity, as a share
    of the circuit's extent); the centres are kept for the rows' route-against-route figure."""
    import resource

    import pycolmap

    from ..executors import Execution
    from ..reconstruct import sfm_chunks
    from ..reconstruct.sfm import best_model, load_views, run_sfm

    n_text, route, workers = name.split(":")
    n, workers = int(n_text), int(workers)
    root = _footage_dir(work, n)
    images = root / "images"
    names = sorted(p.name for p in images.glob("*.jpg"))
    out = root / f"{route}{workers}"
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(out.parent / f"{out.name}.chunks", ignore_errors=True)
    report: dict = {"frames": n, "route": route, "workers": workers}
    if route == "chunked":
        config = _config(chunk_frames=CHUNK_FRAMES, chunk_overlap=CHUNK_OVERLAP)
        chunks = out.parent / f"{out.name}.chunks"
        chunks.mkdir(parents=True)
        shutil.copy2(root / "database.db", chunks / sfm_chunks.DATABASE)
        key = sfm_chunks.database_key(images, names, config)
        (chunks / sfm_chunks.DATABASE_MANIFEST).write_text(json.dumps({"key": key}))
        t0 = time.perf_counter()
        result = run_sfm(images, names, out, "images", config, SIZE, Execution(workers=workers))
        report["seconds"] = time.perf_counter() - t0
        report["phases"] = result.seconds
        report["merge"] = result.chunks
        sparse = out / "sparse"
    else:
        config = _config(mapper=route)
        out.mkdir(parents=True)
        shutil.copy2(root / "database.db", out / "database.db")
        t0 = time.perf_counter()
        rec, _ = best_model(pycolmap, out / "database.db", images, out, config, n)
        report["seconds"] = time.perf_counter() - t0
        sparse = out / "sparse"
        sparse.mkdir()
        rec.write(sparse)
    views, rec = load_views(sparse)
    centres = {k: (-v.world_to_cam[:, :3].T @ v.world_to_cam[:, 3]).tolist() for k, v in views.items()}
    (out / "centres.json").write_text(json.dumps(centres))
    truth = dict(zip(names, np.load(root / "poses.npy")[:, :3, 3], strict=True))
    report["registered"] = len(views)
    report["points"] = rec.num_points3D()
    report["vs_truth"] = agreement(centres, truth)
    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    children_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    report["peak_rss_mb"] = max(self_mb, children_mb)
    return report


def agreement(a: dict, b: dict) -> float:
    """Median distance between two sets of camera centres after the best similarity, as a share of
    the second set's extent (quality.centre_agreement)."""
    from ..reconstruct.quality import centre_agreement

    return centre_agreement(a, b)[0]


@group("sfm")
def rows(work: Path, lengths=SFM_LENGTHS) -> list[dict]:
    """The sfm group's rows (each case through run_one, in its own process)."""
    out = []
    for n in lengths:
        footage = run_one("sfm-footage", str(n), work)
        routes = ["global:1", "chunked:1", "chunked:2"]
        if n <= INCREMENTAL_UP_TO:
            routes.insert(1, "incremental:1")
        # the chunked route pinned to as many cores as it has workers (its mapper threads follow),
        # so 2 against 1 is its scaling; one mapper has every core
        runs = {r: run_one("sfm-map", f"{n}:{r}", work, CORES.get(r)) for r in routes}
        root = _footage_dir(work, n)
        centres = {
            r: json.loads((root / f"{r.replace(':', '')}" / "centres.json").read_text()) for r in routes
        }
        one, two = runs["chunked:1"], runs["chunked:2"]
        database = sum(footage["seconds"].values())
        for route, run in runs.items():
            out.append(
                {
                    "what": f"SfM mapping, {n}-frame circuit (320x240, 120 m up), {_route_name(route)}",
                    "figure": f"{run['seconds']:.0f} s ({1000 * run['seconds'] / n:.0f} ms a frame), "
                    f"peak RSS {run['peak_rss_mb']:.0f} MB, {run['registered']}/{n} registered, "
                    f"centres vs the true cameras {100 * run['vs_truth']:.3f}% of the extent"
                    + (f"; {run['merge']}" if run.get("merge") else ""),
                    "reference": f"the database before it (features + sequential matches): {database:.0f} s",
                    "ratio": run["seconds"] / runs["global:1"]["seconds"],
                    "target": "time against one global mapper",
                    "pipeline": run,
                    "bare": footage,
                }
            )
        out.append(
            {
                "what": f"SfM chunked, {n} frames: 2 workers on 2 cores against 1 on 1, and against one "
                "global mapper",
                "figure": f"{one['seconds']:.0f} s -> {two['seconds']:.0f} s; chunked centres vs one "
                f"mapper's {100 * agreement(centres['chunked:1'], centres['global:1']):.3f}% of the extent",
                "reference": "target: >= 1.7x; centres within 0.1% of the scene extent",
                "ratio": one["seconds"] / two["seconds"],
                "target": ">= 1.7",
                "pipeline": two,
                "bare": one,
            }
        )
    return out


def _route_name(route: str) -> str:
    kind, workers = route.split(":")
    if kind == "chunked":
        return (
            f"chunked ({CHUNK_FRAMES} frames, overlap {CHUNK_OVERLAP}), {workers} worker(s) on as many cores"
        )
    return f"one {kind} mapper (every core)"


MATCHING_LENGTHS = (100, 300)
BATCHED_LENGTH = 300
"""the circuit whose sequential matching is timed in batches on 1 and 2 workers"""
EXHAUSTIVE_UP_TO = 100
"""exhaustive matching is measured up to this many frames (4950 pairs; 300 frames are 44850)"""


@case("sfm-matching")
def case_matching(name: str, work: Path) -> dict:
    """The circuit's frames as an unordered set (names from a hash: nothing says their order),
    name N:MATCHER with MATCHER exhaustive or retrieval: features, the vocabulary (retrieval),
    matches and one global mapper, each timed; the verified pairs, the registered frames and the
    camera centres against the true ones."""
    import hashlib
    import resource

    import pycolmap

    from ..reconstruct.sfm import best_model, build_database, load_views

    n_text, matcher = name.split(":")
    n = int(n_text)
    root, names = _film(work, n)
    out = root / f"unordered-{matcher}"
    shutil.rmtree(out, ignore_errors=True)
    images = out / "images"
    images.mkdir(parents=True)
    renamed = {}
    for frame in names:
        hashed = hashlib.sha256(frame.encode()).hexdigest()[:12] + ".jpg"
        shutil.copy2(root / "images" / frame, images / hashed)
        renamed[hashed] = frame
    config = _config(matcher=matcher)
    seconds = build_database(out / "database.db", images, sorted(renamed), matcher, config)
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        _, inliers = db.read_two_view_geometry_num_inliers()
        tried = db.num_matched_image_pairs()
    finally:
        db.close()
    t0 = time.perf_counter()
    rec, _ = best_model(pycolmap, out / "database.db", images, out, config, n)
    seconds["map"] = time.perf_counter() - t0
    sparse = out / "sparse"
    sparse.mkdir()
    rec.write(sparse)
    views, _ = load_views(sparse)
    centres = {
        renamed[k]: (-v.world_to_cam[:, :3].T @ v.world_to_cam[:, 3]).tolist() for k, v in views.items()
    }
    truth = dict(zip(names, np.load(root / "poses.npy")[:, :3, 3], strict=True))
    return {
        "frames": n,
        "matcher": matcher,
        "seconds": seconds,
        "pairs_verified": int(sum(1 for k in inliers if k >= 15)),
        "pairs_tried": int(tried),
        "registered": len(views),
        "vs_truth": agreement(centres, truth),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


@case("sfm-batched")
def case_batched(name: str, work: Path) -> dict:
    """The circuit's database (features, sequential matches) built with matching in batches on
    WORKERS processes, name N:WORKERS (1: one process over every pair, as before batches): the
    seconds of each step and a digest of every pair's match and geometry rows."""
    import hashlib

    import pycolmap

    from ..executors import Execution
    from ..reconstruct.sfm import build_database

    n_text, workers_text = name.split(":")
    n, workers = int(n_text), int(workers_text)
    root, names = _film(work, n)
    db = root / f"batched{workers}" / "database.db"
    shutil.rmtree(db.parent, ignore_errors=True)
    db.parent.mkdir(parents=True)
    seconds = build_database(
        db, root / "images", names, "sequential", _config(), None, Execution(workers=workers)
    )
    digest = hashlib.sha256()
    database = pycolmap.Database.open(str(db))
    try:
        for pair_id, m in zip(*database.read_all_matches(), strict=True):
            digest.update(f"{pair_id}".encode() + m.tobytes())
        for pair_id, g in zip(*database.read_two_view_geometries(), strict=True):
            digest.update(f"{pair_id}{g.config}".encode() + g.inlier_matches.tobytes())
            for x in (g.F, g.E, g.H):
                digest.update(b"-" if x is None else x.tobytes())
        pairs = len(database.read_two_view_geometry_num_inliers()[0])
    finally:
        database.close()
    shutil.rmtree(db.parent)
    return {"frames": n, "workers": workers, "seconds": seconds, "pairs": pairs, "rows": digest.hexdigest()}


@group("sfm-matching")
def rows_matching(work: Path, lengths=MATCHING_LENGTHS) -> list[dict]:
    """Retrieval matching of an unordered set against exhaustive matching (up to EXHAUSTIVE_UP_TO
    frames) and against the sequence's own sequential matching (the sfm group's database); then
    sequential matching in batches on 2 workers against one process."""
    out = []
    for n in lengths:
        retrieval = run_one("sfm-matching", f"{n}:retrieval", work)
        if n <= EXHAUSTIVE_UP_TO:
            reference = run_one("sfm-matching", f"{n}:exhaustive", work)
            what = "exhaustive matching of the same set"
        else:
            reference = run_one("sfm-footage", str(n), work)
            what = "sequential matching of the frames in order (overlap 10)"
        s = retrieval["seconds"]
        cost = s["vocabulary"] + s["match"]
        ref_match = reference["seconds"]["match"]
        ref_text = f"{what}: matching {ref_match:.0f} s"
        if "registered" in reference:
            ref_text += (
                f", {reference['pairs_verified']} pairs verified, {reference['registered']}/{n} registered, "
                f"centres {100 * reference['vs_truth']:.3f}% of the extent from the true cameras"
            )
        out.append(
            {
                "what": f"SfM matching, {n}-frame circuit as an unordered set (320x240): retrieval (a "
                "vocabulary tree trained on the set's own features, 20 images a query), one global mapper",
                "figure": f"vocabulary {s['vocabulary']:.0f} s + matching {s['match']:.0f} s, "
                f"{retrieval['pairs_verified']} of {retrieval['pairs_tried']} pairs verified, "
                f"{retrieval['registered']}/{n} registered, centres {100 * retrieval['vs_truth']:.3f}% of "
                f"the extent from the true cameras (mapping {s['map']:.0f} s)",
                "reference": ref_text,
                "ratio": cost / ref_match,
                "target": "none set (time of vocabulary + matching / the reference's matching)",
                "pipeline": retrieval,
                "bare": reference,
            }
        )
    one, two = (run_one("sfm-batched", f"{BATCHED_LENGTH}:{w}", work, w) for w in (1, 2))
    # the matcher "on one thread" keeps about 1.6 cores busy unpinned (matching and verification
    # overlap): one process with both cores is what batches replace on this machine
    free = run_one("sfm-batched", f"{BATCHED_LENGTH}:1", work)
    same = "byte-equal" if one["rows"] == two["rows"] == free["rows"] else "DIFFERENT"
    out.append(
        {
            "what": f"SfM sequential matching of the {BATCHED_LENGTH}-frame circuit (320x240, overlap 10) in "
            "batches on 2 worker processes pinned to 2 cores, against one process on 1",
            "figure": f"matching {one['seconds']['match']:.0f} s -> {two['seconds']['match']:.0f} s "
            f"({two['pairs']} pairs; their match and geometry rows {same}); one process with both "
            f"cores (as without batches) {free['seconds']['match']:.0f} s, "
            f"{free['seconds']['match'] / two['seconds']['match']:.2f}x the batches' time",
            "reference": f"features {one['seconds']['extract']:.0f} s (multi-threaded, not batched)",
            "ratio": one["seconds"]["match"] / two["seconds"]["match"],
            "target": "close to 2 (the speed-up at 2 workers)",
            "pipeline": two,
            "bare": one,
        }
    )
    return out
