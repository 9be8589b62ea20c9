"""Plane-sweep stereo (reconstruct/sweep.py) on scenes with known depth, for the camera motions
users film; the straight-path up; the far cut. The closed loops through build-city are in
test_dense_motion.py."""

from __future__ import annotations

import numpy as np
import pytest

from farsight_data.city import load_city
from farsight_data.render.camera import Intrinsics, PosedCamera, look_pose

SMALL = Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0)


def _views(poses, intrinsics=SMALL):
    out = {}
    for k, p in enumerate(poses):
        out[f"v{k:02d}"] = PosedCamera.from_cam_to_world(intrinsics, p, f"v{k:02d}")
    return out


def _in_view(views, points, reach=None):
    """Per view the indices of the points inside its frame, ahead of it (and nearer than each
    point's `reach`, if given: detail a camera finds only so far away)."""
    out = {}
    for n, v in views.items():
        x = (points - v.centre) @ v.R.T
        uv = x @ v.K.T
        with np.errstate(all="ignore"):
            u, w = uv[:, 0] / x[:, 2], uv[:, 1] / x[:, 2]
        framed = (x[:, 2] > 1) & (u >= 0) & (u < v.width) & (w >= 0) & (w < v.height)
        if reach is not None:
            framed &= np.linalg.norm(points - v.centre, axis=1) < reach
        out[n] = np.flatnonzero(framed)
    return out


def _sparse(views, depths, step=12):
    """(P, 3) points sampled from each view's true depth, and per view the points it sees (its own
    depth agrees within 1%): a stand-in for SfM's tracks."""
    names = sorted(views)
    pts = []
    for name, d in zip(names, depths, strict=True):
        v = views[name]
        rows, cols = np.mgrid[step // 2 : v.height : step, step // 2 : v.width : step]
        z = d[rows, cols]
        ok = z > 0
        rays = np.stack([cols[ok] + 0.5, rows[ok] + 0.5, np.ones(ok.sum())], 1) @ np.linalg.inv(v.K).T
        pts.append((rays * z[ok][:, None]) @ v.R + v.centre)
    P = np.concatenate(pts)
    visible = {}
    for name, d in zip(names, depths, strict=True):
        v = views[name]
        x = (P - v.centre) @ v.R.T
        uv = x @ v.K.T
        with np.errstate(all="ignore"):
            u, w = uv[:, 0] / x[:, 2], uv[:, 1] / x[:, 2]
        inside = np.flatnonzero((x[:, 2] > 0) & (u >= 0) & (u < v.width) & (w >= 0) & (w < v.height))
        own = d[w[inside].astype(int), u[inside].astype(int)]
        visible[name] = inside[np.abs(own - x[inside, 2]) < 0.01 * x[inside, 2]]
    return P, visible


def _film(city_dir, poses):
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    with CityRenderer(load_city(city_dir), RenderConfig(SMALL)) as r:
        frames = [r.render(p) for p in poses]
    return [f.rgb for f in frames], [f.depth_m for f in frames]


def _truth_on_grid(depth):
    """True depth on COLMAP's map grid (the ray through the corner point (col, row)): where the four
    pixels around the point agree within 1% (no depth edge), their mean; else 0."""
    q = np.stack([depth[:-1, :-1], depth[1:, :-1], depth[:-1, 1:], depth[1:, 1:]])
    ok = (q > 0).all(0) & (q.max(0) <= 1.01 * q.min(0))
    out = np.zeros_like(depth)
    out[1:, 1:] = np.where(ok, q.mean(0), 0.0)
    return out


MOTIONS = {
    # a drone flying straight ahead 60 m up, pitched 35 degrees down, 4 m a frame
    "forward": [look_pose(np.array([-60.0 + 4.0 * k, 5.0, 60.0]), 0.0, np.radians(-35)) for k in range(7)],
    # a car driving ahead along the central avenue at 1.7 m, 1.5 m a frame
    "street": [look_pose(np.array([-100.0 + 1.5 * k, 0.0, 1.7]), 0.0, np.radians(-2)) for k in range(7)],
}


@pytest.mark.parametrize("motion", sorted(MOTIONS))
def test_sweep_recovers_depth_when_the_camera_moves_forward(tiny_city, motion):
    """The epipole inside the image (pair rectification degenerates there): the sweep still gets
    most of the surface. Measured (one view, 320x240, 4 sources): forward 0.903 complete, median
    0.82%, 0.896 within 5%; street 0.921, 1.46%, 0.805 (the road at grazing angles)."""
    from farsight_data.reconstruct.dense import _depth_range
    from farsight_data.reconstruct.sweep import SweepConfig, choose_sources, sweep_depth

    rgb, depth = _film(tiny_city, MOTIONS[motion])
    views = _views(MOTIONS[motion])
    names = sorted(views)
    P, visible = _sparse(views, depth)
    config = SweepConfig()
    sources = choose_sources(views, P, visible, config)
    ref = names[3]
    assert sources[ref], "an interior view of a forward sequence has sources"
    depth_map, score = sweep_depth(
        views[ref],
        rgb[3],
        [(views[n], rgb[names.index(n)]) for n in sources[ref]],
        _depth_range(views[ref], P, visible[ref]),
        config,
    )
    assert depth_map.shape == (SMALL.height, SMALL.width)
    truth = _truth_on_grid(depth[3])
    both = (truth > 0) & (depth_map > 0)
    rel = np.abs(depth_map[both] - truth[both]) / truth[both]
    completeness = both.sum() / (truth > 0).sum()
    within5 = np.mean(rel < 0.05)
    print(f"{motion}: completeness {completeness:.3f}, median {np.median(rel):.4f}, within 5% {within5:.3f}")
    assert completeness >= 0.7
    assert np.median(rel) <= 0.02
    assert within5 >= 0.8


def test_sweep_maps_large_frames_at_the_working_size(tiny_city):
    """A frame larger than the working size is matched and mapped at that size; the map's K is the
    frame's scaled to it, as COLMAP's fusion reads it."""
    from farsight_data.reconstruct.sweep import SweepConfig, sweep_depth, working_size

    poses = MOTIONS["forward"][2:5]
    rgb, depth = _film(tiny_city, poses)
    views = _views(poses)
    names = sorted(views)
    # the same frames declared twice as large (the images upsampled): a 640x480 frame at working size 320
    big = Intrinsics(640, 480, 420.0, 420.0, 320.0, 240.0)
    big_views = _views(poses, big)
    up = [np.kron(im, np.ones((2, 2, 1), np.uint8)) for im in rgb]
    config = SweepConfig(max_size=320)
    assert working_size(big_views[names[1]], config.max_size) == (320, 240)
    d_big, _ = sweep_depth(
        big_views[names[1]],
        up[1],
        [(big_views[names[0]], up[0]), (big_views[names[2]], up[2])],
        (20.0, 600.0),
        config,
    )
    assert d_big.shape == (240, 320)
    # a coarse level at the working size itself: no refinement level, the coarse answer kept
    d_one, _ = sweep_depth(
        views[names[1]], rgb[1], [(views[names[0]], rgb[0])], (20.0, 600.0), SweepConfig(coarse_scale=1.0)
    )
    assert d_one.shape == (240, 320) and (d_one > 0).mean() > 0.3
    truth = _truth_on_grid(depth[1])
    both = (truth > 0) & (d_big > 0)
    assert both.sum() / (truth > 0).sum() >= 0.6
    assert np.median(np.abs(d_big[both] - truth[both]) / truth[both]) <= 0.03


def test_sources_need_parallax():
    """A camera that only turns has no source at any triangulation angle; every view of a
    forward sequence gets sources (the rectified-pair rule finds none there)."""
    from farsight_data.reconstruct.sweep import SweepConfig, choose_sources

    rng = np.random.default_rng(0)
    points = rng.uniform([-150, 20, 0], [150, 400, 30], (5000, 3))

    turning = _views([look_pose(np.array([0.0, 0.0, 10.0]), np.radians(80 + 2 * k)) for k in range(6)])
    assert all(
        v == [] for v in choose_sources(turning, points, _in_view(turning, points), SweepConfig()).values()
    )
    ahead = _views([look_pose(np.array([0.0, 4.0 * k, 10.0]), np.radians(90)) for k in range(12)])
    picked = choose_sources(ahead, points, _in_view(ahead, points), SweepConfig())
    assert all(len(picked[f"v{k:02d}"]) >= 2 for k in range(12))
    # where the rectified-pair rule finds no partner at all
    from farsight_data.reconstruct.stereo import StereoConfig, choose_neighbours

    assert all(
        v == [] for v in choose_neighbours(ahead, points, _in_view(ahead, points), StereoConfig()).values()
    )


def test_a_view_moving_forward_takes_sources_from_behind():
    """Forward motion: what is nearest the camera (the road under a car) has left the frames ahead,
    so a view takes at least two of its four sources from behind where there are two (on the
    street drive of test_dense_motion the ranking alone gave 4 of the 21 views that have two behind
    fewer than two, and their near road matched the far planes). This synthetic sequence (each
    point found only from nearer than its own reach) does not reproduce that bias: the ranking
    alone gives it two behind of four as well, so the sequence checks which way "behind" points
    (with two sources) and the rule itself is checked on a ranked list."""
    from farsight_data.reconstruct import sweep
    from farsight_data.reconstruct.sweep import SweepConfig, choose_sources, shared_ground_heights

    rng = np.random.default_rng(2)
    points = rng.uniform([-40, 20, 0], [40, 400, 30], (6000, 3))
    views = _views([look_pose(np.array([0.0, 4.0 * k, 2.0]), np.radians(90)) for k in range(12)])
    seen = _in_view(views, points, reach=rng.uniform(20, 200, len(points)))

    def behind(picked, k):
        return [n for n in picked[f"v{k:02d}"] if int(n[1:]) < k]

    picked = choose_sources(views, points, seen, SweepConfig())
    assert all(len(behind(picked, k)) >= 2 for k in range(3, 12)), picked  # v02: one is far enough
    assert len(picked["v00"]) >= 2 and not behind(picked, 0)  # the first frame has none behind
    # with two sources, both from behind (where "behind" points the wrong way, both are ahead)
    two = choose_sources(views, points, seen, SweepConfig(sources=2))
    assert all(len(behind(two, k)) == 2 for k in range(3, 12)), two
    # the rule itself: the best four, at least two of them from behind where two are
    ranked = [(9.0, "a", False), (8.0, "b", False), (7.0, "c", False), (6.0, "d", True), (5.0, "e", False)]
    ranked += [(4.0, "f", True), (3.0, "g", True)]
    assert sweep._with_views_behind(ranked, SweepConfig()) == ["a", "b", "d", "f"]
    sideways = [(t[0], t[1], False) for t in ranked]  # an orbit: the ranking alone
    assert sweep._with_views_behind(sideways, SweepConfig()) == ["a", "b", "c", "d"]
    # the ground band of a view spans its sources' (cameras at about its height)
    assert shared_ground_heights((0.55, 1.8), [(0.43, 1.1), None, (0.6, 2.2)]) == (0.43, 2.2)
    assert shared_ground_heights(None, [(0.43, 1.1)]) is None


def test_the_last_frames_of_an_approach_get_sources_at_a_larger_scale_change():
    """An approach closing in on a block at 100 m a frame: the last views see the block much nearer
    than the view before them (1.5x at the end), so within the 1.3 scale ratio they have no source;
    such a view takes its sources up to max_scale_change_alone (2) instead of getting no map."""
    from farsight_data.reconstruct.sweep import SweepConfig, choose_sources

    rng = np.random.default_rng(1)
    points = rng.uniform([-80, -80, 0], [80, 80, 60], (4000, 3))
    # 45 degrees down towards the block, from 1.3 km out to 300 m
    poses = [
        look_pose(np.array([-d / np.sqrt(2), 0.0, d / np.sqrt(2)]), 0.0, np.radians(-45))
        for d in range(1300, 299, -100)
    ]
    views = _views(poses)
    seen = {n: np.arange(len(points)) for n in views}  # the block fills every frame
    last = f"v{len(poses) - 1:02d}"
    strict = choose_sources(views, points, seen, SweepConfig(max_scale_change_alone=1.3))
    assert strict[last] == []
    picked = choose_sources(views, points, seen, SweepConfig())
    assert picked[last], picked
    # a view with sources within the strict ratio keeps exactly those
    assert all(picked[n] == strict[n] for n in views if strict[n])


def test_up_of_a_straight_pitched_flight_comes_from_the_seed_line():
    """Cameras pitched 35 degrees down on a straight, level or climbing path: their mean up is 35
    degrees off; the image x-axes and the seeds' line with its heights give the true up."""
    from farsight_data.geo.align import up_from_cameras, up_from_line_and_axes

    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    model_from_world = q * np.sign(np.linalg.det(q))  # a random rotation of the model frame
    for climb in (0.0, 0.2):
        centres = np.array([[5.0 * k, 2.0, 60.0 + climb * 5.0 * k] for k in range(10)])
        poses = [look_pose(c, 0.0, np.radians(-35)) for c in centres]
        rotations = np.array([np.linalg.inv(p)[:3, :3] @ model_from_world.T for p in poses])
        model = centres @ model_from_world.T
        true_up = model_from_world @ [0.0, 0.0, 1.0]
        mean_up = up_from_cameras(rotations)
        assert np.degrees(np.arccos(mean_up @ true_up)) > 30  # the trap
        up = up_from_line_and_axes(model, centres, rotations[0, 0], mean_up)
        assert np.degrees(np.arccos(np.clip(up @ true_up, -1, 1))) < 0.01
    # a sideways flight (the path along the x axes): the line adds nothing, so no answer
    side = np.array([[0.0, 5.0 * k, 60.0] for k in range(10)])
    rot = np.array([np.linalg.inv(look_pose(c, 0.0, np.radians(-35)))[:3, :3] for c in side])
    assert up_from_line_and_axes(side, side, rot[0, 0], up_from_cameras(rot)) is None


def _fused_ply(path, xyz: np.ndarray):
    """A binary PLY point cloud as stereo fusion writes it (positions, normals, colours)."""
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    dtype += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.zeros(len(xyz), dtype)
    rec["x"], rec["y"], rec["z"] = np.asarray(xyz, np.float32).T
    rec["nz"] = 1.0
    rec["red"] = 200
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(rec)}"]
    header += [f"property {'float' if t == '<f4' else 'uchar'} {n}" for n, t in dtype] + ["end_header"]
    path.write_bytes(("\n".join(header) + "\n").encode() + rec.tobytes())
    return path


def _dropped(*args) -> tuple[int, int]:
    from farsight_data.reconstruct.dense import filter_fused_points

    kept = filter_fused_points(*args)
    return kept.beyond, kept.under_water


def test_far_points_are_dropped_from_the_fused_cloud(tmp_path):
    import trimesh

    rng = np.random.default_rng(2)
    near = rng.uniform(-50, 50, (500, 3))
    far = rng.uniform(-50, 50, (40, 3)) + [3000.0, 0, 0]
    ply = _fused_ply(tmp_path / "fused.ply", np.concatenate([near, far]))
    assert _dropped(ply, np.zeros((1, 3)), 1100.0) == (40, 0)
    cloud = trimesh.load(ply, process=False)
    assert len(cloud.vertices) == 500 and np.abs(cloud.vertices).max() <= 50
    assert _dropped(ply, np.zeros((1, 3)), 1100.0) == (0, 0)
    # under a water plane at z = -10 (model frame, up +z): the points below it go too
    from farsight_data.reconstruct.water import WaterPlane

    under = int((cloud.vertices[:, 2] < -10).sum())
    assert 0 < under < 500
    assert _dropped(ply, np.zeros((1, 3)), 1100.0, WaterPlane(np.array([0.0, 0, 1]), -10.0)) == (0, under)
    assert trimesh.load(ply, process=False).vertices[:, 2].min() >= -10


def test_the_fused_cloud_is_filtered_in_one_pass(tmp_path, monkeypatch):
    """Far points, points under the water and points the maps see through go in one read and one
    write; a far point the maps also see through counts once, as far; the positions returned are
    the file's."""
    import trimesh

    from farsight_data import fileio
    from farsight_data.reconstruct import dense
    from farsight_data.reconstruct.free_space import FreeSpaceConfig
    from farsight_data.reconstruct.water import WaterPlane
    from farsight_data.render.camera import Intrinsics, PosedCamera

    # two cameras near the origin looking along +z at a surface 100 m away
    intr = Intrinsics(64, 48, 40.0, 40.0, 32.0, 24.0)
    maps = [
        (PosedCamera(intr, np.eye(3), np.array([x, 0.0, 0.0])), np.full((48, 64), 100.0)) for x in (-1, 1)
    ]
    rng = np.random.default_rng(3)

    def at(z: float, n: int) -> np.ndarray:
        return np.column_stack([rng.uniform(-5, 5, (n, 2)), np.full(n, z)])

    # on the surface, in the air in front of it, under the water (z < -10), dry behind the cameras,
    # and one point in the air 70 m out
    xyz = np.concatenate([at(100, 200), at(50, 30), at(-20, 20), at(-5, 10), [[0.0, 0.0, 70.0]]])
    xyz = xyz.astype(np.float32).astype(np.float64)
    water, centre = WaterPlane(np.array([0.0, 0, 1]), -10.0), np.zeros((1, 3))
    writes = []
    real = fileio.atomic_path
    monkeypatch.setattr(dense, "atomic_path", lambda path: (writes.append(path), real(path))[1])
    ply = _fused_ply(tmp_path / "a.ply", xyz)
    kept = dense.filter_fused_points(ply, centre, 60.0, water, maps, FreeSpaceConfig())
    assert (kept.beyond, kept.under_water, kept.seen_through) == (200 + 1, 20, 30)
    assert writes == [ply] and len(kept.xyz) == 10
    np.testing.assert_array_equal(kept.xyz, trimesh.load(ply, process=False).vertices)
    kept = dense.filter_fused_points(
        _fused_ply(tmp_path / "b.ply", xyz), centre, 1100.0, None, maps, FreeSpaceConfig()
    )
    assert (kept.beyond, kept.under_water, kept.seen_through) == (0, 0, 30 + 1)
    assert len(kept.xyz) == 200 + 20 + 10 and len(writes) == 2
    ply = _fused_ply(tmp_path / "c.ply", xyz[:200])
    assert dense.filter_fused_points(ply, centre, 1100.0, None, maps, FreeSpaceConfig()).seen_through == 0
    assert len(writes) == 2  # every point stays: the file is not rewritten


def test_points_measured_from_afar_go_where_a_camera_passes_near_them(tmp_path):
    """A point is dropped where a camera centre is nearer to it than camera_clearance times its
    depth uncertainty at one pixel of parallax, 0.05 z^2 / reach, in the most precise map that
    measured it (its depth there within `agree`), counting the cameras at least CLOSER times
    nearer than that map's view: a tower filmed from 1 km and then flown past."""
    from farsight_data.reconstruct import dense
    from farsight_data.reconstruct.colmap_io import write_map
    from farsight_data.render.camera import Intrinsics, PosedCamera

    intr = Intrinsics(64, 48, 400.0, 400.0, 32.0, 24.0)
    far_view = PosedCamera(intr, np.eye(3), np.array([0.0, 0.0, -1000.0]))
    near_view = PosedCamera(intr, np.eye(3), np.array([0.0, 0.0, -200.0]))
    write_map(tmp_path / "far.bin", np.full((48, 64), 1000.0, np.float32))
    near_depth = np.full((48, 64), 200.0, np.float32)
    near_depth[:, 32:] = 150.0  # the right half: another surface, 25% off (it did not measure those)
    write_map(tmp_path / "near.bin", near_depth)
    # reach 0.05 f b with a 50 m baseline: 1000 m, so the far map's uncertainty at 1000 m is 50 m,
    # the near map's at 200 m 2 m
    far, near = (far_view, tmp_path / "far.bin", 1000.0), (near_view, tmp_path / "near.bin", 1000.0)
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.uniform(-4.9, -0.5, 100), rng.uniform(0.5, 4.9, 100)])  # map columns <= 31, >= 33
    xyz = np.column_stack([x, rng.uniform(-4.9, 4.9, 200), np.zeros(200)]).astype(np.float32)
    xyz = xyz.astype(np.float64)
    left = xyz[:, 0] < 0  # the near map measured these; only the far map the others
    sigma, depth = dense.point_uncertainty(xyz, [far, near], 0.02)
    np.testing.assert_allclose(sigma[left], 0.05 * 200.0**2 / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(sigma[~left], 0.05 * 1000.0**2 / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(depth, np.where(left, 200.0, 1000.0), rtol=1e-6)
    alone = dense.point_uncertainty(xyz, [near], 0.02)[0]
    assert np.isinf(alone[~left]).all() and np.isfinite(alone[left]).all()  # no map measured those

    def kept(measured, clearance, passing, name):
        """the points kept with the maps' cameras and one passing `passing` m from the patch"""
        centres = np.array([m[0].centre for m in measured] + [[passing, 0.0, 0.0]])
        ply = _fused_ply(tmp_path / name, xyz)
        out = dense.filter_fused_points(ply, centres, np.inf, None, (), None, measured, clearance, 0.02)
        assert len(out.xyz) == len(xyz) - out.imprecise
        return out.xyz

    # 300 m: nearer than 10 x 50 m to what only the far map measured, and 3x nearer than it
    np.testing.assert_array_equal(kept([far, near], 10.0, 300.0, "a.ply"), xyz[left])
    assert len(kept([far], 10.0, 300.0, "b.ply")) == 0  # the far map alone: every point
    assert len(kept([far, near], 3.0, 300.0, "c.ply")) == len(xyz)  # the near view (200 m): beyond 3 x 50 m
    assert len(kept([far, near], 0.0, 300.0, "d.ply")) == len(xyz)  # 0: the rule off
    # within 20 x 50 m but not twice nearer than the far view: as good as its map makes it
    assert len(kept([far], 20.0, 450.0, "e.ply")) == 0
    assert len(kept([far], 20.0, 700.0, "f.ply")) == len(xyz)


def test_focal_and_field_of_view_are_checked():
    from farsight_data.errors import FarsightError
    from farsight_data.reconstruct.sfm import SfmConfig

    assert SfmConfig(fov_deg=90.0).focal(640) == pytest.approx(320.0)
    assert SfmConfig(focal_px=420.0).focal(640) == 420.0
    for bad in ({"focal_px": 400.0, "fov_deg": 60.0}, {"fov_deg": float("nan")}, {"fov_deg": 180.0}):
        with pytest.raises(FarsightError):
            SfmConfig(**bad)


def test_exposure_gains_of_the_views_are_recovered_and_levelled():
    """Faces seen by several views at different exposures: view_gains recovers each view's gain
    (up to the common mean) and the levelled colours agree across views."""
    from farsight_data.reconstruct.texture import view_gains

    rng = np.random.default_rng(3)
    true_gain = np.array([[1.0, 1.0, 1.0], [1.4, 1.3, 1.2], [0.7, 0.75, 0.8], [1.1, 1.0, 0.9]])
    F, k = 400, 3
    albedo = rng.uniform(30, 160, (F, 3))
    views = np.stack([rng.choice(4, k, replace=False) for _ in range(F)])
    views[::7, 2] = -1  # some faces seen by two views only
    colour = albedo[:, None, :] * true_gain[np.maximum(views, 0)] + rng.normal(0, 0.5, (F, k, 3))
    gains = view_gains(views, colour, 4)
    ratio = gains / true_gain
    assert np.allclose(ratio / ratio.mean(0), 1.0, atol=0.01)
    levelled = colour / gains[np.maximum(views, 0)]
    ok = views >= 0
    spread = np.nanmax(np.where(ok[..., None], levelled, np.nan), 1) - np.nanmin(
        np.where(ok[..., None], levelled, np.nan), 1
    )
    raw = np.nanmax(np.where(ok[..., None], colour, np.nan), 1) - np.nanmin(
        np.where(ok[..., None], colour, np.nan), 1
    )
    assert np.median(spread) < 0.1 * np.median(raw)
    # one view only: nothing to level against
    assert np.allclose(view_gains(np.zeros((5, 1), int), np.full((5, 1, 3), 90.0), 1), 1.0)


def test_exposure_gains_from_a_subsample_of_many_faces(monkeypatch):
    """Above GAIN_FACES faces the gains come from a regular subsample of them: still recovered."""
    from farsight_data.reconstruct import texture

    rng = np.random.default_rng(4)
    true_gain = np.array([[1.0, 1.0, 1.0], [1.4, 1.3, 1.2], [0.7, 0.75, 0.8], [1.1, 1.0, 0.9]])
    F, k = 3000, 3
    albedo = rng.uniform(30, 160, (F, 3))
    views = np.stack([rng.choice(4, k, replace=False) for _ in range(F)])
    colour = albedo[:, None, :] * true_gain[views] + rng.normal(0, 0.5, (F, k, 3))
    whole = texture.view_gains(views, colour, 4)
    monkeypatch.setattr(texture, "GAIN_FACES", 400)  # every 8th face
    sampled = texture.view_gains(views, colour, 4)
    assert not np.array_equal(sampled, whole)  # a subsample was taken
    ratio = sampled / true_gain
    assert np.allclose(ratio / ratio.mean(0), 1.0, atol=0.01)


def test_what_the_depth_maps_see_through_is_removed(tmp_path):
    """Three views look down at a wall 10 m away. Their maps put the wall at 10 m, except a pole
    (one map pixel wide, 6 m) in front of it. A point at 5 m on the wall's rays is free space; the
    wall, the pole and a point behind the wall (hidden, not seen through) stay; a floater that only
    one map sees through, or that more maps confirm than see through, stays too."""
    from farsight_data.reconstruct.colmap_io import write_map
    from farsight_data.reconstruct.free_space import (
        FreeSpaceConfig,
        carve_mesh,
        consistent_maps,
        free_space_votes,
        seen_through,
    )
    from farsight_data.render.camera import Intrinsics, PosedCamera

    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    maps = []
    for k, y in enumerate((-0.5, 0.0, 0.5)):  # side by side, looking along +x
        view = PosedCamera.from_cam_to_world(intr, look_pose(np.array([0.0, y, 0.0]), 0.0), f"v{k}")
        depth = np.full((24, 32), 10.0, np.float32)  # a working size of half the frame
        u, _, w = view.K @ view.R @ (np.array([6.0, 0.0, 0.0]) - view.centre)
        depth[:, int(np.rint(u / w / 2))] = 6.0  # the pole at (6, 0), one map column
        if k == 2:
            depth[:4, :4] = 30.0  # a wrong match in one map: no other map agrees, so it cannot vote
        write_map(tmp_path / f"v{k}.bin", depth)
        maps.append((view, tmp_path / f"v{k}.bin"))
    maps = consistent_maps(maps, 0.02, 0.5)
    assert (maps[2][1][:4, :4] == 0).all() and (maps[2][1][4:, 4:] > 0).mean() > 0.9
    points = np.array(
        [
            [5.0, -1.0, 0.2],  # free space in front of the wall: every map sees past it
            [10.0, -1.0, 0.2],  # on the wall
            [6.0, 0.0, 0.0],  # the pole
            [14.0, -1.0, 0.2],  # behind the wall: hidden, not seen through
        ]
    )
    through, confirmed = free_space_votes(points, maps, 0.05)
    assert through.tolist() == [3, 0, 0, 0]
    assert confirmed.tolist() == [0, 3, 3, 0]
    # where the maps have no depth (a hole, the sky) they say nothing
    holes = [(view, np.zeros_like(depth)) for view, depth in maps]
    assert free_space_votes(points, holes, 0.05)[0].tolist() == [0, 0, 0, 0]
    config = FreeSpaceConfig()
    assert seen_through(points, maps, config).tolist() == [True, False, False, False]
    # one map alone does not remove a point (min_views 2) ...
    assert not seen_through(points[:1], maps[:1], config).any()
    # ... nor do maps that confirm it more often than they see through it
    maps_wall_at_5 = [(view, np.full((24, 32), 5.0, np.float32)) for view, _ in maps]
    assert not seen_through(points[:1], maps[:2] + maps_wall_at_5, config).any()
    assert not seen_through(points, maps, FreeSpaceConfig(tolerance=0.0)).any()  # off
    # the mesh: a triangle at the floater goes, one on the wall stays
    import trimesh

    tri = np.array([[0, 0.2, -0.2], [0, -0.2, -0.2], [0, 0.0, 0.3]])
    mesh = trimesh.Trimesh(
        np.concatenate([tri + [5, -1.0, 0.2], tri + [10, -1.0, 0.2]]), [[0, 1, 2], [3, 4, 5]]
    )
    carved, removed = carve_mesh(mesh, maps, config)
    assert removed == 1 and np.allclose(carved.triangles_center, [[10.0, -1.0, 0.2 - 0.1 / 3]])


def test_views_far_back_on_a_forward_line_confirm_the_surface_far_ahead(tmp_path):
    """A camera driving ahead, a frame every 2 m, looks at a wall 100 m ahead: the nearest views
    see the wall from under a degree, so only the views far back along the line can confirm its
    maps (voting_neighbours' far ones). A floater in front of the wall is then seen through; the
    wall itself stays. A map pixel with no depth of its own says nothing even where the wall's
    depth lies beside it (a road matched in patches, the facades far behind it in the gaps)."""
    from farsight_data.reconstruct.colmap_io import write_map
    from farsight_data.reconstruct.free_space import (
        FreeSpaceConfig,
        consistent_maps,
        free_space_votes,
        seen_through,
        voting_neighbours,
    )

    intr = Intrinsics(64, 48, 40.0, 40.0, 32.0, 24.0)
    views, files = [], []
    for k in range(21):
        view = PosedCamera.from_cam_to_world(intr, look_pose(np.array([-2.0 * k, 0.0, 0.0]), 0.0), f"v{k}")
        write_map(tmp_path / f"v{k}.bin", np.full((48, 64), 100.0 + 2.0 * k, np.float32))
        views.append(view)
        files.append((view, tmp_path / f"v{k}.bin"))
    centres = np.array([v.centre for v in views])
    axes = np.array([v.axis for v in views])
    near, far = voting_neighbours(0, centres, axes, 4)
    assert near == [1, 2, 3, 4] and far == [5, 10, 20]  # 2-8 m back, then 10, 20 and 40 m
    maps = consistent_maps(files, 0.02, 2.0)
    kept = maps[0][1] > 0
    # the wall 21 m off the axis: 0.9 degrees from 8 m back, 3.3 from 40 m back; at the epipole
    # (under 6 m off) no view sees it from 2 degrees
    assert kept[24, 40] and kept[24, 23] and not kept[22:26, 30:34].any()
    assert not (consistent_maps(files[:5], 0.02, 2.0)[0][1][24, 23:41] > 0).any()  # near ones only
    floater = np.array([[50.0, 12.0, 0.0], [100.0, 24.0, 0.0]])  # in front of the wall; on it
    through, confirmed = free_space_votes(floater, maps, 0.05)
    assert through[0] >= 2 and through[1] == 0 and confirmed[1] >= 2
    assert seen_through(floater, maps, FreeSpaceConfig()).tolist() == [True, False]
    # the floater's own pixels made holes in every map: the wall's depth beside them does not vote
    holed = []
    for view, depth in maps:
        d = depth.copy()
        u, v, w = view.K @ view.R @ (floater[0] - view.centre)
        d[int(np.rint(v / w)), int(np.rint(u / w))] = 0.0  # on_map: map[r, c] at the point (c, r)
        holed.append((view, d))
    assert free_space_votes(floater[:1], holed, 0.05)[0][0] == 0


def test_the_depth_range_reaches_sparse_points_other_views_found_in_the_frustum():
    """A view's range comes from its own sparse points (half the 1st percentile to twice the
    99th), and reaches nearer where points that only other views saw lie in its frustum nearer
    still (a glass tower SIFT found nothing on in this frame); points outside the frustum or
    behind the camera do not count."""
    from farsight_data.reconstruct.dense import _depth_range
    from farsight_data.render.camera import Intrinsics, PosedCamera

    view = PosedCamera.from_cam_to_world(Intrinsics(), look_pose(np.zeros(3), 0.0), "v")
    rng = np.random.default_rng(0)
    own = np.column_stack([rng.uniform(100, 200, 200), rng.uniform(-20, 20, 200), rng.uniform(-20, 20, 200)])
    others = np.array([[20.0, 0.0, 0.0]] * 10 + [[5.0, 50.0, 0.0]] * 10 + [[-10.0, 0.0, 0.0]] * 10)
    points = np.concatenate([own, others])
    seen = np.arange(len(own))
    near, far = _depth_range(view, own, seen)
    assert 50 <= near <= 51 and 390 <= far <= 400
    near_all, far_all = _depth_range(view, points, seen)
    assert far_all == far
    assert near_all == pytest.approx(10.0)  # the points at 20 m ahead; not those beside or behind
    assert _depth_range(view, np.concatenate([own, others[10:]]), seen) == (near, far)


def test_a_view_close_above_the_road_takes_its_nearest_frames_for_its_near_field():
    """A car-height camera driving ahead: the ranking by shared points at a good angle prefers
    frames 5-10 behind (the facades 20-400 m ahead want the baseline), which see the road a few
    metres ahead of the view at a third of its size. The view's near field (its frustum's nearest
    sparse points) then takes the two nearest frames behind it (sweep._near_field_sources), which
    frame all of it at nearly its own scale; the view is named a near-field one (its ground family
    is swept whatever its reach). Sideways motion (an orbit), whose ranked sources see the near
    field at its own scale, keeps the ranking and names no view."""
    from farsight_data.reconstruct.sweep import SweepConfig, source_plan

    rng = np.random.default_rng(3)
    facades = rng.uniform([-40, 20, 0], [40, 400, 30], (6000, 3))
    road = np.column_stack([rng.uniform(-3, 3, 600), rng.uniform(3, 60, 600), np.zeros(600)])
    points = np.vstack([facades, road])
    views = _views([look_pose(np.array([0.0, 2.0 * k, 2.0]), np.radians(90)) for k in range(16)])
    reach = np.r_[rng.uniform(20, 200, len(facades)), np.full(len(road), 12.0)]
    seen = _in_view(views, points, reach=reach)
    picked, near = source_plan(views, points, seen, SweepConfig())
    for k in range(3, 16):
        name = f"v{k:02d}"
        assert name in near, (name, picked[name])
        assert picked[name][:2] == [f"v{k - 1:02d}", f"v{k - 2:02d}"], (name, picked[name])
        assert len(picked[name]) == 4
        # the rest from the ranking, one of them ahead where the view has frames enough ahead
        # (the last ones see too little parallax in the next two or three)
        if k <= 12:
            assert any(int(n[1:]) > k for n in picked[name][2:]), (name, picked[name])

    # an orbit around a block: its ranked sources see the near field at its own scale
    block = rng.uniform([-60, -60, 0], [60, 60, 40], (4000, 3))
    orbit = []
    for k in range(12):
        a = np.radians(4.0 * k)
        centre = np.array([250 * np.cos(a), 250 * np.sin(a), 120.0])
        to = -centre
        orbit.append(look_pose(centre, np.arctan2(to[1], to[0]), np.arctan2(to[2], np.linalg.norm(to[:2]))))
    views = _views(orbit)
    picked, near = source_plan(views, block, _in_view(views, block), SweepConfig())
    assert near == set() and all(len(v) >= 2 for v in picked.values()), picked


def test_a_near_field_view_sweeps_its_ground_family_whatever_its_reach(tiny_city, monkeypatch):
    """The car's view of tests' street motion: sparse points on the road bring the fronto planes'
    near bound to it, so the ground family, which reaches no nearer, is skipped (FAMILY_REACH);
    a view named a near-field one (source_plan) sweeps it anyway, with the wide windows of a
    ground-sweeping view: one ground plane fits the road over a whole window at its grazing
    angle, no fronto plane does (the road's coverage and share within 5% measured 0.917 / 0.835
    without, 1.000 / 1.000 with)."""
    from farsight_data.reconstruct import sweep
    from farsight_data.reconstruct.dense import _depth_range
    from farsight_data.reconstruct.sweep import SweepConfig, choose_sources, sweep_depth

    rgb, depth = _film(tiny_city, MOTIONS["street"])
    views = _views(MOTIONS["street"])
    names = sorted(views)
    P, visible = _sparse(views, depth)
    config = SweepConfig()
    ref = names[3]
    sources = [(views[n], rgb[names.index(n)]) for n in choose_sources(views, P, visible, config)[ref]]
    swept = []
    scorer = sweep._Scorer

    def spy(ref_grid, plane_view, best_of, config):
        swept.append(plane_view)
        return scorer(ref_grid, plane_view, best_of, config)

    monkeypatch.setattr(sweep, "_Scorer", spy)
    truth = _truth_on_grid(depth[3])
    road = np.zeros_like(truth, bool)
    road[int(0.6 * truth.shape[0]) :] = True
    road &= truth > 0
    figures = {}
    for near_field in (False, True):
        swept.clear()
        d, _ = sweep_depth(
            views[ref],
            rgb[3],
            sources,
            _depth_range(views[ref], P, visible[ref]),
            config,
            P[visible[ref]],
            np.array([0.0, 0.0, 1.0]),
            near_field=near_field,
        )
        assert swept and all(p == near_field for p in swept), (near_field, swept)
        both = road & (d > 0)
        rel = np.abs(d[both] - truth[both]) / truth[both]
        figures[near_field] = (both.sum() / road.sum(), float(np.mean(rel < 0.05)))
    print("road (lower 40%): coverage, within 5% without / with the ground family:", figures)
    assert figures[True][0] >= 0.98 and figures[True][1] >= 0.98
    assert figures[True][1] > figures[False][1] + 0.1


def _noise(seed: int, n: int = 400) -> np.ndarray:
    import cv2

    g = np.random.default_rng(seed).uniform(0, 255, (n, n)).astype(np.float32)
    return cv2.GaussianBlur(g, (0, 0), 1.5)


def _film_square(view, front, back):
    """(RGB, depth) of a 4 m square 10 m ahead (world x = 10, its centre on the x axis) before a
    wall at x = 20, each textured by its own noise (5 cm texels), cast per pixel."""
    import cv2

    v, u = np.mgrid[0 : view.height, 0 : view.width].astype(np.float64)
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ np.linalg.inv(view.K).T @ view.R
    grey = np.zeros(u.shape, np.float32)
    depth = np.zeros(u.shape)
    for x, tex, square in ((20.0, back, False), (10.0, front, True)):
        t = (x - view.centre[0]) / rays[..., 0]
        p = view.centre + rays * t[..., None]
        hit = (np.abs(p[..., 1]) < 2.0) & (np.abs(p[..., 2]) < 2.0) if square else np.ones(u.shape, bool)
        mx = (p[..., 1] / 0.05 + tex.shape[1] / 2).astype(np.float32)
        my = (p[..., 2] / 0.05 + tex.shape[0] / 2).astype(np.float32)
        sample = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        grey[hit] = sample[hit]
        depth[hit] = (t * (rays @ view.axis))[hit]
    return np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, -1), depth


def test_the_background_beside_a_silhouette_keeps_its_own_depth():
    """A window straddling a foreground edge matches the foreground, so the coarse sweep draws
    the foreground out over the background beside it; the silhouette pass gives those pixels their
    own depth back, its second round the pixels beside them, and shiftable windows (an option)
    score a pixel by a support on its own side. Measured (320x240, a square 10 m ahead of a wall
    at 20 m, 4 sources beside; background pixels given the square's depth, within 5%): neither
    183, 0.986; shiftable windows alone 172, 0.995; one round of the pass 29, 0.996; two (the
    defaults) 8, 0.998; two with shiftable windows 3, 0.999."""
    from farsight_data.reconstruct.sweep import SweepConfig, sweep_depth

    front, back = _noise(1), _noise(2)
    views = [
        PosedCamera.from_cam_to_world(SMALL, look_pose(np.array([0.0, y, 0.0]), 0.0), f"v{k}")
        for k, y in enumerate((-0.8, -0.4, 0.0, 0.4, 0.8))
    ]
    films = [_film_square(v, front, back) for v in views]
    sources = [(views[k], films[k][0]) for k in (0, 1, 3, 4)]
    truth = _truth_on_grid(films[2][1])
    settings = {
        "neither": SweepConfig(silhouette_radii=(), shift_window=1),
        "shift": SweepConfig(silhouette_radii=(), shift_window=5),
        "one round": SweepConfig(silhouette_rounds=1),
        "defaults": SweepConfig(),
        "defaults and shift": SweepConfig(shift_window=5),
    }
    figures = {}
    for name, config in settings.items():
        depth, _ = sweep_depth(views[2], films[2][0], sources, (5.0, 40.0), config)
        both = (truth > 0) & (depth > 0)
        fattened = both & (truth > 15.0) & (np.abs(depth - 10.0) < 1.0)
        within5 = np.mean(np.abs(depth[both] - truth[both]) < 0.05 * truth[both])
        figures[name] = (int(fattened.sum()), float(within5), both.sum() / (truth > 0).sum())
    print(figures)
    fat = {k: v[0] for k, v in figures.items()}
    within = {k: v[1] for k, v in figures.items()}
    assert fat["neither"] >= 100, "the scene shows the fattening the pass is for"
    assert fat["one round"] <= fat["neither"] / 3
    assert fat["defaults"] <= fat["one round"] / 2
    assert fat["defaults and shift"] < fat["defaults"]
    assert within["shift"] > within["neither"] and within["defaults"] > within["one round"]
    assert len({v[2] for v in figures.values()}) == 1, "the same pixels keep a depth"


def test_zncc_of_a_flat_bright_window_stays_in_range():
    """A flat window at a bright level (sky near 230 grey levels, a third of a level of noise,
    rounded as a frame is) scores near 0, never beyond +-1; float32 box sums of E[x^2] - E[x]^2
    left its variance within rounding of zero, and a 1e-6 floor let it score up to +-14. Texture
    at the same level still matches."""
    from farsight_data.reconstruct.sweep import _Zncc

    rng = np.random.default_rng(0)
    flat_ref = np.round(230.0 + rng.normal(0.0, 0.3, (64, 64))).astype(np.float32)
    flat_src = np.round(230.0 + rng.normal(0.0, 0.3, (64, 64))).astype(np.float32)
    score = _Zncc(flat_ref, 5)(flat_src)
    assert np.abs(score).max() <= 1.0
    assert np.abs(score[4:-4, 4:-4]).mean() < 0.1
    textured = np.clip(200.0 + rng.normal(0.0, 20.0, (64, 64)), 0, 255).astype(np.float32)
    noisy = textured + rng.normal(0.0, 2.0, textured.shape).astype(np.float32)
    assert _Zncc(textured, 5)(noisy)[4:-4, 4:-4].mean() > 0.95
