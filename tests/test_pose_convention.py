"""A known 3D point, projected with the written K and cam_to_world, lands where it is rendered."""

import numpy as np
import trimesh
from conftest import grid_quad, make_city_dir

from farsight_data.dataset.shards import DatasetReader
from farsight_data.render.camera import project
from farsight_data.render.render_trajectory import RenderTrajectoryConfig, render_trajectories
from farsight_data.render.trajectory import JitterConfig
from farsight_data.semantics import BUILDING, GROUND, OBJECT

# far enough (r / d <= 1 / 80) that a sphere's silhouette centroid is its centre's projection to < 0.05 px
MARKERS = np.array([[55.0, 4.0, 8.0], [48.0, -12.0, 1.0], [60.0, -3.0, 14.0]])


def test_projected_marker_centres_match_rendered_marker_pixels(tmp_path):
    geometries = {
        "ground": (grid_quad([-50, -80, 0], [150, 0, 0], [0, 160, 0]), GROUND),
        "wall": (grid_quad([90, -80, 0], [0, 160, 0], [0, 0, 80]), BUILDING),
    }
    for i, p in enumerate(MARKERS):
        # a sphere: its silhouette's centroid is its centre's projection (up to (r / d)^2)
        ball = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
        ball.apply_translation(p)
        geometries[f"marker{i}"] = (ball, OBJECT)
    make_city_dir(tmp_path / "city", geometries, {"a": (0, 0, 0), "b": (10, 1, 0)}, [("a", "b", 3)])
    # jitter makes the rotation non-trivial (yaw and pitch)
    config = RenderTrajectoryConfig(jitter=JitterConfig(yaw_deg=4.0, pitch_deg=3.0), seed=5)
    render_trajectories(tmp_path / "city", tmp_path / "ds", None, config, progress=False)
    samples = list(DatasetReader(tmp_path / "ds"))
    assert len(samples) == 3
    yaws = []
    for s in samples:
        uv, z = project(MARKERS, s.K, s.cam_to_world)
        assert np.all(z > 0)
        yaws.append(np.arctan2(s.cam_to_world[1, 2], s.cam_to_world[0, 2]))
        for k, (u, v) in enumerate(uv):
            # pixels of this marker: object class within a window around the prediction
            u0, v0 = int(u) - 25, int(v) - 25
            win = s.semantics[max(v0, 0) : v0 + 50, max(u0, 0) : u0 + 50] == OBJECT
            ys, xs = np.nonzero(win)
            assert len(xs) > 40, f"marker {k} not rendered near {u:.1f}, {v:.1f}"
            # pixel (x, y) is centred at (x + 0.5, y + 0.5)
            cu, cv = xs.mean() + max(u0, 0) + 0.5, ys.mean() + max(v0, 0) + 0.5
            assert abs(cu - u) < 0.2 and abs(cv - v) < 0.2, (k, cu - u, cv - v)
            assert s.depth_m[int(v), int(u)] > 0
    assert np.ptp(yaws) > 1e-3  # the jitter was applied and recorded
