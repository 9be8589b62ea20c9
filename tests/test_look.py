"""Looks (sun, sky, haze) and camera heights per trajectory: RGB only, exact to the formula,
deterministic under the seed, recorded in every sample."""

from __future__ import annotations

import json

import numpy as np
import pytest

from farsight_data.city import TrajectorySpec, load_city
from farsight_data.dataset.shards import DatasetReader
from farsight_data.errors import FarsightError
from farsight_data.render.look import SKY_RGB, LookConfig, draw_look
from farsight_data.render.render_trajectory import RenderTrajectoryConfig, render_trajectories
from farsight_data.render.renderer import load_city_meshes
from farsight_data.render.trajectory import GroundProbe, JitterConfig, trajectory_poses
from farsight_data.semantics import SKY

BETA_PER_KM = 2.0
SPEC = (TrajectorySpec("west", "center", 3, 1.7),)


@pytest.fixture(scope="module")
def clear_and_hazy(tiny_city, tmp_path_factory):
    root = tmp_path_factory.mktemp("look")
    clear = RenderTrajectoryConfig(seed=1)
    hazy = RenderTrajectoryConfig(seed=1, look=LookConfig(haze_per_km=(BETA_PER_KM, BETA_PER_KM)))
    for name, config in (("clear", clear), ("hazy", hazy)):
        render_trajectories(tiny_city, root / name, SPEC, config, progress=False)
    return [list(DatasetReader(root / n)) for n in ("clear", "hazy")]


def test_haze_changes_rgb_only_and_follows_the_extinction_law(clear_and_hazy):
    for a, b in zip(*clear_and_hazy, strict=True):
        assert np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.semantics, b.semantics)
        assert "look" not in a.meta and b.meta["look"]["haze_per_km"] == BETA_PER_KM
        h, w = a.depth_m.shape
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(a.K).T
        range_m = a.depth_m * np.linalg.norm(rays, axis=-1)
        surface = a.depth_m > 0
        keep = np.exp(-BETA_PER_KM / 1000 * range_m)[..., None]
        horizon = np.array(b.meta["look"]["sky_horizon_rgb"]) * 255
        expected = a.rgb.astype(float) * keep + horizon * (1 - keep)
        err = np.abs(b.rgb.astype(float) - expected)[surface]
        assert err.max() <= 1.0  # 1/255: the rounding of the hazed value
        # a far wall (the tiny city is 300 m across) is pulled towards the sky colour, a near one hardly moves
        far = surface & (range_m > 100)
        near = surface & (range_m < 20)
        assert far.sum() > 50 and near.sum() > 50
        to_horizon = {
            n: np.abs(img.astype(float)[far] - horizon).mean() for n, img in (("a", a.rgb), ("b", b.rgb))
        }
        assert to_horizon["b"] < (np.exp(-BETA_PER_KM * 0.1) + 0.01) * to_horizon["a"]
        assert np.abs(b.rgb.astype(int)[near] - a.rgb.astype(int)[near]).mean() < 8
        sky = a.semantics == SKY
        assert sky.any() and np.abs(b.rgb[sky].astype(int) - a.rgb[sky].astype(int)).max() <= 1


def test_looks_and_heights_are_drawn_per_trajectory_from_the_seed(tiny_city, tmp_path):
    varied = RenderTrajectoryConfig(
        seed=5,
        look=LookConfig(vary_light=True, haze_per_km=(0.0, 3.0)),
        jitter=JitterConfig(height_m=(1.5, 150.0)),
        samples_per_shard=2,
    )
    specs = (TrajectorySpec("west", "center", 2, 1.7), TrajectorySpec("south", "center", 2, 1.7))
    for name in ("a", "b"):
        render_trajectories(tiny_city, tmp_path / name, specs, varied, progress=False)
    for f in sorted((tmp_path / "a" / "shards").iterdir()):
        assert f.read_bytes() == (tmp_path / "b" / "shards" / f.name).read_bytes()
    samples = list(DatasetReader(tmp_path / "a"))
    looks = {s.meta["trajectory"]: json.dumps(s.meta["look"], sort_keys=True) for s in samples}
    per_trajectory = {
        t: {json.dumps(s.meta["look"], sort_keys=True) for s in samples if s.meta["trajectory"] == t}
        for t in looks
    }
    assert all(len(v) == 1 for v in per_trajectory.values())  # one look per trajectory
    assert len(set(looks.values())) == 2  # and another for the other trajectory
    for s in samples:
        look = s.meta["look"]
        assert 10 <= look["sun_elevation_deg"] <= 70 and 0 <= look["haze_per_km"] <= 3
    # a different seed draws a different look
    other = draw_look(varied.look, np.random.default_rng(99))
    assert json.dumps(other.to_json(), sort_keys=True) not in looks.values()


def test_camera_heights_stand_above_the_ground_under_them(tiny_city):
    city = load_city(tiny_city)
    probe = GroundProbe(city, load_city_meshes(city))
    jitter = JitterConfig(height_m=(1.5, 150.0))
    heights = []
    for t in city.trajectories:
        poses = trajectory_poses(city, t, probe, 3, jitter)
        above = poses[:, 2, 3] - probe.heights(poses[:, :2, 3])
        assert np.all(above >= 1.5 - 1e-6) and np.all(above <= 150.0 + 1e-6)
        assert np.allclose(above, above[0], atol=0.01)  # one height per trajectory, on the ground's profile
        assert np.array_equal(poses, trajectory_poses(city, t, probe, 3, jitter))
        heights.append(above[0])
    assert len(set(np.round(heights, 3))) == len(heights)
    # without a range, the trajectory's own height, and the angle draws are unchanged by the option
    plain = trajectory_poses(city, city.trajectories[0], probe, 3, JitterConfig())
    assert np.allclose(plain[:, 2, 3] - probe.heights(plain[:, :2, 3]), city.trajectories[0].height_m)


def test_a_climbing_camera_spans_the_street_and_the_roofs(tiny_city):
    city = load_city(tiny_city)
    probe = GroundProbe(city, load_city_meshes(city))
    jitter = JitterConfig(height_m=(1.5, 150.0), climb=True)
    directions = set()
    for t in city.trajectories:
        poses = trajectory_poses(city, t, probe, 3, jitter)
        above = poses[:, 2, 3] - probe.heights(poses[:, :2, 3])
        ends = sorted([above[0], above[-1]])
        assert 1.5 - 1e-6 <= ends[0] <= 1.5 * 100 ** (1 / 3) and 150 / 100 ** (1 / 3) <= ends[1] <= 150 + 1e-6
        ratios = above[1:] / above[:-1]
        assert np.allclose(ratios, ratios[0], rtol=1e-6)  # log-linear: one ratio per step
        directions.add(bool(ratios[0] > 1))
        assert np.array_equal(poses, trajectory_poses(city, t, probe, 3, jitter))
        # the angles are the same draws as without the climb
        held = trajectory_poses(city, t, probe, 3, JitterConfig(height_m=(1.5, 150.0)))
        assert np.allclose(held[:, :3, :3], poses[:, :3, :3])
    assert directions == {True, False}  # some climb, some descend (tiny city, seed 3)


@pytest.mark.parametrize(
    "make",
    [
        lambda: JitterConfig(climb=True),
        lambda: LookConfig(haze_per_km=(2.0, 1.0)),
        lambda: LookConfig(haze_per_km=(-1.0, 1.0)),
        lambda: JitterConfig(height_m=(0.0, 10.0)),
        lambda: JitterConfig(height_m=(50.0, 10.0)),
        lambda: JitterConfig(yaw_deg=-1.0),
    ],
)
def test_bad_variety_settings_fail_when_made(make):
    with pytest.raises(FarsightError):
        make()


def test_the_default_look_is_the_flat_sky():
    assert draw_look(LookConfig(), np.random.default_rng(0)) is None
    fixed = draw_look(LookConfig(haze_per_km=(1.0, 1.0)), np.random.default_rng(0))
    assert fixed.sky_horizon_rgb == fixed.sky_zenith_rgb == SKY_RGB and fixed.haze_per_km == 1.0


def test_a_trajectory_through_a_via_seed_turns_there(tiny_city, tmp_path):
    from click.testing import CliRunner

    from farsight_data.cli import main

    city = load_city(tiny_city)
    probe = GroundProbe(city, load_city_meshes(city))
    spec = TrajectorySpec("west", "north", 12, 1.7, via=("center",))
    assert spec.name == "west-center-north" and spec.to_json()["via"] == ["center"]
    poses = trajectory_poses(city, spec, probe, 0)
    w, c, n = (np.asarray(city.seeds[s].world)[:2] for s in ("west", "center", "north"))
    xy = poses[:, :2, 3]
    forward = poses[:, :3, 2]  # OpenCV: the camera looks along +z
    first, second = np.linalg.norm(c - w), np.linalg.norm(n - c)
    on_first = int(np.ceil(12 * first / (first + second)))  # frames spread by length
    assert np.allclose(xy[0], w)
    for i in range(12):
        a, b = (w, c) if i < on_first else (c, n)
        # on its leg, heading along it
        t = np.dot(xy[i] - a, b - a) / np.dot(b - a, b - a)
        assert -1e-9 <= t <= 1 and np.allclose(a + t * (b - a), xy[i], atol=1e-6)
        assert np.allclose(forward[i, :2] / np.linalg.norm(forward[i, :2]), (b - a) / np.linalg.norm(b - a))
    assert np.allclose(poses[:, 2, 3] - probe.heights(xy), 1.7)
    # a two-seed trajectory is unchanged by the polyline code (bytes of old datasets stay)
    straight = trajectory_poses(city, TrajectorySpec("west", "center", 5, 1.7), probe, 0)
    t = np.arange(5) / 5
    assert np.array_equal(straight[:, :2, 3], w + t[:, None] * (c - w))
    out = tmp_path / "corner"

    def path(*via: str) -> list[str]:
        args = ["render-trajectory", "--city", str(tiny_city), "--from", "west", "--to", "north"]
        return args + [a for v in via for a in ("--via", v)]

    result = CliRunner().invoke(main, [*path("center"), "--frames", "4", "--out", str(out), "--workers", "1"])
    assert result.exit_code == 0, result.output
    keys = DatasetReader(out).keys()
    assert len(keys) == 4 and all("-west-center-north-" in k for k in keys)
    again = path("west")
    bad = CliRunner().invoke(main, [*again, "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "two consecutive seeds are the same" in bad.output
