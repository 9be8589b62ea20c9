"""`farsight run pipelines/NAME.toml`: a recipe names cities, render settings, models and evaluation;
the runner chains the stages and resumes.

Every step has a key: the sha256 of its own settings and of the keys of the steps it reads. The
runner keeps the key of each finished step in <workdir>/pipeline.json; a rerun skips a step whose key
is unchanged and whose output exists, and a changed setting changes the keys of that step and of
everything downstream of it, so only those run again. Recipes are validated like every config
(unknown keys rejected, with the file and table in the message).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .config import from_mapping, to_dict
from .errors import FarsightError
from .fileio import content_key, read_json, read_toml, write_json_atomic
from .render.look import LookConfig
from .render.trajectory import JitterConfig
from .untrusted import check_plain_name


@dataclass(frozen=True)
class CityStep:
    """A city: procedural (style, size_m, seed), an existing city directory (dir), or build-city
    inputs (video or images, with seeds). Paths are relative to the directory `farsight run` runs in."""

    name: str
    style: str = "highrise"
    size_m: float = 300.0
    seed: int = 0
    terrain_m: float = 0.0
    """procedural: relief of rolling hills under the city (0: flat)"""
    layout: str = "grid"
    """procedural: 'grid' (one regular grid) or 'varied' (irregular blocks, avenues, river, plazas,
    gable roofs, corner trajectories)"""
    frames: int | None = None
    """frames rendered in this city, spread evenly over its trajectories (default: render.steps each)"""
    dir: str | None = None
    """an existing city directory (e.g. made by farsight build-city)"""
    video: str | None = None
    images: str | None = None
    seeds: str | None = None
    """city_seeds/<city>.toml for build-city (with video or images)"""

    @property
    def source(self) -> str:
        if self.dir is not None:
            return "dir"
        return "build" if (self.video or self.images) else "procedural"


@dataclass(frozen=True)
class RenderStep:
    steps: int = 8
    """frames per trajectory"""
    samples_per_shard: int = 100
    seed: int = 0
    jitter: JitterConfig = field(default_factory=JitterConfig)
    """camera variety: yaw and pitch jitter, camera heights ([render.jitter] height_m = [1.5, 150.0])"""
    look: LookConfig = field(default_factory=LookConfig)
    """sun, sky and haze per trajectory ([render.look] vary_light = true, haze_per_km = [0.0, 2.0])"""
    backend: Literal["local", "ray"] = "local"
    """where to render: local processes or a Ray cluster (how, not what: not part of the step's key)"""
    workers: int | None = None
    """render processes or Ray actors (default: all cores / all cluster CPUs; not part of the key)"""

    def key_settings(self) -> dict[str, Any]:
        """The settings the rendered bytes depend on."""
        return {k: v for k, v in to_dict(self).items() if k not in ("backend", "workers")}


@dataclass(frozen=True)
class ModelStep:
    name: str
    """registered model"""
    run: str | None = None
    """name of the run (runs/<run>, reports/<run>); default: the model's name. Two runs of one model
    (say seg with and without the consistency loss) need two names."""
    width: int | None = None
    height: int | None = None
    """None (both): the model's native size"""
    batch_size: int = 4
    max_steps: int | None = None
    """None: train for `epochs`"""
    epochs: int = 1
    lr: float | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    """the model's own config"""
    stages: tuple[str, ...] = ()
    """stage-wise models (mae-full, rgb2sd): the stages in order, each for max_steps (or epochs)"""
    eval_inputs: tuple[str, ...] = ()
    """mae-* runs: input sets to evaluate with (rgb, rgb,sem, rgb,sparse-depth, ...), one report each;
    empty: one evaluation with the model's default inputs"""

    @property
    def run_name(self) -> str:
        return self.run or self.name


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
    data = read_toml(path, "recipe")
    for key in ("cities", "models"):
        items = data.get(key)
        if not isinstance(items, list) or not items:
            raise FarsightError(f"{path}: needs at least one [[{key}]]")
    recipe = from_mapping(Recipe, data, str(path))
    # names become folders under the workdir (cities/<name>, runs/<run>, reports/<run>): one plain
    # component each, so a recipe from elsewhere writes nowhere else
    check_plain_name(recipe.name, f"{path}: recipe name")
    for c in recipe.cities:
        check_plain_name(c.name, f"{path}: city name")
    for m in recipe.models:
        check_plain_name(m.run_name, f"{path}: run name")
    names = [c.name for c in recipe.cities]
    if len(set(names)) != len(names):
        raise FarsightError(f"{path}: city names must be unique")
    runs = [m.run_name for m in recipe.models]
    if len(set(runs)) != len(runs):
        raise FarsightError(f"{path}: run names must be unique (give two runs of one model a run = name)")
    r = recipe.render
    if r.steps < 1 or r.samples_per_shard < 1 or (r.workers is not None and r.workers < 1):
        raise FarsightError(f"{path}: [render] steps, samples_per_shard and workers must be >= 1")
    for c in recipe.cities:
        where = f"{path}: city {c.name}"
        if c.dir is not None and (c.video or c.images or c.seeds):
            raise FarsightError(f"{where}: give dir, or build-city inputs (video/images and seeds), not both")
        if c.video and c.images:
            raise FarsightError(f"{where}: give one of video and images")
        if bool(c.video or c.images) != bool(c.seeds):
            raise FarsightError(f"{where}: build-city needs seeds and one of video or images")
        if c.frames is not None and c.frames < 1:
            raise FarsightError(f"{where}: frames must be >= 1")
        if c.source == "procedural":
            try:
                _procedural_config(c, recipe.render)
            except FarsightError as exc:
                raise FarsightError(f"{where}: {exc}") from None
    for m in recipe.models:
        if m.max_steps is not None and m.max_steps < 1 or m.epochs < 1:
            raise FarsightError(f"{path}: model {m.run_name}: max_steps and epochs must be >= 1")
        if m.batch_size < 1 or (m.lr is not None and not m.lr > 0):
            raise FarsightError(f"{path}: model {m.run_name}: batch_size must be >= 1 and lr > 0")
        _check_model(m, path)
    return recipe


def _procedural_config(c: CityStep, render: RenderStep):
    """The generator's config of a procedural recipe city (checked when it is made)."""
    from .render.procedural import ProceduralCityConfig

    return ProceduralCityConfig(
        style=c.style,
        size_m=c.size_m,
        seed=c.seed,
        steps=render.steps,
        terrain_m=c.terrain_m,
        layout=c.layout,
        name=c.name,
    )


def _check_model(m: ModelStep, path: Path) -> None:
    """A misspelt model, setting or stage, or a size the model cannot take, fails here, not after
    the cities are rendered: the model is built once from the recipe's entry."""
    from . import models

    try:
        size = models.resolve_size(m.name, m.width, m.height)
        model = models.build(m.name, dict(m.settings), size, m.lr)
        for stage in m.stages:
            model.set_stage(stage)
    except FarsightError as exc:
        raise FarsightError(f"{path}: model {m.run_name}: {exc}") from None


def spread_frames(frames: int, n: int) -> list[int]:
    """`frames` over `n` trajectories, as evenly as whole frames allow (the first ones get the rest)."""
    return [frames // n + (1 if i < frames % n else 0) for i in range(n)]


def _file_key(path: Path, what: str) -> str:
    from .fileio import sha256_file

    if not path.exists():
        raise FarsightError(f"{what} {path} does not exist")
    if path.is_dir():
        return _key(sorted((p.name, sha256_file(p)) for p in path.iterdir() if p.is_file()))
    return sha256_file(path)


def _mesh_key(city_dir: Path) -> str:
    """The mesh file a city directory's city.json names (a replaced mesh.glb is a new city)."""
    from .city import load_city

    return _file_key(load_city(city_dir).mesh_path, "city mesh")


def _key(*parts: Any) -> str:
    return content_key(parts)[:16]


@dataclass
class Step:
    name: str
    key: str
    output: Path
    run: Any
    """callable doing the work"""


def plan(recipe: Recipe, workdir: Path) -> list[Step]:
    from .learn.evaluate import EvalConfig, evaluate
    from .learn.train import TrainConfig, train
    from .render.procedural import generate_city
    from .render.render_trajectory import Execution, RenderTrajectoryConfig, render_trajectories

    steps: list[Step] = []
    datasets, data_keys = [], []
    for c in recipe.cities:
        city_dir, ds_dir = workdir / "cities" / c.name, workdir / "datasets" / c.name
        if c.source == "dir":
            city_dir = Path(c.dir)
            ck = _key(
                "city-dir", _file_key(city_dir / "city.json", f"city {c.name}: dir"), _mesh_key(city_dir)
            )
        elif c.source == "build":
            ck = _key("build", _build_inputs_key(c))
            steps.append(Step(f"build {c.name}", ck, city_dir / "city.json", _builder(c, city_dir)))
        else:
            ck = _key("city", to_dict(c))
            cfg = _procedural_config(c, recipe.render)
            steps.append(
                Step(
                    f"city {c.name}",
                    ck,
                    city_dir / "city.json",
                    lambda cfg=cfg, d=city_dir: generate_city(cfg, d, overwrite=True),
                )
            )
        rk = _key("render", ck, recipe.render.key_settings(), c.frames)
        r = recipe.render
        rcfg = RenderTrajectoryConfig(
            jitter=r.jitter, look=r.look, seed=r.seed, samples_per_shard=r.samples_per_shard
        )

        execution = Execution(backend=recipe.render.backend, workers=recipe.render.workers)

        def do_render(d=city_dir, o=ds_dir, r=rcfg, frames=c.frames, x=execution):
            specs = _trajectories(d, recipe.render.steps, frames)
            return render_trajectories(d, o, specs, r, overwrite=True, progress=False, execution=x)

        steps.append(Step(f"render {c.name}", rk, ds_dir / "dataset.json", do_render))
        datasets.append(ds_dir)
        data_keys.append(rk)
    eval_keys = []
    for m in recipe.models:
        run_dir = workdir / "runs" / m.run_name
        tcfg = TrainConfig(
            model=m.name,
            model_config=dict(m.settings),
            split=recipe.split,
            width=m.width,
            height=m.height,
            batch_size=m.batch_size,
            max_steps=m.max_steps,
            epochs=m.epochs,
            stages=tuple(m.stages),
            lr=m.lr,
            seed=recipe.seed,
            checkpoint_every=m.max_steps or 1000,
        )
        # what the weights depend on: the data and the training config, not the run's name or the
        # input sets it is evaluated with
        tk = _key("train", data_keys, to_dict(tcfg))

        def do_train(r=run_dir, t=tcfg):
            shutil.rmtree(r, ignore_errors=True)
            return train(datasets, r, t, progress=False)

        steps.append(Step(f"train {m.run_name}", tk, run_dir / "checkpoint.pt", do_train))
        for inputs in m.eval_inputs or (None,):
            report = _report_name(m, inputs)
            ek = _key("eval", tk, to_dict(recipe.eval), inputs)
            steps.append(
                Step(
                    f"eval {report}",
                    ek,
                    workdir / "reports" / report / "metrics.json",
                    lambda r=run_dir, o=workdir / "reports" / report, i=inputs: evaluate(
                        datasets, o, EvalConfig(run=r, baselines=recipe.eval.baselines, inputs=i)
                    ),
                )
            )
            eval_keys.append(ek)
    from .learn.evaluate import compare

    reports = [
        workdir / "reports" / _report_name(m, i) for m in recipe.models for i in m.eval_inputs or (None,)
    ]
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


def _report_name(m: ModelStep, inputs: str | None) -> str:
    return m.run_name if inputs is None else f"{m.run_name}@{inputs.replace(',', '+')}"


def _trajectories(city_dir: Path, steps: int, frames: int | None):
    """The city's trajectories with `steps` frames each, or `frames` in all spread over them."""
    from dataclasses import replace

    from .city import load_city

    city = load_city(city_dir)
    if not city.trajectories:
        raise FarsightError(f"city {city_dir} lists no trajectories to render")
    counts = spread_frames(frames, len(city.trajectories)) if frames else [steps] * len(city.trajectories)
    return tuple(replace(t, steps=n) for t, n in zip(city.trajectories, counts, strict=True))


def _build_inputs_key(c: CityStep) -> list[str]:
    source = Path(c.video or c.images)
    return [
        _file_key(source, f"city {c.name}: video/images"),
        _file_key(Path(c.seeds), f"city {c.name}: seeds"),
    ]


def _builder(c: CityStep, city_dir: Path):
    def build():
        from .reconstruct.build_city import BuildSources, build_city

        sources = BuildSources(
            seeds=Path(c.seeds),
            video=Path(c.video) if c.video else None,
            images=Path(c.images) if c.images else None,
        )
        return build_city(city_dir, sources, overwrite=True)

    return build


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
