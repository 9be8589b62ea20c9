"""render-trajectory end to end on the tiny procedural city: shards, reader, resume, determinism."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from farsight_data.dataset.shards import DatasetReader
from farsight_data.fileio import machine_info
from farsight_data.render import render_trajectory as rt
from farsight_data.render.render_trajectory import Execution, RenderTrajectoryConfig, render_trajectories
from farsight_data.semantics import BUILDING, GROUND, SKY


def test_dataset_contract(tiny_dataset):
    info = json.loads((tiny_dataset / "dataset.json").read_text())
    assert info["format"] == "farsight-dataset/1" and info["n_samples"] == 24
    assert not (tiny_dataset / "progress.json").exists()
    names = [s["file"] for s in info["shards"]]
    assert "shards/highrise-west-center-00000.tar" in names and len(names) == 8  # 4 trajectories x 2 shards
    assert info["provenance"]["versions"]["pyrender"] and info["identity"]["config"]["seed"] == 1
    assert info["provenance"]["machine"] == machine_info() and machine_info()["cores"] >= 1
    reader = DatasetReader(tiny_dataset)
    assert len(reader) == 24 and len(reader.keys()) == 24
    s = reader.get("highrise-west-center-00003")
    assert s.rgb.shape == (480, 640, 3) and s.rgb.dtype == np.uint8
    assert s.depth_m.shape == (480, 640) and s.depth_m.dtype == np.float32
    assert s.semantics.dtype == np.uint8
    for field in (
        "K",
        "cam_to_world",
        "width",
        "height",
        "near",
        "far",
        "city",
        "trajectory",
        "frame_index",
        "depth_type",
        "semantics_classes",
        "scale_m_per_unit",
        "alignment_residual_m",
    ):
        assert field in s.meta, field
    assert s.meta["trajectory"] == "west-center" and s.meta["frame_index"] == 3 and s.meta["far"] == 1000.0


def test_frames_look_like_a_city(tiny_dataset):
    for s in list(DatasetReader(tiny_dataset))[::5]:
        classes = set(np.unique(s.semantics))
        assert {SKY, GROUND, BUILDING} <= classes
        assert s.rgb.std() > 20  # not blank
        facade = s.semantics == BUILDING
        grey = s.rgb.astype(float).mean(axis=2)
        # textures show: a facade is not a flat shade (windows, panes, bricks)
        assert facade.sum() > 5000 and grey[facade].std() > 8
        assert np.all(s.depth_m[s.semantics == SKY] == 0)
        assert np.all(s.depth_m[s.semantics != SKY] > 0)
        assert s.depth_m.max() <= 1000.0


def test_shards_read_back_with_webdataset(tiny_dataset):
    import webdataset as wds

    urls = [str(p) for p in DatasetReader(tiny_dataset).shard_paths]
    keys = [sample["__key__"] for sample in wds.WebDataset(urls, shardshuffle=False)]
    assert sorted(keys) == sorted(DatasetReader(tiny_dataset).keys()) and len(set(keys)) == 24
    first = next(iter(wds.WebDataset(urls[:1], shardshuffle=False)))
    assert set(first) >= {"__key__", "rgb.png", "depth.exr", "sem.png", "json"}


def test_torch_adapter_iterates_every_sample_once(tiny_dataset):
    import torch

    from farsight_data.dataset.torch_data import ShardDataset

    loader = torch.utils.data.DataLoader(ShardDataset(tiny_dataset), batch_size=4, num_workers=2)
    keys = []
    for batch in loader:
        assert batch["rgb"].shape[1:] == (3, 480, 640) and batch["depth"].dtype == torch.float32
        assert torch.equal(batch["valid"], batch["depth"] > 0)
        keys += batch["key"]
    assert sorted(keys) == sorted(DatasetReader(tiny_dataset).keys())
    subset = {keys[0], keys[5]}
    assert {b["key"] for b in ShardDataset(tiny_dataset, keys=subset)} == subset


def test_same_seed_gives_identical_bytes(tiny_city, tiny_dataset, tmp_path):
    render_trajectories(
        tiny_city,
        tmp_path / "again",
        None,
        RenderTrajectoryConfig(samples_per_shard=4, seed=1),
        progress=False,
    )
    for a in sorted((tiny_dataset / "shards").iterdir()):
        assert a.read_bytes() == (tmp_path / "again" / "shards" / a.name).read_bytes(), a.name
    assert (tiny_dataset / "dataset.json").read_bytes() == (tmp_path / "again" / "dataset.json").read_bytes()


@pytest.mark.parametrize("workers", [1, 2])
def test_resume_after_interruption_gives_the_same_dataset(
    tiny_city, tiny_dataset, tmp_path, monkeypatch, workers
):
    out = tmp_path / "ds"
    config = RenderTrajectoryConfig(samples_per_shard=4, seed=1)
    execution = Execution(workers=workers)
    real_write, calls = rt._write_shard_file, []

    def write_then_die(path, data):
        calls.append(path)
        if len(calls) == 4:
            real_write(path, data[: len(data) // 2])  # half-written temporary file, then the "kill"
            raise KeyboardInterrupt
        real_write(path, data)

    monkeypatch.setattr(rt, "_write_shard_file", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        render_trajectories(tiny_city, out, None, config, progress=False, execution=execution)
    assert not (out / "dataset.json").exists()
    progress = json.loads((out / "progress.json").read_text())
    assert len(progress["shards"]) == 3
    assert not list((out / "shards").glob(".*.tmp"))  # the partial shard did not survive
    # corrupt one finished shard: resume must notice its sha256 and render it again
    *kept, victim = sorted(progress["shards"].values(), key=lambda r: r["file"])
    (out / victim["file"]).write_bytes(b"garbage")
    monkeypatch.setattr(rt, "_write_shard_file", real_write)
    summary = render_trajectories(tiny_city, out, None, config, progress=False, execution=execution)
    assert summary.shards_reused == 2
    assert summary.frames_rendered == 24 - sum(r["samples"] for r in kept)
    assert (out / "dataset.json").read_bytes() == (tiny_dataset / "dataset.json").read_bytes()
    for a in sorted((tiny_dataset / "shards").iterdir()):
        assert a.read_bytes() == (out / "shards" / a.name).read_bytes()
    again = render_trajectories(tiny_city, out, None, config, progress=False)
    assert again.already_complete and again.frames_rendered == 0


def test_range_output_is_ray_distance(tiny_city, tmp_path):
    from farsight_data.city import TrajectorySpec, load_city

    config = RenderTrajectoryConfig(write_range=True)
    city = load_city(tiny_city)
    spec = (TrajectorySpec("south", "center", 2, 1.7),)
    render_trajectories(tiny_city, tmp_path / "r", spec, config, progress=False)
    s = next(iter(DatasetReader(tmp_path / "r")))
    assert s.range_m is not None and city.name in s.key
    rays = np.linalg.inv(s.K) @ np.array([639.5, 0.5, 1.0])
    assert np.isclose(s.range_m[0, 639], s.depth_m[0, 639] * np.linalg.norm(rays), rtol=1e-6)
    assert np.all(s.range_m >= s.depth_m)
    assert np.isclose(s.range_m[240, 320], s.depth_m[240, 320], rtol=1e-5)


def test_overwrite_replaces_a_finished_dataset(tiny_city, tiny_dataset, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(tiny_dataset, out)
    summary = render_trajectories(
        tiny_city,
        out,
        None,
        RenderTrajectoryConfig(samples_per_shard=12, seed=1),
        overwrite=True,
        progress=False,
    )
    assert summary.shards_total == 4 and len(list((out / "shards").iterdir())) == 4
    # the summary splits the time: the frames' part (renderers started, frames drawn, shards
    # written) and the set-up around it
    assert 0 < summary.frames_seconds < summary.seconds
    (line,) = summary.lines()
    setup = summary.seconds - summary.frames_seconds
    assert f"{24 / summary.frames_seconds:.2f} frames/s after {setup:.1f} s of set-up" in line, line
