"""Rendered depth against exact ray-plane intersections computed from the written K and cam_to_world.

Targets (issue "Depth you can trust to 1000 m"): over interior pixels (more than 1 px from a
silhouette), relative error median <= 1e-5 and max <= 3e-5 for surfaces from 0.15 m to 999.9 m; a
surface at 999.9 m is present, one at 1000.1 m is not; no pixel mixes two surfaces.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import grid_quad, make_city_dir

from farsight_data.dataset.shards import DatasetReader
from farsight_data.render.camera import Intrinsics
from farsight_data.render.render_trajectory import RenderTrajectoryConfig, render_trajectories
from farsight_data.render.renderer import RenderConfig

WALL_DISTANCES_M = (0.15, 1.0, 10.0, 100.0, 500.0, 900.0, 999.9, 1000.1)
FAR_M = 1000.0
CAMERA_HEIGHT_M = 1.7
NEAR_M = 0.1
MEDIAN_TARGET, MAX_TARGET = 1e-5, 3e-5


def _similarity(scale: float, yaw_rad: float, t) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    m = np.eye(4)
    m[:3, :3] = scale * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = t
    return m


class Plane:
    """A bounded plane: points o + s u + t v, s, t in [0, 1] (u, v orthogonal)."""

    def __init__(self, origin, u, v, class_id: int) -> None:
        self.o, self.u, self.v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
        self.n = np.cross(self.u, self.v)
        self.class_id = class_id

    def mesh(self):
        return grid_quad(self.o, self.u, self.v)

    def intersect(self, o: np.ndarray, dirs: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Ray parameter t (z-depth for camera rays scaled to z = 1), inf where the ray misses."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.o - o) @ self.n) / (dirs @ self.n)
            p = o + t[:, None] * dirs - self.o
            s = p @ self.u / (self.u @ self.u)
            r = p @ self.v / (self.v @ self.v)
            hit = (t > 0) & (s >= -margin) & (s <= 1 + margin) & (r >= -margin) & (r <= 1 + margin)
        return np.where(hit, t, np.inf)


def walls_scene() -> list[Plane]:
    """Camera at (0, 0, 1.7) looking east; wall k faces it at x = d_k in its own eighth of the image."""
    planes = [Plane([-5, -1200, 0], [1205, 0, 0], [0, 2400, 0], 1)]  # ground
    w = 640 // len(WALL_DISTANCES_M)
    for k, d in enumerate(WALL_DISTANCES_M):
        # image columns [w k, w (k + 1)) <-> lateral offsets; image right is -y (south)
        y_left = -(w * k - 320) / 420.0 * d
        y_right = -(w * (k + 1) - 320) / 420.0 * d
        top = CAMERA_HEIGHT_M + 0.4 * d  # rows above v = 72 see sky
        planes.append(Plane([d, y_right, 0], [0, y_left - y_right, 0], [0, 0, top], 2))
    return planes


def tilted_scene() -> list[Plane]:
    """Planes turned away from the camera by 30-80 degrees at 3 m to 950 m, each in a fifth of the image."""
    planes = [Plane([-5, -1200, 0], [1205, 0, 0], [0, 2400, 0], 1)]
    for k, (d, tilt_deg) in enumerate(
        [(3.0, 30.0), (40.0, 60.0), (250.0, 75.0), (600.0, 45.0), (950.0, 80.0)]
    ):
        u_px = 64 + 128 * k
        az = -np.arctan((u_px - 320) / 420.0)  # direction of the sector's central ray
        centre = np.array([d, d * np.tan(az), CAMERA_HEIGHT_M])
        half = 0.12 * d / np.cos(np.radians(tilt_deg))
        yaw = az + np.radians(tilt_deg)  # turn the plane about the vertical through its centre
        along = np.array([-np.sin(yaw), np.cos(yaw), 0.0]) * 2 * half
        up = np.array([0.0, 0.0, 0.5 * d])
        planes.append(Plane(centre - along / 2 - up / 2, along, up, 2))
    return planes


def expected_depth(planes: list[Plane], K, cam_to_world, shape, margin: float = 0.0):
    """Exact z-depth and surface index (0 none, i + 1 plane i) for every pixel centre, and every plane's t."""
    h, w = shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays_cam = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    dirs = (cam_to_world[:3, :3] @ rays_cam).T  # scaled so camera z = 1: t is the z-depth
    ts = np.stack([p.intersect(cam_to_world[:3, 3], dirs, margin) for p in planes])
    nearest = np.argmin(ts, axis=0)
    depth = ts[nearest, np.arange(u.size)]
    surface = np.where(np.isfinite(depth), nearest + 1, 0)
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return depth.reshape(h, w), surface.reshape(h, w), ts.reshape(len(planes), h, w)


def interior(surface: np.ndarray) -> np.ndarray:
    """Pixels more than 1 px from a silhouette: their 3x3 neighbourhood sees one surface."""
    pad = np.pad(surface, 1, mode="edge")
    same = np.ones_like(surface, dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= pad[1 + dy : 1 + dy + surface.shape[0], 1 + dx : 1 + dx + surface.shape[1]] == surface
    return same


def _render(root, planes, depth_mode="precise", model_to_world=None):
    geometries = {f"plane{i}": (p.mesh(), p.class_id) for i, p in enumerate(planes)}
    make_city_dir(
        root / "city",
        geometries,
        {"a": (0.0, 0.0, 0.0), "b": (0.5, 0.0, 0.0)},
        [("a", "b", 1)],
        model_to_world,
    )
    config = RenderTrajectoryConfig(render=RenderConfig(depth=depth_mode))
    render_trajectories(root / "city", root / "ds", None, config, progress=False)
    return next(iter(DatasetReader(root / "ds")))


# the mesh stored in non-metric model units, rotated and shifted: depth must still come out in metres
MODEL_FRAMES = {"metric": None, "similarity": _similarity(scale=2.5, yaw_rad=0.4, t=[30.0, -12.0, 5.0])}


@pytest.fixture(scope="module", params=sorted(MODEL_FRAMES))
def walls_sample(request, tmp_path_factory):
    planes = walls_scene()
    return _render(
        tmp_path_factory.mktemp("walls"), planes, model_to_world=MODEL_FRAMES[request.param]
    ), planes


def test_walls_from_015_to_9999_m_meet_the_precision_target(walls_sample):
    sample, planes = walls_sample
    assert np.allclose(sample.cam_to_world[:3, 3], [0, 0, CAMERA_HEIGHT_M], atol=1e-6)
    expected, surface, _ = expected_depth(planes, sample.K, sample.cam_to_world, sample.depth_m.shape)
    inside = interior(surface)
    got = sample.depth_m.astype(np.float64)
    for k, d in enumerate(WALL_DISTANCES_M):
        m = inside & (surface == 2 + k)
        assert m.sum() > 5000, f"wall at {d} m barely in view"
        if d > FAR_M:
            assert np.all(got[m] == 0), f"wall at {d} m is beyond far and must have no depth"
            continue
        assert np.all(got[m] > 0), f"wall at {d} m lost"
        rel = np.abs(got[m] - expected[m]) / expected[m]
        assert np.median(rel) <= MEDIAN_TARGET and rel.max() <= MAX_TARGET, (d, np.median(rel), rel.max())
    ground = inside & (surface == 1)
    rel = np.abs(got[ground] - expected[ground]) / expected[ground]
    assert ground.sum() > 10000 and np.median(rel) <= MEDIAN_TARGET and rel.max() <= MAX_TARGET


def test_no_pixel_mixes_two_surfaces(walls_sample):
    """Every pixel with depth, silhouettes included, carries the exact depth of a surface its ray meets."""
    sample, planes = walls_sample
    _, _, ts = expected_depth(planes, sample.K, sample.cam_to_world, sample.depth_m.shape, margin=1e-3)
    got = sample.depth_m.astype(np.float64)
    has = got > 0
    rel_to_each = np.abs(ts - got[None]) / np.where(np.isfinite(ts), ts, 1.0)
    best = np.min(np.where(np.isfinite(ts), rel_to_each, np.inf), axis=0)
    assert has.sum() > 100000
    assert np.all(best[has] <= MAX_TARGET), np.max(best[has])


def test_sky_classes_and_depth_agree(walls_sample):
    sample, planes = walls_sample
    expected, surface, _ = expected_depth(planes, sample.K, sample.cam_to_world, sample.depth_m.shape)
    inside = interior(surface)
    none = inside & (surface == 0)
    assert none.sum() > 1000
    assert np.all(sample.depth_m[none] == 0) and np.all(sample.semantics[none] == 0)
    assert np.all(sample.semantics[inside & (surface == 1)] == 1)
    assert np.all(sample.semantics[inside & (surface >= 2)] == 2)
    # the same pixels are covered in every pass: depth exists exactly where a surface is labelled,
    # except the wall beyond far, which is labelled (it is a building) but has no depth
    beyond = surface == 1 + len(WALL_DISTANCES_M)
    assert np.array_equal(sample.depth_m[~beyond] > 0, sample.semantics[~beyond] != 0)
    assert sample.meta["depth_type"] == "z"


def test_tilted_planes(tmp_path):
    planes = tilted_scene()
    sample = _render(tmp_path, planes)
    expected, surface, _ = expected_depth(planes, sample.K, sample.cam_to_world, sample.depth_m.shape)
    inside = interior(surface)
    got = sample.depth_m.astype(np.float64)
    for k in range(1, len(planes)):
        m = inside & (surface == k + 1)
        beyond = m & (expected > FAR_M)  # the 80-degree plane at 950 m reaches past the far plane
        assert np.all(got[beyond] == 0)
        m &= expected <= FAR_M
        assert m.sum() > 500, k
        rel = np.abs(got[m] - expected[m]) / expected[m]
        assert np.median(rel) <= MEDIAN_TARGET and rel.max() <= MAX_TARGET, (k, np.median(rel), rel.max())


def test_zbuffer_mode_is_what_a_24_bit_buffer_allows(tmp_path):
    """The plain depth-buffer path, kept for comparison: error ~ z / near * 2^-24, and 999.9 m is lost."""
    planes = walls_scene()
    sample = _render(tmp_path, planes, depth_mode="zbuffer")
    expected, surface, _ = expected_depth(planes, sample.K, sample.cam_to_world, sample.depth_m.shape)
    inside = interior(surface)
    quantum = 2.0**-24 / NEAR_M
    for k, d in enumerate(WALL_DISTANCES_M):
        m = inside & (surface == 2 + k)
        if d > 999.0:
            assert np.all(sample.depth_m[m] == 0)
            continue
        rel = np.abs(sample.depth_m[m] - expected[m]) / expected[m]
        assert rel.max() <= 6.0 * quantum * d + 2e-6, (d, rel.max())


@pytest.mark.parametrize("shading", ["lit", "unlit"])
def test_one_pass_and_the_separate_passes_give_the_same_bytes(tiny_city, shading):
    """On EGL a frame is one colour pass writing two render targets (colour; precise depth and
    class id); the references: the colour pass and a depth + labels pass (a float target), and
    as on OSMesa a label pass of its own. Every byte of RGB, depth and labels is the same all
    three ways, over varied poses of the tiny city (street level to 150 m, yaw, pitch), lit
    (with the depth pre-pass) and unlit (flat shading, one pass), and the RGB is the same with
    the colour drawn in one plain pass (no depth pre-pass)."""
    from dataclasses import replace

    from farsight_data.city import load_city
    from farsight_data.render.renderer import CityRenderer, load_city_meshes
    from farsight_data.render.trajectory import GroundProbe, JitterConfig, trajectory_poses

    city = replace(load_city(tiny_city), shading=shading)
    meshes = load_city_meshes(city)
    probe = GroundProbe(city, meshes)
    jitter = JitterConfig(yaw_deg=20.0, pitch_deg=8.0, height_m=(1.5, 150.0))
    poses = [p for t in city.trajectories for p in trajectory_poses(city, t, probe, 5, jitter)[:4]]
    with CityRenderer(city, RenderConfig(Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0)), meshes) as r:
        if not r.one_pass:
            pytest.skip(f"no framebuffer objects on {r.platform}: labels take their own pass there")
        one = [r.render(p) for p in poses]
        r.one_pass = False
        two = [r.render(p) for p in poses]
        r.one_pass_labels = False
        separate = [r.render(p) for p in poses]
        r._offscreen.depth_prepass = False  # and the colour in one plain pass, without the pre-pass
        plain_colour = [r.render(p).rgb for p in poses]
    for a, b, c, rgb in zip(one, two, separate, plain_colour, strict=True):
        for ref in (b, c):
            assert np.array_equal(a.rgb, ref.rgb)
            assert np.array_equal(a.depth_m.view(np.uint32), ref.depth_m.view(np.uint32))
            assert np.array_equal(a.semantics, ref.semantics)
        assert np.array_equal(a.rgb, rgb)
    classes = np.unique(np.concatenate([f.semantics.ravel() for f in one]))
    assert {0, 1, 2}.issubset(set(classes.tolist()))  # sky, ground and buildings were all drawn


def _coloured(mesh, rgba):
    import trimesh

    m = mesh.copy()
    m.visual = trimesh.visual.ColorVisuals(m, face_colors=np.tile(rgba, (len(m.faces), 1)))
    return m


def _walls(tmp_path, front_alpha: int, camera_y: float = -30.0):
    """A red and a blue copy of one wall (a tie in depth; different classes, so the label says
    which won), a nearer front wall over part of them (opaque or half transparent), the ground;
    and the camera looking at them from 1.7 m up at y = camera_y (-30: 50 m away, with sky over
    the walls)."""
    from farsight_data.render.renderer import LabelledMesh

    wall = grid_quad([-20.0, 20.0, -5.0], [40.0, 0.0, 0.0], [0.0, 0.0, 30.0])
    front = grid_quad([-20.0, 10.0, -5.0], [15.0, 0.0, 0.0], [0.0, 0.0, 30.0])
    ground = grid_quad([-200.0, -200.0, 0.0], [400.0, 0.0, 0.0], [0.0, 400.0, 0.0])
    geometries = {"ground": (ground, 1), "wall": (wall, 2), "front": (front, 2)}
    city = make_city_dir(tmp_path / "city", geometries, {"a": (0, 0, 0), "b": (0, 1, 0)}, [("a", "b", 2)])
    meshes = [
        LabelledMesh("a-ground", _coloured(ground, [90, 110, 80, 255]), 1),
        LabelledMesh("b-wall-red", _coloured(wall, [220, 30, 30, 255]), 2),
        LabelledMesh("c-wall-blue", _coloured(wall, [30, 30, 220, 255]), 3),
        LabelledMesh("d-front", _coloured(front, [30, 200, 30, front_alpha]), 4),
    ]
    pose = np.eye(4)
    pose[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # OpenCV axes: looking along +y, image down -z
    pose[:3, 3] = [0.0, camera_y, 1.7]
    return city, meshes, pose


@pytest.mark.parametrize("front_alpha", [255, 128])
def test_the_depth_prepass_shades_the_pixels_one_pass_would(tmp_path, front_alpha):
    """The colour pass draws depth first and then shades each pixel's nearest surface once; every
    RGB byte must be what one plain pass gives. The scene has the cases that could differ: a red
    and a blue copy of one wall (a tie in depth, which the first drawn wins in one pass), a
    nearer wall covering part of them, and that front wall half transparent (blending: the scene
    is then drawn in one pass, else the pre-pass would hide what shows through)."""
    from farsight_data.render.renderer import CityRenderer

    city, meshes, pose = _walls(tmp_path, front_alpha, camera_y=0.0)
    with CityRenderer(city, RenderConfig(Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0)), meshes) as r:
        if not r._offscreen.labels_with_depth:
            pytest.skip(f"no framebuffer objects on {r.platform}: the pre-pass needs them")
        prepassed = r.render(pose).rgb
        r._offscreen.depth_prepass = False
        one_pass = r.render(pose).rgb
    assert np.array_equal(prepassed, one_pass)
    # the tie went to the first drawn (red) wall, right of the front wall
    wall_px = prepassed[60, 300].astype(int)
    assert wall_px[0] > 2 * wall_px[2], wall_px
    front_px = prepassed[60, 40].astype(int)
    if front_alpha == 255:
        assert front_px[1] > 2 * max(front_px[0], front_px[2]), front_px  # green
    else:
        assert front_px[0] > front_px[2] and front_px[1] > front_px[2], front_px  # green over red


def _one_and_separate(tmp_path, front_alpha: int):
    from farsight_data.render.renderer import CityRenderer

    city, meshes, pose = _walls(tmp_path, front_alpha)
    with CityRenderer(city, RenderConfig(Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0)), meshes) as r:
        if not r.one_pass:
            pytest.skip(f"no framebuffer objects on {r.platform}: one pass needs them")
        one = r.render(pose)
        r.one_pass = False
        separate = r.render(pose)
    return one, separate


def _same_frame(a, b) -> bool:
    return (
        np.array_equal(a.rgb, b.rgb)
        and np.array_equal(a.depth_m.view(np.uint32), b.depth_m.view(np.uint32))
        and np.array_equal(a.semantics, b.semantics)
    )


@pytest.mark.parametrize("front_alpha", [255, 128])
def test_one_pass_keeps_the_tie_and_the_blended_surface(tmp_path, front_alpha):
    """The cases where one pass could differ: a tie in depth (the first drawn, red, class 2 wins
    in every pass), a nearer wall, and that wall half transparent (the colour blends what shows
    through; the depth and class of the second target must not blend)."""
    one, separate = _one_and_separate(tmp_path, front_alpha)
    assert _same_frame(one, separate)
    seen = set(np.unique(one.semantics).tolist())
    assert {2, 4} <= seen and 3 not in seen  # the front wall, and the tie went to the red wall
    sky = one.semantics == 0
    assert sky.any() and np.array_equal(sky, one.depth_m == 0)  # sky: cleared to no surface


@pytest.mark.parametrize("rule", ["second-clear", "no-blend"])
def test_each_rule_of_one_pass_matters(tmp_path, monkeypatch, rule):
    """Break one rule of the one-pass render and the frame is no longer the separate passes':
    without its own clear the second target keeps the sky colour as depth; with blending on it,
    the half-transparent wall blends depth and class ids."""
    from farsight_data.render import offscreen

    if rule == "second-clear":
        monkeypatch.setattr(offscreen.GL, "glClearBufferfv", lambda *a: None)
    else:
        monkeypatch.setattr(offscreen.GL, "glDisablei", lambda *a: None)
    one, separate = _one_and_separate(tmp_path, 128)
    assert not _same_frame(one, separate)


def test_a_pyrender_whose_shaders_cannot_be_patched_falls_back_to_the_separate_passes(
    tmp_path, monkeypatch, caplog
):
    """Another pyrender release may not have the lines the one-pass program patches: the frame
    then comes from the separate passes (the same bytes), with one warning, not a traceback."""
    from farsight_data.render import offscreen
    from farsight_data.render.renderer import CityRenderer

    city, meshes, pose = _walls(tmp_path, 255)
    with CityRenderer(city, RenderConfig(Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0)), meshes) as r:
        if not r.one_pass:
            pytest.skip(f"no framebuffer objects on {r.platform}: one pass needs them")
        r.one_pass = False
        separate = r.render(pose)
        r.one_pass = True
        monkeypatch.setattr(offscreen._DepthAndClassProgram, "VERTEX", (("no such line;\n", ""),))
        r._offscreen._renderer._one_pass_shaders.clear()
        with caplog.at_level("WARNING"):
            fallen_back = r.render(pose)
            again = r.render(pose)
    assert not r.one_pass and "one pass a frame is off" in caplog.text
    assert _same_frame(fallen_back, separate) and _same_frame(again, separate)
