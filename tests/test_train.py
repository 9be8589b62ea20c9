"""farsight train: every registered model trains, learns, resumes exactly; losses; bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from farsight_data import models
from farsight_data.cli import main
from farsight_data.errors import FarsightError
from farsight_data.fileio import machine_info
from farsight_data.learn.train import TrainConfig, read_log, train
from farsight_data.models.checkpoint import load_checkpoint
from farsight_data.models.losses import expected_depth, scale_invariant_log_loss

SMALL = dict(width=64, height=48)
# fully connected auto-encoders take the paper's 60x18 (and a smaller hidden layer keeps the CPU tests quick)
MAE = ("mae-flat", "mae-full", "rgb2sd", "rgb2d")


def _size(name: str) -> dict:
    return dict(width=60, height=18) if name in MAE else SMALL


def _quick(name: str) -> dict:
    return {"hidden": 256, "semantic_code": 64} if name in MAE else {}


PREDICTS = {
    "cnn": {"depth"},
    "cgan": {"depth"},
    "seg": {"semantics"},
    "mae-flat": {"depth", "semantics"},
    "mae-full": {"depth", "semantics"},
    "rgb2sd": {"depth", "semantics"},
    "rgb2d": {"depth"},
}


@pytest.mark.parametrize("name", models.names())
def test_every_registered_model_trains_two_steps_and_its_checkpoint_loads(name, tiny_dataset, tmp_path):
    config = TrainConfig(
        model=name, split="random:0.5", batch_size=2, max_steps=2, checkpoint_every=1, **_size(name)
    )
    summary = train([tiny_dataset], tmp_path / "run", config, progress=False)
    assert summary.steps == 2 and summary.train_frames == 12 and summary.test_frames == 12
    assert summary.lines() == [
        f"trained {name}: step 2 (2 now, {summary.seconds:.1f} s) on 12 frames -> {tmp_path / 'run'}"
    ]
    logs = read_log(tmp_path / "run")
    assert [r["step"] for r in logs] == [1, 2] and all(
        np.isfinite(r["loss"]) and r["samples_per_s"] > 0 for r in logs
    )
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    w, h = _size(name)["width"], _size(name)["height"]
    fresh = models.build(name, {}, (w, h))
    fresh.load_state_dict(ckpt["model"])
    fresh.load_optimizer_state(ckpt["optimizers"])
    rgb = torch.rand(1, 3, h, w)
    assert set(fresh.predicts) == PREDICTS[name]  # and each is exercised below
    if "depth" in fresh.predicts:
        depth = fresh.predict_depth(rgb)
        assert depth.shape == (1, 1, h, w) and torch.all(depth > 0)
    if "semantics" in fresh.predicts:
        labels = fresh.predict_semantics(rgb)
        assert labels.shape == (1, h, w) and labels.min() >= 0 and labels.max() <= 4
    run = json.loads((tmp_path / "run" / "config.json").read_text())
    assert run["train"]["model"] == name and run["split"] == {"train": 12, "test": 12}
    assert run["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert run["machine"] == machine_info()


# loss falls by at least this factor in 60 steps when overfitting 4 frames (CPU: ~4 s per model); each
# bound is about twice the ratio measured here (in the comment), so a model that stops learning fails
OVERFIT = {
    "cnn": ("si_log", 60, 0.3),  # 0.157
    "cgan": ("g_l1", 60, 0.4),  # 0.215 (adversarial: noisier)
    "seg": ("ce", 60, 0.08),  # 0.036
    "mae-flat": ("depth", 60, 0.1),  # 0.048
    "mae-full": ("depth", 60, 0.1),  # 0.044
    "rgb2sd": ("depth", 60, 0.08),  # 0.035
    "rgb2d": ("depth", 60, 0.02),  # 0.004
}


@pytest.mark.parametrize("name", models.names())
def test_each_model_overfits_four_frames(name, tiny_dataset, tmp_path):
    from farsight_data.dataset.shards import DatasetReader

    term, steps, factor = OVERFIT[name]
    keys = tmp_path / "four.txt"
    keys.write_text("\n".join(sorted(DatasetReader(tiny_dataset).keys())[:4]) + "\n")
    config = TrainConfig(
        model=name,
        model_config=_quick(name),
        split=f"keys:{keys}",
        batch_size=4,
        max_steps=steps,
        augment=False,
        checkpoint_every=steps,
        **_size(name),
    )
    train([tiny_dataset], tmp_path / "run", config, progress=False)
    curve = [r[term] for r in read_log(tmp_path / "run")]
    first, last = np.mean(curve[:3]), np.mean(curve[-3:])
    assert last < factor * first, (name, first, last)


def test_resume_after_a_stop_equals_an_uninterrupted_run(tiny_dataset, tmp_path, monkeypatch):
    from farsight_data.models.cnn import BinnedMultiScaleCNN

    config = TrainConfig(
        model="cnn", split="all", batch_size=4, max_steps=8, checkpoint_every=3, seed=3, **SMALL
    )
    train([tiny_dataset], tmp_path / "whole", config, progress=False)
    real, calls = BinnedMultiScaleCNN.train_step, []

    def stop_at_five(self, batch):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt  # the stop: step 4 logged, checkpoint at step 3
        return real(self, batch)

    monkeypatch.setattr(BinnedMultiScaleCNN, "train_step", stop_at_five)
    with pytest.raises(KeyboardInterrupt):
        train([tiny_dataset], tmp_path / "stopped", config, progress=False)
    monkeypatch.setattr(BinnedMultiScaleCNN, "train_step", real)
    assert len(read_log(tmp_path / "stopped")) == 4
    train([tiny_dataset], tmp_path / "stopped", config, resume=True, progress=False)
    a, b = read_log(tmp_path / "whole"), read_log(tmp_path / "stopped")
    assert [r["step"] for r in b] == list(range(1, 9))
    assert np.allclose([r["loss"] for r in a], [r["loss"] for r in b], rtol=1e-5)
    wa = torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=False)["model"]
    wb = torch.load(tmp_path / "stopped" / "checkpoint.pt", weights_only=False)["model"]
    assert all(torch.allclose(wa[k].float(), wb[k].float(), rtol=1e-4, atol=1e-6) for k in wa)


def test_same_seed_same_loss_curve_other_seed_other_curve(tiny_dataset, tmp_path):
    runs = {}
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        config = TrainConfig(model="cgan", split="all", batch_size=2, max_steps=4, seed=seed, **SMALL)
        train([tiny_dataset], tmp_path / name, config, progress=False)
        runs[name] = [r["loss"] for r in read_log(tmp_path / name)]
    assert runs["a"] == runs["b"] and runs["a"] != runs["c"]


def test_scale_invariant_loss_by_hand():
    pred = torch.tensor([[[[2.0, 4.0], [1.0, 8.0]]]])
    target = torch.tensor([[[[1.0, 2.0], [1.0, 0.0]]]])
    valid = target > 0
    d = np.log([2.0, 2.0, 1.0])  # log pred - log target on the 3 valid pixels
    for lam in (0.0, 0.5, 1.0):
        want = np.mean(d**2) - lam * np.sum(d) ** 2 / 9
        assert np.isclose(float(scale_invariant_log_loss(pred, target, valid, lam)), want, rtol=1e-6)
    # fully scale invariant: a global factor costs nothing
    assert float(scale_invariant_log_loss(3 * target + (~valid), target, valid, 1.0)) < 1e-10


def test_range_balance_levels_the_evaluations_depth_bands():
    from farsight_data.learn.metrics import RANGES_M
    from farsight_data.models.losses import RANGE_EDGES_M, range_balance_weights

    assert RANGE_EDGES_M == tuple(hi for _, hi in RANGES_M[:-1])
    # one pixel at 5 m, three at 50 m, one at 300 m, one at 800 m, two without depth
    target = torch.tensor([[[[5.0, 50.0, 50.0, 50.0], [300.0, 800.0, 0.0, 0.0]]]])
    valid = target > 0
    w = range_balance_weights(target, valid, 1.0)
    assert torch.allclose(w, torch.tensor([[[[1.5, 0.5, 0.5, 0.5], [1.5, 1.5, 0.0, 0.0]]]]))
    half = range_balance_weights(
        target, valid, 0.5
    )  # share^-0.5: the 50 m band's pixels at 3^-0.5 of the others
    assert np.isclose(float(half[0, 0, 0, 1] / half[0, 0, 0, 0]), 3**-0.5) and np.isclose(
        float(half.sum()), 6.0
    )
    assert torch.equal(range_balance_weights(target, valid, 0.0), valid.float())
    # the weighted loss: the far pixel's error now counts as much as the three 50 m pixels' together
    pred = target.clone()
    pred[0, 0, 1, 1] = 400.0  # the 800 m pixel at half its depth
    d2 = float(np.log(2.0) ** 2)
    assert np.isclose(float(scale_invariant_log_loss(pred, target, valid, 0.0)), d2 / 6)
    assert np.isclose(float(scale_invariant_log_loss(pred, target, valid, 0.0, weight=w)), 1.5 * d2 / 6)
    from farsight_data.models.cgan import CganConfig
    from farsight_data.models.cnn import CnnConfig

    for config in (CnnConfig, CganConfig):
        with pytest.raises(FarsightError, match=r"range_balance must be a number in \[0, 2\]"):
            config(range_balance=-1.0)


def test_expected_depth_from_bins_by_hand():
    from farsight_data.models.cnn import CnnConfig, bin_centres

    centres = bin_centres(CnnConfig())
    assert (
        len(centres) == 250 and np.isclose(float(centres[0]), 2.0) and np.isclose(float(centres[-1]), 998.0)
    )
    logits = torch.full((1, 250, 1, 1), -1e9)
    logits[0, 10], logits[0, 20] = 0.0, np.log(3.0)  # p = 1/4 at 42 m, 3/4 at 82 m
    assert np.isclose(float(expected_depth(logits, centres)), 0.25 * 42 + 0.75 * 82)
    log_centres = bin_centres(CnnConfig(bins="log"))
    assert np.isclose(float(log_centres[0]), 1.0) and np.isclose(float(log_centres[-1]), 1000.0, rtol=1e-6)


def _cli(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    return result.exit_code, lines


def test_bad_training_input(tiny_dataset, tmp_path):
    base = ["train", "--data", str(tiny_dataset), "--width", "64", "--height", "48", "--max-steps", "1"]
    code, lines = _cli(["train", "--model", "cnn", "--data", str(tmp_path), "--out", str(tmp_path / "r0")])
    assert code == 2 and "dataset.json is missing" in lines[-1]
    code, lines = _cli(base + ["--model", "nope", "--out", str(tmp_path / "r1")])
    assert code == 2 and "unknown model 'nope'" in lines[-1] and "cnn" in lines[-1]
    code, lines = _cli(base + ["--model", "cnn", "--split", "city:highrise", "--out", str(tmp_path / "r2")])
    assert code == 2 and "no training frames" in lines[-1]
    code, lines = _cli(
        [
            "train",
            "--data",
            str(tiny_dataset),
            "--model",
            "cnn",
            "--width",
            "16",
            "--height",
            "16",
            "--out",
            str(tmp_path / "r3"),
        ]
    )
    assert code == 2 and "at least 32 px" in lines[-1]
    code, _ = _cli(base + ["--model", "cnn", "--out", str(tmp_path / "r4")])
    assert code == 0
    code, lines = _cli(base + ["--model", "cgan", "--out", str(tmp_path / "r4"), "--resume"])
    assert code == 2 and "is a run of model 'cnn'" in lines[-1]
    for r in ("r1", "r2", "r3"):
        assert not (tmp_path / r / "checkpoint.pt").exists()
    with pytest.raises(FarsightError, match="random:FRACTION"):
        train([tiny_dataset], tmp_path / "r5", TrainConfig(model="cnn", split="random:x", **SMALL))


def test_each_model_trains_at_its_native_size_when_none_is_given(tiny_dataset, tmp_path):
    listing = CliRunner().invoke(main, ["train", "--list"])
    assert listing.exit_code == 0
    lines = {ln.split(" ")[0]: ln for ln in listing.output.splitlines()}
    assert "(native 60x18)" in lines["mae-full"] and "(native 160x120)" in lines["cnn"]
    out = tmp_path / "mae"
    args = [
        "train",
        "--model",
        "mae-full",
        "--data",
        str(tiny_dataset),
        "--out",
        str(out),
        "--max-steps",
        "2",
    ]
    result = CliRunner().invoke(main, [*args, "--set", "hidden=64", "--set", "semantic_code=16"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "config.json").read_text())["size"] == [60, 18]
    assert load_checkpoint(out / "checkpoint.pt")["size"] == [60, 18]
    half = CliRunner().invoke(main, [*args[:-4], "--out", str(tmp_path / "half"), "--width", "60"])
    assert half.exit_code == 2 and "give both width and height, or neither" in half.output


# steps of the learning test per model (batch 4, 38 training frames of two varied cities); the
# auto-encoders at their native 60x18 with the quick hidden sizes above. Measured here (abs_rel, ours
# against the per-pixel median's): cnn 0.78 / 1.67 at 100 steps (1.16 at 200), cgan 0.53 / 1.67 at
# 75 (0.47 at 200), mae-full 1.03 / 1.59, mae-flat 1.11 / 1.59, rgb2sd 0.80 / 1.59, rgb2d 1.10 / 1.59
# at 300.
LEARN_STEPS = {"cnn": 100, "cgan": 75, "mae-flat": 300, "mae-full": 300, "rgb2sd": 300, "rgb2d": 300}


@pytest.mark.parametrize("name", sorted(LEARN_STEPS))
def test_a_short_training_beats_both_baselines_that_never_look_at_the_image(
    name, learning_datasets, tmp_path
):
    """The median and the per-pixel median of the training depth, on the same split at the same
    size: a model that learns a constant or a depth template fails. abs_rel is asserted; delta1 and
    rmse are printed: at this length every model is still smoother than the template, which has more
    pixels within 25% (delta1 0.40 against 0.26-0.37) and, against rgb2d, a lower rmse (62 m against
    67 m). On the demo, trained longer, every model beats both on abs_rel and rmse (docs/results.md)."""
    from farsight_data.learn.evaluate import EvalConfig, evaluate

    assert "depth" in models.build(name, _quick(name), (60, 18) if name in MAE else (64, 48)).predicts
    steps = LEARN_STEPS[name]
    size = {} if name in MAE else SMALL
    config = TrainConfig(
        model=name,
        model_config=_quick(name),
        split="random:0.6",
        max_steps=steps,
        checkpoint_every=steps,
        **size,
    )
    train(learning_datasets, tmp_path / "run", config, progress=False)
    evaluate(
        learning_datasets,
        tmp_path / "report",
        EvalConfig(run=tmp_path / "run", baselines=("median", "pixel-median")),
    )
    methods = json.loads((tmp_path / "report" / "metrics.json").read_text())["methods"]
    ours = methods[f"{name} (run)"]["images"]
    for baseline in ("median", "pixel-median"):
        theirs = methods[baseline]["images"]
        print(
            name,
            baseline,
            {k: (round(ours[k], 4), round(theirs[k], 4)) for k in ("abs_rel", "delta1", "rmse")},
        )
        assert ours["abs_rel"] < 0.9 * theirs["abs_rel"]


def test_the_learning_test_covers_every_depth_model():
    assert set(LEARN_STEPS) == {n for n in models.names() if "depth" in PREDICTS[n]}


def test_the_learning_data_is_varied(learning_datasets):
    """Issue 16's variety test: two styles, camera heights and looks: one per-pixel median depth
    explains each city's frames no better than abs_rel 0.35 (the demo's target; measured 1.42 for
    highrise and 0.47 for garden here, against 0.16 for the demo's street-level frames of old)."""
    from farsight_data.dataset.inspect import inspect_dataset

    for d in learning_datasets:
        assert inspect_dataset(d, None).template_abs_rel > 0.35


@pytest.mark.parametrize("name", ["cnn", "cgan", "mae-full", "mae-flat", "rgb2d"])
def test_the_ground_prior_gives_the_ground_planes_depth_where_its_gate_opens(name):
    from farsight_data.render.camera import camera_channels, look_pose

    torch.manual_seed(0)
    config = {"ground_prior": True, **({"bins": "log"} if name == "cnn" else {})}
    model = models.build(name, config, (64, 48)).eval()
    assert model.needs_camera  # ground_prior implies the camera channels
    K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])
    camera = torch.from_numpy(camera_channels(K, look_pose(np.array([0.0, 0.0, 20.0]), 0.0, -0.3), 64, 48))
    rgb = torch.rand(1, 3, 48, 64)
    if name in ("cnn", "cgan"):  # the gate is the output's last channel
        gate = (model.head[-1].bias if name == "cnn" else model.generator.out.bias)[-1:]
    else:  # the auto-encoders: a gate decoder, one logit a pixel
        gate = model.gate.bias
    ground = 10.0 ** (3.0 * camera[1].double())
    below = torch.isfinite(ground) & (ground < 999.0)
    with torch.no_grad():
        gate.fill_(60.0)  # open: the prior outweighs the network's own output
        opened = model.predict_depth(rgb, camera[None])[0, 0].double()
        gate.fill_(-60.0)  # shut: the network's own output
        shut = model.predict_depth(rgb, camera[None])[0, 0].double()
    with pytest.raises(FarsightError, match="camera channels"):
        model.predict_depth(rgb)
    ratio = opened[below] / ground[below]
    assert below.sum() > 1000 and float((ratio - 1).abs().max()) < 0.02
    assert float(((shut[below] / ground[below]) - 1).abs().median()) > 0.2  # not the prior by chance
