"""Chunked structure from motion: a long ordered sequence mapped as overlapping chunks.

An hour of drone video is thousands of frames, and one mapper over all of them grows worse than
linearly. Here (`SfmConfig.chunk_frames`):

1. features and sequential matches of every frame go into one database (extraction and sequential
   matching are linear in the frames), kept in `<sfm>.chunks/` beside the stage's folder;
2. the sequence is cut into overlapping chunks (`plan_chunks`: equal lengths, each sharing at
   least `chunk_overlap` frames with the next), and each chunk is mapped on its own
   (`map_chunk`: the stage's mapper limited to the chunk's images) as independent jobs on the
   executors (this process, worker processes or Ray tasks, which read the database from the shared
   folder). A finished chunk is a folder with its key, so a rerun after a kill maps only the
   chunks that had not finished;
3. the chunks are merged in order (`merge_chunks`): each is brought into the previous chunk's frame
   by the similarity of the 3D points both triangulated from the same keypoints of their shared
   frames (else of the shared frames' camera centres: pycolmap's
   align_reconstructions_via_proj_centers, RANSAC), the poses of every registered frame are
   gathered (a shared frame keeps the earlier chunk's pose), points are triangulated at those poses
   from every match in the database (so the overlaps' matches tie the chunks together), and one
   global bundle adjustment refines poses, points and the camera.

A chunk that does not register (a blank stretch of video), or that cannot be aligned to its
neighbour, is a gap: the merged model is the longest run of linked chunks and the gap is named in
the manifest and the summary; frames outside it are unregistered (a seed there is an error naming
the gap, in build-city). The merged model is the same whatever the executor: each chunk's mapping
depends on its images, the database and the seed only (bytes equal with `reproducible`).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import to_dict
from ..errors import FarsightError
from ..fileio import atomic_dir, content_key, read_json, sha256_file, write_json_atomic

log = logging.getLogger(__name__)

MIN_SHARED = 3
"""registered frames two chunks must share to be aligned (a similarity needs three centres)"""
ALIGN_TOLERANCE = 0.05
"""RANSAC inlier distance of the chunk alignment, as a share of the shared frames' extent"""
DATABASE = "database.db"
DATABASE_MANIFEST = "database.json"
CHUNK_MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Chunk:
    index: int
    first: int
    """index of the chunk's first frame in the ordered sequence"""
    names: tuple[str, ...]

    @property
    def label(self) -> str:
        return f"chunk {self.index} (frames {self.first}-{self.first + len(self.names) - 1})"


def plan_chunks(names: list[str], chunk_frames: int, overlap: int) -> list[Chunk]:
    """Overlapping chunks of equal length (chunk_frames, the last ones ending at the sequence's end)
    covering `names` in order, each sharing at least `overlap` frames with the next: starts spaced
    evenly, so no chunk is a short remainder."""
    n = len(names)
    if n <= chunk_frames:
        return [Chunk(0, 0, tuple(names))]
    count = int(np.ceil((n - overlap) / (chunk_frames - overlap)))
    starts = [round(i * (n - chunk_frames) / (count - 1)) for i in range(count)]
    return [Chunk(i, s, tuple(names[s : s + chunk_frames])) for i, s in enumerate(starts)]


@dataclass(frozen=True)
class ChunkJob:
    chunk: Chunk
    database: Path
    image_dir: Path
    out_dir: Path
    config: object  # SfmConfig (typed loosely: this module is imported by sfm.py)
    key: str
    threads: int
    """threads of the chunk's mapper (the cores shared among the workers)"""


@dataclass
class ChunkReport:
    index: int
    registered: int
    points: int
    seconds: float
    mapper: str | None


def map_chunk(job: ChunkJob) -> ChunkReport:
    """Map one chunk's images from the shared database into job.out_dir/{sparse, manifest.json}
    (written whole or not at all). A chunk whose mapping fails leaves a manifest with 0 registered
    frames: a gap, not an error."""
    import pycolmap

    from .sfm import best_model

    t0 = time.perf_counter()
    with atomic_dir(job.out_dir, overwrite=True) as tmp, tempfile.TemporaryDirectory() as scratch:
        names = list(job.chunk.names)
        # each chunk maps from its own copy: chunks mapping at once from one SQLite file failed to
        # open it now and then ("No registered database factory succeeded")
        database = Path(scratch) / DATABASE
        shutil.copyfile(job.database, database)
        rec, used = best_model(
            pycolmap, database, job.image_dir, tmp, job.config, len(names), names, job.threads
        )
        registered = 0 if rec is None else rec.num_reg_images()
        if rec is not None and registered >= MIN_SHARED:
            (tmp / "sparse").mkdir()
            rec.write(tmp / "sparse")
        else:
            registered = 0
        report = ChunkReport(
            job.chunk.index,
            registered,
            0 if rec is None or not registered else rec.num_points3D(),
            time.perf_counter() - t0,
            used if registered else None,
        )
        write_json_atomic(tmp / CHUNK_MANIFEST, {"key": job.key, **report.__dict__})
    return report


def _finished(job: ChunkJob) -> ChunkReport | None:
    path = job.out_dir / CHUNK_MANIFEST
    if not path.exists():
        return None
    try:
        data = read_json(path, "sfm chunk manifest")
        if data.get("key") != job.key:
            return None
        report = ChunkReport(**{k: data[k] for k in ChunkReport.__dataclass_fields__})
    except (FarsightError, KeyError, TypeError):
        return None
    if report.registered and not (job.out_dir / "sparse").is_dir():
        return None
    return report


def run_chunks(
    image_dir: Path,
    image_names: list[str],
    work: Path,
    config,
    prepare_database,
    execution,
    image_hashes: dict[str, str] | None = None,
) -> tuple[Path, list[Chunk], dict[int, ChunkReport], int, dict[str, float]]:
    """The database (prepare_database(path) writes it; reused while its key holds) and every
    chunk's model under `work`: (database, chunks, reports by chunk, chunks mapped now, seconds).
    image_hashes: each image's sha256 by name, if the caller has them (database_key)."""
    from tqdm import tqdm

    from ..executors import cores_available, map_jobs

    work.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    features = _unchunked(config)
    db_key = database_key(image_dir, image_names, config, image_hashes)
    database = work / DATABASE
    db_manifest = work / DATABASE_MANIFEST
    if not (database.exists() and _key(db_manifest) == db_key):
        shutil.rmtree(work)
        work.mkdir(parents=True)
        partial = work / f".{DATABASE}.tmp"
        partial.unlink(missing_ok=True)
        seconds.update(prepare_database(partial))
        os.replace(partial, database)
        write_json_atomic(db_manifest, {"key": db_key})
    chunks = plan_chunks(image_names, config.chunk_frames, config.chunk_overlap)
    workers = execution.workers if execution is not None else 1
    backend = execution.backend if execution is not None else "local"
    # the cores shared among the chunks mapped at once (a Ray task has one CPU)
    parallel = max(1, min(workers if workers is not None else cores_available(), len(chunks)))
    threads = 1 if config.reproducible or backend == "ray" else max(1, cores_available() // parallel)
    jobs = [
        ChunkJob(
            c,
            database,
            Path(image_dir),
            work / f"chunk_{c.index:04d}",
            config,
            content_key({"database": db_key, "names": c.names, "config": features}),
            threads,
        )
        for c in chunks
    ]
    reports = {j.chunk.index: r for j in jobs if (r := _finished(j)) is not None}
    todo = [j for j in jobs if j.chunk.index not in reports]
    bar = tqdm(
        total=len(jobs),
        initial=len(reports),
        unit="chunk",
        desc="sfm chunks",
        disable=None if execution is None or execution.progress is None else not execution.progress,
    )
    t0 = time.perf_counter()
    ray_address = execution.ray_address if execution is not None else None
    for report in map_jobs(map_chunk, todo, backend, workers, ray_address, "sfm chunk"):
        reports[report.index] = report
        bar.update(1)
        log.info("sfm %s: %d registered", chunks[report.index].label, report.registered)
    bar.close()
    seconds["map chunks"] = time.perf_counter() - t0
    return database, chunks, reports, len(todo), seconds


def _unchunked(config) -> dict:
    return {k: v for k, v in to_dict(config).items() if k not in ("chunk_frames", "chunk_overlap")}


def database_key(
    image_dir: Path, image_names: list[str], config, image_hashes: dict[str, str] | None = None
) -> str:
    """What the features and matches depend on: every image's bytes (new pixels under an old name
    are new work; their sha256 from image_hashes where given, else read here) and the SfM
    settings other than the chunking."""
    hashes = image_hashes or {}
    images = [(n, hashes.get(n) or sha256_file(Path(image_dir) / n)) for n in image_names]
    return content_key({"images": images, "config": _unchunked(config)})


def _key(path: Path) -> str | None:
    try:
        return read_json(path, "sfm database manifest").get("key") if path.exists() else None
    except FarsightError:
        return None


@dataclass
class Merge:
    """How the chunks became one model: what the manifest and the summary say."""

    chunks: int
    merged: list[int]
    """the chunks in the merged model (one linked run)"""
    gaps: list[str]
    """chunks left out, and why"""
    boundaries: list[dict]
    """per linked pair: shared frames, what aligned them (points or camera centres), and the median
    distance between a shared frame's two centres after alignment as a share of the shared frames'
    extent"""
    seconds: dict[str, float] = field(default_factory=dict)
    """align, triangulate, bundle adjustment"""

    def report(self) -> dict:
        return {
            "chunks": self.chunks,
            "merged": self.merged,
            "gaps": self.gaps,
            "boundaries": self.boundaries,
            "seconds": self.seconds,
        }

    def line(self) -> str:
        shared = [b["shared"] for b in self.boundaries]
        residual = max((b["residual"] for b in self.boundaries), default=0.0)
        by = sorted({b["by"] for b in self.boundaries})
        text = f"{len(self.merged)} of {self.chunks} chunks merged"
        if shared:
            text += (
                f" by shared frames ({min(shared)}-{max(shared)} a boundary, aligned by "
                f"{' and '.join(by)}; their centres a median {100 * residual:.2g}% of their extent "
                "apart at worst before the global bundle adjustment)"
            )
        if self.gaps:
            text += "; left out: " + "; ".join(self.gaps)
        return text


def merge_chunks(database: Path, image_dir: Path, work: Path, chunks, reports, config, known_focal: bool):
    """The chunks' models as one pycolmap Reconstruction (see the module's docstring) and the Merge."""
    import pycolmap

    from ..render.camera import PosedCamera, intrinsics_from_K
    from .sfm import reconstruction_at_poses

    t0 = time.perf_counter()
    models = {}
    gaps = []
    for c in chunks:
        if reports[c.index].registered:
            models[c.index] = pycolmap.Reconstruction(str(work / f"chunk_{c.index:04d}" / "sparse"))
        else:
            gaps.append(f"{c.label} registered no model")
    runs: list[list[int]] = []
    boundaries: dict[int, dict] = {}
    previous = None
    for c in chunks:
        if c.index not in models:
            previous = None
            continue
        if previous is not None:
            link = _align(models[c.index], models[previous])
            if link is None:
                gaps.append(f"{c.label} could not be aligned to chunk {previous} (too few shared frames)")
            else:
                boundaries[c.index] = link
                runs[-1].append(c.index)
                previous = c.index
                continue
        runs.append([c.index])
        previous = c.index
    if not runs:
        raise FarsightError(
            f"SfM registered none of the {len(chunks)} chunks; try more overlap between frames "
            "(a higher --fps)"
        )
    merged = max(runs, key=lambda run: (sum(models[i].num_reg_images() for i in run), -run[0]))
    for run in runs:
        if run is not merged:
            gaps.append(
                f"chunks {run[0]}-{run[-1]} (frames {chunks[run[0]].first}-"
                f"{chunks[run[-1]].first + len(chunks[run[-1]].names) - 1}) not linked to the merged model"
            )
    poses: dict[str, PosedCamera] = {}
    for i in merged:
        for image in models[i].images.values():
            if image.has_pose and image.name not in poses:
                pose = np.vstack([image.cam_from_world().inverse().matrix(), [0, 0, 0, 1]])
                camera = models[i].cameras[image.camera_id]
                own = intrinsics_from_K(camera.calibration_matrix(), camera.width, camera.height)
                poses[image.name] = PosedCamera.from_cam_to_world(own, pose, image.name)
    rec = reconstruction_at_poses(database, poses)
    camera_id = next(iter(rec.cameras))
    rec.cameras[camera_id].params = np.median([models[i].cameras[camera_id].params for i in merged], axis=0)
    seconds = {"align": time.perf_counter() - t0}
    t0 = time.perf_counter()
    triangulated = work / "triangulated"
    shutil.rmtree(triangulated, ignore_errors=True)
    triangulated.mkdir()
    triangulation = pycolmap.IncrementalPipelineOptions()
    if config.reproducible:
        triangulation.num_threads = 1
    rec = pycolmap.triangulate_points(rec, database, image_dir, triangulated, options=triangulation)
    shutil.rmtree(triangulated)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    if config.reproducible:
        options.ceres.solver_options.num_threads = 1
    if known_focal:
        options.refine_focal_length = options.refine_extra_params = False
    seconds["triangulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pycolmap.bundle_adjustment(rec, options)
    seconds["bundle adjustment"] = time.perf_counter() - t0
    merge = Merge(len(chunks), merged, gaps, [boundaries[i] for i in merged[1:]], seconds)
    return rec, merge


def _centres(rec) -> dict[str, np.ndarray]:
    return {im.name: np.asarray(im.projection_center()) for im in rec.images.values() if im.has_pose}


def _align(source, target) -> dict | None:
    """Transform `source` in place into `target`'s frame; the boundary's figures, or None when it
    cannot be aligned. By the 3D points both chunks triangulated from the same keypoints of their
    shared frames (hundreds, spread over the scene: a long lever arm), else by the shared frames'
    camera centres alone (a short one: they span a few steps of the path)."""
    import pycolmap

    a, b = _centres(source), _centres(target)
    shared = sorted(set(a) & set(b))
    if len(shared) < MIN_SHARED:
        return None
    points = np.array([b[n] for n in shared])
    extent = float(np.linalg.norm(points.max(0) - points.min(0)))
    if not extent > 0:
        return None
    sim, by_points = _align_by_points(source, target, shared), True
    if sim is None:
        by_points = False
        sim = pycolmap.align_reconstructions_via_proj_centers(source, target, ALIGN_TOLERANCE * extent)
    if sim is None:
        return None
    source.transform(sim)
    a = _centres(source)
    distance = np.array([np.linalg.norm(a[n] - b[n]) for n in shared]) / extent
    return {
        "shared": len(shared),
        "by": "points" if by_points else "camera centres",
        "residual": float(np.median(distance)),
        "scale": float(sim.scale),
    }


MIN_COMMON_POINTS = 20
"""3D points two chunks must share (each seen by two or more shared frames in both) to be aligned
by points"""


def _align_by_points(source, target, shared):
    """The similarity taking `source`'s points onto `target`'s, for the points that the same
    keypoints of at least two shared frames observe in both (the chunks come from one database, so
    a keypoint is the same in both); least squares (Umeyama) with the points beyond 3x the median
    residual dropped, four rounds. None with too few points."""
    import pycolmap

    from ..geo.align import umeyama

    pairs: dict[tuple[int, int], int] = {}
    for name in shared:
        a, b = source.find_image_with_name(name), target.find_image_with_name(name)
        for pa, pb in zip(a.points2D, b.points2D, strict=True):
            if pa.has_point3D() and pb.has_point3D():
                key = (pa.point3D_id, pb.point3D_id)
                pairs[key] = pairs.get(key, 0) + 1
    keys = sorted(k for k, v in pairs.items() if v >= 2)
    if len(keys) < MIN_COMMON_POINTS:
        return None
    src = np.array([source.points3D[i].xyz for i, _ in keys])
    dst = np.array([target.points3D[j].xyz for _, j in keys])
    keep = np.ones(len(keys), bool)
    for _ in range(4):
        sim = umeyama(src[keep], dst[keep])
        error = np.linalg.norm(sim.apply(src) - dst, axis=1)
        keep = error <= 3.0 * np.median(error[keep])
        if keep.sum() < MIN_COMMON_POINTS:
            return None
    return pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.rotation), sim.translation)
