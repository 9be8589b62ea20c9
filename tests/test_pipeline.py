"""farsight run: the ci_tiny recipe end to end; reruns skip; a changed setting reruns its dependents."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from farsight_data.cli import main
from farsight_data.errors import FarsightError
from farsight_data.pipeline import load_recipe

RECIPE = Path(__file__).resolve().parents[1] / "pipelines" / "ci_tiny.toml"


def _copy(tmp_path: Path, text: str | None = None) -> Path:
    path = tmp_path / "recipe.toml"
    path.write_text(text or RECIPE.read_text())
    return path


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result.exit_code, [ln for ln in result.output.splitlines() if ln.strip()]


def test_ci_tiny_runs_then_resumes_then_reruns_only_what_changed(tmp_path):
    recipe = _copy(tmp_path)
    work = ["--workdir", str(tmp_path / "w")]
    code, lines = _run(["run", str(recipe), *work])
    assert code == 0, lines
    assert lines[-1].startswith("ci_tiny: 20 tasks run, 0 unchanged")
    reports = tmp_path / "w" / "reports"
    for run in ("cnn", "cgan", "seg-ce", "seg-lh", "mae-flat", "mae-full@rgb", "mae-full@rgb+sem", "rgb2sd"):
        assert (reports / run / "report.md").exists(), run
    assert (tmp_path / "w" / "runs" / "mae-full" / "stages" / "all.pt").exists()
    seg = [json.loads((reports / r / "metrics.json").read_text()) for r in ("seg-ce", "seg-lh")]
    assert seg[0] != seg[1]  # two runs of one model, each with its own report
    code, lines = _run(["run", str(recipe), *work])
    assert code == 0 and lines[-1].startswith(
        "ci_tiny: 0 tasks run, 20 unchanged"
    )  # nothing to do, and it says so
    changed = _copy(
        tmp_path, RECIPE.read_text().replace('model = "cgan"\nmax_steps = 3', 'model = "cgan"\nmax_steps = 4')
    )
    code, lines = _run(["run", str(changed), "--dry-run", *work])
    planned = [ln.split(None, 1) for ln in lines]
    assert len(planned) == 20
    assert [name for verb, name in planned if verb == "run"] == ["train cgan", "eval cgan", "report summary"]
    code, lines = _run(["run", str(changed), *work])
    assert code == 0 and "run   train cgan" in lines and "run   eval cgan" in lines
    assert lines[-1].startswith("ci_tiny: 3 tasks run, 17 unchanged")  # cgan's train and eval, the summary
    assert (tmp_path / "w" / "reports" / "summary" / "report.md").exists()


def test_recipes_are_validated(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(RECIPE.read_text().replace("max_steps = 3", "max_stpes = 3", 1))
    with pytest.raises(FarsightError, match="unknown key.*max_stpes"):
        load_recipe(bad)
    code, lines = _run(["run", str(bad)])
    assert code == 2 and len(lines) == 1 and "max_stpes" in lines[0]
    bad.write_text('name = "x"\n')
    with pytest.raises(FarsightError, match=r"needs at least one \[\[cities\]\]"):
        load_recipe(bad)


@pytest.mark.parametrize("recipe", sorted((RECIPE.parent).glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_recipe_loads_and_plans(recipe, tmp_path):
    from farsight_data.pipeline import plan

    r = load_recipe(recipe)
    tasks = plan(r, tmp_path)
    assert [t.name for t in tasks][-1] == "report summary"
    made = sum(c.kind != "dir" for c in r.cities)  # procedural or built cities have a task of their own
    evals = sum(max(1, len(m.eval_inputs)) for m in r.models)
    assert len(tasks) == made + len(r.cities) + len(r.models) + evals + 1


def test_a_city_directory_with_frames_spread_over_its_trajectories(tiny_city, tmp_path, monkeypatch):
    import shutil

    from farsight_data.dataset.shards import DatasetReader
    from farsight_data.pipeline import spread_frames

    assert spread_frames(250, 4) == [63, 63, 62, 62] and sum(spread_frames(7, 3)) == 7
    monkeypatch.chdir(tmp_path)  # the recipe's dir is relative to the folder it runs from
    shutil.copytree(tiny_city, tmp_path / "tiny")
    recipe = tmp_path / "dir.toml"
    recipe.write_text(
        """name = "dir"
split = "random:0.5"
[[cities]]
name = "mine"
dir = "tiny"
frames = 7
[[models]]
model = "cnn"
max_steps = 1
[eval]
baselines = ["median"]
"""
    )
    code, lines = _run(["run", str(recipe), "--workdir", str(tmp_path / "w")])
    assert code == 0, lines
    assert not any(ln.startswith("run   city") for ln in lines)  # the directory is used as it is
    data = DatasetReader(tmp_path / "w" / "datasets" / "mine")
    assert len(data) == 7 and [t["frames"] for t in data.info["trajectories"]] == [2, 2, 2, 1]


@pytest.mark.parametrize(
    "city, message",
    [
        ('dir = "x"\nvideo = "v.mp4"\nseeds = "s.toml"', "not both"),
        ('video = "v.mp4"', "needs seeds and one of video or images"),
        ('video = "v.mp4"\nimages = "i"\nseeds = "s.toml"', "one of video and images"),
        ("frames = 0", "frames must be >= 1"),
        # a procedural city's table is the generator's own: the errors name the city
        ("[cities.procedural]\nframes = 3", r"city c: \[cities.procedural\] frames is the recipe's"),
        ('[cities.procedural]\nname = "x"', r"city c: \[cities.procedural\] name is the recipe's"),
        ('dir = "x"\n[cities.procedural]\nstyle = "garden"', "give one way for the city to come in"),
        ('style = "garden"\n[cities.procedural]\nsize_m = 400.0', r"in \[cities.procedural\] only"),
        ("[cities.procedural]\nsize_m = 150.0", "city c: .*too small"),
        ('[cities.procedural]\nstyle = "gardn"', "city c: .*'style' must be one of .*got 'gardn'"),
        # Earth Studio footage: the export needs the frames; origin goes with an export
        ('earth_studio = "tour.json"', "earth_studio gives the cameras of video or images footage"),
        ('images = "frames"', "build-city needs seeds"),  # neither seeds nor an export
        ('images = "frames"\nseeds = "s.toml"\norigin = [47.0, 8.0, 400.0]', "origin goes with earth_studio"),
        (
            'images = "frames"\nearth_studio = "tour.json"\norigin = [147.0, 8.0, 400.0]',
            "city c: origin: .*not on Earth",
        ),
        ('dir = "x"\nearth_studio = "tour.json"', "not both"),
        ('images = "frames"\nearth_studio = "../tour.json"', "earth_studio"),
    ],
)
def test_bad_city_sources_are_refused(tmp_path, city, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'name = "b"\n[[cities]]\nname = "c"\n{city}\n[[models]]\nmodel = "cnn"\n')
    with pytest.raises(FarsightError, match=message):
        load_recipe(bad)


def test_two_runs_of_one_model_need_two_names(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "b"\n[[cities]]\nname = "c"\n[[models]]\nmodel = "seg"\n[[models]]\nmodel = "seg"\n'
    )
    with pytest.raises(FarsightError, match="run names must be unique"):
        load_recipe(bad)


def test_build_city_inputs_plan_a_build_task_keyed_by_their_bytes(tmp_path, monkeypatch):
    from farsight_data.pipeline import plan

    monkeypatch.chdir(tmp_path)  # a recipe's paths are relative to the folder it runs from
    video, seeds = tmp_path / "fly.mp4", tmp_path / "seeds.toml"
    video.write_bytes(b"not really a video")
    seeds.write_text('city = "c"\n')
    recipe = tmp_path / "build.toml"
    recipe.write_text(
        'name = "b"\n[[cities]]\nname = "c"\nvideo = "fly.mp4"\nseeds = "seeds.toml"\n'
        '[[models]]\nmodel = "cnn"\nmax_steps = 1\n'
    )
    first = plan(load_recipe(recipe), tmp_path / "w")
    assert [s.name for s in first][:2] == ["build c", "render c"]
    assert first[0].output == tmp_path / "w" / "cities" / "c" / "city.json"
    seeds.write_text('city = "c"\n# edited\n')
    second = plan(load_recipe(recipe), tmp_path / "w")
    assert second[0].key != first[0].key and second[1].key != first[1].key  # the render depends on it
    assert second[2].key != first[2].key
    video.unlink()
    with pytest.raises(FarsightError, match="video/images .* does not exist"):
        plan(load_recipe(recipe), tmp_path / "w")


def test_a_recipe_city_carries_build_city_settings(tmp_path, monkeypatch):
    """[cities.build] is build-city's own config: parsed into it, part of the build task's key
    only when set (a recipe without it keeps its key), refused where no build runs."""
    from farsight_data.pipeline import plan

    monkeypatch.chdir(tmp_path)
    (tmp_path / "fly.mp4").write_bytes(b"not really a video")
    (tmp_path / "seeds.toml").write_text('city = "c"\n')
    city = 'name = "b"\n[[cities]]\nname = "c"\nvideo = "fly.mp4"\nseeds = "seeds.toml"\n'
    models = '[[models]]\nmodel = "cnn"\nmax_steps = 1\n'
    recipe = tmp_path / "build.toml"
    recipe.write_text(city + models)
    default = plan(load_recipe(recipe), tmp_path / "w")[0].key
    recipe.write_text(
        city + '[cities.build]\nup = "ground"\n[cities.build.sfm]\nmapper = "incremental"\n' + models
    )
    loaded = load_recipe(recipe)
    build = loaded.cities[0].build
    assert build.up == "ground" and build.sfm.mapper == "incremental"
    assert plan(loaded, tmp_path / "w")[0].key != default
    procedural = 'name = "b"\n[[cities]]\nname = "c"\n[cities.build.sfm]\nmapper = "global"\n' + models
    recipe.write_text(procedural)
    with pytest.raises(FarsightError, match="build settings go with build-city inputs"):
        load_recipe(recipe)
    recipe.write_text(city + '[cities.build]\nlabels = "file"\n' + models)
    with pytest.raises(FarsightError, match="labels file or a tileset is for farsight build-city"):
        load_recipe(recipe)


def test_a_stage_the_model_lacks_is_refused_when_the_recipe_loads(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "b"\n[[cities]]\nname = "c"\n[[models]]\nmodel = "rgb2sd"\nwidth = 60\nheight = 18\n'
        'stages = ["channels", "semantic"]\nmodel_config = { hidden = 32, semantic_code = 8 }\n'
    )
    with pytest.raises(FarsightError, match="model rgb2sd: .*no stage 'semantic'"):
        load_recipe(bad)


def test_how_a_render_runs_is_not_part_of_its_key(tmp_path):
    from farsight_data.pipeline import plan

    keys = []
    for extra in ("", "workers = 1\n", 'backend = "ray"\nworkers = 8\n'):
        path = tmp_path / "r.toml"
        path.write_text(
            RECIPE.read_text().replace("samples_per_shard = 8\n", "samples_per_shard = 8\n" + extra)
        )
        tasks = plan(load_recipe(path), tmp_path / "w")
        keys.append(next(t.key for t in tasks if t.name == "render tiny"))
    assert keys[0] == keys[1] == keys[2]
    path.write_text(RECIPE.read_text().replace("samples_per_shard = 8", "samples_per_shard = 4"))
    assert next(s.key for s in plan(load_recipe(path), tmp_path / "w") if s.name == "render tiny") != keys[0]


def test_the_train_key_is_what_the_weights_depend_on(tmp_path):
    """Adding an input set to evaluate with reruns that evaluation only, not the training."""
    from farsight_data.pipeline import plan

    def keys(models_toml: str) -> dict[str, str]:
        path = tmp_path / "r.toml"
        path.write_text('name = "k"\n[[cities]]\nname = "c"\n' + models_toml)
        return {s.name: s.key for s in plan(load_recipe(path), tmp_path / "w")}

    base = '[[models]]\nmodel = "mae-full"\nwidth = 60\nheight = 18\nmax_steps = 2\n'
    one = keys(base + 'eval_inputs = ["rgb"]\n')
    two = keys(base + 'eval_inputs = ["rgb", "rgb,sem"]\n')
    assert one["train mae-full"] == two["train mae-full"]
    assert one["eval mae-full@rgb"] == two["eval mae-full@rgb"] and "eval mae-full@rgb+sem" in two
    assert keys(base.replace("max_steps = 2", "max_steps = 3"))["train mae-full"] != one["train mae-full"]


@pytest.mark.parametrize(
    "change, message",
    [
        (('model = "cnn"', 'model = "cnnn"'), "unknown model 'cnnn'"),
        (('model = "cnn"', 'model = "cnn"\nmodel_config = { binz = 2 }'), "binz"),
        (('model = "cnn"', 'model = "cnn"\nbatch_size = 0'), "batch_size, max_steps and epochs must be >= 1"),
        (("frames_per_trajectory = 4", "frames_per_trajectory = 0"), "frames_per_trajectory must be >= 1"),
        (("samples_per_shard = 8", "samples_per_shard = 0"), "samples per shard must be >= 1"),
        (
            ("samples_per_shard = 8", "samples_per_shard = 8\ntile_m = -1.0"),
            r"tile size \(metres, 0: no tiling\) must be a number in \[0, 1e\+06\]",
        ),
        (("samples_per_shard = 8", "samples_per_shard = 8\nparts = 2"), "a recipe renders all"),
        # a library error names the setting as the recipe writes it, not a command-line option
        (("samples_per_shard = 8", "samples_per_shard = 8\nworkers = 0"), r"(?<!-)workers must be >= 1"),
        (
            ('style = "highrise"', 'style = "highrise"\nlayout = "radial"'),
            r"city tiny: .*'layout' must be one of 'grid', 'varied', got 'radial'",
        ),
        (
            ('style = "highrise"', 'style = "highrize"'),
            r"city tiny: .*'style' must be one of .*got 'highrize'",
        ),
        (("size_m = 300.0", "size_m = 150.0"), "city tiny: .*too small"),
    ],
)
def test_a_misspelt_model_or_setting_fails_when_the_recipe_loads(tmp_path, change, message):
    text = RECIPE.read_text()
    assert change[0] in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(change[0], change[1], 1))
    with pytest.raises(FarsightError, match=message):
        load_recipe(bad)


def test_a_city_directory_is_keyed_by_its_mesh_too(tiny_city, tmp_path, monkeypatch):
    import shutil

    from farsight_data.pipeline import plan

    monkeypatch.chdir(tmp_path)
    city = tmp_path / "city"
    shutil.copytree(tiny_city, city)
    recipe = tmp_path / "dir.toml"
    recipe.write_text('name = "d"\n[[cities]]\nname = "mine"\ndir = "city"\n[[models]]\nmodel = "cnn"\n')
    before = {s.name: s.key for s in plan(load_recipe(recipe), tmp_path / "w")}
    (city / "mesh.glb").write_bytes((city / "mesh.glb").read_bytes() + b"\0\0\0\0")
    after = {s.name: s.key for s in plan(load_recipe(recipe), tmp_path / "w")}
    assert after["render mine"] != before["render mine"]


def test_a_recipe_sets_what_render_trajectory_and_train_take(tmp_path):
    """[render] holds the render stage's whole config and its execution settings; [[models]] a whole
    TrainConfig; each setting reaches the stage, and changes the keys it should."""
    from farsight_data.pipeline import plan
    from farsight_data.render.camera import Intrinsics

    extra = (
        'samples_per_shard = 8\ntile_m = 0.0\nwrite_range = true\nworkers = 1\ndepth = "zbuffer"\n'
        "[render.intrinsics]\nwidth = 320\nheight = 240\nfx = 210.0\nfy = 210.0\ncx = 160.0\ncy = 120.0\n"
        "[render.jitter]\nclimb = true\nheight_m = [2.0, 40.0]\n"
    )
    path = _copy(tmp_path, RECIPE.read_text().replace("samples_per_shard = 8\n", extra))
    recipe = load_recipe(path)
    r = recipe.render
    assert r.dataset.render.tile_m == 0.0 and r.dataset.render.depth == "zbuffer" and r.dataset.write_range
    assert r.dataset.render.intrinsics == Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0)
    assert r.dataset.jitter.climb and r.execution.workers == 1
    changed = {t.name: t.key for t in plan(recipe, tmp_path / "w")}
    base = {t.name: t.key for t in plan(load_recipe(_copy(tmp_path)), tmp_path / "w")}
    assert changed["render tiny"] != base["render tiny"] and changed["city tiny"] == base["city tiny"]
    m = load_recipe(
        _copy(tmp_path, RECIPE.read_text().replace('model = "cnn"', 'model = "cnn"\naugment = false'))
    )
    cnn = next(x for x in m.models if x.run_name == "cnn").train
    assert not cnn.augment and cnn.split == "random:0.5" and cnn.checkpoint_every == 3  # the recipe's split
    keyed = {t.name: t.key for t in plan(m, tmp_path / "w")}
    assert keyed["train cnn"] != base["train cnn"] and keyed["train cgan"] == base["train cgan"]


def test_the_old_recipe_key_names_still_load_with_a_warning(tmp_path):
    old = (
        RECIPE.read_text()
        .replace("frames_per_trajectory = ", "steps = ")
        .replace("model = ", "name = ")
        .replace("model_config = ", "settings = ")
    )
    with pytest.warns(FutureWarning) as warned:
        renamed = load_recipe(_copy(tmp_path, old))
    said = sorted(str(w.message).split(": ", 1)[1] for w in warned)
    assert said == [
        "[models] name is deprecated and goes in the next release; use model",
        "[models] settings is deprecated and goes in the next release; use model_config",
        "[render] steps is deprecated and goes in the next release; use frames_per_trajectory",
    ]
    assert renamed == load_recipe(_copy(tmp_path))
    both = RECIPE.read_text().replace("frames_per_trajectory = 4", "frames_per_trajectory = 4\nsteps = 4")
    with pytest.raises(FarsightError, match=r"\[render\] give frames_per_trajectory only"):
        load_recipe(_copy(tmp_path, both))


def test_a_procedural_city_is_the_generators_own_config(tmp_path):
    """[cities.procedural] is ProceduralCityConfig itself, with its defaults; the recipe gives it
    the frames and the name; the city's key is what the generated city depends on, and only that."""
    from farsight_data.pipeline import plan
    from farsight_data.render.procedural import ProceduralCityConfig

    models = '[[models]]\nmodel = "cnn"\nmax_steps = 1\n'
    path = tmp_path / "p.toml"
    path.write_text(
        'name = "p"\n[render]\nframes_per_trajectory = 5\n[[cities]]\nname = "a"\n[cities.procedural]\n'
        'style = "garden"\nlayout = "varied"\nheight_m = 30.0\n[[cities]]\nname = "b"\n' + models
    )
    recipe = load_recipe(path)
    a, b = recipe.cities
    assert a.procedural == ProceduralCityConfig(style="garden", layout="varied", height_m=30.0)
    assert b.procedural is None and b.kind == "procedural"
    from farsight_data.pipeline import _procedural_config

    assert _procedural_config(b, recipe.render) == ProceduralCityConfig(frames=5, name="b")  # size 2400
    keys = {t.name: t.key for t in plan(recipe, tmp_path / "w")}
    path.write_text(path.read_text().replace('name = "b"\n', 'name = "b"\nframes = 3\n'))
    more = {t.name: t.key for t in plan(load_recipe(path), tmp_path / "w")}
    assert more["city b"] == keys["city b"] and more["render b"] != keys["render b"]
    path.write_text(path.read_text().replace("height_m = 30.0", "height_m = 40.0"))
    higher = {t.name: t.key for t in plan(load_recipe(path), tmp_path / "w")}
    assert higher["city a"] != keys["city a"] and higher["city b"] == keys["city b"]


def test_the_old_flat_procedural_keys_still_load_with_a_warning(tmp_path):
    """style, size_m, seed, terrain_m, layout beside the city's name (the old form) load into
    [cities.procedural] with their old default size (300 m, not the generator's 2400)."""
    table = RECIPE.read_text()
    assert "[cities.procedural]\nstyle" in table
    flat = table.replace("[cities.procedural]\n", "", 1)
    with pytest.warns(FutureWarning, match=r"city tiny: style, size_m, seed beside the city's name"):
        assert load_recipe(_copy(tmp_path, flat)) == load_recipe(_copy(tmp_path, table))
    short = 'name = "b"\n[[cities]]\nname = "c"\nstyle = "garden"\n[[models]]\nmodel = "cnn"\n'
    with pytest.warns(FutureWarning, match="defaults to the generator's 2400 m, not 300"):
        old = load_recipe(_copy(tmp_path, short))
    assert (old.cities[0].procedural.style, old.cities[0].procedural.size_m) == ("garden", 300.0)


def test_a_recipe_city_from_earth_studio_footage_is_keyed_by_its_export(tmp_path, monkeypatch):
    """video or images with an Earth Studio export: seeds optional, the export (and a local one's
    origin) in the build task's key; a city without one keeps the key it had."""
    from farsight_data.pipeline import plan

    monkeypatch.chdir(tmp_path)
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "tour_0000.jpeg").write_bytes(b"not really a frame")
    (tmp_path / "tour.json").write_text("{}")
    (tmp_path / "seeds.toml").write_text('city = "c"\n')
    models = '[[models]]\nmodel = "cnn"\nmax_steps = 1\n'
    recipe = tmp_path / "es.toml"

    def key(city: str) -> str:
        recipe.write_text(f'name = "b"\n[[cities]]\nname = "c"\nimages = "frames"\n{city}\n' + models)
        return plan(load_recipe(recipe), tmp_path / "w")[0].key

    tour = key('earth_studio = "tour.json"')
    (tmp_path / "tour.json").write_text('{"edited": true}')
    assert key('earth_studio = "tour.json"') != tour
    local = key('earth_studio = "tour.json"\norigin = [47.3769, 8.5417, 408.0]')
    assert local != key('earth_studio = "tour.json"\norigin = [47.3769, 8.5417, 409.0]')
    checked = key('earth_studio = "tour.json"\nseeds = "seeds.toml"')
    assert checked != key('earth_studio = "tour.json"')
    from farsight_data.pipeline import _build_inputs_key, _file_key, _key

    recipe.write_text(
        'name = "b"\n[[cities]]\nname = "c"\nimages = "frames"\nseeds = "seeds.toml"\n' + models
    )
    footage = load_recipe(recipe).cities[0]  # the key of a city without an export, as before it had one
    assert _build_inputs_key(footage) == [_file_key(Path("frames"), ""), _file_key(Path("seeds.toml"), "")]
    assert plan(load_recipe(recipe), tmp_path / "w")[0].key == _key("build", _build_inputs_key(footage))
