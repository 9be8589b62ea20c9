"""Data-parallel training: two gloo processes on the CPU give the single-process run (same global batch)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from farsight_data.learn.train import TrainConfig, read_log, train

# rgb2d without input corruption or dropped modalities: a step is deterministic given the batch
SETTINGS = {"hidden": 256, "corruption": 0.0, "missing_modalities": False}
STEPS = 6


def _single(tiny_dataset, out):
    config = TrainConfig(
        model="rgb2d",
        model_config=SETTINGS,
        split="random:0.5",
        width=60,
        height=18,
        batch_size=4,
        max_steps=STEPS,
        seed=3,
    )
    return train([tiny_dataset], out, config, progress=False)


def _nproc_cli(tiny_dataset, out, nproc=2, extra=()):
    cmd = [
        sys.executable, "-m", "farsight_data.cli", "train", "--model", "rgb2d",
        "--data", str(tiny_dataset), "--out", str(out), "--split", "random:0.5",
        "--width", "60", "--height", "18", "--batch-size", "4", "--max-steps", str(STEPS),
        "--seed", "3", "--set", "hidden=256", "--set", "corruption=0.0", "--set", "missing_modalities=false",
        "--nproc", str(nproc), *extra,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


def test_two_gloo_processes_match_one_process(tiny_dataset, tmp_path):
    _single(tiny_dataset, tmp_path / "one")
    done = _nproc_cli(tiny_dataset, tmp_path / "two")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "trained rgb2d: step 6" in done.stdout
    assert json.loads((tmp_path / "two" / "config.json").read_text())["processes"] == 2
    one, two = read_log(tmp_path / "one"), read_log(tmp_path / "two")
    assert [r["step"] for r in two] == list(range(1, STEPS + 1))  # one log, written by process 0
    np.testing.assert_allclose([r["loss"] for r in two], [r["loss"] for r in one], rtol=1e-5)
    a = torch.load(tmp_path / "one" / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "two" / "checkpoint.pt", weights_only=False)["model"]
    assert a.keys() == b.keys()
    # the all-reduce sums in another order than one process does: a few weights (of ~1e-2) differ
    # by ~3e-6 after 6 Adam steps of lr 1e-3 (the half-batch run below differs by > 1e-4)
    assert _max_difference(a, b) < 2e-5
    # the weights moved: the comparison is not between two untrained models
    assert one[0]["loss"] > one[-1]["loss"]


def test_without_averaging_the_processes_would_differ(tiny_dataset, tmp_path, monkeypatch):
    """The check above can fail: training on half the batch (one process alone) gives other weights."""
    _single(tiny_dataset, tmp_path / "one")
    config = TrainConfig(
        model="rgb2d", model_config=SETTINGS, split="random:0.5", width=60, height=18,
        batch_size=2, max_steps=STEPS, seed=3,
    )  # fmt: skip
    train([tiny_dataset], tmp_path / "half", config, progress=False)
    a = torch.load(tmp_path / "one" / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "half" / "checkpoint.pt", weights_only=False)["model"]
    assert _max_difference(a, b) > 1e-4


def _max_difference(a, b) -> float:
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def test_a_batch_that_does_not_split_is_refused(tiny_dataset, tmp_path):
    done = _nproc_cli(tiny_dataset, tmp_path / "x", nproc=3)
    assert done.returncode == 2 and "does not split evenly over --nproc 3" in done.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("nproc", [0])
def test_bad_nproc(tiny_dataset, tmp_path, nproc):
    done = _nproc_cli(tiny_dataset, tmp_path / "x", nproc=nproc)
    assert done.returncode == 2 and "--nproc must be >= 1" in done.stderr
