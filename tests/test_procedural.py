import json

import numpy as np
import pytest
import trimesh

from farsight_data.city import load_city
from farsight_data.errors import FarsightError
from farsight_data.geo.geodesy import GeoPoint, geodetic_to_enu
from farsight_data.render.procedural import STYLES, ProceduralCityConfig, generate_city
from farsight_data.render.renderer import load_city_meshes
from farsight_data.semantics import BUILDING, GROUND, OBJECT, VEGETATION


def test_tiny_city_contract(tiny_city):
    city = load_city(tiny_city)
    meshes = load_city_meshes(city)
    triangles = sum(len(m.mesh.faces) for m in meshes)
    assert triangles < 20_000
    assert {m.class_id for m in meshes} == {GROUND, BUILDING, VEGETATION, OBJECT}
    # every geometry is labelled, and the ground has no long edges (depth precision)
    assert all(m.class_id != 255 for m in meshes)
    for m in meshes:
        if m.class_id == GROUND:
            assert m.mesh.edges_unique_length.max() <= 50.0
        assert m.mesh.visual.kind == "texture"
    # seeds: lat/lon consistent with the geo origin
    origin = GeoPoint(**city.geo_origin)
    for s in city.seeds.values():
        enu = geodetic_to_enu(s.lat, s.lon, origin.alt + s.world[2], origin)[0]
        assert np.allclose(enu[:2], s.world[:2], atol=1e-3)
    assert {(t.start, t.end) for t in city.trajectories} >= {("west", "center")}
    assert np.allclose(city.model_to_world, np.eye(4)) and city.scale_m_per_unit == 1.0


def test_same_seed_same_bytes_other_seed_other_city(tmp_path):
    cfg = ProceduralCityConfig(style="oldtown", size_m=200, seed=7)
    generate_city(cfg, tmp_path / "a")
    generate_city(cfg, tmp_path / "b")
    generate_city(ProceduralCityConfig(style="oldtown", size_m=200, seed=8), tmp_path / "c")
    a, b, c = ((tmp_path / n / "mesh.glb").read_bytes() for n in "abc")
    assert a == b and a != c
    ja, jb = (json.loads((tmp_path / n / "city.json").read_text()) for n in "ab")
    ja["provenance"].pop("versions"), jb["provenance"].pop("versions")
    assert ja == jb


def test_styles_differ_in_structure(tmp_path):
    stats = {}
    for style in STYLES:
        size = 2 * (STYLES[style].block_m + STYLES[style].street_m) + 100
        city = generate_city(ProceduralCityConfig(style=style, size_m=size, seed=1), tmp_path / style)
        meshes = load_city_meshes(city)
        heights = [m.mesh.vertices[:, 2].max() for m in meshes if m.class_id == BUILDING]
        names = {m.name for m in meshes}
        ground = sum(m.mesh.area for m in meshes if m.class_id == GROUND)
        grass = sum(m.mesh.area for m in meshes if m.name == "ground_grass")
        stats[style] = (max(heights), names, grass / ground)
    assert stats["highrise"][0] > 3 * stats["sprawl"][0]
    assert any("glass" in n for n in stats["highrise"][1]) and not any(
        "glass" in n for n in stats["sprawl"][1]
    )
    assert stats["sprawl"][2] > 0.5 > stats["oldtown"][2]  # lawns vs paved courtyards


def test_facade_textures_have_detail(tiny_city):
    scene = trimesh.load(tiny_city / "mesh.glb", force="scene")
    facades = [g for n, g in scene.geometry.items() if n.startswith("building_") and n != "building_roof"]
    assert facades
    for g in facades:
        img = np.asarray(g.visual.material.baseColorTexture.convert("L"), dtype=float)
        # windows, bricks, panes: strong local contrast, not a flat colour
        assert img.std() > 8 and np.abs(np.diff(img, axis=1)).mean() > 2.5


def test_bad_generator_input(tmp_path):
    with pytest.raises(FarsightError, match="too small"):
        generate_city(ProceduralCityConfig(style="sprawl", size_m=300), tmp_path / "x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(FarsightError, match="not empty"):
        generate_city(ProceduralCityConfig(size_m=300), tmp_path / "full")
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_terrain_hills_under_a_city_and_cameras_on_them(tmp_path):
    from farsight_data.render.procedural import Terrain, _Layout
    from farsight_data.render.trajectory import GroundProbe, JitterConfig, trajectory_poses

    config = ProceduralCityConfig(style="garden", size_m=600.0, seed=2, steps=6, terrain_m=30.0)
    city = load_city(generate_city(config, tmp_path / "hills").directory)
    # the terrain the generator drew, from its own seed stream
    cuts = _Layout(STYLES["garden"], 600.0, np.random.default_rng(0)).grid_lines()
    terrain = Terrain.hills(cuts, 30.0, np.random.default_rng(np.random.SeedSequence(2).spawn(3)[2]))
    assert np.isclose(np.ptp(terrain.heights), 30.0)
    meshes = load_city_meshes(city)
    for m in meshes:
        v = np.asarray(m.mesh.vertices)
        under = terrain.at(v[:, :2])
        if m.class_id == GROUND:
            assert np.allclose(v[:, 2], under, atol=1e-6)  # the streets follow the hills
    for seed in city.seeds.values():
        assert np.isclose(seed.world[2], terrain.at(np.array(seed.world[:2]))[0])
    probe = GroundProbe(city, meshes)
    rises = []
    for spec in city.trajectories:
        for jitter in (JitterConfig(), JitterConfig(height_m=(1.5, 150.0))):
            poses = trajectory_poses(city, spec, probe, 0, jitter)
            ground = terrain.at(poses[:, :2, 3])
            above = poses[:, 2, 3] - ground
            assert np.all(above > 1.4)  # no camera below (or in) the ground
            assert np.allclose(above, above[0], atol=0.01)  # its height above the slope, to 1 cm
        rises.append(np.ptp(ground))
    assert max(rises) > 3.0  # the trajectories do climb
    with pytest.raises(FarsightError, match="terrain_m must be >= 0"):
        generate_city(ProceduralCityConfig(style="garden", size_m=600.0, terrain_m=-1.0), tmp_path / "bad")


def test_terrain_draws_do_not_change_a_flat_city():
    # the terrain's seed stream is a third child: the layout's and textures' stay the first two
    a, b = np.random.SeedSequence(7).spawn(2), np.random.SeedSequence(7).spawn(3)[:2]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(np.random.default_rng(x).random(4), np.random.default_rng(y).random(4))


def test_drape_stands_each_object_on_the_lowest_ground_under_it():
    from farsight_data.render.procedural import MeshBuilder, Terrain

    cuts = np.array([-50.0, 0.0, 50.0])
    slope = Terrain(cuts, np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0], [10.0, 10.0, 10.0]]))  # +0.1 per m in x
    assert np.allclose(slope.at(np.array([[-50, 7], [25, -3], [50, 50]])), [0.0, 7.5, 10.0])
    b = MeshBuilder()
    b.add_quads(
        "ground_road",
        np.array([[[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]]], float),
        np.zeros((1, 4, 2)),
    )
    b.add_prism(
        "object_metal", "object_metal", np.array([[10.0, 0], [20, 0], [20, 10], [10, 10]]), 0.0, 6.0, (1, 1)
    )
    b.drape(slope)
    ground = b._parts["ground_road"][0][0]
    assert np.allclose(ground[:, 2], [0.0, 10.0, 10.0, 0.0])
    walls, roof = (v for v, _, _ in b._parts["object_metal"])
    bottom = walls[np.isclose(walls[:, 2], walls[:, 2].min())]
    # the whole prism rose by the ground at its downhill edge (x = 10: 6 m): no corner floats
    assert np.isclose(walls[:, 2].min(), 6.0) and np.isclose(roof[:, 2].max(), 12.0)
    assert np.all(bottom[:, 2] <= slope.at(bottom[:, :2]) + 1e-9)
