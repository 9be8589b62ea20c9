"""Seed files: shipped files load and match their cities; every validation error names file, seed, field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from farsight_data.errors import FarsightError
from farsight_data.geo.geodesy import GeoPoint, enu_to_geodetic, geodesic_distance_m, geodetic_to_enu
from farsight_data.geo.gps import interpolate_gps, read_exif_gps, read_gps_csv
from farsight_data.geo.locate import locate_point, triangulate
from farsight_data.geo.seeds import load_seeds
from farsight_data.render.camera import PosedCamera
from farsight_data.render.procedural import STYLES, seeds_toml

ROOT = Path(__file__).resolve().parents[1]
LUND = ROOT.parent / "shared" / "data" / "lund"

GOOD = """
city = "t"
[[seeds]]
name = "a"
lat = 41.0
lon = -87.0
model = [0.0, 0.0, 0.0]
[[seeds]]
name = "b"
lat = 41.001
lon = -87.0
frame = "frame_000003.jpg"
[[trajectories]]
from = "a"
to = "b"
frames = 10
"""


def _write(tmp_path, text: str) -> Path:
    p = tmp_path / "city.toml"
    p.write_text(text)
    return p


def test_a_good_file_loads(tmp_path):
    s = load_seeds(_write(tmp_path, GOOD))
    assert s.city == "t" and list(s.seeds) == ["a", "b"]
    assert s.seeds["a"].location == "model" and s.seeds["b"].location == "frame"
    assert s.trajectories[0].frames == 10 and s.trajectories[0].height_m == 1.7
    assert s.trajectories[0].via == () and s.trajectories[0].name == "a-b"
    assert np.isclose(s.world("b")[1], 111.0, atol=0.5)  # 0.001 degree of latitude ~ 111 m north


def test_the_old_name_of_frames_still_loads_with_a_warning(tmp_path):
    with pytest.warns(FutureWarning, match="trajectory 0: steps is deprecated .* use frames"):
        s = load_seeds(_write(tmp_path, GOOD.replace("frames = 10", "steps = 10")))
    assert s.trajectories[0].frames == 10
    with pytest.raises(FarsightError, match="give frames only"):
        load_seeds(_write(tmp_path, GOOD.replace("frames = 10", "frames = 10\nsteps = 10")))


def test_a_city_json_of_the_last_release_keeps_its_frame_counts(tiny_city, tmp_path):
    import json
    import shutil

    from farsight_data.city import load_city

    city = tmp_path / "old"
    shutil.copytree(tiny_city, city)
    doc = json.loads((city / "city.json").read_text())
    for t in doc["trajectories"]:
        t["steps"] = t.pop("frames") + 1
    (city / "city.json").write_text(json.dumps(doc))
    assert [t.frames for t in load_city(city).trajectories] == [
        t.frames + 1 for t in load_city(tiny_city).trajectories
    ]


@pytest.mark.parametrize(
    "change, message",
    [
        (('name = "b"', 'name = "a"'), "seed 'a': field 'name' is not unique"),
        (("lat = 41.001", "lat = 91.0"), "seed 'b': field 'lat' must be a finite number in [-90, 90]"),
        (
            ("lon = -87.0\nmodel", "lon = -187.0\nmodel"),
            "seed 'a': field 'lon' must be a finite number in [-180, 180]",
        ),
        (
            ("model = [0.0, 0.0, 0.0]", 'model = [0.0, 0.0, 0.0]\nframe = "x.jpg"'),
            "seed 'a': fields model and frame",
        ),
        (
            ('frame = "frame_000003.jpg"', 'pixels = [{ frame = "f1.jpg", uv = [1.0, 2.0] }]'),
            "seed 'b': field 'pixels' needs at least two",
        ),
        (
            (
                'frame = "frame_000003.jpg"',
                'pixels = [{ frame = "f1.jpg", uv = [1.0, 2.0] }, { frame = "f1.jpg", uv = [3.0, 2.0] }]',
            ),
            "two different frames",
        ),
        (('to = "b"', 'to = "c"'), "trajectory 0: field 'to' names unknown seed 'c'"),
        (('to = "b"', 'to = "b"\nvia = ["c"]'), "trajectory 0: field 'via' must be a list of known seeds"),
        (('to = "b"', 'to = "b"\nvia = ["b"]'), "two consecutive seeds of the path are the same seed"),
        (("frames = 10", "frames = 0"), "trajectory 0: field 'frames' must be an integer in [1, 100000000]"),
        (("lat = 41.001\n", ""), "seed 'b': field 'lat' is missing"),
        (('name = "a"\nlat', 'name = "a"\nlatt = 1.0\nlat'), "seed 'a': unknown field(s) latt"),
        (("lat = 41.0\n", "lat = 'north'\n"), "seed 'a': field 'lat' must be a number"),
        (('city = "t"', 'city = "t"\ncolour = 1'), "file: unknown field(s) colour"),
    ],
)
def test_validation_errors_name_file_seed_and_field(tmp_path, change, message):
    old, new = change
    assert old in GOOD
    path = _write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(FarsightError) as info:
        load_seeds(path)
    assert str(path) in str(info.value) and message in str(info.value), str(info.value)


def test_one_seed_and_bad_toml(tmp_path):
    one = GOOD.split('[[seeds]]\nname = "b"')[0]
    with pytest.raises(FarsightError, match="at least two"):
        load_seeds(_write(tmp_path, one))
    with pytest.raises(FarsightError, match="not valid TOML"):
        load_seeds(_write(tmp_path, "city = "))
    with pytest.raises(FarsightError, match="does not exist"):
        load_seeds(tmp_path / "nope.toml")


@pytest.mark.parametrize("style", sorted(STYLES))
def test_shipped_procedural_seed_files_are_exact(style):
    path = ROOT / "city_seeds" / f"{style}.toml"
    assert path.read_text() == seeds_toml(style), f"regenerate {path} with seeds_toml({style!r})"
    seeds = load_seeds(path)
    for name, s in seeds.seeds.items():
        assert np.allclose(seeds.world(name), s.model, atol=1e-3)  # model frame = ENU, to 1 mm


def test_shipped_template_and_lund_files_load():
    template = load_seeds(ROOT / "city_seeds" / "template.toml")
    assert len(template.seeds) >= 2 and template.trajectories
    lund = load_seeds(ROOT / "city_seeds" / "lund.toml")
    assert len(lund.seeds) >= 3 and all(s.location == "frame" for s in lund.seeds.values())


@pytest.mark.skipif(not LUND.exists(), reason="shared/data/lund is not beside this checkout")
def test_lund_seeds_are_the_frames_exif_gps():
    lund = load_seeds(ROOT / "city_seeds" / "lund.toml")
    for s in lund.seeds.values():
        g = read_exif_gps(LUND / s.frame)
        assert abs(g.lat - s.lat) < 1e-8 and abs(g.lon - s.lon) < 1e-8 and g.alt == s.alt
    a, b = lund.seeds["f01"], lund.seeds["f27"]
    assert 120 < geodesic_distance_m(GeoPoint(a.lat, a.lon), GeoPoint(b.lat, b.lon)) < 220  # a ~180 m walk


def test_geodesy_round_trip_and_distances_a_few_km_apart():
    origin = GeoPoint(40.7608, -111.8910, 1290.0)
    rng = np.random.default_rng(0)
    enu = rng.uniform(-3000, 3000, (50, 3))
    geo = enu_to_geodetic(enu, origin)
    assert np.abs(geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], origin) - enu).max() < 1e-3
    pair = np.array([[-2000.0, -1500.0, 0.0], [2500.0, 1800.0, 0.0]])
    d_enu = np.hypot(4500.0, 3300.0)
    for alt in (0.0, 1290.0):
        flat = enu_to_geodetic(pair, GeoPoint(origin.lat, origin.lon, alt))
        d_geo = geodesic_distance_m(GeoPoint(*flat[0]), GeoPoint(*flat[1]))
        # on the ellipsoid the tangent plane and the geodesic agree over a few km; at altitude h the
        # local frame's distances are longer by h / R (2e-4 at Salt Lake City's 1290 m)
        assert abs(d_enu / d_geo - 1 - alt / 6.37e6) < 2e-6, (alt, d_enu / d_geo - 1)


def _view(centre, yaw):
    f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    r = np.array([np.cross(f, [0, 0, 1.0]), [0, 0, -1.0], f])
    return PosedCamera.from_K(
        np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), np.column_stack([r, -r @ centre]), 640, 480
    )


def test_triangulated_seed_and_frame_seed(tmp_path):
    point = np.array([20.0, 3.0, 0.0])
    views = {"a.jpg": _view(np.array([0.0, 0.0, 1.7]), 0.1), "b.jpg": _view(np.array([5.0, -2.0, 1.7]), 0.3)}
    uvs = [views[k].project(point) for k in views]
    x, err = triangulate(list(views.values()), uvs)
    assert np.allclose(x, point, atol=1e-8) and err < 1e-8
    (u0, v0), (u1, v1) = (uvs[0] + [0.3, 0.0]).tolist(), uvs[1].tolist()
    text = GOOD.replace(
        'frame = "frame_000003.jpg"',
        f'pixels = [{{ frame = "a.jpg", uv = [{u0!r}, {v0!r}] }}, '
        f'{{ frame = "b.jpg", uv = [{u1!r}, {v1!r}] }}]',
    )
    seeds = load_seeds(_write(tmp_path, text))
    located = locate_point(seeds.seeds["b"], views)
    assert located.method == "pixels" and np.linalg.norm(located.model - point) < 0.1
    assert 0.01 < located.reprojection_error_px < 0.3  # the 0.3 px offset shows in the report
    frame_seed = load_seeds(_write(tmp_path, GOOD)).seeds["b"]
    with pytest.raises(FarsightError, match="not registered"):
        locate_point(frame_seed, views)


def test_gps_csv(tmp_path):
    p = tmp_path / "gps.csv"
    p.write_text("time_s,lat,lon,alt\n2.0,41.001,-87.0,10\n0.0,41.0,-87.0,0\n")
    track = read_gps_csv(p)
    out = interpolate_gps(track, [0.5, 3.0])
    assert np.allclose(out[0], [41.00025, -87.0, 2.5]) and np.all(np.isnan(out[1]))
    p.write_text("t,lat\n1,2\n")
    with pytest.raises(FarsightError, match="time_s,lat,lon,alt"):
        read_gps_csv(p)


def test_check_seeds_command(tmp_path):
    from click.testing import CliRunner

    from farsight_data.cli import main

    ok = CliRunner().invoke(main, ["check-seeds", str(ROOT / "city_seeds" / "highrise.toml")])
    assert ok.exit_code == 0 and "west" in ok.output
    line = next(ln for ln in ok.output.splitlines() if "trajectory west-center" in ln)
    assert "100 frames at 1.7 m" in line
    # west and center are 770 m apart on the ground (ENU); the geodesic at 150 m altitude is 2e-5 shorter
    assert abs(float(line.split(",")[-1].split()[0]) - 770.0) < 0.1
    bad = _write(tmp_path, GOOD.replace("lat = 41.001", "lat = 95.0"))
    result = CliRunner().invoke(main, ["check-seeds", str(bad)])
    assert (
        result.exit_code == 2 and result.output.count("\n") == 1 and "seed 'b': field 'lat'" in result.output
    )
