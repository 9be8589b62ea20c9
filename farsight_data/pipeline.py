"""`farsight run pipelines/NAME.toml`: a recipe names cities, render settings, models and evaluation;
the runner chains the stages and resumes.

Every task has a key: the sha256 of its own settings and of the keys of the tasks it reads. The
runner keeps the key of each finished task in <workdir>/pipeline.json; a rerun skips a task whose key
is unchanged and whose output exists, and a changed setting changes the keys of that task and of
everything downstream of it, so only those run again. Recipes are validated like every config
(unknown keys rejected, with the file and table in the message).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .config import INLINE, field_default, from_mapping, to_dict
from .errors import FarsightError
from .executors import Execution
from .fileio import content_key, read_json, read_toml, write_json_atomic
from .learn.train import TrainConfig
from .reconstruct.build_city import BuildCityConfig
from .render.procedural import ProceduralCityConfig
from .render.render_trajectory import Partition, PoseSource, RenderTrajectoryConfig
from .untrusted import check_plain_name, check_relative_name

RENAMED_KEYS = {
    "render": {"steps": "frames_per_trajectory"},
    "models": {"name": "model", "settings": "model_config"},
}
"""Recipe keys renamed this release: the old name still works, with a warning, until the next"""


FLAT_PROCEDURAL_KEYS = ("style", "size_m", "seed", "terrain_m", "layout")
"""A procedural city's settings as earlier recipes wrote them, beside its name: moved into
[cities.procedural] with a warning this release (with their old default size, 300 m)"""
FLAT_PROCEDURAL_SIZE_M = 300.0


@dataclass(frozen=True)
class RecipeCity:
    """A city: a name plus one way it comes in: the procedural generator ([cities.procedural]),
    an existing city directory (dir), or build-city's inputs (video or images, with seeds) and its
    own settings ([cities.build]). Paths are relative to the directory `farsight run` runs in
    and stay under it (no `..`, not absolute: a recipe from elsewhere reads nothing outside; a link
    you place there may lead anywhere)."""

    name: str
    procedural: ProceduralCityConfig | None = None
    """[cities.procedural]: the generator's own config (style, size_m, seed, terrain_m, layout,
    height_m, with its defaults: `farsight procedural-city`'s); its frames are [render]
    frames_per_trajectory and its name the city's. A city with no dir, video or images is
    procedural, with these defaults where the table is left out"""
    frames: int | None = None
    """frames rendered in this city, spread evenly over its trajectories (default:
    [render] frames_per_trajectory each)"""
    dir: str | None = None
    """an existing city directory (e.g. made by farsight build-city)"""
    video: str | None = None
    images: str | None = None
    seeds: str | None = None
    """city_seeds/<city>.toml for build-city (with video or images; optional with earth_studio)"""
    earth_studio: str | None = None
    """a Google Earth Studio camera export of the video or images (build-city --earth-studio): the
    frames' cameras, exact and metric, so seeds are optional (given, they are checks)"""
    origin: tuple[float, float, float] | None = None
    """[LAT, LON, ALT] of a local Earth Studio export's origin track point (build-city --origin)"""
    source_frames: bool = False
    """a city from footage (dir or video/images): render it at the footage's own registered cameras
    with the real frames as RGB (render-trajectory --source-frames: metric depth where the city has
    a surface that agrees with the photo, 0 elsewhere) instead of along its trajectories; with
    `split = "city:NAME"` (NAME: the built city's name) the real frames are the test split"""
    build: BuildCityConfig = field(default_factory=BuildCityConfig)
    """[cities.build] (with video or images): build-city's own settings, as its config names them
    ([cities.build.frames] fps, [cities.build.sfm] mapper, [cities.build.dense] method, up,
    water_level_m, ...); a mesh or tileset of your own is for build-city itself"""

    @property
    def kind(self) -> str:
        """How the city comes in: "procedural", "dir" or "build" (build-city's inputs)."""
        if self.dir is not None:
            return "dir"
        return "build" if (self.video or self.images) else "procedural"


@dataclass(frozen=True)
class RecipeRender:
    """[render]: the frames per trajectory, the render stage's own config (RenderTrajectoryConfig:
    seed, samples_per_shard, write_range; the renderer's tile_m, depth, near_m, far_m, gl and
    [render.intrinsics]; [render.jitter]; [render.look]) and how it runs (Execution: backend,
    workers, ray_address; Partition: max_frames), side by side in one table: whatever
    render-trajectory takes."""

    frames_per_trajectory: int = 8
    dataset: RenderTrajectoryConfig = field(default_factory=RenderTrajectoryConfig, metadata=INLINE)
    execution: Execution = field(default_factory=Execution, metadata=INLINE)
    """how, not what: not part of the task's key"""
    partition: Partition = field(default_factory=Partition, metadata=INLINE)
    """max_frames, the guard on what a render plans; part and parts are refused (a recipe renders
    all); not part of the task's key"""

    def __post_init__(self) -> None:
        if self.frames_per_trajectory < 1:
            raise FarsightError(f"frames_per_trajectory must be >= 1, got {self.frames_per_trajectory}")
        if self.partition.partitioned:
            raise FarsightError(
                "part and parts split farsight render-trajectory into array jobs; a recipe renders all"
            )

    def key_settings(self) -> dict[str, Any]:
        """The settings the rendered bytes depend on."""
        return {"frames_per_trajectory": self.frames_per_trajectory, "dataset": to_dict(self.dataset)}


@dataclass(frozen=True)
class RecipeModel:
    """[[models]]: a training run (TrainConfig's keys: model, model_config, width, height, max_steps,
    ...; split and seed default to the recipe's) and how it is evaluated."""

    train: TrainConfig = field(metadata=INLINE)
    run: str | None = None
    """name of the run (runs/<run>, reports/<run>); default: the model's name. Two runs of one model
    (say seg with and without the consistency loss) need two names."""
    eval_inputs: tuple[str, ...] = ()
    """mae-* runs: input sets to evaluate with (rgb, rgb,sem, rgb,sparse-depth, ...), one report each;
    empty: one evaluation with the model's default inputs"""

    @property
    def run_name(self) -> str:
        return self.run or self.train.model

    def key_settings(self) -> dict[str, Any]:
        """What the weights depend on: not the run's name, the input sets it is evaluated with or how
        often it is checkpointed."""
        return {k: v for k, v in to_dict(self.train).items() if k != "checkpoint_every"}


@dataclass(frozen=True)
class RecipeEval:
    baselines: tuple[str, ...] = ("median", "pixel-median", "ground-plane")


@dataclass(frozen=True)
class Recipe:
    name: str
    cities: tuple[RecipeCity, ...]
    models: tuple[RecipeModel, ...]
    render: RecipeRender = field(default_factory=RecipeRender)
    split: str = "random:0.6"
    """every model's split unless it names its own"""
    seed: int = 0
    """every model's training seed unless it names its own"""
    eval: RecipeEval = field(default_factory=RecipeEval)
    workdir: str | None = None
    """where everything the recipe makes goes: a relative path under the folder `farsight run` is
    run from (no `..`, not absolute: a recipe from elsewhere writes nowhere else); default
    out/<name>; `farsight run --workdir DIR` puts it anywhere the user says"""


def load_recipe(path: Path) -> Recipe:
    path = Path(path)
    data = read_toml(path, "recipe")
    for key in ("cities", "models"):
        items = data.get(key)
        if not isinstance(items, list) or not items or not all(isinstance(i, dict) for i in items):
            raise FarsightError(f"{path}: needs at least one [[{key}]]")
    _rename_old_keys(data, path)
    _move_flat_procedural_keys(data["cities"], path)
    for m in data["models"]:  # the recipe's split and seed are every model's unless it names its own
        m.setdefault("split", data.get("split", field_default(Recipe, "split")))
        m.setdefault("seed", data.get("seed", field_default(Recipe, "seed")))
        m.setdefault("checkpoint_every", m.get("max_steps") or 1000)  # once, at the end
    cities = tuple(
        from_mapping(RecipeCity, c, f"{path}: city {c.get('name', i)}") for i, c in enumerate(data["cities"])
    )
    recipe = replace(from_mapping(Recipe, data | {"cities": []}, str(path)), cities=cities)
    # names become folders under the workdir (cities/<name>, runs/<run>, reports/<run>): one plain
    # component each, so a recipe from elsewhere writes nowhere else
    check_plain_name(recipe.name, f"{path}: recipe name")
    if recipe.workdir is not None:
        check_relative_name(recipe.workdir, f"{path}: workdir")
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
    for c in recipe.cities:
        where = f"{path}: city {c.name}"
        for key in ("dir", "video", "images", "seeds", "earth_studio"):
            if getattr(c, key) is not None:
                check_relative_name(getattr(c, key), f"{where}: {key}")
        if c.dir is not None and (c.video or c.images or c.seeds or c.earth_studio):
            raise FarsightError(f"{where}: give dir, or build-city inputs (video/images and seeds), not both")
        if c.video and c.images:
            raise FarsightError(f"{where}: give one of video and images")
        if c.earth_studio and not (c.video or c.images):
            raise FarsightError(f"{where}: earth_studio gives the cameras of video or images footage")
        if c.origin is not None and not c.earth_studio:
            raise FarsightError(f"{where}: origin goes with earth_studio (the origin of a local export)")
        if c.origin is not None:
            from .geo.geodesy import GeoPoint

            try:
                GeoPoint(*c.origin)
            except FarsightError as exc:
                raise FarsightError(f"{where}: origin: {exc}") from None
        if bool(c.video or c.images) != bool(c.seeds or c.earth_studio):
            raise FarsightError(f"{where}: build-city needs seeds and one of video or images")
        if c.frames is not None and c.frames < 1:
            raise FarsightError(f"{where}: frames must be >= 1")
        if c.procedural is not None and c.kind != "procedural":
            raise FarsightError(
                f"{where}: give one way for the city to come in: [cities.procedural], dir, or "
                "video/images with seeds"
            )
        if c.build != BuildCityConfig() and c.kind != "build":
            raise FarsightError(f"{where}: build settings go with build-city inputs (video or images)")
        if c.build.labels == "file" or c.build.labels_file is not None or c.build.tiles is not None:
            raise FarsightError(
                f"{where}: a labels file or a tileset is for farsight build-city, not a recipe city"
            )
        if c.source_frames and c.kind == "procedural":
            raise FarsightError(f"{where}: source_frames renders a city's footage: give dir, video or images")
        if c.source_frames and c.frames is not None:
            raise FarsightError(
                f"{where}: source_frames renders every registered frame; frames does not apply"
            )
    for m in recipe.models:
        _check_model(m, path)
    return recipe


def _rename_old_keys(data: dict[str, Any], path: Path) -> None:
    """Old key names (RENAMED_KEYS) -> the new ones, with a warning on stderr; both is an error."""
    import warnings

    tables = [("render", data["render"])] if isinstance(data.get("render"), dict) else []
    tables += [("models", m) for m in data["models"]]
    used = {}
    for name, table in tables:
        for old, new in RENAMED_KEYS[name].items():
            if old in table:
                if new in table:
                    raise FarsightError(f"{path}: [{name}] give {new} only ({old} is its old name)")
                table[new] = table.pop(old)
                used[name, old] = new
    for (name, old), new in used.items():
        message = f"{path}: [{name}] {old} is deprecated and goes in the next release; use {new}"
        warnings.warn(message, FutureWarning, stacklevel=3)


def _move_flat_procedural_keys(cities: list[dict[str, Any]], path: Path) -> None:
    """A city's procedural settings written beside its name (FLAT_PROCEDURAL_KEYS, the old form) ->
    [cities.procedural], with their old default size and a warning; both forms is an error. The
    generator's frames and name are the recipe's: refused in the table."""
    import warnings

    for i, c in enumerate(cities):
        where = f"{path}: city {c.get('name', i)}"
        table = c.get("procedural")
        if isinstance(table, dict):
            for key in ("frames", "name"):
                if key in table:
                    what = "[render] frames_per_trajectory" if key == "frames" else "the city's name"
                    raise FarsightError(f"{where}: [cities.procedural] {key} is the recipe's ({what})")
        flat = {k: c.pop(k) for k in FLAT_PROCEDURAL_KEYS if k in c}
        if not flat:
            continue
        if table is not None:
            raise FarsightError(
                f"{where}: give the procedural settings in [cities.procedural] only "
                f"({', '.join(flat)} beside the name is the old form)"
            )
        c["procedural"] = {"size_m": FLAT_PROCEDURAL_SIZE_M} | flat
        warnings.warn(
            f"{where}: {', '.join(flat)} beside the city's name is deprecated and goes in the next "
            f"release; put them in [cities.procedural] (where size_m defaults to the generator's "
            f"{field_default(ProceduralCityConfig, 'size_m'):g} m, not {FLAT_PROCEDURAL_SIZE_M:g})",
            FutureWarning,
            stacklevel=3,
        )


def _procedural_config(c: RecipeCity, render: RecipeRender) -> ProceduralCityConfig:
    """The generator's config of a procedural recipe city: its own table, the recipe's frames and
    the city's name."""
    return replace(c.procedural or ProceduralCityConfig(), frames=render.frames_per_trajectory, name=c.name)


def _check_model(m: RecipeModel, path: Path) -> None:
    """A misspelt model, setting or stage, or a size the model cannot take, fails here, not after
    the cities are rendered: the model is built once from the recipe's entry."""
    from . import models

    t = m.train
    try:
        size = models.resolve_size(t.model, t.width, t.height)
        model = models.build(t.model, dict(t.model_config), size, t.lr)
        for stage in t.stages:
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
class Task:
    """One unit of a recipe's work: make or build a city, render it, train, evaluate, summarise."""

    name: str
    key: str
    output: Path
    run: Any
    """callable doing the work"""


def plan(recipe: Recipe, workdir: Path) -> list[Task]:
    from .learn.evaluate import EvalConfig, evaluate
    from .learn.train import train

    tasks: list[Task] = []
    datasets, data_keys = [], []
    for c in recipe.cities:
        city_dir, ds_dir = workdir / "cities" / c.name, workdir / "datasets" / c.name
        city_task, ck, city_dir = _city_task(c, recipe, city_dir)
        tasks += [city_task] if city_task is not None else []
        real = ("source frames",) if c.source_frames else ()  # trajectory renders keep their keys
        rk = _key("render", ck, recipe.render.key_settings(), c.frames, *real)
        tasks.append(
            Task(f"render {c.name}", rk, ds_dir / "dataset.json", _renderer(c, recipe, city_dir, ds_dir))
        )
        datasets.append(ds_dir)
        data_keys.append(rk)
    eval_keys = []
    for m in recipe.models:
        run_dir = workdir / "runs" / m.run_name
        tk = _key("train", data_keys, m.key_settings())

        def do_train(r=run_dir, t=m.train):
            shutil.rmtree(r, ignore_errors=True)
            return train(datasets, r, t, progress=False)

        tasks.append(Task(f"train {m.run_name}", tk, run_dir / "checkpoint.pt", do_train))
        for inputs in m.eval_inputs or (None,):
            report = _report_name(m, inputs)
            ek = _key("eval", tk, to_dict(recipe.eval), inputs)
            tasks.append(
                Task(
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
    tasks.append(
        Task(
            "report summary",
            _key("summary", eval_keys),
            summary / "report.md",
            lambda: compare(reports, summary),
        )
    )
    return tasks


def _city_task(c: RecipeCity, recipe: Recipe, city_dir: Path) -> tuple[Task | None, str, Path]:
    """(the task that makes city `c`, none for a city dir; the city's key; its directory)."""
    from .render.procedural import generate_city

    if c.kind == "dir":
        city_dir = Path(c.dir)
        key = _key("city-dir", _file_key(city_dir / "city.json", f"city {c.name}: dir"), _mesh_key(city_dir))
        return None, key, city_dir
    if c.kind == "build":
        # the build settings enter the key only when set: recipes without them keep their keys
        settings = () if c.build == BuildCityConfig() else (to_dict(c.build),)
        key = _key("build", _build_inputs_key(c), *settings)
        return Task(f"build {c.name}", key, city_dir / "city.json", _builder(c, city_dir)), key, city_dir
    cfg = _procedural_config(c, recipe.render)
    key = _key("city", to_dict(cfg))  # what the generated city depends on, and only that
    run = lambda: generate_city(cfg, city_dir, overwrite=True)
    return Task(f"city {c.name}", key, city_dir / "city.json", run), key, city_dir


def _renderer(c: RecipeCity, recipe: Recipe, city_dir: Path, ds_dir: Path):
    """The render task's work: city `c` along its trajectories, or at its footage's own cameras."""
    from .render.render_trajectory import render_trajectories

    r = recipe.render
    common = dict(overwrite=True, progress=False, execution=r.execution, partition=r.partition)

    def do_render():
        if c.source_frames:
            source = PoseSource(source_frames=True)
            return render_trajectories(city_dir, ds_dir, None, r.dataset, source=source, **common)
        specs = _trajectories(city_dir, r.frames_per_trajectory, c.frames)
        return render_trajectories(city_dir, ds_dir, specs, r.dataset, **common)

    return do_render


def _report_name(m: RecipeModel, inputs: str | None) -> str:
    return m.run_name if inputs is None else f"{m.run_name}@{inputs.replace(',', '+')}"


def _trajectories(city_dir: Path, per_trajectory: int, frames: int | None):
    """The city's trajectories with `per_trajectory` frames each, or `frames` in all spread over them."""
    from dataclasses import replace

    from .city import load_city

    city = load_city(city_dir)
    if not city.trajectories:
        raise FarsightError(f"city {city_dir} lists no trajectories to render")
    counts = (
        spread_frames(frames, len(city.trajectories)) if frames else [per_trajectory] * len(city.trajectories)
    )
    return tuple(replace(t, frames=n) for t, n in zip(city.trajectories, counts, strict=True))


def _build_inputs_key(c: RecipeCity) -> list:
    """The content of build-city's inputs (an Earth Studio export and its origin only where given:
    recipes without one keep their keys)."""
    key = [_file_key(Path(c.video or c.images), f"city {c.name}: video/images")]
    key.append(None if c.seeds is None else _file_key(Path(c.seeds), f"city {c.name}: seeds"))
    if c.earth_studio is not None:
        key += [_file_key(Path(c.earth_studio), f"city {c.name}: earth_studio"), c.origin]
    return key


def _builder(c: RecipeCity, city_dir: Path):
    def build():
        from .geo.geodesy import GeoPoint
        from .reconstruct.build_city import BuildSources, build_city

        sources = BuildSources(
            seeds=Path(c.seeds) if c.seeds else None,
            video=Path(c.video) if c.video else None,
            images=Path(c.images) if c.images else None,
            earth_studio=Path(c.earth_studio) if c.earth_studio else None,
            origin=GeoPoint(*c.origin) if c.origin else None,
        )
        return build_city(city_dir, sources, c.build, overwrite=True)

    return build


def run_recipe(path: Path, dry_run: bool = False, echo=print, workdir: Path | None = None) -> dict[str, int]:
    """Run (or with dry_run, plan) the recipe at `path` in `workdir` (the user's own choice, any
    path), else in the recipe's workdir under the current folder."""
    recipe = load_recipe(path)
    if workdir is None:
        workdir = Path(recipe.workdir or f"out/{recipe.name}")
    tasks = plan(recipe, workdir)
    state_path = workdir / "pipeline.json"
    state = read_json(state_path, "pipeline state") if state_path.exists() else {}
    finished = state.get("tasks", state.get("steps", {}))  # "steps": a pipeline.json of the last release
    done = ran = 0
    for task in tasks:
        fresh = finished.get(task.name) == task.key and task.output.exists()
        if dry_run:
            echo(f"{'skip' if fresh else 'run '}  {task.name}")
            continue
        if fresh:
            echo(f"skip  {task.name} (unchanged)")
            done += 1
            continue
        echo(f"run   {task.name}")
        task.run()
        finished[task.name] = task.key
        workdir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(state_path, {"tasks": finished})
        ran += 1
    if not dry_run:
        report = workdir / "reports" / "summary" / "report.md"
        echo(f"{recipe.name}: {ran} tasks run, {done} unchanged; report: {report}")
    return {"ran": ran, "skipped": done}
