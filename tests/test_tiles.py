"""build-city --tiles: OGC 3D Tiles in, a metric ENU city out.

The round trip writes a procedural city as a tileset with every trap of the format in it (ECEF,
RTC_CENTER inline and as float32 at a byteOffset, y-up glb, glTF node matrices, Draco, a scaling
tile transform, an external tileset, two REPLACE levels, a b3dm padded after its glb, a 1.1 glb with
CESIUM_RTC) and checks that the depth rendered from the loaded city equals the original's.
`test_each_trap_undone_in_the_writer_breaks_the_round_trip` writes the tileset wrong in one way
at a time and checks that the comparison then fails: the round trip really tests each trap.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from farsight_data.city import load_city
from farsight_data.cli import main
from farsight_data.errors import FarsightError
from farsight_data.geo.geodesy import ecef_to_enu, enu_to_ecef
from farsight_data.reconstruct.tiles_writer import ORIGIN, TRAPS, write_tileset

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "3d-tiles-samples"
ROUND_TRIP_SHARE = 0.9999  # of pixels within 1e-5 relative: a pixel on a triangle edge may flip


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result.exit_code, [line for line in result.output.splitlines() if line.strip()]


def _failed(code, lines, *needles):
    assert code == 2, lines
    assert lines and lines[-1].startswith("error: "), lines
    for n in needles:
        assert n in lines[-1], (n, lines[-1])


# ----------------------------------------------------------------------------- the checks


@pytest.fixture(scope="module")
def truth(tiny_city):
    """(poses, depth per pose) of the tiny city: its first trajectory and an oblique view over it."""
    from farsight_data.render.camera import look_pose
    from farsight_data.render.renderer import CityRenderer, RenderConfig, load_city_meshes
    from farsight_data.render.trajectory import GroundProbe, trajectory_poses

    city = load_city(tiny_city)
    poses = list(trajectory_poses(city, city.trajectories[0], GroundProbe(city, load_city_meshes(city)), 0))
    poses.append(look_pose(np.array([-150.0, -150.0, 120.0]), np.radians(45.0), -np.arctan2(120.0, 212.0)))
    with CityRenderer(city, RenderConfig()) as r:
        depths = [r.render(p).depth_m.copy() for p in poses]
    return poses, depths


def _agreement(city_dir: Path, truth) -> float:
    """Share of pixels (with a surface in either) whose depth agrees to 1e-5 relative."""
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    poses, depths = truth
    city = load_city(city_dir)
    good = total = 0
    with CityRenderer(city, RenderConfig()) as r:
        for pose, expected in zip(poses, depths, strict=True):
            got = r.render(pose).depth_m
            either = (got > 0) | (expected > 0)
            ok = np.abs(got - expected) <= 1e-5 * np.maximum(expected, 1e-6)
            good += int((ok & either).sum())
            total += int(either.sum())
    return good / total


def _build(tileset: Path, out: Path, *extra):
    args = ["build-city", "--tiles", str(tileset), "--center", f"{ORIGIN.lat},{ORIGIN.lon},{ORIGIN.alt}"]
    return _run(args + ["--radius-m", "600", "--out", str(out), *extra])


def test_round_trip_depth_equals_the_original_city(tiny_city, truth, tmp_path):
    tileset = write_tileset(tiny_city, tmp_path / "tiles")
    code, lines = _build(tileset, tmp_path / "city")
    assert code == 0, lines
    print("\n".join(lines))
    share = _agreement(tmp_path / "city", truth)
    print(f"round trip: {share:.6f} of pixels within 1e-5 relative")
    assert share >= ROUND_TRIP_SHARE
    city = load_city(tmp_path / "city")
    assert np.array_equal(city.model_to_world, np.eye(4)) and city.alignment["method"] == "3d-tiles"
    assert city.provenance["tileset"]["copyright"] == ["test city (c) nobody"]
    assert city.provenance["tileset"]["contents"] == 4  # the four quadrants, not the coarse root
    assert city.geo_origin == {"lat": ORIGIN.lat, "lon": ORIGIN.lon, "alt": ORIGIN.alt}
    assert len(city.seeds) == 2 and len(city.trajectories) == 1
    out = tmp_path / "ds"
    code, lines = _run(["render-trajectory", "--city", str(tmp_path / "city"), "--all", "--out", str(out)])
    assert code == 0, lines


@pytest.mark.parametrize("undo", TRAPS)
def test_each_trap_undone_in_the_writer_breaks_the_round_trip(tiny_city, truth, tmp_path, undo):
    tileset = write_tileset(tiny_city, tmp_path / "tiles", undo=undo)
    code, lines = _build(tileset, tmp_path / "city")
    if code == 2:  # content thrown far away (off the Earth, outside the radius) or a non-affine matrix
        print(f"{undo} undone: {lines[-1]}")
        reasons = ("not on the Earth's surface", "no tile content within", "transform is not affine")
        assert any(r in lines[-1] for r in reasons), lines
        return
    assert code == 0, lines
    share = _agreement(tmp_path / "city", truth)
    print(f"{undo} undone: {share:.4f}")
    assert share < ROUND_TRIP_SHARE  # the round trip's own check fails


def test_draco_without_dracopy_is_a_clear_error(tiny_city, tmp_path, monkeypatch):
    import sys

    tileset = write_tileset(tiny_city, tmp_path / "tiles")
    monkeypatch.setitem(sys.modules, "DracoPy", None)
    code, lines = _build(tileset, tmp_path / "city")
    _failed(code, lines, "q1.b3dm", "need DracoPy")
    assert not (tmp_path / "city" / "city.json").exists()


def test_shared_samples_load_and_the_building_fills_its_box(tmp_path):
    from farsight_data.reconstruct.tiles import TilesConfig, load_tiles

    path = SAMPLES / "TilesetWithRequestVolume" / "tileset.json"
    doc = json.loads(path.read_text())
    building = next(c for c in doc["root"]["children"] if c.get("content", {}).get("uri") == "building.b3dm")
    t = np.asarray(building["transform"], dtype=np.float64).reshape(4, 4).T
    box = np.asarray(building["boundingVolume"]["box"], dtype=np.float64)
    # the box in ECEF metres: centre and half-axes through the (scaling) tile transform
    centre_ecef = t[:3, :3] @ box[:3] + t[:3, 3]
    half_axes = (t[:3, :3] @ box[3:].reshape(3, 3).T).T
    from farsight_data.geo.geodesy import ecef_to_geodetic

    lat, lon, _ = ecef_to_geodetic(centre_ecef[None])[0]
    loaded = load_tiles(path, TilesConfig(center=(lat, lon), radius_m=300.0), progress=False)
    assert loaded.plan.skipped_point_clouds == 1 and loaded.plan.tilesets == 2
    names = [n for n, _ in loaded.meshes]
    assert any(n.startswith("city/ll.b3dm") for n in names)
    vertices = np.concatenate([m.vertices for n, m in loaded.meshes if n.startswith("building.b3dm")])
    ecef = enu_to_ecef(vertices, loaded.origin) - centre_ecef
    for axis in half_axes:
        length = np.linalg.norm(axis)
        extent = ecef @ (axis / length)
        assert np.isclose(extent.max(), length, rtol=0.02) and np.isclose(-extent.min(), length, rtol=0.02)
    assert 60 < 2 * np.linalg.norm(half_axes, axis=1).max() < 70  # metres: the transform scales by 5


def test_discrete_lod_stops_at_the_finest_level_present(tmp_path):
    from farsight_data.geo.geodesy import ecef_to_geodetic
    from farsight_data.reconstruct.tiles import TilesConfig, load_tiles

    path = SAMPLES / "TilesetWithDiscreteLOD" / "tileset.json"
    t = np.asarray(json.loads(path.read_text())["root"]["transform"], dtype=np.float64).reshape(4, 4).T
    lat, lon, _ = ecef_to_geodetic(t[:3, 3][None])[0]
    loaded = load_tiles(path, TilesConfig(center=(lat, lon), radius_m=2000.0), progress=False)
    assert [c.path.name for c in loaded.plan.contents] == ["dragon_medium.b3dm"]
    assert any("finer level is missing" in w for w in loaded.plan.warnings)
    coarse = load_tiles(
        path, TilesConfig(center=(lat, lon), radius_m=2000.0, max_error_m=5.0), progress=False
    )
    assert [c.path.name for c in coarse.plan.contents] == ["dragon_low.b3dm"]


def _sample_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "rv"
    shutil.copytree(SAMPLES / "TilesetWithRequestVolume", dst)
    return dst


def _building_center() -> str:
    from farsight_data.geo.geodesy import ecef_to_geodetic

    doc = json.loads((SAMPLES / "TilesetWithRequestVolume" / "tileset.json").read_text())
    building = next(c for c in doc["root"]["children"] if c.get("content", {}).get("uri") == "building.b3dm")
    t = np.asarray(building["transform"], dtype=np.float64).reshape(4, 4).T
    lat, lon, _ = ecef_to_geodetic(t[:3, 3][None])[0]
    return f"{lat},{lon}"


def _build_sample(ts: Path, out: Path, center: str | None = None, *extra):
    return _run(
        ["build-city", "--tiles", str(ts), "--center", center or _building_center(), "--radius-m", "300"]
        + ["--out", str(out), *extra]
    )


@pytest.mark.parametrize(
    "mutate, needles",
    [
        (lambda d: (d / "tileset.json").write_text("{not json"), ["tileset.json", "not valid JSON"]),
        (lambda d: (d / "tileset.json").write_text('{"asset": {}}'), ["tileset.json", "no root"]),
        (lambda d: (d / "building.b3dm").write_bytes(b"xxxx" * 10), ["building.b3dm", "not a b3dm"]),
        (
            lambda d: (d / "building.b3dm").write_bytes((d / "building.b3dm").read_bytes()[:200]),
            ["building.b3dm", "truncated"],
        ),
        (lambda d: (d / "city" / "ll.b3dm").unlink(), ["ll.b3dm", "is missing"]),
        (lambda d: _point_back_at_the_parent(d), ["cycle"]),
        (lambda d: _retarget(d, "building.b3dm", "../outside.b3dm"), ["outside its folder"]),
        (lambda d: _retarget(d, "building.b3dm", "/etc/passwd"), ["outside its folder"]),
        (lambda d: _retarget(d, "building.b3dm", "https://example.com/b.b3dm"), ["is a URL"]),
    ],
)
def test_bad_tilesets(tmp_path, mutate, needles):
    ts = _sample_copy(tmp_path)
    mutate(ts)
    out = tmp_path / "city"
    code, lines = _build_sample(ts / "tileset.json", out)
    _failed(code, lines, *needles)
    assert not (out / "city.json").exists()


def _retarget(d: Path, old: str, new: str) -> None:
    path = d / "tileset.json"
    path.write_text(path.read_text().replace(f'"{old}"', f'"{new}"'))


def _point_back_at_the_parent(d: Path) -> None:
    """city/tileset.json's first tile names the parent tileset as its content: a cycle."""
    path = d / "city" / "tileset.json"
    doc = json.loads(path.read_text())
    doc["root"]["children"][0]["content"] = {"uri": "ll.json"}
    path.write_text(json.dumps(doc))
    (d / "city" / "ll.json").write_text(
        (d / "tileset.json").read_text().replace('"city/tileset.json"', '"tileset.json"')
    )


def test_centre_outside_the_tileset(tmp_path):
    code, lines = _build_sample(
        SAMPLES / "TilesetWithRequestVolume" / "tileset.json", tmp_path / "c", "10.0,10.0"
    )
    _failed(code, lines, "no tile content within 300 m")


def test_a_non_ecef_tileset_needs_crs(tmp_path):
    """A tileset in Web Mercator (EPSG:3857): coordinates as large as ECEF's, but not on the ellipsoid."""
    import trimesh

    from farsight_data.reconstruct.tiles import Y_UP_TO_Z_UP

    ts = tmp_path / "merc"
    ts.mkdir()
    from pyproj import Transformer

    x, y = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True).transform(ORIGIN.lon, ORIGIN.lat)
    box = trimesh.creation.box((400.0, 400.0, 20.0))
    box.apply_transform(np.linalg.inv(Y_UP_TO_Z_UP))
    (ts / "b.glb").write_bytes(trimesh.Scene([box]).export(file_type="glb"))
    t = np.eye(4)
    t[:3, 3] = [x, y, 420.0]
    root = {
        "transform": list(t.T.ravel()),
        "boundingVolume": {"box": [0, 0, 0, 200, 0, 0, 0, 200, 0, 0, 0, 10]},
        "geometricError": 0,
        "content": {"uri": "b.glb"},
    }
    (ts / "tileset.json").write_text(json.dumps({"asset": {"version": "1.1"}, "root": root}))
    center = f"{ORIGIN.lat},{ORIGIN.lon}"
    code, lines = _run(
        [
            "build-city",
            "--tiles",
            str(ts / "tileset.json"),
            "--center",
            center,
            "--radius-m",
            "200",
            "--out",
            str(tmp_path / "c"),
        ]
    )
    _failed(code, lines, "not on the Earth's surface", "--crs")
    code, lines = _run(
        ["build-city", "--tiles", str(ts / "tileset.json"), "--center", center, "--radius-m", "200"]
        + ["--crs", "EPSG:3857", "--out", str(tmp_path / "c")]
    )
    assert code == 0, lines
    city = load_city(tmp_path / "c")
    import trimesh as tm

    mesh = tm.load(city.mesh_path, force="mesh", process=False)
    # Web Mercator stretches by 1/cos(lat) (1.48 at 47.4 degrees): the 400 m box is 271 m on the ground
    extent = np.ptp(mesh.vertices, axis=0)
    assert np.allclose(extent[:2], 400.0 * np.cos(np.radians(ORIGIN.lat)), rtol=0.01), extent
    assert np.isclose(extent[2], 20.0, rtol=0.01)


def test_tiles_and_frames_together_are_refused(tmp_path):
    code, lines = _run(
        ["build-city", "--tiles", "t.json", "--images", str(tmp_path), "--center", "1,1", "--radius-m", "5"]
        + ["--out", str(tmp_path / "c")]
    )
    _failed(code, lines, "--tiles")


def test_ecef_helpers_round_trip():
    enu = np.array([[0.0, 0.0, 0.0], [1000.0, -500.0, 30.0]])
    assert np.allclose(ecef_to_enu(enu_to_ecef(enu, ORIGIN), ORIGIN), enu, atol=1e-8)
    with pytest.raises(FarsightError):
        from farsight_data.reconstruct.tiles import TilesConfig

        TilesConfig(center=(100.0, 0.0), radius_m=10.0)


def _labels_agreement(city_a: Path, city_b: Path, poses) -> float:
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    labels = []
    for city in (city_a, city_b):  # one renderer at a time (EGL)
        with CityRenderer(load_city(city), RenderConfig()) as r:
            labels.append([r.render(p).semantics.copy() for p in poses])
    agree = sum(int((a == b).sum()) for a, b in zip(*labels, strict=True))
    return agree / sum(a.size for a in labels[0])


def test_classes_from_node_names_match_the_original_labels(tiny_city, truth, tmp_path):
    """The writer names each glTF node after the city geometry it came from (building_glass_0,
    ground_asphalt, ...): --classes-from node-name must give back the original labels, which the
    heuristic alone does not."""
    from farsight_data.reconstruct.tiles import class_of_value

    values = ("Street light", "oak tree", "Roof", "road", 2, "x")
    assert [class_of_value(v) for v in values] == [4, 3, 2, 1, 2, 255]
    tileset = write_tileset(tiny_city, tmp_path / "tiles")
    code, lines = _build(tileset, tmp_path / "named", "--classes-from", "node-name")
    assert code == 0, lines
    assert any(line.startswith("classes from 'node-name'") for line in lines), lines
    poses = truth[0][:3]
    named = _labels_agreement(tiny_city, tmp_path / "named", poses)
    code, lines = _build(tileset, tmp_path / "heuristic")
    assert code == 0, lines
    heuristic = _labels_agreement(tiny_city, tmp_path / "heuristic", poses)
    print(f"labels agree: node names {named:.4f}, heuristic {heuristic:.4f}")
    assert named > 0.999 and heuristic < named


def test_classes_from_a_batch_table_property():
    """The sample's city tiles have a batch table whose `id` runs 0, 1, 2, ... per building: ids 0-4
    read as class ids, the rest name no class (left to the heuristic)."""
    from farsight_data.reconstruct.tiles import TilesConfig, load_tiles

    path = SAMPLES / "TilesetWithRequestVolume" / "tileset.json"
    lat, lon = (float(v) for v in _building_center().split(","))
    loaded = load_tiles(
        path, TilesConfig(center=(lat, lon), radius_m=300.0, classes_from="id"), progress=False
    )
    start = 0
    checked = 0
    for name, mesh in loaded.meshes:
        classes = loaded.face_classes[start : start + len(mesh.faces)]
        start += len(mesh.faces)
        ids = mesh.vertex_attributes.get("_BATCHID")
        if name.startswith("city/") and ids is not None:
            face_ids = np.asarray(ids).reshape(-1)[mesh.faces[:, 0]].astype(int)
            assert np.array_equal(classes, np.where(face_ids < 5, face_ids, 255))
            checked += len(face_ids)
    assert checked > 0 and start == len(loaded.face_classes)


def _external_levels(d: Path, levels: int, width: int) -> None:
    """city/tileset.json's first tile names l0.json; each level's root has `width` children that
    all name the next level's file (no cycle: a DAG whose walk is width^levels tiles)."""
    city = d / "city" / "tileset.json"
    doc = json.loads(city.read_text())
    region = doc["root"]["boundingVolume"]
    doc["root"]["children"][0]["content"] = {"uri": "l0.json"}
    city.write_text(json.dumps(doc))
    for k in range(levels):
        child = {"boundingVolume": region, "geometricError": 1e6, "content": {"uri": f"l{k + 1}.json"}}
        if k == levels - 1:
            child["content"] = {"uri": "ll.b3dm"}
        level = {
            "asset": {"version": "1.0"},
            "geometricError": 1e6,
            "root": {
                "boundingVolume": region,
                "geometricError": 1e6,
                "refine": "ADD",
                "children": [child] * width,
            },
        }
        (d / "city" / f"l{k}.json").write_text(json.dumps(level))


def test_a_chain_of_external_tilesets_stops_at_the_depth_limit(tmp_path):
    """100 external tilesets in a chain (once: a RecursionError at 600): the depth counts through them."""
    ts = _sample_copy(tmp_path)
    _external_levels(ts, 100, 1)
    out = tmp_path / "city"
    code, lines = _build_sample(ts / "tileset.json", out)
    _failed(code, lines, "deeper than 64 (external tilesets included)")
    assert not (out / "city.json").exists()


def test_external_tilesets_that_share_files_are_walked_within_a_budget(tmp_path):
    """14 levels of 4 children naming each level's one file: 4^14 tiles from 15 files (once: a walk
    that never ended). The walk stops at the visit budget (200,000 by default; 5,000 here, so the
    test is quick), each shared file read once."""
    from farsight_data.errors import FarsightError
    from farsight_data.geo.geodesy import GeoPoint
    from farsight_data.reconstruct.tiles import TilesConfig, plan_tileset

    ts = _sample_copy(tmp_path)
    _external_levels(ts, 14, 4)
    lat, lon = (float(v) for v in _building_center().split(","))
    config = TilesConfig(center=(lat, lon), radius_m=300.0, max_tiles=5000)
    with pytest.raises(FarsightError, match="more than 5,000 tiles to visit"):
        plan_tileset(ts / "tileset.json", config, GeoPoint(lat, lon, 0.0), np.zeros((1, 3)))
    code, lines = _build_sample(ts / "tileset.json", tmp_path / "city", None, "--max-tiles", "5000")
    _failed(code, lines, "more than 5,000 tiles to visit")
    _external_levels(ts, 3, 4)  # 4^3 leaves: within the budget, every one of them kept
    plan = plan_tileset(ts / "tileset.json", config, GeoPoint(lat, lon, 0.0), np.zeros((1, 3)))
    assert sum(c.path.name == "ll.b3dm" for c in plan.contents) == 4**3
