"""Rendering split over processes, Ray actors and scheduler array jobs gives the serial run's bytes."""

from __future__ import annotations

import json
import os

import pytest
from hypothesis import given
from hypothesis import strategies as st

from farsight_data.city import TrajectorySpec, load_city
from farsight_data.errors import FarsightError
from farsight_data.executors import Execution
from farsight_data.render.render_trajectory import (
    Partition,
    RenderTrajectoryConfig,
    partition,
    render_trajectories,
)

CONFIG = RenderTrajectoryConfig(samples_per_shard=4, seed=1)  # as the tiny_dataset fixture


def assert_same_dataset(a, b):
    assert (a / "dataset.json").read_bytes() == (b / "dataset.json").read_bytes()
    names = sorted(p.name for p in (a / "shards").iterdir())
    assert names == sorted(p.name for p in (b / "shards").iterdir())
    for name in names:
        assert (a / "shards" / name).read_bytes() == (b / "shards" / name).read_bytes(), name
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())


def test_worker_processes_match_the_serial_run(tiny_city, tiny_dataset, tmp_path):
    summary = render_trajectories(
        tiny_city, tmp_path / "par", None, CONFIG, progress=False, execution=Execution(workers=2)
    )
    assert summary.frames_rendered == 24
    assert summary.render_pids and os.getpid() not in summary.render_pids  # rendered in worker processes
    assert_same_dataset(tiny_dataset, tmp_path / "par")


@given(n=st.integers(0, 12), k=st.integers(1, 6))
def test_partitions_cover_every_trajectory_once(n, k):
    trajectories = tuple(TrajectorySpec(f"s{i}", f"e{i}") for i in range(n))
    parts = [partition(trajectories, i, k) for i in range(k)]
    flat = [t for part in parts for t in part]
    assert sorted(flat, key=lambda t: t.name) == sorted(trajectories, key=lambda t: t.name)
    assert len(flat) == len(set(flat))


def test_array_job_parts_share_one_output_and_the_last_writes_dataset_json(tiny_city, tiny_dataset, tmp_path):
    out = tmp_path / "parts"
    n_traj = len(load_city(tiny_city).trajectories)
    k = 3
    assert n_traj > k  # some part renders more than one trajectory
    frames = 0
    for i in (2, 0, 1):  # any order, as a scheduler runs them
        done_before = (out / "dataset.json").exists()
        assert not done_before
        s = render_trajectories(
            tiny_city,
            out,
            None,
            CONFIG,
            progress=False,
            execution=Execution(workers=1),
            partition=Partition(i, k),
        )
        frames += s.frames_rendered
        assert s.part == f"part-{i:05d}-of-{k:05d}"
    assert frames == 24 and s.parts_waiting == 0
    assert_same_dataset(tiny_dataset, out)


def test_an_unfinished_part_resumes_in_a_whole_run(tiny_city, tiny_dataset, tmp_path):
    out = tmp_path / "mixed"
    s = render_trajectories(
        tiny_city,
        out,
        None,
        CONFIG,
        progress=False,
        execution=Execution(workers=1),
        partition=Partition(1, 2),
    )
    assert s.parts_waiting == 1 and not (out / "dataset.json").exists()
    whole = render_trajectories(tiny_city, out, None, CONFIG, progress=False, execution=Execution(workers=1))
    assert whole.shards_reused == s.shards_total and whole.frames_rendered == 24 - s.frames_rendered
    assert_same_dataset(tiny_dataset, out)


def test_ray_local_cluster_matches_the_serial_run(tiny_city, tiny_dataset, tmp_path):
    import ray  # in requirements-dev.lock: make setup installs it

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        summary = render_trajectories(
            tiny_city, tmp_path / "ray", None, CONFIG, progress=False, execution=Execution(backend="ray")
        )
    finally:
        ray.shutdown()
    assert summary.frames_rendered == 24
    assert summary.render_pids and os.getpid() not in summary.render_pids  # rendered by Ray actors
    assert_same_dataset(tiny_dataset, tmp_path / "ray")


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"workers": 0}, "^workers must be >= 1"),
        ({"part": 3, "parts": 3}, "^part must be in 0..2"),
        ({"parts": 0}, "^parts must be >= 1"),
        ({"backend": "spark"}, "unknown execution backend"),
    ],
)
def test_bad_execution_settings_cannot_be_made(settings, message):
    kind = Partition if {"part", "parts"} & set(settings) else Execution
    with pytest.raises(FarsightError, match=message):
        kind(**settings)


def test_overwrite_is_refused_for_one_part(tiny_city, tiny_dataset, tmp_path):
    out = tmp_path / "p"
    render_trajectories(
        tiny_city,
        out,
        None,
        CONFIG,
        progress=False,
        execution=Execution(workers=1),
        partition=Partition(0, 2),
    )
    before = json.loads(next((out / "parts").glob("*.json")).read_text())
    with pytest.raises(FarsightError, match="delete the other parts' work"):
        render_trajectories(
            tiny_city,
            out,
            None,
            CONFIG,
            overwrite=True,
            progress=False,
            execution=Execution(workers=1),
            partition=Partition(1, 2),
        )
    assert json.loads(next((out / "parts").glob("*.json")).read_text()) == before


def test_render_trajectory_cli_rejects_a_part_out_of_range(tiny_city, tmp_path):
    from click.testing import CliRunner

    from farsight_data.cli import main

    args = ["render-trajectory", "--city", str(tiny_city), "--all", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(main, [*args, "--part", "2", "--parts", "2"])
    assert result.exit_code == 2 and "--part must be in 0..1" in result.output
    # the old names still work for one release, with a deprecation message
    old = CliRunner().invoke(main, [*args, "--shard-index", "2", "--num-shards", "2"])
    assert old.exit_code == 2 and "--part must be in 0..1" in old.output
    assert "--shard-index is deprecated" in old.output and "use --part" in old.output
    both = CliRunner().invoke(main, [*args, "--part", "1", "--shard-index", "1", "--parts", "2"])
    assert both.exit_code == 2 and "give --part only" in both.output
    result = CliRunner().invoke(main, [*args, "--backend", "spark"])
    assert result.exit_code == 2 and "spark" in result.output
    assert not (tmp_path / "o").exists()


def test_an_error_about_a_setting_names_the_option_on_the_command_line(tiny_city, tmp_path):
    """The library names the setting (max_frames), the command line shows the option that sets it
    (--max-frames), and nothing else in the message is rewritten."""
    from click.testing import CliRunner

    from farsight_data.cli import main

    with pytest.raises(FarsightError, match="^max_frames must be an integer"):
        Partition(max_frames=0)
    args = ["render-trajectory", "--city", str(tiny_city), "--all", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(main, [*args, "--max-frames", "0"])
    assert result.exit_code == 2 and "error: --max-frames must be an integer in [1," in result.output
    assert "max_frames" not in result.output
    # the guard itself: more frames planned for this part than max_frames, before anything is written
    frames = sum(t.frames for t in load_city(tiny_city).trajectories)
    result = CliRunner().invoke(main, [*args, "--max-frames", str(frames - 1)])
    assert result.exit_code == 2, result.output
    assert f"{frames:,} frames to render, more than --max-frames {frames - 1:,}" in result.output
    assert not (tmp_path / "o").exists()
    result = CliRunner().invoke(main, [*args, "--max-frames", str(frames), "--workers", "1"])
    assert result.exit_code == 0, result.output


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_a_setting_a_recipe_can_give_is_named_as_a_setting(tiny_dataset, tmp_path):
    """device comes from a recipe's [[models]] as well as from --device: the library's message
    names the setting, the command line's the option."""
    from click.testing import CliRunner

    from farsight_data.cli import main
    from farsight_data.learn.train import TrainConfig, train

    config = TrainConfig(model="cnn", max_steps=1, device="cuda")
    with pytest.raises(FarsightError, match="^device cuda: torch sees no CUDA GPU"):
        train([tiny_dataset], tmp_path / "lib", config)
    args = ["train", "--model", "cnn", "--data", str(tiny_dataset), "--out", str(tmp_path / "cli")]
    result = CliRunner().invoke(main, [*args, "--max-steps", "1", "--device", "cuda"])
    assert result.exit_code == 2 and "error: --device cuda: torch sees no CUDA GPU" in result.output
