"""farsight eval: metrics by hand, masking, range bins, reports for runs and for prediction files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from farsight_data.cli import main
from farsight_data.fileio import machine_info
from farsight_data.learn.metrics import DepthAccumulator, semantic_metrics


def test_metrics_by_hand():
    g = np.array([[1.0, 2.0], [4.0, 0.0]])
    p = np.array([[2.0, 2.0], [2.0, 5.0]])
    acc = DepthAccumulator()
    acc.add(p, g)
    r = acc.result()["pixels"]
    assert np.isclose(r["abs_rel"], (1.0 + 0.0 + 0.5) / 3)
    assert np.isclose(r["rmse"], np.sqrt((1 + 0 + 4) / 3))
    d = np.log([2.0, 1.0, 0.5])
    assert np.isclose(r["si_mse"], np.mean((d - d.mean()) ** 2)) and np.isclose(r["si_log_rmse"], np.std(d))
    assert (
        np.isclose(r["delta1"], 1 / 3) and np.isclose(r["delta2"], 1 / 3) and np.isclose(r["delta3"], 1 / 3)
    )


def test_field_metrics_and_cumulative_caps_by_hand_on_3x3():
    """sq_rel, rmse_log, log10, KITTI's SILog and the 0-80 / 0-250 m caps, computed by hand."""
    g = np.array([[2.0, 10.0, 40.0], [79.0, 80.0, 120.0], [250.0, 600.0, 0.0]])  # one sky pixel
    p = np.array([[1.0, 10.0, 50.0], [79.0, 100.0, 120.0], [200.0, 600.0, 9.0]])
    acc = DepthAccumulator()
    acc.add(p, g)
    r = acc.result()
    gv, pv = g.ravel()[:8], p.ravel()[:8]
    e = np.log(pv) - np.log(gv)
    px = r["pixels"]
    assert np.isclose(px["sq_rel"], np.mean([1 / 2, 0, 100 / 40, 0, 400 / 80, 0, 2500 / 250, 0]))
    assert np.isclose(px["rmse_log"], np.sqrt(np.mean(e**2)))
    assert np.isclose(px["log10"], np.mean(np.abs(np.log10(pv / gv))))
    silog = 100 * np.sqrt(np.mean(e**2) - np.mean(e) ** 2)
    assert np.isclose(px["silog"], silog) and np.isclose(px["silog"], 100 * px["si_log_rmse"])
    assert np.isclose(
        silog, 100 * np.sqrt(np.mean((np.log([0.5, 1, 1.25, 1, 1.25, 1, 0.8, 1]) - np.mean(e)) ** 2))
    )
    caps = r["ranges"]
    # cumulative: every pixel up to the cap, across the bands (80 m is in both caps, 250 m in 0-250)
    assert caps["0-80"]["n_pixels"] == 5 and caps["0-250"]["n_pixels"] == 7 and caps["0-80"]["cumulative"]
    near = np.arange(5)
    assert np.isclose(caps["0-80"]["abs_rel"], np.mean(np.abs(pv[near] - gv[near]) / gv[near]))
    assert np.isclose(caps["0-250"]["rmse"], np.sqrt(np.mean((pv[:7] - gv[:7]) ** 2)))
    assert sum(caps[k]["n_pixels"] for k in ("0-10", "10-100", "100-250", "250-500", "500-1000")) == 8


def test_ten_percent_too_far():
    rng = np.random.default_rng(0)
    acc = DepthAccumulator()
    for _ in range(3):
        g = rng.uniform(0.5, 999.0, (20, 30))
        g[:5] = 0.0  # sky
        acc.add(1.1 * g, g)
    out = acc.result()
    for avg in ("images", "pixels"):
        m = out[avg]
        assert np.isclose(m["abs_rel"], 0.1) and m["delta1"] == 1.0
        assert m["si_mse"] < 1e-12 and m["si_log_rmse"] < 1e-6  # a global scale costs nothing (float32)
    assert out["n_pixels"] == 3 * 15 * 30  # 5 of 20 rows are sky


def test_the_far_field_shares_within_10_and_25_percent_by_hand():
    """Per band beyond a sensor's reach: 300 m predicted 5% and 30% long, 600 m 9% short, 15% long
    and 24% short, 800 m exact. Ratios just off each threshold, so a <= for < fails too."""
    g = np.array([[300.0, 300.0, 600.0, 600.0, 600.0, 800.0, 50.0]])
    p = g * np.array([[1.05, 1.30, 0.91, 1.15, 0.76, 1.0, 1.101]])
    acc = DepthAccumulator()
    acc.add(p, g)
    out = acc.result()
    near, far = out["ranges"]["250-500"], out["ranges"]["500-1000"]
    assert (near["within10"], near["within25"]) == (0.5, 0.5)
    assert (far["within10"], far["within25"]) == (0.5, 1.0)
    assert np.isclose(out["pixels"]["within10"], 3 / 7) and np.isclose(out["pixels"]["within25"], 6 / 7)
    b = acc.binned(np.array([10.0, 400.0, 1000.0]))  # 50 m and 300 m; 600 m and 800 m
    assert np.allclose(b["within10"], [1 / 3, 0.5]) and np.allclose(b["within25"], [2 / 3, 1.0])


def test_sky_never_counts_and_non_positive_predictions_are_excluded_and_counted():
    g = np.array([[0.0, 10.0, 10.0, 10.0]])
    p = np.array([[123.0, 10.0, 0.0, -5.0]])
    acc = DepthAccumulator()
    acc.add(p, g)
    out = acc.result()
    assert out["n_pixels"] == 1 and out["n_excluded_pred_le_0"] == 2
    assert out["pixels"]["abs_rel"] == 0.0


def test_depth_range_bins_on_a_constructed_example():
    g = np.array([5.0, 50.0, 150.0, 300.0, 700.0, 1000.0])
    p = g + np.array([1.0, 2.0, 3.0, 4.0, 5.0, 7.0])
    acc = DepthAccumulator()
    acc.add(p[None], g[None])
    ranges = acc.result()["ranges"]
    assert [ranges[k]["n_pixels"] for k in ("0-10", "10-100", "100-250", "250-500", "500-1000")] == [
        1,
        1,
        1,
        1,
        2,
    ]
    assert np.isclose(ranges["250-500"]["rmse"], 4.0)
    assert np.isclose(ranges["500-1000"]["rmse"], np.sqrt((25 + 49) / 2))
    b = acc.binned(np.array([1.0, 100.0, 1000.0]))
    assert b["n_pixels"] == [2, 3] and np.isclose(b["rmse"][0], np.sqrt(2.5))


def test_semantic_metrics_by_hand():
    t = np.array([[1, 1, 2, 2, 255]])
    p = np.array([[1, 2, 2, 2, 0]])
    m = semantic_metrics(p, t)
    assert np.isclose(m["pixel_accuracy"], 3 / 4)
    assert np.isclose(m["classes"]["1"]["iou"], 1 / 2) and np.isclose(m["classes"]["2"]["iou"], 2 / 3)
    assert np.isclose(m["miou"], (1 / 2 + 2 / 3) / 2)


@pytest.fixture(scope="module")
def short_run(tiny_dataset, tmp_path_factory):
    from farsight_data.learn.train import TrainConfig, train

    out = tmp_path_factory.mktemp("run") / "cnn"
    train(
        [tiny_dataset],
        out,
        TrainConfig(model="cnn", split="random:0.5", width=64, height=48, batch_size=4, max_steps=3),
        progress=False,
    )
    return out


def test_a_cnn_with_camera_input_gets_the_pose_in_training_and_in_eval(tiny_dataset, tmp_path):
    from farsight_data.errors import FarsightError
    from farsight_data.learn.data import DepthFrames, _flip_draw
    from farsight_data.learn.train import TrainConfig, train
    from farsight_data.models import load_run_model
    from farsight_data.render.camera import camera_channels

    run = tmp_path / "run"
    config = TrainConfig(
        model="cnn",
        model_config={"camera_input": True},
        split="random:0.5",
        width=64,
        height=48,
        batch_size=2,
        max_steps=2,
    )
    train([tiny_dataset], run, config, progress=False)  # the model refuses a batch without them
    model = load_run_model(run)
    assert model.needs_camera
    frames = DepthFrames([tiny_dataset], None, (64, 48), augment=True, seed=0, camera=True)
    flipped = [i for i, it in enumerate(frames.items) if _flip_draw(0, 0, it["key"])]
    kept = [i for i, it in enumerate(frames.items) if not _flip_draw(0, 0, it["key"])]
    for i, flip in ((flipped[0], True), (kept[0], False)):
        item, raw = frames[i], frames.items[i]
        want = torch.from_numpy(camera_channels(raw["K"].numpy(), raw["cam_to_world"].numpy(), 64, 48))
        assert torch.equal(item["camera"], want.flip(-1) if flip else want)  # flipped with the image
    with torch.no_grad():
        given = model.predict_depth(item["rgb"][None], item["camera"][None])
        other = model.predict_depth(item["rgb"][None], torch.zeros_like(item["camera"][None]))
    assert not torch.allclose(given, other)  # it reads them
    with pytest.raises(FarsightError, match="camera_input"):
        model.predict_depth(item["rgb"][None])
    out = tmp_path / "report"
    args = ["eval", "--run", str(run), "--data", str(tiny_dataset), "--out", str(out), "--baselines", ""]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    scored = json.loads((out / "metrics.json").read_text())["methods"]["cnn (run)"]
    assert scored["images"]["abs_rel"] > 0


def test_an_auto_encoder_with_the_ground_prior_gets_the_pose_with_any_inputs(tiny_dataset, tmp_path):
    """mae-full with ground_prior: the camera channels reach it in training, in eval with RGB
    alone and in eval with other input sets (--inputs), for depth and for semantics."""
    from farsight_data.learn.data import DepthFrames
    from farsight_data.learn.train import TrainConfig, train
    from farsight_data.models import load_run_model

    run = tmp_path / "run"
    config = TrainConfig(
        model="mae-full",
        model_config={"ground_prior": True, "hidden": 64, "semantic_code": 16},
        split="random:0.5",
        width=40,
        height=30,
        batch_size=2,
        max_steps=2,
    )
    train([tiny_dataset], run, config, progress=False)  # the model refuses a batch without them
    model = load_run_model(run)
    assert model.needs_camera
    item = DepthFrames([tiny_dataset], None, (40, 30), camera=True)[0]
    with torch.no_grad():
        given = model.predict({"rgb": item["rgb"][None], "camera": item["camera"][None]})
        other = model.predict({"rgb": item["rgb"][None], "camera": torch.zeros_like(item["camera"][None])})
    assert not torch.allclose(given["depth"], other["depth"])  # it reads them
    for inputs in ([], ["--inputs", "rgb,sparse-depth"]):
        out = tmp_path / f"report{len(inputs)}"
        args = ["eval", "--run", str(run), "--data", str(tiny_dataset), "--out", str(out), "--baselines", ""]
        result = CliRunner().invoke(main, args + inputs)
        assert result.exit_code == 0, result.output
        (scored,) = json.loads((out / "metrics.json").read_text())["methods"].values()
        assert scored["images"]["abs_rel"] > 0


def test_eval_of_a_run_writes_the_report(short_run, tiny_dataset, tmp_path):
    out = tmp_path / "report"
    result = CliRunner().invoke(
        main, ["eval", "--run", str(short_run), "--data", str(tiny_dataset), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["methods"]) == {"cnn (cnn)", "median", "pixel-median", "ground-plane"}
    assert metrics["split"]["test"] == 12 and metrics["resolution"] == [64, 48]
    capability = torch.backends.cpu.get_cpu_capability()
    assert metrics["machine"] == {**machine_info(), "torch_cpu_capability": capability}
    for r in metrics["methods"].values():
        assert set(r["images"]) >= {"abs_rel", "rmse", "si_mse", "si_log_rmse", "delta1", "delta2", "delta3"}
        assert set(r["ranges"]) == {"0-10", "10-100", "100-250", "250-500", "500-1000", "0-80", "0-250"}
        assert {"sq_rel", "rmse_log", "log10", "silog"} <= set(r["images"])
    report = (out / "report.md").read_text()
    assert "| median |" in report and "Command:" in report and "rmse_vs_depth.png" in report
    far = report.split("## The far field")[1].split("##")[0]  # the first table, one row a method
    assert "500-1000 m within 10% | within 25%" in far
    assert sum(f"| {name} |" in far for name in metrics["methods"]) == len(metrics["methods"])
    assert (out / "rmse_vs_depth.png").stat().st_size > 10_000 and (out / "examples.png").exists()
    both = tmp_path / "both"
    result = CliRunner().invoke(
        main, ["eval", "--compare", str(out), "--compare", str(out), "--out", str(both)]
    )
    assert result.exit_code == 0 and (both / "rmse_vs_depth.png").exists()
    # a method scored identically by two reports (here: the same report twice) appears once
    summary = (both / "report.md").read_text()
    assert "resolution -x-" not in summary and "each method at its own" in summary
    assert "0-80 m (cap)" in summary and "cumulative" in summary
    compared = json.loads((both / "metrics.json").read_text())["methods"]
    assert sorted(compared) == sorted(f"{out.name}: {n}" for n in metrics["methods"])


def test_eval_of_prediction_files(tiny_dataset, tmp_path):
    from farsight_data.dataset.exr import write_depth_exr
    from farsight_data.dataset.shards import DatasetReader

    preds = tmp_path / "preds"
    preds.mkdir()
    samples = list(DatasetReader(tiny_dataset))
    for s in samples[:-1]:
        write_depth_exr(preds / f"{s.key}.depth.exr", s.depth_m * 1.1)
    args = [
        "eval",
        "--predictions",
        str(preds),
        "--data",
        str(tiny_dataset),
        "--split",
        "all",
        "--baselines",
        "",
        "--out",
        str(tmp_path / "rep"),
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2 and samples[-1].key in result.output and "1 of 24" in result.output
    write_depth_exr(preds / f"{samples[-1].key}.depth.exr", samples[-1].depth_m * 1.1)
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())["methods"]["predictions (preds)"]
    assert np.isclose(m["pixels"]["abs_rel"], 0.1, atol=1e-6) and m["pixels"]["delta1"] == 1.0
