"""Chunked structure from motion (reconstruct/sfm_chunks.py) on a fly-over the test films itself.

60 frames at 320x240 of the garden city from 120 m up, pitched 40 degrees down, along a gentle
curve, saved as a numbered image sequence (matched sequentially). Mapped as 3 chunks of 27 frames
(10-11 shared a boundary), merged and bundle-adjusted, the camera centres agree with one mapper
over all 60 frames and with the true cameras; 1 and 2 workers give the same bytes; a run killed
after two chunks remaps only the third. A blank stretch of footage is a gap named in the manifest,
and a seed in it is one error naming the gap. Measured values in the comments.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from farsight_data.errors import FarsightError
from farsight_data.executors import Execution
from farsight_data.reconstruct import sfm_chunks
from farsight_data.reconstruct.quality import centre_agreement
from farsight_data.reconstruct.sfm import SfmConfig, load_views, run_sfm
from farsight_data.reconstruct.sfm_chunks import plan_chunks

N_FRAMES = 60
MATCHED = 6
"""each frame matched with the next 6 (the default 10 costs more matching and changes nothing here)"""
CHUNKED = SfmConfig(overlap=MATCHED, reproducible=True, chunk_frames=27, chunk_overlap=10)


def _fly_over(n: int) -> list[np.ndarray]:
    from farsight_data.render.camera import look_pose

    poses = []
    for k in range(n):
        t = k / (n - 1)
        heading = np.arctan2(80 * np.pi * np.cos(np.pi * t), 600)
        poses.append(
            look_pose(np.array([-300 + 600 * t, 80 * np.sin(np.pi * t), 120.0]), heading, np.radians(-40))
        )
    return poses


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    from PIL import Image

    from farsight_data.city import load_city
    from farsight_data.render.camera import Intrinsics
    from farsight_data.render.procedural import ProceduralCityConfig, generate_city
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    root = tmp_path_factory.mktemp("fly_over")
    generate_city(ProceduralCityConfig(style="garden", size_m=1200.0, seed=5, frames=4), root / "truth")
    images = root / "images"
    images.mkdir()
    poses = _fly_over(N_FRAMES)
    with CityRenderer(
        load_city(root / "truth"), RenderConfig(Intrinsics(320, 240, 220.0, 220.0, 160.0, 120.0))
    ) as r:
        for k, pose in enumerate(poses):
            Image.fromarray(r.render(pose).rgb).save(images / f"frame_{k:06d}.jpg", quality=92)
    names = sorted(p.name for p in images.iterdir())
    return root, images, names, np.array([p[:3, 3] for p in poses])


def _centres(sfm_dir) -> dict[str, np.ndarray]:
    views, _ = load_views(sfm_dir / "sparse")
    return {name: -v.world_to_cam[:, :3].T @ v.world_to_cam[:, 3] for name, v in views.items()}


def test_chunks_cover_the_sequence_with_the_overlap_asked_for():
    names = [f"f{i}" for i in range(60)]
    chunks = plan_chunks(names, 27, 10)
    assert [(c.first, len(c.names)) for c in chunks] == [(0, 27), (16, 27), (33, 27)]
    assert chunks[-1].names[-1] == "f59"
    for a, b in zip(chunks, chunks[1:], strict=False):
        assert len(set(a.names) & set(b.names)) >= 10
    assert plan_chunks(names[:20], 27, 10) == [sfm_chunks.Chunk(0, 0, tuple(names[:20]))]
    many = plan_chunks([f"f{i}" for i in range(1000)], 100, 10)
    assert len(many) == 11 and all(len(c.names) == 100 for c in many)
    assert min(len(set(a.names) & set(b.names)) for a, b in zip(many, many[1:], strict=False)) >= 10


@pytest.mark.parametrize(
    "fields", [{"chunk_overlap": 2}, {"chunk_frames": 12, "chunk_overlap": 10}, {"chunk_frames": 30.5}]
)
def test_chunk_settings_that_cannot_link_are_refused(fields):
    with pytest.raises(FarsightError, match="chunk"):
        SfmConfig(**fields)


@pytest.mark.slow
def test_a_fly_over_in_three_chunks_matches_one_model_and_resumes(footage, monkeypatch):
    root, images, names, truth = footage
    single = run_sfm(images, names, root / "single", "images", SfmConfig(overlap=MATCHED), (320, 240))
    assert single.registered == N_FRAMES

    # a run killed while mapping its third chunk keeps the two it finished
    real = sfm_chunks.map_chunk

    def killed_at_the_third(job):
        if job.chunk.index == 2:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(sfm_chunks, "map_chunk", killed_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        run_sfm(images, names, root / "one", "images", CHUNKED, (320, 240), Execution(workers=1))
    assert not (root / "one").exists()  # nothing that looks finished
    # the two-worker run below starts from the same database, with no chunk mapped
    shutil.copytree(root / "one.chunks", root / "two.chunks", ignore=shutil.ignore_patterns("chunk_*"))
    monkeypatch.setattr(sfm_chunks, "map_chunk", real)
    resumed = run_sfm(images, names, root / "one", "images", CHUNKED, (320, 240), Execution(workers=1))
    manifest = json.loads((root / "one" / "manifest.json").read_text())
    assert manifest["chunks"]["mapped_this_run"] == 1  # only the chunk the kill cut off
    assert "extract" not in resumed.seconds  # the database was reused too
    assert manifest["chunks"]["merged"] == [0, 1, 2] and manifest["chunks"]["gaps"] == []
    assert [c["registered"] for c in manifest["chunks"]["per_chunk"]] == [27, 27, 27]
    assert not (root / "one.chunks").exists()  # the work folder goes once the model is written
    assert resumed.registered == N_FRAMES
    assert "3 of 3 chunks merged by shared frames (10-11 a boundary" in resumed.chunks

    # the merged model against one mapper over every frame, and against the true cameras
    # (measured: a median 0.026%, max 0.054% of the extent from one model's; 0.069% / 0.19% from the
    # truth, where one model is 0.057%; aligned by camera centres instead of points: 0.080% / 0.20%)
    median, worst = centre_agreement(_centres(root / "one"), _centres(root / "single"))
    assert median < 0.0006 and worst < 0.0015, (median, worst)
    median, worst = centre_agreement(_centres(root / "one"), dict(zip(names, truth, strict=True)))
    assert median < 0.0015 and worst < 0.004, (median, worst)

    # two workers: the same bytes
    two = run_sfm(images, names, root / "two", "images", CHUNKED, (320, 240), Execution(workers=2))
    assert json.loads((root / "two" / "manifest.json").read_text())["chunks"]["mapped_this_run"] == 3
    assert "extract" not in two.seconds
    for part in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (root / "two" / "sparse" / part).read_bytes() == (root / "one" / "sparse" / part).read_bytes()


@pytest.mark.slow
def test_a_blank_stretch_is_a_gap_and_a_seed_in_it_names_the_gap(footage, tmp_path, monkeypatch):
    from farsight_data.cli import main
    from farsight_data.geo.geodesy import GeoPoint, enu_to_geodetic
    from farsight_data.reconstruct import sfm_chunks
    from farsight_data.reconstruct.routes import footage as footage_route

    root, images, names, truth = footage
    names = names[:45]  # a sequence still (more than 40 numbered frames), in 4 chunks of 16
    blanked = tmp_path / "images"
    blanked.mkdir()
    from PIL import Image

    for k, name in enumerate(names):
        if k < 31:
            shutil.copy(images / name, blanked / name)
        else:  # the camera's lens cap for the last 14 frames
            Image.fromarray(np.full((240, 320, 3), 128, np.uint8)).save(blanked / name, quality=92)
    origin = GeoPoint(47.6, -122.3, 50.0)
    lines = ['city = "gap"', "[origin]", f"lat = {origin.lat}", f"lon = {origin.lon}", f"alt = {origin.alt}"]
    for k in (0, 10, 20, 40):
        lat, lon, alt = (float(v) for v in enu_to_geodetic(truth[k][None], origin)[0])
        lines += ["[[seeds]]", f'name = "s{k}"', f"lat = {lat!r}", f"lon = {lon!r}", f"alt = {alt!r}"]
        lines.append(f'frame = "{names[k]}"')
    seeds = tmp_path / "seeds.toml"
    seeds.write_text("\n".join(lines) + "\n")
    args = ["build-city", "--images", str(blanked), "--seeds", str(seeds), "--out", str(tmp_path / "city")]
    args += ["--chunk-frames", "16", "--chunk-overlap", "4", "--reproducible", "--workers", "1"]
    hashed = []  # every frame is read once for its sha256: the route's SfM key hands them on

    def counted(path, _real=footage_route.sha256_file):
        hashed.append(Path(path).name)
        return _real(path)

    for module in (footage_route, sfm_chunks):
        monkeypatch.setattr(module, "sha256_file", counted)
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    error = [line for line in result.output.splitlines() if line.startswith("error")]
    assert len(error) == 1
    assert "seed 's40'" in error[0] and "chunk 3 (frames 29-44) registered no model" in error[0]
    # the SfM stage itself finished: the gap is in its manifest, the rest merged
    manifest = json.loads((tmp_path / "city" / "sfm" / "manifest.json").read_text())
    assert manifest["chunks"]["gaps"] == ["chunk 3 (frames 29-44) registered no model"]
    assert manifest["chunks"]["merged"] == [0, 1, 2]
    assert manifest["registered"] == 31
    assert not (tmp_path / "city" / "city.json").exists()
    frames = [n for n in hashed if n.endswith(".jpg")]
    assert sorted(frames) == sorted(names), sorted(set(frames) ^ set(names))


# --- matching that scales: retrieval with a vocabulary tree trained on the footage (retrieval.py)


def test_the_vocabulary_size_and_its_training_sample():
    from farsight_data.reconstruct.retrieval import MAX_WORDS, MIN_WORDS, training_sample, word_count

    assert word_count(0) == MIN_WORDS and word_count(10**9) == MAX_WORDS
    assert word_count(103_244) == 1024  # the Lund photographs: 64 descriptors a word at most
    assert word_count(2048 * 64) == 2048 and word_count(2048 * 64 - 1) == 1024
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (n, 128), dtype=np.uint8) for n in (4000, 100, 0, 900)]
    sample = training_sample(images, limit=1000)
    assert sample.dtype == np.float32 and len(sample) == 1000
    # every image gives the same share: the small ones are not crowded out by the large one
    first_rows = [img[0].astype(np.float32) for img in images if len(img)]
    for row in first_rows:
        assert (sample == row).all(axis=1).any()
    assert len(training_sample(images, limit=10**6)) == 5000  # all of them when they fit


def test_a_set_with_too_few_features_for_a_vocabulary_is_one_clear_error(tmp_path):
    import pycolmap
    from PIL import Image

    from farsight_data.reconstruct.retrieval import build_vocabulary

    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    images.mkdir()
    for k in range(3):
        Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(images / f"{k}.png")
    db = tmp_path / "database.db"
    pycolmap.extract_features(db, images, device=pycolmap.Device.cpu)
    with pytest.raises(FarsightError, match="too few to train a vocabulary.*--matcher exhaustive"):
        build_vocabulary(db, tmp_path / "vocabulary.bin", 0)
    assert not list(tmp_path.glob("vocabulary.bin*"))  # nothing that looks like a tree


@pytest.mark.slow
def test_an_unordered_set_matched_by_retrieval_registers_like_the_sequence(footage, tmp_path):
    """The fly-over's frames under names that say nothing of their order: retrieval matching (its
    own vocabulary, never a download) registers every frame, with the cameras where they were;
    the same database gives the same tree; loop detection adds pairs beyond the sequential window.
    Measured: 60 / 60 registered, centres a median 0.037% (max 0.16%) of the extent from the truth
    (the sequence matched sequentially and mapped alike: 0.057%); tree 4.6 s, matching 6.2 s."""
    import hashlib

    import pycolmap

    from farsight_data.reconstruct.retrieval import build_vocabulary
    from farsight_data.reconstruct.sfm import build_database

    root, images, names, truth = footage
    shuffled = tmp_path / "images"
    shuffled.mkdir()
    renamed = {}
    for name in names:
        new = hashlib.sha256(name.encode()).hexdigest()[:12] + ".jpg"
        shutil.copy(images / name, shuffled / new)
        renamed[new] = name
    config = SfmConfig(matcher="retrieval", retrieval_images=8, reproducible=True)
    result = run_sfm(shuffled, sorted(renamed), tmp_path / "sfm", "images", config, (320, 240))
    assert result.registered == N_FRAMES
    assert (tmp_path / "sfm" / "vocabulary.bin").exists() and "vocabulary" in result.seconds
    centres = {renamed[k]: v for k, v in _centres(tmp_path / "sfm").items()}
    median, worst = centre_agreement(centres, dict(zip(names, truth, strict=True)))
    assert median < 0.002 and worst < 0.006, (median, worst)

    again = build_vocabulary(tmp_path / "sfm" / "database.db", tmp_path / "again.bin", config.seed)
    assert again.path.read_bytes() == (tmp_path / "sfm" / "vocabulary.bin").read_bytes()

    def pair_gaps(db) -> set[int]:
        database = pycolmap.Database.open(str(db))
        try:
            order = {im.image_id: names.index(im.name) for im in database.read_all_images()}
            pair_ids, _ = database.read_two_view_geometry_num_inliers()
        finally:
            database.close()
        return {abs(order[a] - order[b]) for a, b in map(pycolmap.pair_id_to_image_pair, pair_ids)}

    sequence = names[:40]
    for loop in (False, True):
        db = tmp_path / f"loop{loop}" / "database.db"
        db.parent.mkdir()
        build_database(db, images, sequence, "sequential", SfmConfig(overlap=MATCHED, loop_detection=loop))
        gaps = pair_gaps(db)
        if loop:
            assert max(gaps) > MATCHED and (db.parent / "vocabulary.bin").exists()
        else:
            assert max(gaps) == MATCHED and not (db.parent / "vocabulary.bin").exists()


# --- matching spread over the executors (sfm_matching.py)


def _rows(db) -> dict:
    """Every pair's raw matches and two-view geometry in a database, as bytes by image names."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    try:
        names = {im.image_id: im.name for im in database.read_all_images()}
        rows = {}

        def pair(pair_id) -> tuple[str, str]:
            return tuple(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))

        for pair_id, m in zip(*database.read_all_matches(), strict=True):
            rows[("matches", *pair(pair_id))] = m.tobytes()
        for pair_id, g in zip(*database.read_two_view_geometries(), strict=True):
            parts = [str(g.config).encode(), g.inlier_matches.tobytes()]
            parts += [b"-" if x is None else x.tobytes() for x in (g.F, g.E, g.H)]
            rows[("geometry", *pair(pair_id))] = b"|".join(parts)
    finally:
        database.close()
    return rows


@pytest.mark.slow
def test_matching_in_batches_on_two_workers_writes_the_rows_of_one_process(footage, tmp_path):
    """Sequential and exhaustive pairs matched as batches in worker processes: the same matches and
    geometries, byte for byte, as one process over every pair (the mapper reads nothing else)."""
    from farsight_data.reconstruct.sfm import build_database

    root, images, names, truth = footage
    config = SfmConfig(overlap=MATCHED)
    for matcher, frames in (("sequential", names), ("exhaustive", names[:21])):
        serial, batched = tmp_path / f"{matcher}1.db", tmp_path / f"{matcher}2.db"
        build_database(serial, images, frames, matcher, config)
        seconds = build_database(batched, images, frames, matcher, config, None, Execution(workers=2))
        assert "match" in seconds
        one, two = _rows(serial), _rows(batched)
        pairs = {k[1:] for k in one}
        if matcher == "sequential":  # every neighbouring pair matches: all 339 have their rows
            assert len(pairs) == len(frames) * MATCHED - MATCHED * (MATCHED + 1) // 2
        else:  # of the 210, the frames far apart along the flight share no features (measured: 193)
            assert len(pairs) > 150
        assert one == two
        assert not any(p.name.endswith(".match") for p in tmp_path.iterdir())  # the batches' copies go
