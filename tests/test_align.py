"""Alignment: similarities recovered, noise averages out, outliers flagged, no rolled worlds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from farsight_data.errors import FarsightError
from farsight_data.geo.align import (
    AlignConfig,
    Similarity,
    align,
    rotation_between,
    umeyama,
    up_from_cameras,
    up_from_ground,
)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_similarity(rng) -> Similarity:
    return Similarity(
        float(np.exp(rng.uniform(np.log(1e-3), np.log(1e3)))),
        random_rotation(rng),
        rng.uniform(-1000, 1000, 3),
    )


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 30))
def test_noiseless_similarity_is_recovered(seed, n):
    rng = np.random.default_rng(seed)
    truth = random_similarity(rng)
    model = rng.uniform(-1, 1, (n, 3)) * rng.uniform(0.1, 10)
    world = truth.apply(model)
    sim, report = align(
        [f"p{i}" for i in range(n)], model, world, config=AlignConfig(robust="none", collinear_below=0.0)
    )
    assert abs(sim.scale / truth.scale - 1) < 1e-9
    assert np.allclose(sim.rotation, truth.rotation, atol=1e-8)
    assert report.residual_rms_m < 1e-6 * max(1.0, np.abs(world).max())


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_noise_averages_out_as_points_are_added(seed):
    rng = np.random.default_rng(seed)
    truth = Similarity(40.0, random_rotation(rng), rng.uniform(-100, 100, 3))
    errors = {}
    for n in (4, 64):
        trials = []
        for _ in range(30):
            model = rng.uniform(-10, 10, (n, 3))
            world = truth.apply(model) + rng.normal(0, 2.0, (n, 3))
            sim = umeyama(model, world)
            trials.append(abs(sim.scale / truth.scale - 1))
        errors[n] = np.sqrt(np.mean(np.square(trials)))
    assert errors[64] < 0.5 * errors[4]


def test_an_outlier_seed_is_flagged():
    rng = np.random.default_rng(4)
    truth = Similarity(100.0, random_rotation(rng), rng.uniform(-1000, 1000, 3))  # seeds ~200 m apart
    model = rng.uniform(-1, 1, (6, 3))
    world = truth.apply(model) + rng.normal(0, 0.05, (6, 3))
    world[3] += [40.0, -25.0, 3.0]  # a seed placed at the wrong intersection
    names = [f"s{i}" for i in range(6)]
    sim, report = align(names, model, world)
    assert report.outliers == ["s3"]
    assert report.per_seed_residual_m["s3"] > 30 and report.residual_rms_m < 0.2
    assert abs(sim.scale / truth.scale - 1) < 0.02
    assert any("s3" in w for w in report.warnings)


def test_papers_two_seed_example():
    """144.45 m between two seeds 3.47 mm apart in the model: 41,628 m per model unit."""
    from farsight_data.geo.geodesy import GeoPoint, enu_to_geodetic, geodesic_distance_m, geodetic_to_enu

    origin = GeoPoint(41.8781, -87.6298, 180.0)
    geo = enu_to_geodetic(np.array([[0.0, 0.0, 0.0], [102.14, 102.14, 0.0]]), origin)
    d = geodesic_distance_m(GeoPoint(*geo[0]), GeoPoint(*geo[1]))
    assert abs(d - 144.45) < 0.01
    world = geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], origin)
    model = np.array([[0.1, 0.2, 0.05], [0.1 + 0.00347, 0.2, 0.05]])
    sim, report = align(["a", "b"], model, world, up_model=np.array([0.0, 0.0, 1.0]))
    assert abs(sim.scale - 41_628) < 15  # 144.45 / 0.00347 = 41,628.2
    assert report.method.startswith("two-point") and np.allclose(sim.apply(model), world, atol=1e-6)


def test_straight_path_does_not_roll_the_world():
    """Points on a line: the 7-parameter fit leaves the roll about the line free; up-first does not."""
    rng = np.random.default_rng(1)
    truth = Similarity(3.0, random_rotation(rng), np.array([5.0, -3.0, 2.0]))
    t = np.linspace(0, 50, 40)
    world = np.column_stack([t, 0.02 * rng.standard_normal(40), 1.7 + 0.02 * rng.standard_normal(40)])
    model = (world - truth.translation) @ truth.rotation / truth.scale  # inverse of truth
    world_noisy = world + rng.normal(0, 0.3, world.shape)
    up_model = truth.rotation.T @ np.array([0.0, 0.0, 1.0])
    sim, report = align([f"f{i}" for i in range(40)], model, world_noisy, up_model=up_model)
    assert "up from the reconstruction" in report.method
    assert np.allclose(sim.rotation @ up_model, [0, 0, 1], atol=1e-9)  # no roll
    free = umeyama(model, world_noisy)
    roll_free = np.degrees(np.arccos(np.clip((free.rotation @ up_model)[2], -1, 1)))
    assert roll_free > 1.0  # the unconstrained fit does tilt the world
    with pytest.raises(FarsightError, match="up direction"):
        align([f"f{i}" for i in range(40)], model, world_noisy)


def test_collinear_seeds_use_up_first():
    model = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0.001, 0], [3.0, 0, 0.001]])
    world = model * 10
    _, report = align(list("abcd"), model, world, up_model=np.array([0, 0, 1.0]))
    assert "yaw" in report.method and any("collinear" in w for w in report.warnings)


def test_gps_ransac_and_the_scale_warning():
    rng = np.random.default_rng(2)
    truth = Similarity(12.0, random_rotation(rng), np.array([10.0, 20.0, 30.0]))
    up_model = truth.rotation.T @ [0, 0, 1.0]
    # a 180 m walk with 5 m GPS noise and two wild fixes
    t = np.linspace(0, 180, 29)
    world_true = np.column_stack([t, 15 * np.sin(t / 60), np.zeros_like(t)])
    model = (world_true - truth.translation) @ truth.rotation / truth.scale
    gps = world_true + rng.normal(0, 5.0, world_true.shape)
    gps[[4, 17]] += [[80, 0, 0], [0, -90, 0]]
    names = [f"{i:02d}.jpg" for i in range(29)]
    sim, report = align(names, model, gps, up_model=up_model, config=AlignConfig(robust="ransac", seed=3))
    assert {"04.jpg", "17.jpg"} <= set(report.outliers)
    assert abs(sim.scale / truth.scale - 1) < 0.1 and "RANSAC" in report.method
    # the same noise on a 20 m path: the geometry cannot fix the scale, and the report says so
    short = world_true * (20 / 180) + rng.normal(0, 5.0, world_true.shape)
    _, bad = align(names, model * (20 / 180), short, up_model=up_model, config=AlignConfig(robust="ransac"))
    assert any("cannot determine the scale" in w for w in bad.warnings)


def test_up_estimators():
    rng = np.random.default_rng(0)
    truth = random_rotation(rng)  # world -> model rotation
    up_model = truth @ [0, 0, 1.0]
    # cameras looking horizontally in the world (OpenCV y = world down), any heading
    rots = []
    for yaw in rng.uniform(0, 2 * np.pi, 10):
        f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        r = np.array([np.cross(f, [0, 0, 1]), [0, 0, -1.0], f])  # rows: camera axes in world
        rots.append(r @ truth.T)  # world_to_cam in the model frame
    assert np.allclose(up_from_cameras(np.array(rots)), up_model, atol=1e-9)
    ground = np.column_stack([rng.uniform(-50, 50, (500, 2)), rng.normal(0, 0.05, 500)])
    walls = np.column_stack([rng.uniform(-50, 50, 100), np.full(100, 20.0), rng.uniform(0, 30, 100)])
    pts = np.vstack([ground, walls]) @ truth.T
    cams = np.array([[0, 0, 1.7], [10, 0, 1.7]]) @ truth.T
    assert np.degrees(np.arccos(up_from_ground(pts, cams) @ up_model)) < 0.5
    assert np.allclose(rotation_between([0, 0, 1.0], [0, 0, -1.0]) @ [0, 0, 1.0], [0, 0, -1])


def test_up_from_image_axes_is_not_tilted_by_the_pitch():
    """Upright cameras pitched 15 degrees down, turning along a pass: the image x-axes give the
    model's up exactly (and zero roll); minus the mean down vector is off by the pitch."""
    from farsight_data.geo.align import roll_deg, up_from_image_axes
    from farsight_data.render.camera import look_pose

    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    model_from_world = q * np.sign(np.linalg.det(q))  # an arbitrary model orientation
    rotations = []
    for yaw in np.radians(np.linspace(40, 140, 20)):
        c2w = look_pose(np.zeros(3), yaw, np.radians(-15.0))
        rotations.append((model_from_world @ c2w[:3, :3]).T)  # world_to_cam in model axes
    rotations = np.array(rotations)
    true_up = model_from_world @ [0.0, 0.0, 1.0]
    up, spread = up_from_image_axes(rotations)
    assert spread > 0.5 and np.degrees(np.arccos(min(1.0, up @ true_up))) < 1e-6
    assert roll_deg(rotations, up) < 1e-6
    mean_up = up_from_cameras(rotations)
    assert np.degrees(np.arccos(mean_up @ true_up)) > 10.0  # the bias this replaces (13 degrees here)
    # cameras that all face one way: the axes fix only the roll; up is the mean up in their plane
    same = np.array([rotations[3]] * 5)
    up, spread = up_from_image_axes(same)
    assert spread < 0.05 and abs(up @ same[0][0]) < 1e-9 and up @ true_up > 0.95
