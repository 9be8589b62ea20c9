"""Each bad input: one clear line naming the problem, exit code 2, nothing that looks finished."""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner
from conftest import grid_quad, make_city_dir

from farsight_data.cli import main


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    lines = [line for line in result.output.strip().splitlines() if line]
    return result.exit_code, lines


@pytest.fixture()
def small_city(tmp_path):
    geometries = {"ground": (grid_quad([-50, -50, 0], [100, 0, 0], [0, 100, 0]), 1)}
    seeds = {"a": (0.0, 0.0, 0.0), "b": (20.0, 0.0, 0.0), "far": (5000.0, 0.0, 0.0)}
    make_city_dir(tmp_path / "city", geometries, seeds, [("a", "b", 2)])
    return tmp_path / "city"


def _assert_failed(code, lines, *needles, out=None):
    assert code == 2, lines
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for n in needles:
        assert n in lines[0], (n, lines[0])
    if out is not None:
        assert not (out / "dataset.json").exists()


def test_city_without_city_json(tmp_path):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "ds"
    code, lines = _run(["render-trajectory", "--city", str(tmp_path / "empty"), "--all", "--out", str(out)])
    _assert_failed(code, lines, "city.json is missing", out=out)
    assert not out.exists()


def test_mesh_that_does_not_load(small_city, tmp_path):
    (small_city / "mesh.glb").write_bytes(b"this is not a glb file")
    out = tmp_path / "ds"
    code, lines = _run(["render-trajectory", "--city", str(small_city), "--all", "--out", str(out)])
    _assert_failed(code, lines, "does not load", "mesh.glb", out=out)
    assert not out.exists()


def test_unknown_seed_names(small_city, tmp_path):
    out = tmp_path / "ds"
    code, lines = _run(
        ["render-trajectory", "--city", str(small_city), "--from", "a", "--to", "nope", "--out", str(out)]
    )
    _assert_failed(code, lines, "unknown seed 'nope'", out=out)
    assert not out.exists()


def test_steps_below_one(small_city, tmp_path):
    out = tmp_path / "ds"
    code, lines = _run(
        ["render-trajectory", "--city", str(small_city), "--all", "--frames", "0", "--out", str(out)]
    )
    _assert_failed(code, lines, "--frames must be >= 1", out=out)


def test_seed_outside_the_mesh(small_city, tmp_path):
    out = tmp_path / "ds"
    code, lines = _run(
        ["render-trajectory", "--city", str(small_city), "--from", "a", "--to", "far", "--out", str(out)]
    )
    _assert_failed(code, lines, "'far' is outside the mesh", out=out)
    assert not out.exists()


def test_output_exists_and_is_not_a_dataset(small_city, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    code, lines = _run(["render-trajectory", "--city", str(small_city), "--all", "--out", str(out)])
    _assert_failed(code, lines, "is not a dataset", out=out)
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]
    # --overwrite does not make it one either: we never delete what we did not write
    code, lines = _run(
        ["render-trajectory", "--city", str(small_city), "--all", "--out", str(out), "--overwrite"]
    )
    _assert_failed(code, lines, "is not a dataset", out=out)


def test_unwritable_output(small_city, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a directory")
    out = blocker / "ds"
    code, lines = _run(["render-trajectory", "--city", str(small_city), "--all", "--out", str(out)])
    _assert_failed(code, lines, "cannot write", out=None)


def test_finished_dataset_with_other_settings_is_not_touched(small_city, tmp_path):
    out = tmp_path / "ds"
    code, _ = _run(["render-trajectory", "--city", str(small_city), "--all", "--out", str(out)])
    assert code == 0
    before = (out / "dataset.json").read_bytes()
    code, lines = _run(
        ["render-trajectory", "--city", str(small_city), "--all", "--frames", "3", "--out", str(out)]
    )
    _assert_failed(code, lines, "other settings", "--overwrite")
    assert (out / "dataset.json").read_bytes() == before
    code, lines = _run(["render-trajectory", "--city", str(small_city), "--all", "--out", str(out)])
    assert code == 0 and "already complete" in lines[-1]


def test_bad_city_json_field(small_city, tmp_path):
    data = json.loads((small_city / "city.json").read_text())
    data["model_to_world"] = [[1, 0], [0, 1]]
    (small_city / "city.json").write_text(json.dumps(data))
    code, lines = _run(
        ["render-trajectory", "--city", str(small_city), "--all", "--out", str(tmp_path / "ds")]
    )
    _assert_failed(code, lines, "city.json", "model_to_world")


def test_inspect_of_a_non_dataset(tmp_path):
    code, lines = _run(["inspect", str(tmp_path)])
    _assert_failed(code, lines, "not a dataset")


def test_procedural_city_into_a_non_empty_directory(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep").write_text("k")
    code, lines = _run(["procedural-city", "--out", str(tmp_path / "x"), "--size-m", "300"])
    _assert_failed(code, lines, "not empty")
    shutil.rmtree(tmp_path / "x")
