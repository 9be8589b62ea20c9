"""`farsight run pipelines/NAME.toml`: a recipe names cities, render settings, models and evaluation;
the runner chains the stages and resumes.

Every step has a key: the sha256 of its own settings and of the keys of the steps it reads. The
runner keeps the key of each finished step in <workdir>/pipeline.json; a rerun skips a step whose key
is unchanged and whose output exists, and a changed setting changes the keys of that step and of
everything downstream of it, so only those run again. Recipes are validated like every config
(unknown keys rejected, with the file and table in the message).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import from_mapping, to_dict
from .errors import FarsightError
from .fileio import read_json, write_json_atomic


@dataclass(frozen=True)
class CityStep:
    name: str
    style: str = "highrise"
    size_m: float = 300.0
    seed: int = 0


@dataclass(frozen=True)
class RenderStep:
    steps: int = 8
    """frames per trajectory"""
    samples_per_shard: int = 100
    seed: int = 0


@dataclass(frozen=True)
class ModelStep:
    name: str
    """registered model"""
    width: int = 64
    height: int = 48
    batch_size: int = 4
    max_steps: int = 10
    lr: float | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    """the model's own config"""


@dataclass(frozen=True)
class EvalStep:
    baselines: tuple[str, ...] = ("median", "pixel-median", "ground-plane")


@dataclass(frozen=True)
class Recipe:
    name: str
    cities: tuple[CityStep, ...]
    models: tuple[ModelStep, ...]
    render: RenderStep = field(default_factory=RenderStep)
    split: str = "random:0.6"
    seed: int = 0
    eval: EvalStep = field(default_factory=EvalStep)
    workdir: str | None = None
    """default: out/<name>"""


def load_recipe(path: Path) -> Recipe:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FarsightError(f"recipe {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise FarsightError(f"{path}: not valid TOML ({exc})") from None
    for key in ("cities", "models"):
        items = data.get(key)
        if not isinstance(items, list) or not items:
            raise FarsightError(f"{path}: needs at least one [[{key}]]")
    recipe = from_mapping(Recipe, data, str(path))
    names = [c.name for c in recipe.cities]
    if len(set(names)) != len(names):
        raise FarsightError(f"{path}: city names must be unique")
    return recipe


def _key(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class Step:
    name: str
    key: str
    output: Path
    run: Any
    """callable doing the work"""


def plan(recipe: Recipe, workdir: Path) -> list[Step]:
    from .learn.evaluate import evaluate
    from .learn.train import TrainConfig, train
    from .render.procedural import ProceduralCityConfig, generate_city
    from .render.render_trajectory import RenderTrajectoryConfig, render_trajectories

    steps: list[Step] = []
    datasets, data_keys = [], []
    for c in recipe.cities:
        city_dir, ds_dir = workdir / "cities" / c.name, workdir / "datasets" / c.name
        ck = _key("city", to_dict(c))
        cfg = ProceduralCityConfig(
            style=c.style, size_m=c.size_m, seed=c.seed, steps=recipe.render.steps, name=c.name
        )
        steps.append(
            Step(
                f"city {c.name}",
                ck,
                city_dir / "city.json",
                lambda cfg=cfg, d=city_dir: generate_city(cfg, d, overwrite=True),
            )
        )
        rk = _key("render", ck, to_dict(recipe.render))
        rcfg = RenderTrajectoryConfig(
            seed=recipe.render.seed, samples_per_shard=recipe.render.samples_per_shard
        )
        steps.append(
            Step(
                f"render {c.name}",
                rk,
                ds_dir / "dataset.json",
                lambda d=city_dir, o=ds_dir, r=rcfg: render_trajectories(
                    d, o, None, r, overwrite=True, progress=False
                ),
            )
        )
        datasets.append(ds_dir)
        data_keys.append(rk)
    eval_keys = []
    for m in recipe.models:
        run_dir, rep_dir = workdir / "runs" / m.name, workdir / "reports" / m.name
        tk = _key("train", data_keys, recipe.split, recipe.seed, to_dict(m))
        tcfg = TrainConfig(
            model=m.name,
            model_config=dict(m.settings),
            split=recipe.split,
            width=m.width,
            height=m.height,
            batch_size=m.batch_size,
            max_steps=m.max_steps,
            lr=m.lr,
            seed=recipe.seed,
            checkpoint_every=m.max_steps,
        )

        def do_train(r=run_dir, t=tcfg):
            shutil.rmtree(r, ignore_errors=True)
            return train(datasets, r, t, progress=False)

        steps.append(Step(f"train {m.name}", tk, run_dir / "checkpoint.pt", do_train))
        ek = _key("eval", tk, to_dict(recipe.eval))
        steps.append(
            Step(
                f"eval {m.name}",
                ek,
                rep_dir / "metrics.json",
                lambda r=run_dir, o=rep_dir: evaluate(datasets, o, run=r, baselines=recipe.eval.baselines),
            )
        )
        eval_keys.append(ek)
    from .learn.evaluate import compare

    reports = [workdir / "reports" / m.name for m in recipe.models]
    summary = workdir / "reports" / "summary"
    steps.append(
        Step(
            "report summary",
            _key("summary", eval_keys),
            summary / "report.md",
            lambda: compare(reports, summary),
        )
    )
    return steps


def run_recipe(path: Path, dry_run: bool = False, echo=print) -> dict[str, int]:
    recipe = load_recipe(path)
    workdir = Path(recipe.workdir or f"out/{recipe.name}")
    steps = plan(recipe, workdir)
    state_path = workdir / "pipeline.json"
    state = read_json(state_path, "pipeline state") if state_path.exists() else {"steps": {}}
    done = ran = 0
    for step in steps:
        fresh = state["steps"].get(step.name) == step.key and step.output.exists()
        if dry_run:
            echo(f"{'skip' if fresh else 'run '}  {step.name}")
            continue
        if fresh:
            echo(f"skip  {step.name} (unchanged)")
            done += 1
            continue
        echo(f"run   {step.name}")
        step.run()
        state["steps"][step.name] = step.key
        workdir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(state_path, state)
        ran += 1
    if not dry_run:
        report = workdir / "reports" / "summary" / "report.md"
        echo(f"{recipe.name}: {ran} steps run, {done} unchanged; report: {report}")
    return {"ran": ran, "skipped": done}
