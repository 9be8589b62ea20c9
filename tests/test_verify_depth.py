"""verify-depth: ray casting agrees with the precise depth, and catches depth that is off."""

from __future__ import annotations

from click.testing import CliRunner

from farsight_data.cli import main
from farsight_data.render.render_trajectory import RenderTrajectoryConfig, render_trajectories
from farsight_data.render.renderer import RenderConfig
from farsight_data.render.verify_depth import VerifyDepthConfig, verify_depth


def test_procedural_city_depth_agrees_with_ray_casting(tiny_city, tiny_dataset):
    summary = verify_depth(tiny_dataset, tiny_city, VerifyDepthConfig(frames=3, seed=2))
    checks = summary.checks
    assert len(checks) == 3 and summary.disagreeing == []
    assert summary.lines()[-1] == "all 3 frames agree with ray casting"
    for c in checks:
        assert c.interior_pixels > 200_000 and c.presence_mismatch == 0
        assert c.max_rel_error < 3e-5, (c.key, c.max_rel_error)
        assert "10-100" in c.bins and c.bins["10-100"]["pixels"] > 1000
    result = CliRunner().invoke(
        main, ["verify-depth", str(tiny_dataset), "--city", str(tiny_city), "--frames", "2"]
    )
    assert result.exit_code == 0, result.output
    assert "all 2 frames agree" in result.output and "10-100 m" in result.output


def test_24_bit_depth_buffer_is_caught(tiny_city, tmp_path):
    """The plain depth-buffer path errs by ~1e-4 at 100 m: verify-depth must say so and exit 1."""
    config = RenderTrajectoryConfig(render=RenderConfig(depth="zbuffer"))
    from farsight_data.city import TrajectorySpec

    render_trajectories(
        tiny_city, tmp_path / "zb", (TrajectorySpec("south", "center", 2),), config, progress=False
    )
    result = CliRunner().invoke(main, ["verify-depth", str(tmp_path / "zb"), "--city", str(tiny_city)])
    assert result.exit_code == 1
    assert "DISAGREES" in result.output and "disagree with ray casting" in result.output


def test_wrong_city_is_refused(tiny_dataset, tmp_path):
    from farsight_data.render.procedural import ProceduralCityConfig, generate_city

    other = tmp_path / "other"
    generate_city(ProceduralCityConfig(style="oldtown", size_m=200, seed=1), other)
    result = CliRunner().invoke(main, ["verify-depth", str(tiny_dataset), "--city", str(other)])
    assert result.exit_code == 2 and "not the city" in result.output
