"""Geometry-guided segmentation: the consistency losses by hand, and the model against a depth run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from farsight_data.cli import main
from farsight_data.learn.train import TrainConfig, train
from farsight_data.models.seg import consistency_loss


def _one_hot(labels: np.ndarray, c: int = 2) -> torch.Tensor:
    return torch.nn.functional.one_hot(torch.tensor(labels), c).permute(2, 0, 1)[None].float()


def test_holistic_and_per_class_losses_by_hand():
    probs = _one_hot(np.array([[0, 0, 1], [0, 0, 1]]))  # one semantic edge between columns 1 and 2
    flat = torch.zeros(1, 1, 2, 3)  # log depth without an edge
    # x: max_c |dS_c/dx| = [0, 1] per row, weight exp(0) = 1 -> mean 0.5; y: rows equal -> 0
    assert np.isclose(float(consistency_loss(probs, flat, "holistic")), 0.5)
    # per class: each class changes by 1 at the edge -> 0.5 each, mean over classes 0.5
    assert np.isclose(float(consistency_loss(probs, flat, "per-class")), 0.5)
    soft = torch.tensor([[[[0.9, 0.6]], [[0.1, 0.4]]]])  # two classes, one row, two columns
    d = torch.tensor([[[[0.0, 1.0]]]])
    w = np.exp(-1.0)
    # the y terms of a one-row image are empty: compare the x term alone through a padded copy
    soft2, d2 = soft.repeat(1, 1, 2, 1), d.repeat(1, 1, 2, 1)
    assert np.isclose(float(consistency_loss(soft2, d2, "holistic")), 0.3 * w)
    assert np.isclose(float(consistency_loss(soft2, d2, "per-class")), 0.3 * w)


def test_holistic_loss_vanishes_where_depth_edges_meet_semantic_edges():
    labels = np.zeros((6, 6), int)
    labels[:, 3:] = 1
    probs = _one_hot(labels)
    depth_with_edge = torch.zeros(1, 1, 6, 6)
    depth_with_edge[..., 3:] = 30.0  # a depth edge (in log metres) exactly at the semantic edge
    depth_without = torch.zeros(1, 1, 6, 6)
    with_edge = float(consistency_loss(probs, depth_with_edge))
    without = float(consistency_loss(probs, depth_without))
    assert with_edge < 1e-12 and without > 0.1
    # a depth edge elsewhere does not excuse the semantic edge
    depth_elsewhere = torch.zeros(1, 1, 6, 6)
    depth_elsewhere[..., 1:] = 30.0
    assert float(consistency_loss(probs, depth_elsewhere)) > 0.1


def test_seg_with_a_frozen_depth_run_and_its_evaluation(tiny_dataset, tmp_path):
    small = dict(width=64, height=48, batch_size=4, max_steps=3, split="random:0.5")
    train([tiny_dataset], tmp_path / "depth", TrainConfig(model="cnn", **small), progress=False)
    # the documented options (not --set): --depth-run implies --depth-source run
    args = ["train", "--data", str(tiny_dataset), "--width", "64", "--height", "48", "--max-steps", "3"]
    args += ["--split", "random:0.5"]
    wrong = CliRunner().invoke(
        main,
        [*args, "--model", "cnn", "--out", str(tmp_path / "x")] + ["--depth-run", str(tmp_path / "depth")],
    )
    assert wrong.exit_code == 2 and "seg settings; model cnn has none" in wrong.output
    not_a_run = CliRunner().invoke(
        main, [*args, "--model", "seg", "--out", str(tmp_path / "x"), "--depth-run", str(tmp_path)]
    )
    assert not_a_run.exit_code == 2 and "not a training run" in not_a_run.output
    ok = CliRunner().invoke(
        main,
        [*args, "--model", "seg", "--out", str(tmp_path / "seg"), "--depth-run", str(tmp_path / "depth")],
    )
    assert ok.exit_code == 0, ok.output
    saved = json.loads((tmp_path / "seg" / "config.json").read_text())["model_config"]
    assert saved["depth_source"] == "run" and saved["depth_run"] == str(tmp_path / "depth")
    out = tmp_path / "report"
    result = CliRunner().invoke(
        main,
        [
            "eval",
            "--run",
            str(tmp_path / "seg"),
            "--data",
            str(tiny_dataset),
            "--baselines",
            "",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    m = json.loads((out / "metrics.json").read_text())["methods"]["seg (seg)"]["semantics"]
    assert 0 <= m["pixel_accuracy"] <= 1 and "miou" in m and "## Semantics" in (out / "report.md").read_text()


def test_consistency_against_the_plain_baseline_in_one_report(tiny_dataset, tmp_path):
    small = dict(width=64, height=48, batch_size=4, max_steps=3, split="random:0.5")
    for name, lam in (("with_lh", 0.1), ("baseline", 0.0)):
        train(
            [tiny_dataset],
            tmp_path / name,
            TrainConfig(model="seg", model_config={"lam": lam}, **small),
            progress=False,
        )
        result = CliRunner().invoke(
            main,
            [
                "eval",
                "--run",
                str(tmp_path / name),
                "--data",
                str(tiny_dataset),
                "--baselines",
                "",
                "--out",
                str(tmp_path / f"rep_{name}"),
            ],
        )
        assert result.exit_code == 0, result.output
    result = CliRunner().invoke(
        main,
        [
            "eval",
            "--compare",
            str(tmp_path / "rep_with_lh"),
            "--compare",
            str(tmp_path / "rep_baseline"),
            "--out",
            str(tmp_path / "both"),
        ],
    )
    assert result.exit_code == 0, result.output
    report = (tmp_path / "both" / "report.md").read_text()
    section = report.split("## Semantics")[1]
    assert "rep_with_lh: seg (with_lh)" in section and "rep_baseline: seg (baseline)" in section
    assert "IoU building" in section


def test_seg_checks_its_depth_settings_wherever_they_come_from(tiny_dataset, tmp_path):
    """SegConfig itself refuses a depth run without depth_source run, and a folder that is no run:
    a recipe's model_config meets the same checks as --depth-run (which names the options)."""
    from farsight_data.errors import FarsightError
    from farsight_data.models.seg import SegConfig

    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(FarsightError, match="^depth_run .*: not a training run"):
        SegConfig(depth_source="run", depth_run=str(run))
    (run / "checkpoint.pt").write_bytes(b"")
    assert SegConfig(depth_source="run", depth_run=str(run)).depth_run == str(run)
    with pytest.raises(FarsightError, match="^depth_run goes with depth_source run, not gt"):
        SegConfig(depth_run=str(run))
    with pytest.raises(FarsightError, match="^depth_source run needs depth_run"):
        SegConfig(depth_source="run")
    args = ["train", "--model", "seg", "--data", str(tiny_dataset), "--out", str(tmp_path / "x")]
    result = CliRunner().invoke(main, [*args, "--depth-source", "gt", "--depth-run", str(run)])
    assert result.exit_code == 2 and "--depth-run goes with --depth-source run, not gt" in result.output
