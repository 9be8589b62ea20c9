"""Multi-modal auto-encoders: inputs missing, valid-only depth loss, corruption, corner keypoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from farsight_data import models
from farsight_data.models.mae import corner_mask, modalities


def _batch(b=2, h=18, w=60):
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(b, 1, h, w, generator=g) * 100 + 1
    depth[:, :, :4] = 0.0  # sky rows
    sem = torch.randint(0, 5, (b, h, w), generator=g)
    return {"rgb": torch.rand(b, 3, h, w, generator=g), "depth": depth, "valid": depth > 0, "semantics": sem}


def test_depth_missing_still_gives_a_full_depth_map():
    for name in ("mae-flat", "mae-full", "rgb2sd", "rgb2d"):
        model = models.build(name, {"hidden": 64, "semantic_code": 16}, (60, 18)).eval()
        batch = _batch()
        for given in (("rgb",), ("rgb", "sem"), ("rgb", "sem", "depth")):
            with torch.no_grad():
                out = model.predict(batch, given)
            assert out["depth"].shape == (2, 1, 18, 60) and torch.all(out["depth"] > 0), (name, given)


def test_depth_loss_ignores_invalid_pixels_exactly():
    model = models.build("mae-full", {"hidden": 64, "semantic_code": 16}, (60, 18))
    batch = _batch()
    mods = modalities(batch, model.config)
    x = {m: mods[m] for m in model.inputs}
    out = model(x)
    out["depth"].retain_grad()
    model.loss(out, mods)["depth"].backward()
    grad = out["depth"].grad
    assert torch.all(grad[~batch["valid"]] == 0) and torch.any(grad[batch["valid"]] != 0)


def test_corruption_zeroes_ten_percent_of_pixels():
    model = models.build("mae-flat", {"hidden": 64}, (60, 18))
    mods = {
        "rgb": torch.ones(64, 3, 18, 60),
        "depth": torch.ones(64, 1, 18, 60),
        "sem": torch.ones(64, 5, 18, 60),
    }
    x = model._inputs(mods, "all", corrupt=True, gen=torch.Generator().manual_seed(1))
    for m, v in x.items():
        zeroed = float((v[:, 0] == 0).float().mean())
        assert abs(zeroed - 0.1) < 0.01, (m, zeroed)
        assert torch.all((v == 0).all(dim=1) | (v == 1).all(dim=1))  # whole pixels, all channels together
    rgb_only = model._inputs(mods, "rgb-only", corrupt=False)
    assert rgb_only["depth"].abs().sum() == 0 and rgb_only["sem"].abs().sum() == 0


def test_shi_tomasi_corners_find_the_corners_of_a_square():
    img = np.zeros((40, 40, 3))
    img[10:30, 10:30] = 1.0
    mask = corner_mask(img, n=4)
    ys, xs = np.nonzero(mask)
    corners = {(10, 10), (10, 29), (29, 10), (29, 29)}
    assert len(ys) == 4
    for y, x in zip(ys, xs, strict=True):
        assert min(abs(y - cy) + abs(x - cx) for cy, cx in corners) <= 2


def test_eval_with_subsets_of_inputs(tiny_dataset, tmp_path):
    import json

    from click.testing import CliRunner

    from farsight_data.cli import main
    from farsight_data.learn.train import TrainConfig, train

    cfg = TrainConfig(
        model="mae-full",
        model_config={"hidden": 64, "semantic_code": 16},
        split="random:0.5",
        width=60,
        height=18,
        batch_size=4,
        max_steps=3,
    )
    train([tiny_dataset], tmp_path / "mae", cfg, progress=False)
    scores = {}
    for inputs in (
        "rgb",
        "rgb,sem",
        "rgb,sparse-depth",
        "rgb,sem,sparse-depth",
        "rgb,partial-sem",
        "rgb,noisy-sparse-depth",
    ):
        out = tmp_path / inputs.replace(",", "_")
        result = CliRunner().invoke(
            main,
            [
                "eval",
                "--run",
                str(tmp_path / "mae"),
                "--data",
                str(tiny_dataset),
                "--inputs",
                inputs,
                "--baselines",
                "",
                "--out",
                str(out),
            ],
        )
        assert result.exit_code == 0, result.output
        (m,) = json.loads((out / "metrics.json").read_text())["methods"].values()
        assert "semantics" in m and m["n_pixels"] > 0
        scores[inputs] = m["images"]["abs_rel"]
    assert len(set(scores.values())) > 1  # the inputs given change the estimate
    result = CliRunner().invoke(
        main,
        [
            "eval",
            "--run",
            str(tmp_path / "mae"),
            "--data",
            str(tiny_dataset),
            "--inputs",
            "depth",
            "--out",
            str(tmp_path / "bad"),
        ],
    )
    assert result.exit_code == 2 and "choose one of" in result.output


@pytest.mark.parametrize("ground_prior", [False, True])
def test_stage_wise_training_keeps_each_stage_and_freezes_what_it_should(
    tiny_dataset, tmp_path, ground_prior
):
    from farsight_data.errors import FarsightError
    from farsight_data.learn.train import TrainConfig, read_log, train

    stages = ("channels", "semantic", "stack", "all")
    cfg = TrainConfig(
        model="mae-full",
        model_config={"hidden": 64, "semantic_code": 16, "ground_prior": ground_prior},
        split="all",
        width=60,
        height=18,
        batch_size=4,
        max_steps=2,
        stages=stages,
    )
    train([tiny_dataset], tmp_path / "run", cfg, progress=False)
    assert [r["stage"] for r in read_log(tmp_path / "run")] == [s for s in stages for _ in range(2)]
    w = {s: torch.load(tmp_path / "run" / "stages" / f"{s}.pt", weights_only=False) for s in stages}
    enc, shared = "encoders.rgb.weight", "shared.weight"
    # channels trains the per-channel encoders; stack trains only the new layers over frozen encoders
    assert torch.equal(w["semantic"][enc], w["channels"][enc]) and torch.equal(
        w["stack"][enc], w["semantic"][enc]
    )
    assert torch.equal(w["channels"][shared], w["semantic"][shared]) and not torch.equal(
        w["stack"][shared], w["semantic"][shared]
    )
    assert not torch.equal(w["semantic"]["encoders.sem.weight"], w["channels"]["encoders.sem.weight"])
    assert not torch.equal(w["all"][enc], w["stack"][enc])
    if ground_prior:  # the camera's encoder and the gate are new layers: trained from stack on
        camera, gate = "encoders.camera.weight", "gate.weight"
        model = models.build("mae-full", cfg.model_config, (60, 18))
        model.set_stage("channels")  # the per-channel stage leaves the camera's encoder alone
        assert (
            model.encoders["rgb"].weight.requires_grad and not model.encoders["camera"].weight.requires_grad
        )
        assert torch.equal(w["channels"][camera], w["semantic"][camera])
        assert not torch.equal(w["stack"][camera], w["semantic"][camera])
        assert not torch.equal(w["stack"][gate], w["semantic"][gate])
    with __import__("pytest").raises(FarsightError, match="one stage"):
        train(
            [tiny_dataset],
            tmp_path / "cnn",
            TrainConfig(model="cnn", width=64, height=48, max_steps=1, stages=("stack",)),
            progress=False,
        )


def test_sparse_depth_training_mode_and_partial_semantics():
    model = models.build("mae-full", {"hidden": 32, "semantic_code": 8, "train_sparse_depth": True}, (60, 18))
    batch = _batch()
    mods = modalities(batch, model.config)
    x = model._inputs(mods, "sparse-depth", corrupt=False)
    kept = (x["depth"] != 0).flatten(1).sum(1)
    assert torch.all(kept > 0) and torch.all(kept <= 50)  # depth only at (at most 50) corners
    terms = model.train_step(batch)
    assert np.isfinite(terms["loss"])
    with torch.no_grad():
        partial = model.predict(batch, ("rgb", "partial-sem"))
        full = model.predict(batch, ("rgb", "sem"))
    assert not torch.equal(partial["depth"], full["depth"])


def test_random_choices_come_from_the_models_seeded_generator(tiny_dataset):
    """Input corruption and the missing-modality modes draw from model.generator: the global RNG's
    state does not change a training step, the model's seed does."""
    import torch

    from farsight_data import models
    from farsight_data.learn.data import DepthFrames, keys_by_city

    keys = [k for ks in keys_by_city([tiny_dataset]).values() for k in ks][:4]
    data = DepthFrames([tiny_dataset], keys, (60, 18))
    batch = {k: torch.stack([data[i][k] for i in range(4)]) for k in ("rgb", "depth", "valid", "semantics")}

    def step(model_seed: int, global_seed: int) -> dict:
        torch.manual_seed(0)
        model = models.build("mae-flat", {"hidden": 64, "missing_modalities": True}, (60, 18))
        model.set_seed(model_seed)
        torch.manual_seed(global_seed)
        return model.train_step(batch)

    assert step(1, 5) == step(1, 99)
    assert step(1, 5) != step(2, 5)
