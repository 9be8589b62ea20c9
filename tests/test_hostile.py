"""Hostile inputs, mutated from valid examples of each format the project reads: the rule is exit 0
with a sound output, or exit 2 with one `error:` line; never a traceback, a hang, a finished-looking
output from a failed run, or a file written outside the output folder.

Each property draws a valid example, mutates one value somewhere in it (NaN, infinities, huge and
negative numbers, the wrong type, deep nesting, NUL bytes, long names) or truncates it, and runs
the command that reads it. The mutations are ours; the inputs seen in the issue are the start of
the list, not all of it."""

from __future__ import annotations

import json
import math
import os
import signal
import tomllib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from farsight_data.cli import main

REPO = Path(__file__).resolve().parents[1]
DEEP = 100_000

# values a hostile file puts where a valid one has a value
VALUES = [
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    0,
    -1,
    10**30,
    "x",
    "",
    "a" * 300,
    "nul\x00byte",
    [],
    [1.0, 2.0],
    {},
    {"a": 1},
    True,
]


@contextmanager
def _time_limit(seconds: int):
    """A hang is a failure: SIGALRM after `seconds`."""

    def _alarm(signum, frame):
        raise TimeoutError(f"no answer within {seconds} s (a hang)")

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _rule(args, seconds: int = 120) -> tuple[int, list[str]]:
    """Run the CLI; exceptions propagate (a traceback fails the test). Exit 0, or 2 with exactly one
    `error:` line and no traceback text."""
    with _time_limit(seconds):
        result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert result.exit_code in (0, 2), (result.exit_code, lines)
    assert not any("Traceback" in ln for ln in lines), lines
    if result.exit_code == 2:
        errors = [ln for ln in lines if ln.startswith("error:")]
        assert len(errors) == 1, lines
    return result.exit_code, lines


def _paths(doc, prefix=()):
    """Every path to a leaf or container inside a JSON-like document."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


def _set(doc, path, value):
    import copy

    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


def _drop(doc, path):
    import copy

    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    return doc


@st.composite
def mutated(draw, doc):
    """(document or None, raw text or None): one value replaced, one key dropped, deep nesting
    spliced in, or the serialised text truncated."""
    paths = _paths(doc)
    kind = draw(st.sampled_from(["value", "value", "value", "drop", "deep", "truncate"]))
    path = paths[draw(st.integers(0, len(paths) - 1))]
    if kind == "value":
        return _set(doc, path, draw(st.sampled_from(VALUES))), None
    if kind == "drop":
        return _drop(doc, path), None
    if kind == "deep":
        return _set(doc, path, "@DEEP@"), None
    return None, draw(st.floats(0.0, 0.99))


def _json_text(doc, cut) -> str:
    if doc is None:
        return cut
    text = json.dumps(doc, allow_nan=True)
    return text.replace('"@DEEP@"', "[" * DEEP + "]" * DEEP)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return "[" * DEEP + "]" * DEEP if v == "@DEEP@" else json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _toml_text(doc) -> str:
    """A TOML document of `doc` with every table inline (valid for any dict of ours)."""
    return "".join(f"{json.dumps(str(k))} = {_toml_value(v)}\n" for k, v in doc.items())


def _write(path: Path, doc, cut, as_toml: bool, valid_text: str) -> None:
    if doc is None:  # truncated: a prefix of the valid text
        path.write_text(valid_text[: int(len(valid_text) * cut)])
    else:
        path.write_text(_toml_text(doc) if as_toml else _json_text(doc, None))


FAST = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
    derandomize=True,
    database=None,
)
SLOW = settings(
    max_examples=int(os.environ.get("FARSIGHT_HOSTILE_EXAMPLES", 8)),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
    derandomize=True,
    database=None,
)


def test_the_toml_writer_of_these_tests_round_trips():
    """The mutations go through _toml_text: it must write what it is given (else the properties
    test the writer)."""
    for name in ("city_seeds/highrise.toml", "pipelines/ci_tiny.toml"):
        doc = tomllib.loads((REPO / name).read_text())
        assert tomllib.loads(_toml_text(doc)) == doc


SEEDS = tomllib.loads((REPO / "city_seeds" / "highrise.toml").read_text())


@FAST
@given(mutation=mutated(SEEDS))
def test_mutated_seeds_files(tmp_path, mutation):
    doc, cut = mutation
    path = tmp_path / "seeds.toml"
    _write(path, doc, cut, True, (REPO / "city_seeds" / "highrise.toml").read_text())
    code, lines = _rule(["check-seeds", path])
    if code == 0:  # what it accepted is sound: every seed at a finite ENU position
        from farsight_data.geo.seeds import load_seeds

        seeds = load_seeds(path)
        assert all(np.isfinite(seeds.world(name)).all() for name in seeds.seeds), lines


RECIPE = tomllib.loads((REPO / "pipelines" / "ci_tiny.toml").read_text())


@FAST
@given(mutation=mutated(RECIPE))
def test_mutated_recipes_plan_or_refuse_and_write_nothing_outside(tmp_path, mutation):
    doc, cut = mutation
    inside = tmp_path / "here"
    inside.mkdir(exist_ok=True)
    path = inside / "recipe.toml"
    _write(path, doc, cut, True, (REPO / "pipelines" / "ci_tiny.toml").read_text())
    before = sorted(p.name for p in tmp_path.iterdir())
    cwd = os.getcwd()
    os.chdir(inside)
    try:
        _rule(["run", path, "--dry-run"])
    finally:
        os.chdir(cwd)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing beside the folder


@pytest.mark.parametrize("workdir", ["../escape", "/tmp/farsight-escape", "a/../../b", "nul\x00"])
def test_a_recipe_workdir_outside_the_folder_it_runs_from_is_refused(tmp_path, workdir):
    text = (REPO / "pipelines" / "ci_tiny.toml").read_text()
    path = tmp_path / "recipe.toml"
    path.write_text(f"workdir = {json.dumps(workdir)}\n" + text)
    code, lines = _rule(["run", path])
    assert code == 2 and "workdir" in lines[-1], lines
    assert not (tmp_path.parent / "escape").exists() and not Path("/tmp/farsight-escape").exists()


def test_a_recipe_runs_where_the_user_says(tmp_path):
    """--workdir is the user's own choice: any path (here: a dry run plans under it)."""
    code, lines = _rule(
        ["run", REPO / "pipelines" / "ci_tiny.toml", "--dry-run", "--workdir", tmp_path / "w"]
    )
    assert code == 0 and lines and all(ln.startswith(("run ", "skip")) for ln in lines), lines


def _city_doc(tiny_city: Path) -> dict:
    return json.loads((tiny_city / "city.json").read_text())


@SLOW
@given(data=st.data())
def test_mutated_city_json(tiny_city, tmp_path_factory, data):
    import shutil

    doc = _city_doc(tiny_city)
    mutation = data.draw(mutated(doc))
    root = tmp_path_factory.mktemp("city")
    city = root / "city"
    shutil.copytree(tiny_city, city)
    _write(city / "city.json", *mutation, False, (tiny_city / "city.json").read_text())
    out = root / "ds"
    code, _ = _rule(["render-trajectory", "--city", city, "--out", out, *_one_frame(tiny_city)])
    _check_dataset(out, code)


def _one_frame(tiny_city: Path) -> list[str]:
    """Options for one frame of the tiny city's first trajectory, on this process."""
    first = json.loads((tiny_city / "city.json").read_text())["trajectories"][0]
    return ["--from", first["from"], "--to", first["to"], "--frames", "1", "--workers", "1"]


def test_the_unmutated_inputs_give_datasets(tiny_city, tmp_path):
    """The properties below start from inputs that work: without this, a property whose every
    example fails for an unrelated reason would pass without testing anything."""
    code, lines = _rule(
        ["render-trajectory", "--city", tiny_city, "--out", tmp_path / "a", *_one_frame(tiny_city)]
    )
    assert code == 0 and (tmp_path / "a" / "dataset.json").exists(), lines
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"poses": [{"cam_to_world": _above(tiny_city)}]}))
    code, lines = _rule(["render-trajectory", "--city", tiny_city, "--poses", poses, "--out", tmp_path / "b"])
    assert code == 0 and (tmp_path / "b" / "dataset.json").exists(), lines
    code, lines = _rule(["check-seeds", REPO / "city_seeds" / "highrise.toml"])
    assert code == 0, lines
    code, lines = _rule(
        ["run", REPO / "pipelines" / "ci_tiny.toml", "--dry-run", "--workdir", tmp_path / "w"]
    )
    assert code == 0, lines


def _check_dataset(out: Path, code: int) -> None:
    """Exit 0: a finished dataset whose samples are finite; exit 2: nothing that looks finished."""
    if code != 0:
        assert not (out / "dataset.json").exists()
        return
    from farsight_data.dataset.shards import DatasetReader

    for sample in DatasetReader(out):
        assert np.isfinite(sample.depth_m).all() and (sample.depth_m >= 0).all()
        assert np.isfinite(np.asarray(sample.meta["cam_to_world"])).all()


POSES = {"poses": [{"cam_to_world": np.eye(4).tolist(), "name": "a"}, {"cam_to_world": np.eye(4).tolist()}]}


@SLOW
@given(mutation=mutated(POSES))
def test_mutated_poses_files(tiny_city, tmp_path_factory, mutation):
    root = tmp_path_factory.mktemp("poses")
    doc, cut = mutation
    path = root / "poses.json"
    valid = dict(POSES)
    valid["poses"] = [dict(p, cam_to_world=_above(tiny_city)) for p in POSES["poses"]]
    if doc is not None:
        doc = json.loads(
            json.dumps(doc).replace(json.dumps(np.eye(4).tolist()), json.dumps(_above(tiny_city)))
        )
    _write(path, doc, cut, False, json.dumps(valid))
    out = root / "ds"
    code, _ = _rule(
        ["render-trajectory", "--city", tiny_city, "--poses", path, "--out", out, "--workers", "1"]
    )
    _check_dataset(out, code)


def _above(tiny_city: Path) -> list:
    """A camera 30 m over the tiny city's centre, looking east (OpenCV axes)."""
    from farsight_data.render.camera import look_pose

    return look_pose(np.array([0.0, 0.0, 30.0]), 0.0, -0.3).tolist()


NUMERIC = ["--yaw-jitter-deg", "--pitch-jitter-deg", "--height-m", "--near-m", "--far-m", "--tile-m"]


@SLOW
@given(
    option=st.sampled_from(NUMERIC),
    value=st.sampled_from(["nan", "inf", "-inf", "1e308", "-1", "0", "1e-300"]),
)
def test_numeric_options_of_render_trajectory(tiny_city, tmp_path_factory, option, value):
    out = tmp_path_factory.mktemp("opt") / "ds"
    args = ["render-trajectory", "--city", tiny_city, "--out", out, *_one_frame(tiny_city)]
    code, lines = _rule(args + [option, value])
    if value in ("nan", "inf", "-inf"):
        assert code == 2 and option in lines[-1], lines
    _check_dataset(out, code)


@pytest.mark.parametrize("kind", ["fifo", "directory", "missing", "nul", "long"])
def test_file_kinds_where_a_file_is_expected(tiny_city, tmp_path, kind):
    """A FIFO is never opened (its reader would block forever), a directory is not a document, and
    names with NUL bytes or over 255 characters are one error, for a seeds file, a poses file and a
    recipe alike."""
    path = tmp_path / "input"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "directory":
        path.mkdir()
    elif kind == "nul":
        path = tmp_path / "in\x00put"
    elif kind == "long":
        path = tmp_path / ("n" * 300)
    for args in (
        ["check-seeds", path],
        ["render-trajectory", "--city", tiny_city, "--poses", path, "--out", tmp_path / "ds"],
        ["run", path, "--dry-run"],
    ):
        code, lines = _rule(args, seconds=30)
        assert code == 2, (args, lines)
    assert not (tmp_path / "ds" / "dataset.json").exists()


def test_json_nested_deeply_is_one_error(tmp_path):
    from farsight_data.errors import FarsightError
    from farsight_data.fileio import read_json

    path = tmp_path / "deep.json"
    path.write_text("[" * DEEP + "]" * DEEP)
    with pytest.raises(FarsightError, match="nested too deeply"):
        read_json(path, "a document")
    path.write_text('{"a": NaN}')
    with pytest.raises(FarsightError, match="not valid JSON"):
        read_json(path, "a document")


def test_outputs_refuse_values_that_are_not_finite(tmp_path):
    from farsight_data.errors import FarsightError
    from farsight_data.fileio import nan_to_null, write_json_atomic

    with pytest.raises(FarsightError, match=r"model_to_world\[1\]\[2\] is not finite"):
        write_json_atomic(
            tmp_path / "city.json", {"name": "x", "model_to_world": [[1.0], [0.0, 0.0, math.nan]]}
        )
    assert not (tmp_path / "city.json").exists()
    write_json_atomic(tmp_path / "m.json", nan_to_null({"rmse": [1.0, math.nan]}))
    assert json.loads((tmp_path / "m.json").read_text()) == {"rmse": [1.0, None]}


def test_predictions_that_are_not_finite_are_not_scored(tiny_dataset, tmp_path):
    from farsight_data.dataset.exr import write_depth_exr
    from farsight_data.dataset.shards import DatasetReader

    preds = tmp_path / "preds"
    preds.mkdir()
    for sample in DatasetReader(tiny_dataset):
        write_depth_exr(preds / f"{sample.key}.depth.exr", np.full(sample.depth_m.shape, np.inf, np.float32))
    out = tmp_path / "report"
    code, lines = _rule(
        ["eval", "--predictions", preds, "--data", tiny_dataset, "--split", "all", "--out", out]
    )
    assert code == 2 and "not finite" in lines[-1], lines
    assert not (out / "metrics.json").exists()


def test_seeds_at_one_model_point_fix_no_scale(tiny_city, tmp_path):
    """All seeds at one model point: the fit would be 0/0 and every output NaN (a city.json with a
    NaN transform was once written); it is one error before any output."""
    text = (REPO / "city_seeds" / "highrise.toml").read_text()
    import re

    seeds = tmp_path / "seeds.toml"
    seeds.write_text(re.sub(r"model = \[[^\]]*\]", "model = [1.0, 2.0, 3.0]", text))
    out = tmp_path / "city"
    code, lines = _rule(["build-city", "--mesh", tiny_city / "mesh.glb", "--seeds", seeds, "--out", out])
    assert code == 2 and "one model point" in lines[-1], lines
    assert not (out / "city.json").exists()


def _dataset_copy(tiny_dataset: Path, root: Path) -> Path:
    import shutil

    out = root / "ds"
    shutil.copytree(tiny_dataset, out)
    return out


SAMPLE_MUTATIONS = [
    "json",
    "rgb-grey",
    "png-truncated",
    "exr-truncated",
    "exr-channel",
    "tar-truncated",
    "missing",
]


@SLOW
@given(data=st.data())
def test_mutated_datasets_inspect_or_refuse(tiny_dataset, tmp_path_factory, data):
    """dataset.json mutated like any document, or one sample of the first shard broken: its json
    mutated, a greyscale or truncated PNG, an EXR cut short or without its channel, the tar cut
    inside a header, a member missing."""
    import io

    from PIL import Image

    from farsight_data.dataset.shards import read_shard_members, shard_bytes

    root = tmp_path_factory.mktemp("hostile-ds")
    ds = _dataset_copy(tiny_dataset, root)
    info = json.loads((ds / "dataset.json").read_text())
    if data.draw(st.booleans()):
        _write(ds / "dataset.json", *data.draw(mutated(info)), False, (ds / "dataset.json").read_text())
    else:
        shard = sorted((ds / "shards").glob("*.tar"))[0]
        samples = list(read_shard_members(shard))
        key, members = samples[0]
        how = data.draw(st.sampled_from(SAMPLE_MUTATIONS))
        if how == "json":
            doc, cut = data.draw(mutated(json.loads(members["json"])))
            members["json"] = (
                _json_text(doc, None) if doc is not None else members["json"].decode()[: int(cut * 100)]
            ).encode()
        elif how == "rgb-grey":
            buf = io.BytesIO()
            Image.open(io.BytesIO(members["rgb.png"])).convert("L").save(buf, format="PNG")
            members["rgb.png"] = buf.getvalue()
        elif how == "png-truncated":
            members["sem.png"] = members["sem.png"][: len(members["sem.png"]) // 2]
        elif how == "exr-truncated":
            members["depth.exr"] = members["depth.exr"][: len(members["depth.exr"]) // 2]
        elif how == "exr-channel":
            from farsight_data.dataset.exr import encode_depth_exr

            members["depth.exr"] = encode_depth_exr(np.zeros((480, 640), np.float32), channel="G")
        elif how == "missing":
            del members["depth.exr"]
        body = shard_bytes([(key, members), *samples[1:]])
        if how == "tar-truncated":
            body = body[: data.draw(st.integers(1, len(body) - 1))]
        shard.write_bytes(body)
    code, lines = _rule(["inspect", ds, "--out", root / "sheet.png", "-n", "2"])
    if code == 2:
        assert not (root / "sheet.png").exists()


@FAST
@given(data=st.data())
def test_mutated_earth_studio_exports(tmp_path, data):
    """A library-level rule for the export (build-city reads it first thing): one FarsightError,
    or an export whose every camera is finite and on the Earth."""
    from farsight_data.errors import FarsightError
    from farsight_data.geo.geodesy import GeoPoint
    from farsight_data.reconstruct import earth_studio
    from farsight_data.render.camera import Intrinsics, PosedCamera, look_pose

    origin = GeoPoint(47.6, -122.3, 50.0)
    valid = tmp_path / "valid.json"
    poses = [look_pose(np.array([10.0 * k, 0.0, 300.0]), 0.0, -0.5) for k in range(3)]
    fy = 240 / math.tan(math.radians(30.0))  # a 60 degree vertical field of view at 480 rows
    camera = Intrinsics(640, 480, fy, fy, 320.0, 240.0)
    earth_studio.write_export(valid, [PosedCamera.from_cam_to_world(camera, p) for p in poses], origin)
    doc = json.loads(valid.read_text())
    path = tmp_path / "export.json"
    _write(path, *data.draw(mutated(doc)), False, valid.read_text())
    with _time_limit(30):
        try:
            export = earth_studio.load_export(path, origin)
        except FarsightError:
            return
    world = export.cam_to_world(export.enu_origin())
    assert np.isfinite(world).all() and np.isfinite(export.fov_vertical_deg).all()


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--model", "mae-flat", "--set", "hidden=100000000"], "hidden must be in [0, 65536]"),
        (["--model", "cnn", "--width", "100000", "--height", "100000"], "each side must be 8 to 4096"),
        (["--model", "cnn", "--set", "width=1e308"], "must be"),
    ],
)
def test_model_sizes_that_cannot_be_allocated_are_refused(tiny_dataset, tmp_path, extra, needle):
    """A hidden size of 1e8 or a 100000x100000 input once tried to allocate them."""
    out = tmp_path / "run"
    code, lines = _rule(
        ["train", "--data", tiny_dataset, "--out", out, "--max-steps", "1", *extra], seconds=60
    )
    assert code == 2 and needle in lines[-1], lines
    assert not (out / "checkpoint.pt").exists()


def test_a_fifo_where_the_mesh_or_a_shard_should_be_does_not_block(tiny_city, tiny_dataset, tmp_path):
    import shutil

    city = tmp_path / "city"
    shutil.copytree(tiny_city, city)
    (city / "mesh.glb").unlink()
    os.mkfifo(city / "mesh.glb")
    code, lines = _rule(
        ["render-trajectory", "--city", city, "--out", tmp_path / "ds", *_one_frame(tiny_city)], 30
    )
    assert code == 2 and "not a regular file" in lines[-1], lines
    ds = tmp_path / "data"
    shutil.copytree(tiny_dataset, ds)
    shard = sorted((ds / "shards").glob("*.tar"))[0]
    shard.unlink()
    os.mkfifo(shard)
    code, lines = _rule(["inspect", ds, "--out", tmp_path / "sheet.png"], 30)
    assert code == 2 and "not a regular file" in lines[-1], lines


@pytest.mark.parametrize(
    "city",
    [
        'dir = "/etc"',
        'dir = "../city"',
        'video = "/etc/passwd"\nseeds = "s.toml"',
        'images = "i"\nseeds = "../s.toml"',
    ],
)
def test_a_recipe_reads_its_inputs_only_under_the_folder_it_runs_from(tmp_path, city):
    path = tmp_path / "recipe.toml"
    path.write_text(f'name = "r"\n[[cities]]\nname = "c"\n{city}\n[[models]]\nmodel = "cnn"\n')
    code, lines = _rule(["run", path, "--dry-run", "--workdir", tmp_path / "w"])
    assert code == 2 and "leads outside its folder" in lines[-1], lines


@FAST
@given(data=st.data())
def test_mutated_labels_files(tmp_path, data):
    """build-city --mesh --labels FILE: a {part: class id} JSON or one id per face (text), mutated;
    one FarsightError, or labels that are all known class ids for every face or part."""
    from farsight_data import semantics as sem
    from farsight_data.errors import FarsightError
    from farsight_data.reconstruct.labels import user_labels

    parts = {"walls": 6, "road": 4}
    valid = set(sem.CLASS_NAMES) | {sem.UNKNOWN}
    if data.draw(st.booleans()):
        path = tmp_path / "labels.json"
        doc = {"walls": 2, "road": 1}
        _write(path, *data.draw(mutated(doc)), False, json.dumps(doc))
    else:
        path = tmp_path / "labels.txt"
        ids = ["2"] * 6 + ["1"] * 4
        k = data.draw(st.integers(0, len(ids) - 1))
        ids[k] = data.draw(st.sampled_from(["nan", "inf", "-1", "999", "1e308", "x", "", "2 2", "\x00"]))
        path.write_text("\n".join(ids) + "\n")
    try:
        labels = user_labels(path, parts)
    except FarsightError:
        return
    values = list(labels.values()) if isinstance(labels, dict) else labels.tolist()
    assert all(isinstance(v, int) and not isinstance(v, bool) and v in valid for v in values), labels
    if not isinstance(labels, dict):
        assert len(labels) == sum(parts.values())


@pytest.fixture(scope="module")
def short_run(tiny_dataset, tmp_path_factory):
    """A 2-step cnn run at 64x48, and its report: the run folder and metrics.json to mutate."""
    from farsight_data.learn.train import TrainConfig, train

    out = tmp_path_factory.mktemp("run") / "cnn"
    config = TrainConfig(model="cnn", split="random:0.5", width=64, height=48, batch_size=2, max_steps=2)
    train([tiny_dataset], out, config, progress=False)
    report = out.parent / "report"
    code, lines = _rule(["eval", "--run", out, "--data", tiny_dataset, "--out", report])
    assert code == 0, lines
    code, lines = _rule(["eval", "--compare", report, "--out", out.parent / "compared"])
    assert code == 0, lines  # the unmutated report compares: the property below starts from it
    return out, report


def _run_copy(short_run, root: Path) -> Path:
    import shutil

    run = root / "run"
    shutil.copytree(short_run[0], run)
    return run


@SLOW
@given(data=st.data())
def test_mutated_run_folders_are_scored_or_refused(short_run, tiny_dataset, tmp_path_factory, data):
    """A run folder from elsewhere: config.json or split.json mutated, or the checkpoint's weights
    those of another size. Scored (a sound metrics.json) or one error and no report."""
    root = tmp_path_factory.mktemp("hostile-run")
    run = _run_copy(short_run, root)
    name = data.draw(st.sampled_from(["config.json", "split.json"]))
    doc = json.loads((run / name).read_text())
    _write(run / name, *data.draw(mutated(doc)), False, (run / name).read_text())
    out = root / "report"
    code, lines = _rule(["eval", "--run", run, "--data", tiny_dataset, "--out", out], seconds=60)
    if code == 0:
        metrics = json.loads((out / "metrics.json").read_text())  # standard JSON: no NaN tokens
        assert metrics["methods"], lines
    else:
        assert not (out / "metrics.json").exists()


def test_a_run_whose_weights_do_not_fit_its_config_is_one_error(short_run, tiny_dataset, tmp_path):
    run = _run_copy(short_run, tmp_path)
    config = json.loads((run / "config.json").read_text())
    config["train"]["model_config"] = {"width": 8}  # the weights were trained at width 32
    (run / "config.json").write_text(json.dumps(config))
    code, lines = _rule(["eval", "--run", run, "--data", tiny_dataset, "--out", tmp_path / "r"])
    assert code == 2 and "do not fit model cnn" in lines[-1], lines


@FAST
@given(data=st.data())
def test_mutated_reports_compare_or_refuse(short_run, tmp_path_factory, data):
    """eval --compare reads reports it did not write: a mutated metrics.json is compared (a
    report.md that names every method) or refused with one error."""
    root = tmp_path_factory.mktemp("hostile-report")
    import shutil

    report = root / "report"
    shutil.copytree(short_run[1], report)
    doc = json.loads((report / "metrics.json").read_text())
    part = data.draw(st.sampled_from(["methods", "by_depth", None]))
    if part is None:
        mutation = data.draw(mutated({"methods": {}, "by_depth": {}}))
    else:  # mutate inside one method's result or curve, where the structure is deep
        first = sorted(doc[part])[0]
        inner = data.draw(mutated(doc[part][first]))
        mutation = (_set(doc, (part, first), inner[0]), None) if inner[0] is not None else (None, inner[1])
    _write(report / "metrics.json", *mutation, False, (report / "metrics.json").read_text())
    out = root / "compared"
    code, lines = _rule(["eval", "--compare", report, "--out", out], seconds=60)
    if code == 0:
        assert (out / "report.md").exists()


@pytest.mark.parametrize("kind", ["shape", "tiny", "negative", "truncated", "channel", "directory", "fifo"])
def test_prediction_files_of_the_wrong_kind(tiny_dataset, tmp_path, kind):
    """Predictions from elsewhere: another size or 1x1 (refused: scoring them would mean resizing
    someone's prediction), negative depth (excluded and counted), a cut-short EXR, two channels
    and neither Y nor Z, a folder or a FIFO in its place."""
    from farsight_data.dataset.exr import write_depth_exr
    from farsight_data.dataset.shards import DatasetReader

    preds = tmp_path / "preds"
    preds.mkdir()
    keys = []
    for sample in DatasetReader(tiny_dataset):
        keys.append(sample.key)
        write_depth_exr(preds / f"{sample.key}.depth.exr", sample.depth_m.astype(np.float32) + 1.0)
    first = preds / f"{keys[0]}.depth.exr"
    if kind == "shape":
        write_depth_exr(first, np.ones((100, 50), np.float32))
    elif kind == "tiny":
        write_depth_exr(first, np.ones((1, 1), np.float32))
    elif kind == "negative":
        write_depth_exr(first, -np.ones((480, 640), np.float32))
    elif kind == "truncated":
        first.write_bytes(first.read_bytes()[:200])
    elif kind == "channel":  # two channels, neither Y nor Z: which is depth is not known
        import OpenEXR

        plane = np.ones((480, 640), np.float32)
        OpenEXR.File({"type": OpenEXR.scanlineimage}, {"R": plane, "G": plane}).write(str(first))
    elif kind == "directory":
        first.unlink()
        first.mkdir()
    elif kind == "fifo":
        first.unlink()
        os.mkfifo(first)
    out = tmp_path / "report"
    code, lines = _rule(
        ["eval", "--predictions", preds, "--data", tiny_dataset, "--split", "all", "--out", out], 60
    )
    if kind == "negative":
        assert code == 0, lines
        metrics = json.loads((out / "metrics.json").read_text())
        assert next(iter(metrics["methods"].values()))["n_excluded_pred_le_0"] > 0
    else:
        assert code == 2, lines
        assert not (out / "metrics.json").exists()


def test_a_training_log_cut_by_a_kill_does_not_stop_a_resume(short_run, tiny_dataset, tmp_path):
    """A kill mid-write leaves half a line in log.jsonl; --resume keeps the whole lines up to the
    checkpoint and drops the rest."""
    run = _run_copy(short_run, tmp_path)
    log = run / "log.jsonl"
    whole = log.read_text()
    log.write_text(whole + '{"step": 3, "lo')
    code, lines = _rule(
        [
            "train",
            "--data",
            tiny_dataset,
            "--out",
            run,
            "--model",
            "cnn",
            "--split",
            "random:0.5",
            "--width",
            "64",
            "--height",
            "48",
            "--batch-size",
            "2",
            "--max-steps",
            "3",
            "--resume",
        ],
        seconds=120,
    )
    assert code == 0, lines
    entries = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert [e["step"] for e in entries][-1] == 3


@pytest.fixture(scope="module")
def written_tileset(tiny_city, tmp_path_factory) -> Path:
    """The tiny city as a tileset with every trap of the format (reconstruct/tiles_writer.py): an
    external tileset, a scaling transform, REPLACE levels, b3dm, glb, Draco."""
    import sys

    sys.path.insert(0, str(REPO / "tests"))
    from farsight_data.reconstruct.tiles_writer import write_tileset

    return write_tileset(tiny_city, tmp_path_factory.mktemp("tiles") / "ts").parent


def _load_tileset(folder: Path):
    from farsight_data.reconstruct.tiles import TilesConfig, load_tiles
    from farsight_data.reconstruct.tiles_writer import ORIGIN

    config = TilesConfig(center=(ORIGIN.lat, ORIGIN.lon), radius_m=600.0)
    return load_tiles(folder / "tileset.json", config, progress=False)


def test_the_unmutated_tileset_loads(written_tileset):
    loaded = _load_tileset(written_tileset)
    assert loaded.triangles > 0 and len(loaded.plan.contents) == 4


@SLOW
@given(data=st.data())
def test_mutated_tilesets_load_or_refuse(written_tileset, tmp_path_factory, data):
    """The root tileset.json or the external one mutated like any document (bounding volumes,
    transforms, geometric errors, refine, content uris, children), or one uint32 of a b3dm header
    (its lengths) set to any value: one FarsightError, or meshes whose every vertex is finite."""
    import shutil

    from farsight_data.errors import FarsightError

    folder = tmp_path_factory.mktemp("hostile-tiles") / "ts"
    shutil.copytree(written_tileset, folder)
    target = data.draw(st.sampled_from(["tileset.json", "ext/tileset.json", "q0.b3dm"]))
    path = folder / target
    if target.endswith(".json"):
        valid = path.read_text()
        _write(path, *data.draw(mutated(json.loads(valid))), False, valid)
    else:
        body = bytearray(path.read_bytes())
        field = data.draw(st.integers(2, 6))  # byteLength and the four table lengths
        body[4 * field : 4 * field + 4] = data.draw(st.integers(0, 2**32 - 1)).to_bytes(4, "little")
        path.write_bytes(bytes(body))
    with _time_limit(60):
        try:
            loaded = _load_tileset(folder)
        except FarsightError:
            return
    assert loaded.triangles > 0
    for _, mesh in loaded.meshes:
        assert np.isfinite(np.asarray(mesh.vertices)).all()


def test_the_frame_ceiling_guards_before_any_pose_and_is_the_users_to_raise(tiny_city, tmp_path):
    """A city.json asking for 1e8 frames is refused before any pose is made (1e9 once ran out of
    memory); the ceiling is --max-frames: 3 frames under --max-frames 2 are refused, and render
    under --max-frames 3."""
    import shutil

    city = tmp_path / "city"
    shutil.copytree(tiny_city, city)
    doc = json.loads((city / "city.json").read_text())
    doc["trajectories"][0]["frames"] = 10**8
    (city / "city.json").write_text(json.dumps(doc))
    code, lines = _rule(["render-trajectory", "--city", city, "--all", "--out", tmp_path / "a"], 30)
    assert code == 2 and "more than --max-frames 100,000" in lines[-1], lines
    args = ["render-trajectory", "--city", tiny_city, *_one_frame(tiny_city)[:-4], "--frames", "3"]
    code, lines = _rule([*args, "--workers", "1", "--out", tmp_path / "b", "--max-frames", "2"])
    assert code == 2 and "more than --max-frames 2" in lines[-1], lines
    assert not (tmp_path / "b" / "dataset.json").exists()
    code, lines = _rule([*args, "--workers", "1", "--out", tmp_path / "c", "--max-frames", "3"])
    assert code == 0 and json.loads((tmp_path / "c" / "dataset.json").read_text())["n_samples"] == 3, lines
