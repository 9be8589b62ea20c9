import os
import subprocess
import sys

import numpy as np
from click.testing import CliRunner
from PIL import Image

from farsight_data.cli import main
from farsight_data.dataset.inspect import dataset_stats
from farsight_data.dataset.shards import DatasetReader


def test_inspect_writes_a_contact_sheet_and_stats(tiny_dataset, tmp_path):
    out = tmp_path / "sheet.png"
    result = CliRunner().invoke(main, ["inspect", str(tiny_dataset), "--out", str(out), "-n", "3"])
    assert result.exit_code == 0, result.output
    assert (
        "frames: 24" in result.output and "depth > 100 m" in result.output and "sky fraction" in result.output
    )
    img = np.asarray(Image.open(out))
    assert img.shape[0] > 600 and img.shape[1] > 800 and img.std() > 20


def test_stats_agree_with_the_pixels(tiny_dataset):
    samples = list(DatasetReader(tiny_dataset))
    stats = dataset_stats(samples)
    depth = np.stack([s.depth_m for s in samples])
    assert stats.frames == 24
    assert np.isclose(stats.frac_depth_over_100m, (depth > 100).mean())
    assert np.isclose(stats.frac_no_depth, (depth == 0).mean())
    assert np.isclose(sum(stats.histogram_fractions), 1.0)


def test_help_is_instant_and_imports_no_heavy_module():
    heavy = "('torch', 'pyrender', 'trimesh', 'OpenGL')"
    code = f"import sys; from farsight_data import cli; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    result = CliRunner().invoke(main, ["render-trajectory", "--help"])
    assert result.exit_code == 0 and "--samples-per-shard" in result.output


def test_osmesa_backend_renders_the_same_geometry(tiny_city, tmp_path):
    """OSMesa needs its own process (the OpenGL platform is fixed at import)."""
    env = {**os.environ, "PYOPENGL_PLATFORM": "osmesa"}
    for backend in ("osmesa", "egl"):
        args = [
            sys.executable,
            "-m",
            "farsight_data.cli",
            "render-trajectory",
            "--city",
            str(tiny_city),
            "--from",
            "south",
            "--to",
            "center",
            "--frames",
            "1",
            "--gl",
            backend,
            "--out",
            str(tmp_path / backend),
        ]
        run_env = env if backend == "osmesa" else {**os.environ, "PYOPENGL_PLATFORM": "egl"}
        done = subprocess.run(args, capture_output=True, text=True, env=run_env)
        assert done.returncode == 0, done.stderr
    a = next(iter(DatasetReader(tmp_path / "osmesa")))
    b = next(iter(DatasetReader(tmp_path / "egl")))
    assert np.array_equal(a.semantics, b.semantics)
    both = (a.depth_m > 0) & (b.depth_m > 0)
    assert np.array_equal(a.depth_m > 0, b.depth_m > 0)
    # both rasterise the same triangles with the precise depth pass: agreement to the depth target,
    # except on a few grazing-angle edge pixels where the two rasterisers' coverage differs
    d = b.depth_m[both].astype(np.float64)
    err = np.abs(a.depth_m[both] - d)
    assert np.mean(err <= 3e-5 * d) > 0.9999
    assert np.all(err <= 1e-3 * d)
    shard = DatasetReader(tmp_path / "osmesa").info["shards"][0]
    assert shard["opengl"]["platform"] == "osmesa"


def test_auto_backend_falls_back_to_osmesa_when_egl_fails(tiny_city, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["EGL_DEVICE_ID"] = "99"  # no such EGL device: the EGL probe fails
    args = [
        sys.executable,
        "-m",
        "farsight_data.cli",
        "render-trajectory",
        "--city",
        str(tiny_city),
        "--from",
        "south",
        "--to",
        "center",
        "--frames",
        "1",
        "--out",
        str(tmp_path / "auto"),
    ]
    done = subprocess.run(args, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert "falling back to OSMesa" in done.stderr
    assert DatasetReader(tmp_path / "auto").info["shards"][0]["opengl"]["platform"] == "osmesa"


def test_the_variety_figure_by_hand():
    from farsight_data.dataset.inspect import template_abs_rel

    a = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    b = np.array([[3.0, 2.0], [1.0, 0.0]], np.float32)  # 0: no depth there
    # template: medians [[2, 2], [2, 4]] (the last pixel from a alone)
    # a: |2-1|/1, 0, |2-3|/3, 0 -> 1/3; b: 1/3, 0, 1 (three valid pixels) -> 4/9
    assert np.isclose(template_abs_rel([a, b]), (1 / 3 + 4 / 9) / 2)
    assert template_abs_rel([a, a]) == 0.0 and template_abs_rel([a, np.zeros((3, 3))]) is None


def test_every_config_default_on_the_command_line_is_the_configs_own(monkeypatch):
    """Options with _ConfigDefault read their default from the stage's config, and --help shows it."""
    import click

    from farsight_data.cli import _ConfigDefault
    from farsight_data.learn.train import TrainConfig

    checked = 0
    for name, command in main.commands.items():
        for param in command.params:
            if isinstance(param, _ConfigDefault):
                ctx = click.Context(command)
                value = param.get_default(ctx)
                assert param.type_cast_value(ctx, value) == value, (name, param.name)
                checked += 1
    assert checked >= 25

    def help_text() -> str:  # one line, as click wraps it to the terminal
        return " ".join(CliRunner().invoke(main, ["train", "--help"]).output.split())

    assert "[default: random:0.6]" in help_text()
    # the config is the one place a default is written: change it there and the CLI follows
    monkeypatch.setattr(TrainConfig.__dataclass_fields__["batch_size"], "default", 7)
    batch = next(p for p in main.commands["train"].params if p.name == "batch_size")
    assert batch.get_default(click.Context(main.commands["train"])) == 7
    assert "Samples per optimiser step. [default: 7]" in help_text()


def test_the_old_steps_flags_still_work_with_a_deprecation_message(tmp_path):
    import json

    city = tmp_path / "city"
    old = CliRunner().invoke(main, ["procedural-city", "--out", str(city), "--size-m", "300", "--steps", "3"])
    assert old.exit_code == 0 and "--steps is deprecated" in old.output and "use --frames" in old.output
    assert {t["frames"] for t in json.loads((city / "city.json").read_text())["trajectories"]} == {3}
    both = ["procedural-city", "--out", str(tmp_path / "b"), "--steps", "3", "--frames", "3"]
    assert "give --frames only" in CliRunner().invoke(main, both).output
    args = [
        "render-trajectory",
        "--city",
        str(city),
        "--from",
        "west",
        "--to",
        "east",
        "--out",
        str(tmp_path / "d"),
    ]
    result = CliRunner().invoke(main, [*args, "--steps", "2", "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert "--steps is deprecated" in result.output and "2 frames" in result.output


# -- the CLI derived from the configs ----------------------------------------------------------

COMMAND_CONFIGS = {
    "procedural-city": ["ProceduralCityConfig"],
    "render-trajectory": [
        "RenderConfig",
        "RenderTrajectoryConfig",
        "Execution",
        "Partition",
        "JitterConfig",
        "LookConfig",
    ],
    "build-city": [
        "FramesConfig",
        "SfmConfig",
        "BuildCityConfig",
        "Execution",
        "DenseConfig",
        "TextureConfig",
    ],
    "train": ["TrainConfig"],
    "eval": ["EvalConfig"],
    "verify-depth": ["VerifyDepthConfig"],
}


def test_every_option_named_after_a_config_field_is_derived_from_it():
    """An option whose name is a field of the configs its command builds takes the field's
    default (and its choices, for a Literal) from the config, so nothing is written twice; a
    derived option has help (its own, or the field's docstring)."""
    import dataclasses

    import click

    from farsight_data import cli
    from farsight_data.config import field_choices, field_default

    problems = []
    for command, configs in COMMAND_CONFIGS.items():
        fields = {}
        for name in configs:
            cls, _ = cli._config_class(f"{name}.x")
            for f in dataclasses.fields(cls):
                fields.setdefault(f.name, []).append((cls, f.name))
        ctx = click.Context(cli.main.commands[command])
        for param in cli.main.commands[command].params:
            if not isinstance(param, click.Option):
                continue
            where = f"{command} {param.opts[0]}"
            if isinstance(param, cli._ConfigDefault):
                cls, name = cli._config_class(".".join(param.default_of))
                literal = field_choices(cls, name) is not None
                if literal and not isinstance(param.type, cli._FieldChoice) and not param.beyond_choices:
                    problems.append(f"{where}: choices written by hand for a Literal field")
                if not param.get_help_record(ctx)[1].strip():
                    problems.append(f"{where}: no help")
                continue
            for cls, name in fields.get(param.name, []):
                try:
                    default = field_default(cls, name)
                except TypeError:
                    continue  # a required field: nothing to copy
                given = param.get_default(ctx)
                unset = given is None or given == () or given is getattr(click.core, "UNSET", None)
                if default is not None and default != () and not unset:
                    problems.append(f"{where}: default written by hand (the field {cls.__name__}.{name})")
                if isinstance(param.type, click.Choice) and field_choices(cls, name) is not None:
                    problems.append(f"{where}: choices copied from {cls.__name__}.{name}")
    assert not problems, "\n".join(problems)
    # the lazily read choices are the Literal's, and a derived option's default is the field's
    option = next(p for p in cli.main.commands["build-city"].params if p.name == "up")
    assert option.type.choices == ("auto", "image-axes", "cameras", "ground")
    assert option.get_default(click.Context(cli.main.commands["build-city"])) == "auto"
