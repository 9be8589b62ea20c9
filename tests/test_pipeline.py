"""farsight run: the ci_tiny recipe end to end; reruns skip; a changed setting reruns its dependents."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from farsight_data.cli import main
from farsight_data.errors import FarsightError
from farsight_data.pipeline import load_recipe

RECIPE = Path(__file__).resolve().parents[1] / "pipelines" / "ci_tiny.toml"


def _copy(tmp_path: Path, text: str | None = None) -> Path:
    body = (text or RECIPE.read_text()).replace(
        'name = "ci_tiny"', f'name = "ci_tiny"\nworkdir = "{tmp_path / "w"}"', 1
    )
    path = tmp_path / "recipe.toml"
    path.write_text(body)
    return path


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result.exit_code, [ln for ln in result.output.splitlines() if ln.strip()]


def test_ci_tiny_runs_then_resumes_then_reruns_only_what_changed(tmp_path):
    recipe = _copy(tmp_path)
    code, lines = _run(["run", str(recipe)])
    assert code == 0, lines
    assert lines[-1].startswith("ci_tiny: 9 steps run, 0 unchanged")
    for model in ("cnn", "cgan", "mae-full"):
        assert (tmp_path / "w" / "reports" / model / "report.md").exists()
    code, lines = _run(["run", str(recipe)])
    assert code == 0 and lines[-1].startswith(
        "ci_tiny: 0 steps run, 9 unchanged"
    )  # nothing to do, and it says so
    changed = _copy(
        tmp_path, RECIPE.read_text().replace('name = "cgan"\nmax_steps = 3', 'name = "cgan"\nmax_steps = 4')
    )
    code, lines = _run(["run", str(changed), "--dry-run"])
    assert [ln.split()[0] for ln in lines] == ["skip"] * 4 + ["run"] * 2 + ["skip"] * 2 + ["run"]
    code, lines = _run(["run", str(changed)])
    assert code == 0 and "run   train cgan" in lines and "run   eval cgan" in lines
    assert lines[-1].startswith("ci_tiny: 3 steps run, 6 unchanged")  # cgan's train and eval, the summary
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
    steps = plan(r, tmp_path)
    assert [s.name for s in steps][-1] == "report summary"
    assert len(steps) == 2 * len(r.cities) + 2 * len(r.models) + 1
