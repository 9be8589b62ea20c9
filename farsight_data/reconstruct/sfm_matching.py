"""Feature matching spread over the executors: the pairs of a sequential or exhaustive matcher cut
into batches, each batch matched on one thread as independent work (this process, worker processes
or Ray tasks), the results written back into the one database.

Why the result is the same as one process over every pair: pycolmap 4.2.1 matches and verifies
each pair on its own, from the same seed, whatever came before it on that thread. Measured on the
sfm bench's 300-frame circuit (2945 pairs): imported pair lists in two halves, one of them
reversed, each in its own copy of the database, gave matches, inliers and F / E / H byte-equal to
one `match_sequential` run on one thread; on the 29 Lund photographs also in two threads. (Two
threads in one `match_sequential` are not safe: one run of three gave other bytes.) So a batch is
matched with one thread in a copy of the database (`match_image_pairs` over its list of pairs), and
its rows (matches and two-view geometries) are copied into the database in pair order; the batches
and their split do not change a byte of what the mapper reads.

A batch's database holds the whole database but the features of other images (SQLite's own schema
and rows copied: image ids, cameras, rigs and frames are the database's), so it grows with the
batch, not with the footage; the batches live in a folder beside the database and go when merged.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

BATCHES_PER_WORKER = 3
"""batches per worker: the last batch to finish waits for less"""
FEATURE_TABLES = ("keypoints", "descriptors")
"""the database's tables of per-image features (COLMAP's schema): a batch copies only its images'"""
MIN_PAIRS_PER_BATCH = 100
"""fewer pairs than this a batch are matched in this process (a process start costs more)"""


def sequential_pairs(names: list[str], overlap: int) -> list[tuple[str, str]]:
    """COLMAP's sequential pairs (linear overlap): each image with the next `overlap` in `names`'
    order."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 : i + 1 + overlap]]


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


@dataclass(frozen=True)
class MatchBatch:
    index: int
    database: Path
    """the database with every image's features (read only by the batch)"""
    out_dir: Path
    pairs: tuple[tuple[str, str], ...]
    seed: int


def matcher_options(pycolmap, seed: int):
    """(FeatureMatchingOptions, TwoViewGeometryOptions) of every matcher: one thread (the CPU
    matcher on several gave other bytes in one run of three on a 300-frame circuit; each pair on
    its own is matched alike in any order) and the RANSAC seed."""
    matching, verification = pycolmap.FeatureMatchingOptions(), pycolmap.TwoViewGeometryOptions()
    matching.num_threads = 1
    verification.ransac.random_seed = seed
    return matching, verification


def match_batch(batch: MatchBatch) -> Path:
    """Match and verify `batch.pairs` on one thread in a copy of the database; returns the copy."""
    import pycolmap

    batch.out_dir.mkdir(parents=True, exist_ok=True)
    copy = batch.out_dir / f"batch_{batch.index:04d}.db"
    partial = copy.with_name(copy.name + ".partial")
    partial.unlink(missing_ok=True)
    _batch_database(batch.database, partial, {name for pair in batch.pairs for name in pair})
    pair_list = batch.out_dir / f"batch_{batch.index:04d}.txt"
    pair_list.write_text("".join(f"{a} {b}\n" for a, b in batch.pairs))
    matching, verification = matcher_options(pycolmap, batch.seed)
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pair_list)
    pycolmap.match_image_pairs(
        partial,
        matching_options=matching,
        pairing_options=pairing,
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )
    os.replace(partial, copy)
    return copy


def _batch_database(database: Path, out: Path, names: set[str]) -> None:
    """A database at `out` with everything of `database` but the keypoints and descriptors of the
    images outside `names` (a batch needs only its own images' features: a copy of the whole
    database grows with the footage). SQLite's own schema text and rows are copied, so image ids,
    cameras, rigs and frames are the database's."""
    import sqlite3

    src = sqlite3.connect(f"file:{database}?mode=ro", uri=True)
    try:
        schema = [
            sql
            for (sql,) in src.execute(
                "SELECT sql FROM sqlite_master WHERE sql IS NOT NULL AND name NOT LIKE 'sqlite_%' "
                "ORDER BY rowid"
            )
        ]
        tables = [
            t
            for (t,) in src.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'"
            )
        ]
        version = src.execute("PRAGMA user_version").fetchone()[0]
        keep = [(i,) for i, n in src.execute("SELECT image_id, name FROM images") if n in names]
    finally:
        src.close()
    dst = sqlite3.connect(out)
    try:
        for sql in schema:
            dst.execute(sql)
        dst.execute(f"PRAGMA user_version = {int(version)}")
        dst.execute("ATTACH DATABASE ? AS source", (str(database),))
        dst.execute("CREATE TEMP TABLE batch_images (image_id INTEGER PRIMARY KEY)")
        dst.executemany("INSERT INTO batch_images VALUES (?)", keep)
        for table in tables:
            where = (
                " WHERE image_id IN (SELECT image_id FROM batch_images)" if table in FEATURE_TABLES else ""
            )
            dst.execute(f'INSERT INTO main."{table}" SELECT * FROM source."{table}"{where}')
        dst.commit()
    finally:
        dst.close()


def match_in_batches(
    database: Path, pairs: list[tuple[str, str]], seed: int, execution, workers: int
) -> dict[str, float]:
    """Match `pairs` (image names) into `database` as batches on `execution`'s executor (at most
    `workers` at once); returns {"match": seconds}."""
    import pycolmap
    from tqdm import tqdm

    from ..executors import map_jobs

    t0 = time.perf_counter()
    database = Path(database)
    count = max(1, min(workers * BATCHES_PER_WORKER, len(pairs) // MIN_PAIRS_PER_BATCH))
    bounds = [round(k * len(pairs) / count) for k in range(count + 1)]
    work = database.parent / f".{database.name}.match"
    shutil.rmtree(work, ignore_errors=True)
    batches = [
        MatchBatch(k, database, work, tuple(pairs[bounds[k] : bounds[k + 1]]), seed) for k in range(count)
    ]
    bar = tqdm(
        total=count,
        unit="batch",
        desc="sfm matching",
        disable=None if execution.progress is None else not execution.progress,
    )
    copies = []
    try:
        for copy in map_jobs(
            match_batch, batches, execution.backend, workers, execution.ray_address, "sfm matching"
        ):
            copies.append(copy)
            bar.update(1)
        bar.close()
        _merge_rows(pycolmap, database, sorted(copies))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    log.info("sfm matching: %d pairs in %d batches", len(pairs), count)
    return {"match": time.perf_counter() - t0}


def _merge_rows(pycolmap, database: Path, copies: list[Path]) -> None:
    """Every batch's matches and two-view geometries into `database`, one batch's rows in memory at
    a time (both tables are keyed by pair id, so the order of writing does not show; the image ids
    are the database's own, copied with its images)."""
    db = pycolmap.Database.open(str(database))
    try:
        for copy in copies:
            batch = pycolmap.Database.open(str(copy))
            try:
                matches = dict(zip(*batch.read_all_matches(), strict=True))
                geometries = dict(zip(*batch.read_two_view_geometries(), strict=True))
            finally:
                batch.close()
            with pycolmap.DatabaseTransaction(db):
                for pair_id in sorted(matches):
                    db.write_matches(*pycolmap.pair_id_to_image_pair(pair_id), matches[pair_id])
                for pair_id in sorted(geometries):
                    db.write_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id), geometries[pair_id])
    finally:
        db.close()
