"""Rendered depth against exact ray-plane intersections computed from the written K and cam_to_world."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import grid_quad, make_city_dir

from farsight_data.dataset.shards import DatasetReader
from farsight_data.render.render_trajectory import RenderTrajectoryConfig, render_trajectories

WALL_DISTANCES_M = (1.0, 10.0, 100.0, 500.0, 900.0)
CAMERA_HEIGHT_M = 1.7
NEAR_M = 0.1
DEPTH_BUFFER_BITS = 24


def _similarity(scale: float, yaw_rad: float, t) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    m = np.eye(4)
    m[:3, :3] = scale * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = t
    return m


def _walls_scene():
    """Camera at (0, 0, 1.7) looking east; wall k faces it at x = d_k in its own fifth of the image."""
    geometries = {"ground": (grid_quad([-5, -700, 0], [1010, 0, 0], [0, 1400, 0]), 1)}
    walls = []
    for k, d in enumerate(WALL_DISTANCES_M):
        # image columns [128k, 128(k+1)) <-> lateral offsets; image right is -y (south)
        y_left = -(128 * k - 320) / 420.0 * d
        y_right = -(128 * (k + 1) - 320) / 420.0 * d
        top = CAMERA_HEIGHT_M + 0.4 * d  # rows above v = 72 see sky
        walls.append((d, y_right, y_left, top))
        geometries[f"wall{k}"] = (grid_quad([d, y_right, 0], [0, y_left - y_right, 0], [0, 0, top]), 2)
    return geometries, walls


def _expected(walls, K, cam_to_world, shape):
    """Exact z-depth and surface id (0 none, 1 ground, 2 + k wall k) for every pixel centre."""
    h, w = shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays_cam = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    dirs = (cam_to_world[:3, :3] @ rays_cam).T  # scaled so camera z = 1: t is z-depth
    o = cam_to_world[:3, 3]
    depth = np.full(u.size, np.inf)
    surface = np.zeros(u.size, dtype=int)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / dirs[:, 2]
        hit = (t > 0) & (dirs[:, 2] < 0)
        p = o + t[:, None] * dirs
        hit &= (p[:, 0] > -5) & (p[:, 0] < 1005) & (np.abs(p[:, 1]) < 700)
        take = hit & (t < depth)
        depth[take], surface[take] = t[take], 1
        for k, (d, y0, y1, top) in enumerate(walls):
            t = (d - o[0]) / dirs[:, 0]
            p = o + t[:, None] * dirs
            hit = (t > 0) & (p[:, 1] > y0) & (p[:, 1] < y1) & (p[:, 2] > 0) & (p[:, 2] < top)
            take = hit & (t < depth)
            depth[take], surface[take] = t[take], 2 + k
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(h, w), surface.reshape(h, w)


def _interior(surface: np.ndarray) -> np.ndarray:
    """Pixels more than 1 px from a silhouette: their 3x3 neighbourhood sees one surface."""
    pad = np.pad(surface, 1, mode="edge")
    same = np.ones_like(surface, dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= pad[1 + dy : 1 + dy + surface.shape[0], 1 + dx : 1 + dx + surface.shape[1]] == surface
    return same


@pytest.fixture(scope="module")
def walls_dataset(tmp_path_factory):
    geometries, walls = _walls_scene()
    m2w = _similarity(scale=2.5, yaw_rad=0.4, t=[30.0, -12.0, 5.0])  # mesh stored in non-metric model units
    root = tmp_path_factory.mktemp("walls")
    make_city_dir(
        root / "city", geometries, {"a": (0.0, 0.0, 0.0), "b": (0.5, 0.0, 0.0)}, [("a", "b", 1)], m2w
    )
    render_trajectories(root / "city", root / "ds", None, RenderTrajectoryConfig(), progress=False)
    sample = next(iter(DatasetReader(root / "ds")))
    return sample, walls


def test_depth_matches_ray_plane_intersections(walls_dataset):
    sample, walls = walls_dataset
    assert np.allclose(sample.cam_to_world[:3, 3], [0, 0, CAMERA_HEIGHT_M], atol=1e-6)
    expected, surface = _expected(walls, sample.K, sample.cam_to_world, sample.depth_m.shape)
    interior = _interior(surface)
    got = sample.depth_m.astype(np.float64)
    # a 24-bit buffer resolves z to about z^2 / near * 2^-24: relative z / near * 2^-24
    quantum = 2.0**-DEPTH_BUFFER_BITS / NEAR_M
    for k, d in enumerate(WALL_DISTANCES_M):
        m = interior & (surface == 2 + k)
        assert m.sum() > 1000, f"wall at {d} m barely visible"
        rel = np.abs(got[m] - expected[m]) / expected[m]
        allowed = 3.0 * quantum * d + 2e-6
        assert np.median(rel) < allowed, (d, np.median(rel), allowed)
        assert rel.max() < 2 * allowed, (d, rel.max(), allowed)
    ground = interior & (surface == 1) & (expected < 100)
    rel = np.abs(got[ground] - expected[ground]) / expected[ground]
    assert ground.sum() > 10000 and rel.max() < 2 * (3.0 * quantum * 100 + 2e-6)


def test_sky_has_zero_depth_and_classes_follow_surfaces(walls_dataset):
    sample, walls = walls_dataset
    expected, surface = _expected(walls, sample.K, sample.cam_to_world, sample.depth_m.shape)
    interior = _interior(surface)
    none = interior & (surface == 0)
    assert none.sum() > 1000
    assert np.all(sample.depth_m[none] == 0)
    assert np.all(sample.semantics[none] == 0)
    assert np.all(sample.semantics[interior & (surface == 1)] == 1)
    assert np.all(sample.semantics[interior & (surface >= 2)] == 2)
    assert sample.meta["depth_type"] == "z" and sample.meta["scale_m_per_unit"] == pytest.approx(2.5)
