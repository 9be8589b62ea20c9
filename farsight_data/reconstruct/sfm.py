"""The sfm stage: pycolmap feature extraction, matching and mapping on the CPU.

Defaults measured on real footage (docs/architecture.md, "build-city") and here: a video ->
sequential matching with linear overlap 10; an unordered image set -> exhaustive matching, or
retrieval matching (a vocabulary tree trained on the set's own features, retrieval.py) above
RETRIEVAL_MIN_IMAGES images.
Mapper: global (GLOMAP) first, for both: on the 29 Lund photographs it registered 29/29 with every
seed tried, while pycolmap 4.2.1's incremental mapper registered 2, 3, 21, 28 or 29 depending on
the seed (its initial pair search fails on forward walking). When the global mapper registers
under 90%, the incremental mapper is tried with successive seeds. The largest model (most
registered images; not always key 0) is kept and written in COLMAP binary format under sparse/.
With an Earth Studio export (run_sfm_fixed_poses) no mapper runs: points are triangulated at the
export's poses.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import FarsightError
from ..fileio import atomic_dir, write_json_atomic
from ..render.camera import PosedCamera

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SfmConfig:
    matcher: Literal["auto", "sequential", "exhaustive", "retrieval", "spatial"] = "auto"
    """auto: sequential for a video and for an image folder that is a numbered sequence of more than
    SEQUENCE_MIN_IMAGES images (see looks_like_sequence), exhaustive for other image folders of up
    to RETRIEVAL_MIN_IMAGES images and retrieval above (each image matched with the
    `retrieval_images` that a vocabulary tree trained on the footage's own features ranks first);
    spatial: by GPS position (the images' EXIF)"""
    retrieval_images: int = 20
    """retrieval matching and loop detection: each image is matched with this many retrieved images"""
    loop_detection: bool = False
    """sequential matching: every LOOP_PERIOD-th frame is also matched with the `retrieval_images`
    frames a vocabulary tree ranks first (a path that comes back over what it filmed)"""
    mapper: Literal["auto", "global", "incremental"] = "auto"
    """auto: global (GLOMAP), then incremental attempts if under 90% of the frames register"""
    max_image_size: int = 1024
    """SIFT runs on images downscaled to this longest side"""
    overlap: int = 10
    """sequential matching: each frame is matched with this many following frames"""
    min_registered_fraction: float = 0.5
    """fail when fewer frames than this register"""
    focal_px: float | None = None
    """known focal length in pixels (a rendered or calibrated video): a pinhole camera with this focal
    and the principal point at the image centre, kept fixed; None: estimated (SIMPLE_RADIAL)"""
    fov_deg: float | None = None
    """known horizontal field of view in degrees, instead of focal_px: the focal length follows from
    the frames' width, (width / 2) / tan(fov / 2)"""
    mapper_tries: int = 3
    """the mapper is rerun with the next seeds while fewer than 90% of the frames register"""
    chunk_frames: int | None = None
    """map an ordered sequence longer than this as overlapping chunks of this many frames, each
    independent work on the executors (--workers, --backend ray), merged by their shared frames into
    one bundle-adjusted model (sfm_chunks.py); None: one mapper over every frame"""
    chunk_overlap: int = 10
    """frames each chunk shares with the next (at least 3: an alignment needs three camera centres)"""
    seed: int = 0
    reproducible: bool = False
    """True: the same frames give the same bytes (frames, sparse model, mesh, city): the mapper and
    build-city's Poisson meshing also run on one thread, since their multi-threaded solves differ
    in the last bits from run to run. Costs about 20% of the SfM time on 2 cores (a 60-frame video:
    mapping 39-41 s against 28-30 s) and more with more cores. False (default): the mapper and the
    meshing use every core. Either way the images are numbered in name order (not in the order
    their features finish), every RANSAC and mapper draws from `seed` (pycolmap's default, -1,
    seeds from the clock) and the matcher runs on one thread (on several its RANSAC draws land on
    other pairs from run to run; about 5% of the SfM time), so two runs differ only by that float
    noise in the solves"""

    def __post_init__(self) -> None:
        if self.focal_px is not None and self.fov_deg is not None:
            raise FarsightError("give the focal length (focal_px) or the field of view (fov_deg), not both")
        if self.focal_px is not None and not (np.isfinite(self.focal_px) and self.focal_px > 0):
            raise FarsightError(f"focal length must be a positive number of pixels (got {self.focal_px})")
        if self.fov_deg is not None and not (np.isfinite(self.fov_deg) and 1.0 <= self.fov_deg <= 179.0):
            raise FarsightError(f"field of view must be between 1 and 179 degrees (got {self.fov_deg})")
        if not (isinstance(self.retrieval_images, int) and 1 <= self.retrieval_images <= 10_000):
            raise FarsightError(f"retrieval images must be 1 to 10000 (got {self.retrieval_images!r})")
        if not (isinstance(self.chunk_overlap, int) and 3 <= self.chunk_overlap <= 10_000):
            raise FarsightError(f"chunk overlap must be 3 to 10000 frames (got {self.chunk_overlap!r})")
        if self.chunk_frames is not None and not (
            isinstance(self.chunk_frames, int) and self.chunk_overlap + 5 <= self.chunk_frames <= 1_000_000
        ):
            raise FarsightError(
                f"chunk size must be a whole number of frames from the overlap + 5 "
                f"({self.chunk_overlap + 5}) to 1000000 (got {self.chunk_frames!r})"
            )

    @property
    def known_focal(self) -> bool:
        return self.focal_px is not None or self.fov_deg is not None

    def focal(self, width: int) -> float | None:
        """The known focal length in pixels for frames `width` pixels wide, or None."""
        if self.fov_deg is not None:
            return float(width / 2.0 / np.tan(np.radians(self.fov_deg) / 2.0))
        return self.focal_px


MAPPER_THREADS = 1
"""--reproducible runs: pycolmap's multi-threaded bundle adjustment differs in the last bits from run
to run (4e-12 in the poses of a 40-frame video); one thread gives the same bytes"""
SEQUENCE_MIN_IMAGES = 40
"""below this, exhaustive matching of an image folder is cheap enough (780 pairs) to always use"""
RETRIEVAL_MIN_IMAGES = 100
"""auto matcher: an unordered image set of more than this many images is matched by retrieval
(exhaustive matching grows with the square: 4950 pairs at 100 images, 44850 at 300)"""
LOOP_PERIOD = 10
"""loop detection: every this many frames one is queried in the vocabulary tree"""


def looks_like_sequence(names: list[str]) -> bool:
    """True when image names are one numbered sequence: a common prefix and suffix around an integer
    that grows by the same step from name to name in sorted order (frames exported from a video or
    an Earth Studio render: frame_0001.jpg, frame_0002.jpg, ...), with at most 5% of the steps
    different (dropped frames)."""
    import re

    parts = [re.fullmatch(r"(.*?)(\d+)(\D*)", n) for n in names]
    if len(names) < 3 or not all(parts):
        return False
    if len({(p.group(1), p.group(3)) for p in parts}) != 1:
        return False
    numbers = np.array(sorted(int(p.group(2)) for p in parts))
    steps = np.diff(numbers)
    if (steps <= 0).any():
        return False
    return bool(np.mean(steps == np.median(steps)) >= 0.95)


def choose_matcher(config_matcher: str, footage: str, names: list[str]) -> str:
    if config_matcher != "auto":
        return config_matcher
    if footage == "video":
        return "sequential"
    if len(names) > SEQUENCE_MIN_IMAGES and looks_like_sequence(names):
        return "sequential"
    return "retrieval" if len(names) > RETRIEVAL_MIN_IMAGES else "exhaustive"


@dataclass
class SfmResult:
    sparse_dir: Path
    registered: int
    total: int
    points: int
    mean_reprojection_error_px: float
    seconds: dict[str, float]
    chunks: str | None = None
    """how a chunked run merged its chunks (one line; its gaps are in the manifest), None: one model"""

    def report(self) -> dict:
        return {
            "registered": self.registered,
            "total": self.total,
            "points": self.points,
            "mean_reprojection_error_px": self.mean_reprojection_error_px,
            "seconds": self.seconds,
        }


def run_sfm(
    image_dir: Path,
    image_names: list[str],
    out_dir: Path,
    footage: str,
    config: SfmConfig,
    image_size: tuple[int, int] | None = None,
    execution=None,
    image_hashes: dict[str, str] | None = None,
) -> SfmResult:
    """Reconstruct `image_names` in `image_dir`; writes out_dir/{database.db, sparse/, manifest.json}.
    With config.chunk_frames and a longer sequence, as overlapping chunks run by `execution`
    (executors.Execution; None: in this process) and merged (sfm_chunks.py). image_hashes: each
    image's sha256 by name, where the caller has them (chunked SfM keys its database on them;
    None: it hashes the images itself)."""
    import pycolmap

    matcher, image_names = _matching_order(config, footage, image_names)
    if config.known_focal and image_size is None:
        raise FarsightError("a known focal length needs the image size")
    seconds: dict[str, float] = {}

    def prepare_database(db: Path) -> dict[str, float]:
        return build_database(db, image_dir, image_names, matcher, config, image_size, execution)

    if config.chunk_frames is not None and len(image_names) > config.chunk_frames:
        if matcher != "sequential":
            raise FarsightError(
                f"chunked SfM (chunk_frames {config.chunk_frames}) maps an ordered sequence: a video or "
                f"a numbered image sequence matched sequentially, not {matcher} matching of "
                f"{len(image_names)} images (unordered sets are not chunked: leave chunk_frames unset)"
            )
        return _run_chunked(
            image_dir, image_names, Path(out_dir), matcher, config, prepare_database, execution, image_hashes
        )
    with atomic_dir(Path(out_dir), overwrite=True) as tmp:
        db = tmp / "database.db"
        seconds.update(prepare_database(db))
        t0 = time.perf_counter()
        best, used = best_model(pycolmap, db, image_dir, tmp, config, len(image_names))
        seconds["map"] = time.perf_counter() - t0
        _check_registered(best, len(image_names), matcher, config)
        sparse = tmp / "sparse"
        sparse.mkdir()
        best.write(sparse)
        result = SfmResult(
            Path(out_dir) / "sparse",
            best.num_reg_images(),
            len(image_names),
            best.num_points3D(),
            float(best.compute_mean_reprojection_error()),
            seconds,
        )
        write_json_atomic(
            tmp / "manifest.json",
            {"matcher": matcher, "mapper": used, **result.report(), "pycolmap": pycolmap.__version__},
        )
    return result


def build_database(
    db: Path,
    image_dir: Path,
    image_names: list[str],
    matcher: str,
    config: SfmConfig,
    image_size: tuple[int, int] | None = None,
    execution=None,
) -> dict[str, float]:
    """The SfM database of `image_names` (in the order `matcher` pairs them): images, SIFT features
    and verified matches (sequential and exhaustive pairs in batches on `execution`'s executor
    where it has several workers: sfm_matching.py, the same rows); returns the seconds of each
    step."""
    import pycolmap

    extraction, reader = _options(pycolmap, config)
    if config.known_focal:
        reader.camera_model = "SIMPLE_PINHOLE"
        reader.camera_params = f"{config.focal(image_size[0])},{image_size[0] / 2},{image_size[1] / 2}"
    seconds: dict[str, float] = {}
    _features_and_matches(
        pycolmap, db, image_dir, image_names, matcher, reader, extraction, config, seconds, None, execution
    )
    return seconds


def _mapper_sequence(config: SfmConfig) -> list[str]:
    if config.mapper != "auto":
        return [config.mapper] * max(1, config.mapper_tries)
    return ["global"] + ["incremental"] * max(1, config.mapper_tries)


def best_model(
    pycolmap, db: Path, image_dir: Path, work: Path, config: SfmConfig, total: int, names=None, threads=None
):
    """(the model with the most registered images, its mapper) over the mapper attempts: the
    configured mapper (auto: global, then incremental with successive seeds) until 90% of the
    `total` images (`names`, else all the database's) register; (None, None) when none did."""
    mappers = _mapper_sequence(config)
    best, used = None, None
    for attempt, mapper in enumerate(mappers):
        # the incremental mapper's result depends on its seed; a retry is cheap next to matching
        pycolmap.set_random_seed(config.seed + attempt)
        models = work / f"models{attempt}"
        models.mkdir()
        recs = _map(pycolmap, mapper, db, image_dir, models, config, config.seed + attempt, names, threads)
        for rec in recs.values():
            if best is None or (rec.num_reg_images(), rec.num_points3D()) > (
                best.num_reg_images(),
                best.num_points3D(),
            ):
                best, used = rec, mapper
        shutil.rmtree(models)
        if best is not None and best.num_reg_images() >= 0.9 * total:
            break
        log.info(
            "mapper attempt %d registered %s of %d frames", attempt, best and best.num_reg_images(), total
        )
    return best, used


def _check_registered(best, total: int, matcher: str, config: SfmConfig, where: str = "") -> None:
    mapper = "/".join(dict.fromkeys(_mapper_sequence(config)))
    if best is None:
        raise FarsightError(
            f"SfM registered no frames of {total}{where} ({matcher} matching, {mapper} mapper); try "
            "more overlap (--fps higher), --matcher exhaustive, or --mapper incremental"
        )
    registered = best.num_reg_images()
    if registered < max(3, config.min_registered_fraction * total):
        raise FarsightError(
            f"SfM registered only {registered} of {total} frames{where} ({matcher} matching, {mapper} "
            "mapper); try more overlap between frames (a higher --fps), --matcher exhaustive or another "
            "--mapper"
        )


def _run_chunked(
    image_dir, image_names, out_dir: Path, matcher, config, prepare_database, execution, image_hashes
):
    import pycolmap

    from .sfm_chunks import merge_chunks, run_chunks

    work = out_dir.parent / f"{out_dir.name}.chunks"
    database, chunks, reports, mapped, seconds = run_chunks(
        image_dir, image_names, work, config, prepare_database, execution, image_hashes
    )
    with atomic_dir(out_dir, overwrite=True) as tmp:
        t0 = time.perf_counter()
        rec, merge = merge_chunks(database, image_dir, work, chunks, reports, config, config.known_focal)
        seconds["merge"] = time.perf_counter() - t0
        where = f" after merging {len(chunks)} chunks ({'; '.join(merge.gaps)})" if merge.gaps else ""
        _check_registered(rec, len(image_names), matcher, config, where)
        sparse = tmp / "sparse"
        sparse.mkdir()
        rec.write(sparse)
        result = SfmResult(
            out_dir / "sparse",
            rec.num_reg_images(),
            len(image_names),
            rec.num_points3D(),
            float(rec.compute_mean_reprojection_error()),
            seconds,
            merge.line(),
        )
        os.replace(database, tmp / "database.db")
        write_json_atomic(
            tmp / "manifest.json",
            {
                "matcher": matcher,
                "mapper": "/".join(sorted({r.mapper for r in reports.values() if r.mapper})),
                **result.report(),
                "chunks": {
                    **merge.report(),
                    "frames": config.chunk_frames,
                    "overlap": config.chunk_overlap,
                    "mapped_this_run": mapped,
                    "per_chunk": [
                        {"first": c.first, "frames": len(c.names), **vars(reports[c.index])} for c in chunks
                    ],
                },
                "pycolmap": pycolmap.__version__,
            },
        )
    shutil.rmtree(work)
    return result


def _features_and_matches(
    pycolmap,
    db,
    image_dir,
    image_names,
    matcher,
    reader,
    extraction,
    config,
    seconds,
    lens=None,
    execution=None,
):
    """Images, SIFT features and verified matches into the database `db`: one camera for all
    frames (the reader's), or with `lens` one per image, `lens(name)` its PINHOLE intrinsics,
    written before extraction. Sequential (without loop detection) and exhaustive pairs are matched
    in batches on `execution` when it has several workers (sfm_matching.match_in_batches)."""
    t0 = time.perf_counter()
    mode = pycolmap.CameraMode.SINGLE if lens is None else pycolmap.CameraMode.PER_IMAGE
    # image ids in name order before the (multi-threaded) extraction, which would otherwise number
    # the images in the order their features finish: the mapper's order, and so its result, varied
    pycolmap.Database.open(str(db)).close()  # import_images needs the file
    pycolmap.import_images(db, image_dir, camera_mode=mode, image_names=image_names, options=reader)
    if lens is not None:
        database = pycolmap.Database.open(str(db))
        try:
            for image in database.read_all_images():
                camera = database.read_camera(image.camera_id)
                own = lens(image.name)
                camera.params = [own.fx, own.fy, own.cx, own.cy]
                database.update_camera(camera)
        finally:
            database.close()
    pycolmap.extract_features(
        db,
        image_dir,
        image_names=image_names,
        camera_mode=mode,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    seconds["extract"] = time.perf_counter() - t0
    batched = _batched_pairs(matcher, image_names, config, execution)
    if batched is not None:
        from .sfm_matching import match_in_batches

        seconds.update(match_in_batches(Path(db), batched, config.seed, execution, _workers(execution)))
        return
    from .sfm_matching import matcher_options

    t0 = time.perf_counter()
    matching, verification = matcher_options(pycolmap, config.seed)
    vocabulary = None
    if matcher == "retrieval" or (matcher == "sequential" and config.loop_detection):
        from .retrieval import build_vocabulary

        # never COLMAP's default tree: it would be downloaded
        vocabulary = build_vocabulary(Path(db), Path(db).parent / "vocabulary.bin", config.seed)
        seconds["vocabulary"] = vocabulary.seconds
        t0 = time.perf_counter()
    if matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = config.overlap
        pairing.quadratic_overlap = False
        if vocabulary is not None:
            pairing.loop_detection = True
            pairing.loop_detection_period = LOOP_PERIOD
            pairing.loop_detection_num_images = config.retrieval_images
            pairing.vocab_tree_path = str(vocabulary.path)
            pairing.num_threads = 1  # the retrievals' order, and so the database's, from run to run
        pycolmap.match_sequential(
            db,
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
    elif matcher == "retrieval":
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.num_images = config.retrieval_images
        pairing.vocab_tree_path = str(vocabulary.path)
        pairing.num_threads = 1
        pycolmap.match_vocabtree(
            db,
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
    elif matcher == "spatial":
        pycolmap.match_spatial(
            db, matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
        )
    else:
        pycolmap.match_exhaustive(
            db, matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
        )
    seconds["match"] = time.perf_counter() - t0


def _workers(execution) -> int:
    from ..executors import cores_available

    return execution.workers or cores_available()


def _batched_pairs(matcher: str, image_names: list[str], config: SfmConfig, execution):
    """The pairs to match in batches on the executors (names), or None: match in this process (one
    worker, few pairs, or a matcher whose pairs COLMAP chooses: retrieval, spatial, loops)."""
    from .sfm_matching import MIN_PAIRS_PER_BATCH, exhaustive_pairs, sequential_pairs

    if execution is None or (execution.backend == "local" and _workers(execution) < 2):
        return None
    if matcher == "sequential" and not config.loop_detection:
        # COLMAP's sequential matcher orders the images by name (a plain string sort)
        pairs = sequential_pairs(sorted(image_names), config.overlap)
    elif matcher == "exhaustive":
        pairs = exhaustive_pairs(list(image_names))
    else:
        return None
    return pairs if len(pairs) >= 2 * MIN_PAIRS_PER_BATCH else None


def run_sfm_fixed_poses(
    image_dir: Path,
    image_names: list[str],
    out_dir: Path,
    footage: str,
    config: SfmConfig,
    cameras: dict[str, PosedCamera],
    execution=None,
) -> SfmResult:
    """Features and matches as in run_sfm (matching in batches on `execution`'s workers), then
    points triangulated with every camera held at its known pose and pinhole intrinsics (an Earth
    Studio export; by image name): the model is in the poses' own frame, metric, with no mapping
    and no scale to fix. Frames of one lens share one database camera; where the lens changes (a
    tour that zooms) every image has its own."""
    import pycolmap

    missing = sorted(set(image_names) - set(cameras))
    if missing:
        raise FarsightError(
            f"fixed-pose triangulation: no camera for {len(missing)} frames ({missing[0]}, ...)"
        )
    lenses = {cameras[n].intrinsics for n in image_names}
    matcher, image_names = _matching_order(config, footage, image_names)
    seconds: dict[str, float] = {}
    with atomic_dir(Path(out_dir), overwrite=True) as tmp:
        db = tmp / "database.db"
        extraction, reader = _options(pycolmap, config)
        reader.camera_model = "PINHOLE"  # the database's model must be the reconstruction's
        i = cameras[image_names[0]].intrinsics
        reader.camera_params = ",".join(repr(float(v)) for v in (i.fx, i.fy, i.cx, i.cy))
        lens = None if len(lenses) == 1 else (lambda name: cameras[name].intrinsics)
        _features_and_matches(
            pycolmap,
            db,
            image_dir,
            image_names,
            matcher,
            reader,
            extraction,
            config,
            seconds,
            lens,
            execution,
        )
        t0 = time.perf_counter()
        rec = reconstruction_at_poses(db, cameras)
        (tmp / "triangulated").mkdir()
        rec = pycolmap.triangulate_points(rec, db, image_dir, tmp / "triangulated")
        shutil.rmtree(tmp / "triangulated")
        seconds["triangulate"] = time.perf_counter() - t0
        if rec.num_points3D() == 0:
            raise FarsightError(
                f"no points triangulated from {len(image_names)} frames at the given poses: do the frames "
                "belong to this camera path (same order, same footage)?"
            )
        sparse = tmp / "sparse"
        sparse.mkdir()
        rec.write(sparse)
        result = SfmResult(
            Path(out_dir) / "sparse",
            rec.num_reg_images(),
            len(image_names),
            rec.num_points3D(),
            float(rec.compute_mean_reprojection_error()),
            seconds,
        )
        write_json_atomic(
            tmp / "manifest.json",
            {
                "matcher": matcher,
                "mapper": "fixed poses",
                **result.report(),
                "pycolmap": pycolmap.__version__,
            },
        )
    return result


def reconstruction_at_poses(db: Path, cameras: dict[str, PosedCamera]):
    """A pycolmap Reconstruction of the database's cameras and images, each image at the pose of
    its camera (by image name; the database holds the intrinsics), with no points: ready for
    triangulate_points."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    database = pycolmap.Database.open(str(db))
    try:
        for camera in database.read_all_cameras():
            rec.add_camera(camera)
        for rig in database.read_all_rigs():
            rec.add_rig(rig)
        frames = database.read_all_frames()
        for image in database.read_all_images():
            if image.name not in cameras:
                continue  # not posed (a frame a chunked run could not register)
            camera = cameras[image.name]
            frame = next(f for f in frames if any(d.id == image.image_id for d in f.data_ids))
            # pycolmap 4.2: one Frame per image, its rig_from_world the world-to-camera pose, and
            # the Rig in the reconstruction before add_image
            frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(camera.R), -camera.R @ camera.centre)
            rec.add_frame(frame)
            rec.add_image(image)
    finally:
        database.close()
    return rec


def _matching_order(config: SfmConfig, footage: str, image_names: list[str]) -> tuple[str, list[str]]:
    """(matcher, names in the order it pairs them): sequential pairs follow the frames' numbered
    order, not the listing's."""
    matcher = choose_matcher(config.matcher, footage, list(image_names))
    if matcher == "sequential":
        image_names = sorted(image_names, key=_natural_key)
    return matcher, list(image_names)


def _options(pycolmap, config: SfmConfig):
    """(extraction options, reader options) of a run, pycolmap seeded."""
    pycolmap.set_random_seed(config.seed)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    return extraction, pycolmap.ImageReaderOptions()


def _natural_key(name: str):
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _map(
    pycolmap,
    mapper: str,
    db: Path,
    image_dir: Path,
    models: Path,
    config: SfmConfig,
    seed: int,
    names=None,
    threads=None,
):
    """pycolmap's `mapper` over the database's images (or only `names`) on `threads` threads (None:
    every core; one when reproducible)."""
    threads = MAPPER_THREADS if config.reproducible else threads
    if mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed = seed
        if threads is not None:
            options.num_threads = threads
        if names is not None:
            options.image_names = list(names)
        if config.known_focal:
            ba = options.mapper.bundle_adjustment
            ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
        return pycolmap.global_mapping(db, image_dir, models, options)
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = seed
    if threads is not None:
        options.num_threads = threads
    if names is not None:
        options.image_names = list(names)
    if config.known_focal:
        options.ba_refine_focal_length = options.ba_refine_principal_point = (
            options.ba_refine_extra_params
        ) = False
    return pycolmap.incremental_mapping(db, image_dir, models, options)


def load_views(sparse_dir: Path):
    """The registered images of a sparse model as {name: render.camera.PosedCamera} (distortion
    ignored), plus the reconstruction itself."""
    import pycolmap

    from .colmap_io import registered_cameras

    rec = pycolmap.Reconstruction(str(sparse_dir))
    return registered_cameras(rec), rec
