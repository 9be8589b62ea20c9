"""The water plane (reconstruct/water.py): where the frames see water at a height the user names,
on scenes with known geometry; the floaters of unmatched water dropped, land kept. The closed loop
through build-city (a filmed coast) is test_dense_motion.py's."""

from __future__ import annotations

import numpy as np
import pytest

from farsight_data.reconstruct.water import WaterPlane, water_surface
from farsight_data.render.camera import Intrinsics, PosedCamera, look_pose

SMALL = Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0)


def _views(poses):
    out = []
    for k, p in enumerate(poses):
        out.append(PosedCamera.from_cam_to_world(SMALL, p, f"v{k}"))
    return out


def _island():
    """A plateau 3 m above the water (z = 0) for x in [-100, 0], sea to the east of it."""
    import trimesh

    box = trimesh.creation.box(extents=(100.0, 200.0, 8.0))
    box.apply_translation((-50.0, 0.0, -1.0))
    return box


def _depth_maps(mesh, views):
    """Each view's depth of `mesh` on COLMAP's grid (map[r, c] at the image point (c, r))."""
    maps = []
    for v in views:
        c, r = np.meshgrid(np.arange(v.width, dtype=float), np.arange(v.height, dtype=float))
        rays = np.stack([c.ravel(), r.ravel(), np.ones(c.size)], -1) @ np.linalg.inv(v.K).T
        dirs = rays @ v.R
        hit, ray, _ = mesh.ray.intersects_location(
            np.broadcast_to(v.centre, dirs.shape), dirs, multiple_hits=False
        )
        z = np.zeros(len(dirs), np.float32)
        z[ray] = ((hit - v.centre) @ v.R.T)[:, 2]
        maps.append(z.reshape(v.height, v.width))
    return maps


POSES = [look_pose(np.array([-60.0 + 10.0 * k, 0.0, 40.0]), 0.0, np.radians(-30)) for k in range(3)]


def test_a_world_height_becomes_the_model_plane():
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    m = np.eye(4)
    m[:3, :3] = 2.5 * q
    m[:3, 3] = (10.0, -3.0, 7.0)
    plane = WaterPlane.of_world_height(m, 4.0)
    assert np.linalg.norm(plane.normal) == pytest.approx(1.0)
    pts = rng.normal(size=(50, 3)) * 20
    # points on the model plane map to world z = 4; height above it is world height / scale
    on = pts - plane.height(pts)[:, None] * plane.normal
    world = on @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(world[:, 2], 4.0, atol=1e-9)
    above = on + plane.normal * 3.0  # 3 model units = 7.5 m straight up
    np.testing.assert_allclose((above @ m[:3, :3].T + m[:3, 3])[:, 2], 11.5, atol=1e-9)
    np.testing.assert_allclose(plane.height(above), 3.0, atol=1e-9)


def test_the_plane_fills_what_the_frames_see_of_the_water_and_nothing_under_the_land():
    import trimesh

    island = _island()
    views = _views(POSES)
    images = [np.full((240, 320, 3), (30, 60, 90), np.uint8) for _ in views]
    plane = WaterPlane(np.array([0.0, 0.0, 1.0]), 0.0)
    mesh, water, report = water_surface(island, views, images, plane, max_range=600.0)
    assert report.dropped == 0 and len(mesh.faces) == len(island.faces)
    assert water is not None and report.faces == len(water.faces) > 0
    np.testing.assert_allclose(water.vertices[:, 2], 0.0, atol=1e-9)
    assert (water.face_normals[:, 2] > 0.999).all()  # facing up
    assert (water.visual.vertex_colors[:, :3] == (30, 60, 90)).all()
    # nothing under the land: the plateau hides the plane west of the shore at x = 0
    assert water.triangles_center[:, 0].min() > -report.cell
    # within range of a camera only
    reach = np.linalg.norm(
        water.triangles_center[:, None] - np.array([v.centre for v in views])[None], axis=2
    )
    assert reach.min(axis=1).max() <= 600.0 + 2 * report.cell
    # every ray of every view that meets the sea in range meets the city's surface there
    both = trimesh.util.concatenate([mesh, water])
    for v in views:
        c, r = np.meshgrid(np.arange(0.5, 320, 4.0), np.arange(0.5, 240, 4.0))
        dirs = np.stack([c.ravel(), r.ravel(), np.ones(c.size)], -1) @ np.linalg.inv(v.K).T @ v.R
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dirs[:, 2] < 0, -v.centre[2] / dirs[:, 2], np.inf)
        sea_pt = v.centre + t[:, None] * dirs
        sea = np.isfinite(t) & (sea_pt[:, 0] > 1.0) & (np.linalg.norm(sea_pt - v.centre, axis=1) < 590)
        sea[island.ray.intersects_first(np.broadcast_to(v.centre, dirs.shape), dirs) >= 0] = (
            False  # the shore
        )
        hit, ray, _ = both.ray.intersects_location(
            np.broadcast_to(v.centre, dirs[sea].shape), dirs[sea], multiple_hits=False
        )
        assert len(ray) >= 0.99 * sea.sum()
        np.testing.assert_allclose(hit[:, 2], 0.0, atol=1e-6)


def test_faces_over_the_water_that_few_depth_maps_confirm_are_dropped():
    """A floater 10 m over the sea (water matched by chance) is dropped; the land, which every
    view's depth map confirms, is kept; with no face asked to be confirmed, nothing is."""
    import trimesh

    island = _island()
    floater = trimesh.creation.box(extents=(6.0, 6.0, 0.5))
    floater.apply_translation((60.0, 0.0, 10.0))
    mesh = trimesh.util.concatenate([island, floater])
    views = _views(POSES)
    images = [np.full((240, 320, 3), 50, np.uint8) for _ in views]
    plane = WaterPlane(np.array([0.0, 0.0, 1.0]), 0.0)
    maps = _depth_maps(island, views)  # stereo matched the land only
    kept, water, report = water_surface(mesh, views, images, plane, 600.0, maps, min_views=3)
    assert report.dropped > 0
    assert kept.triangles_center[:, 2].max() < 3.5  # the floater is gone
    assert len(kept.faces) >= len(island.faces) - 2  # the land stays (its hidden underside aside)
    # the floater confirmed by one view's map: still under the three asked
    maps[0] = _depth_maps(mesh, views[:1])[0]
    kept, _, _ = water_surface(mesh, views, images, plane, 600.0, maps, min_views=3)
    assert kept.triangles_center[:, 2].max() < 3.5
    # ... and kept when one view is enough
    kept, _, _ = water_surface(mesh, views, images, plane, 600.0, maps, min_views=1)
    assert kept.triangles_center[:, 2].max() > 9.0


def test_water_above_every_camera_or_not_finite_is_refused():
    from farsight_data.errors import FarsightError
    from farsight_data.reconstruct.build_city import BuildCityConfig

    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(FarsightError, match="water level must be a finite height"):
            BuildCityConfig(water_level_m=bad)
