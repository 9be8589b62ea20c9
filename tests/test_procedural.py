import hashlib
import json

import numpy as np
import pytest
import trimesh

from farsight_data.city import load_city
from farsight_data.errors import FarsightError
from farsight_data.fileio import machine_info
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
    assert ja["provenance"]["machine"] == machine_info()
    ja["provenance"].pop("versions"), jb["provenance"].pop("versions")
    assert ja == jb


def test_styles_differ_in_structure(tmp_path):
    stats = {}
    for style in STYLES:
        size = 2 * (STYLES[style].block_m + STYLES[style].street_m) + 100
        city = generate_city(ProceduralCityConfig(style=style, size_m=size, seed=1), tmp_path / style).city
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
    from farsight_data.render.procedural import StreetPlan, Terrain, _Layout
    from farsight_data.render.trajectory import GroundProbe, JitterConfig, trajectory_poses

    config = ProceduralCityConfig(style="garden", size_m=600.0, seed=2, frames=6, terrain_m=30.0)
    city = load_city(generate_city(config, tmp_path / "hills").city.directory)
    # the terrain the generator drew, from its own seed stream
    plan = StreetPlan.grid(STYLES["garden"], 600.0)
    cuts = _Layout(STYLES["garden"], 600.0, np.random.default_rng(0), plan).grid_lines()
    terrain = Terrain.hills(*cuts, 30.0, np.random.default_rng(np.random.SeedSequence(2).spawn(3)[2]))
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
    with pytest.raises(FarsightError, match=r"terrain_m must be a number in \[0, 1000\]"):
        generate_city(ProceduralCityConfig(style="garden", size_m=600.0, terrain_m=-1.0), tmp_path / "bad")


def _geometry_hash(glb) -> str:
    """sha256 over every geometry's name, vertices, faces, uv and texture pixels (not the PNG bytes)."""
    h = hashlib.sha256()
    for name, g in sorted(trimesh.load(glb, force="scene").geometry.items()):
        h.update(name.encode())
        for a in (g.vertices, g.faces, g.visual.uv, np.asarray(g.visual.material.baseColorTexture)):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_the_default_grid_city_is_the_one_drawn_before_terrain_and_varied_layouts(tmp_path):
    # the grid layout's draws come first in the seed's streams, so what later features added (the
    # terrain's and the varied plan's streams, two materials) leaves it unchanged; recorded from the
    # generator before those features existed. Change it only when the grid city is meant to change.
    generate_city(ProceduralCityConfig(style="oldtown", size_m=200, seed=7), tmp_path / "a")
    assert _geometry_hash(tmp_path / "a" / "mesh.glb") == (
        "2400968c2ada7bdb839d40e39adcc8909ad5eeaf0644bc04310c9838f267e6bd"
    )


def test_drape_stands_each_object_on_the_lowest_ground_under_it():
    from farsight_data.render.procedural import MeshBuilder, Terrain

    cuts = np.array([-50.0, 0.0, 50.0])
    slope = Terrain(
        cuts, cuts, np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0], [10.0, 10.0, 10.0]])
    )  # +0.1 per m in x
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


def _varied_plan(style: str, size_m: float, seed: int):
    """The plan generate_city draws for a varied city (its fourth seed stream)."""
    from farsight_data.render.procedural import StreetPlan

    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])
    return StreetPlan.varied(STYLES[style], size_m, rng)


def test_varied_plans_keep_the_seeds_on_streets_and_out_of_the_river():
    rivers = avenues = 0
    for style in STYLES:
        block = STYLES[style].block_m
        for seed in range(12):
            plan = _varied_plan(style, 2400.0, seed)
            seeds = plan.seeds(2400.0)
            for axis in (0, 1):
                c = plan.streets[axis]
                assert 0.0 in c and np.all(np.diff(c) >= 0.6 * block - 1e-9)  # irregular, never closer
                assert np.isclose(plan.widths[axis][c == 0.0], 1.7 * STYLES[style].street_m).all()
                for x, y in seeds.values():  # every seed stands on a crossing of two streets
                    assert (x, y)[axis] in c
            if plan.river is not None:
                rivers += 1
                axis, lo, hi = plan.river
                assert hi - lo > 0.3 * block
                for xy in seeds.values():
                    assert not lo - STYLES[style].sidewalk_m < xy[axis] < hi + STYLES[style].sidewalk_m
                reach = plan.widths[axis] / 2 + plan.sidewalk_m
                assert np.all((plan.streets[axis] + reach <= lo) | (plan.streets[axis] - reach >= hi))
            avenues += plan.avenue is not None
    assert 0.6 * 48 < rivers < 48 and 0.6 * 48 < avenues < 48  # drawn with probability 0.8 each


def test_varied_city_river_avenue_plazas_gable_roofs_and_corner_trajectories(tmp_path):
    # the first seed whose plan has a river and a diagonal avenue
    seed = next(s for s in range(40) if (p := _varied_plan("oldtown", 1200.0, s)).river and p.avenue)
    plan = _varied_plan("oldtown", 1200.0, seed)
    config = ProceduralCityConfig(style="oldtown", size_m=1200.0, seed=seed, frames=4, layout="varied")
    city = load_city(generate_city(config, tmp_path / "a").city.directory)
    generate_city(config, tmp_path / "b")
    assert (tmp_path / "a" / "mesh.glb").read_bytes() == (tmp_path / "b" / "mesh.glb").read_bytes()
    meshes = {m.name: m for m in load_city_meshes(city)}
    assert meshes["ground_water"].class_id == GROUND and meshes["building_roof_tiles"].class_id == BUILDING
    axis, lo, hi = plan.river
    water = np.asarray(meshes["ground_water"].mesh.vertices)
    assert np.all((water[:, axis] >= lo - 1e-6) & (water[:, axis] <= hi + 1e-6))
    assert np.ptp(water[:, 1 - axis]) > 1000  # across the whole city
    heading, width = plan.avenue
    normal = np.array([-np.sin(heading), np.cos(heading)])
    for m in meshes.values():
        if m.class_id != BUILDING:
            continue
        v = np.asarray(m.mesh.vertices)
        assert not np.any((v[:, axis] > lo) & (v[:, axis] < hi))  # nothing built in the river
        assert np.all(np.abs(v[:, :2] @ normal) > width / 2)  # nor on the avenue
    # gable roofs slope: their faces are neither flat nor vertical
    normals = meshes["building_roof_tiles"].mesh.face_normals
    assert np.all((np.abs(normals[:, 2]) > 0.5) & (np.abs(normals[:, 2]) < 0.95)) and np.all(
        normals[:, 2] > 0
    )
    arms = {"west", "east", "south", "north"}
    assert len(city.trajectories) == 4
    for t in city.trajectories:
        assert t.via == ("center",) and t.start in arms and t.end in arms - {t.start}
    seeds = plan.seeds(1200.0)
    assert {n: s.world[:2] for n, s in city.seeds.items()} == {n: tuple(xy) for n, xy in seeds.items()}


def test_varied_towers_stop_at_300_m(tmp_path):
    city = generate_city(
        ProceduralCityConfig(style="highrise", size_m=1200.0, seed=3, layout="varied"), tmp_path / "h"
    ).city
    top = max(m.mesh.vertices[:, 2].max() for m in load_city_meshes(city) if m.class_id == BUILDING)
    assert 150.0 < top <= 300.0 + 1e-6
    with pytest.raises(FarsightError, match="unknown layout"):
        ProceduralCityConfig(layout="radial")


def test_varied_cities_give_every_trajectory_an_open_view(tmp_path):
    """Along every trajectory of a varied city filmed as the demo films it (climbing cameras), some
    frame sees 500-1000 m of city on at least 1% of its pixels. Measured on the four 2400 m demo
    cities (seed 0): 1.5-10% per trajectory varied, against 0.2-11% for the grid (whose canyons
    leave garden and highrise trajectories under 1%). Oldtown, the densest, is tested here."""
    from farsight_data.dataset.shards import DatasetReader
    from farsight_data.render.camera import Intrinsics
    from farsight_data.render.render_trajectory import Execution, RenderTrajectoryConfig, render_trajectories
    from farsight_data.render.renderer import RenderConfig
    from farsight_data.render.trajectory import JitterConfig

    config = ProceduralCityConfig(style="oldtown", size_m=2400.0, seed=0, frames=10, layout="varied")
    generate_city(config, tmp_path / "city")
    render = RenderTrajectoryConfig(
        render=RenderConfig(Intrinsics(160, 120, 105.0, 105.0, 80.0, 60.0)),
        jitter=JitterConfig(yaw_deg=5.0, pitch_deg=4.0, height_m=(1.5, 150.0), climb=True),
    )
    render_trajectories(tmp_path / "city", tmp_path / "ds", None, render, execution=Execution(workers=1))
    best: dict[str, float] = {}
    for sample in DatasetReader(tmp_path / "ds"):
        far = float(((sample.depth_m >= 500) & (sample.depth_m <= 1000)).mean())
        name = sample.key.rsplit("-", 1)[0]
        best[name] = max(best.get(name, 0.0), far)
    assert len(best) == 4 and min(best.values()) >= 0.01, best
