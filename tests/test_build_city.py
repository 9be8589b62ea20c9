"""build-city: closed loop on our own rendered video, real photographs, an imported mesh, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import encode_video

from farsight_data.city import load_city
from farsight_data.cli import main
from farsight_data.geo.align import umeyama
from farsight_data.geo.geodesy import GeoPoint, enu_to_geodetic, geodetic_to_enu

LUND = Path(__file__).resolve().parents[2] / "shared" / "data" / "lund"
ORIGIN = GeoPoint(41.8781, -87.6298, 150.0)  # the highrise style's origin
FLY_FRAMES, FLY_FPS, FOCAL_PX = 40, 10, 420.0


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result.exit_code, [line for line in result.output.splitlines() if line.strip()]


def _seeds_toml(
    path: Path, seeds: dict[str, tuple[np.ndarray, str | None, bool]], trajectory: tuple[str, str]
):
    """seeds: name -> (ENU position, frame name or None for `model`, with_alt)."""
    lines = ['city = "loop"', "[origin]", f"lat = {ORIGIN.lat}", f"lon = {ORIGIN.lon}", f"alt = {ORIGIN.alt}"]
    for name, (enu, frame, with_alt) in seeds.items():
        lat, lon, alt = (float(v) for v in enu_to_geodetic(np.asarray(enu)[None], ORIGIN)[0])
        lines += ["[[seeds]]", f'name = "{name}"', f"lat = {lat!r}", f"lon = {lon!r}"]
        if with_alt:
            lines.append(f"alt = {alt!r}")
        lines.append(f'frame = "{frame}"' if frame else f"model = [{', '.join(repr(float(v)) for v in enu)}]")
    lines += ["[[trajectories]]", f'from = "{trajectory[0]}"', f'to = "{trajectory[1]}"', "frames = 3"]
    path.write_text("\n".join(lines) + "\n")
    return path


def world_camera_centres(city, out: Path) -> tuple[list[str], np.ndarray]:
    """Names and (N, 3) world-frame centres of the registered frames of a built city."""
    from farsight_data.reconstruct.sfm import load_views

    views, _ = load_views(out / "sfm" / "sparse")
    names = sorted(views)
    return names, np.array([(city.model_to_world @ np.append(views[n].centre, 1.0))[:3] for n in names])


@pytest.fixture(scope="module")
def fly_through(tiny_city, tmp_path_factory):
    """A street-level video along the west street of the tiny city, looking 26 degrees to the left."""
    from farsight_data.render.camera import look_pose
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    root = tmp_path_factory.mktemp("fly")
    poses = np.array([look_pose(np.array([x, 0.0, 1.7]), 0.45) for x in np.linspace(-100, -20, FLY_FRAMES)])
    with CityRenderer(load_city(tiny_city), RenderConfig()) as r:
        frames = [r.render(p).rgb for p in poses]
    video = encode_video(frames, root / "fly.mp4", FLY_FPS)
    picks = (0, 13, 26, 39)
    # the trajectory runs where the reconstruction has ground: no frame sees the road under the first
    seeds = _seeds_toml(
        root / "seeds.toml",
        {f"f{k}": (poses[k, :3, 3], f"frame_{k:06d}.jpg", True) for k in picks},
        ("f13", "f26"),
    )
    return root, video, seeds, poses


@pytest.mark.slow
def test_closed_loop_on_a_rendered_video(tiny_city, fly_through):
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    root, video, seeds, poses = fly_through
    out = root / "city"
    code, lines = _run(
        [
            "build-city",
            "--video",
            str(video),
            "--fps",
            str(FLY_FPS),
            "--focal-px",
            str(FOCAL_PX),
            "--dense",
            "sparse",
            "--seeds",
            str(seeds),
            "--out",
            str(out),
        ]
    )
    assert code == 0, lines
    city = load_city(out)
    assert city.reconstruction["registered"] == FLY_FRAMES
    assert city.provenance["config"]["sfm"]["reproducible"] is False  # the default: all cores
    # the sparse route, asked for: this test is about SfM and the alignment (forward footage's
    # dense route is tests/test_dense_motion.py and test_sweep.py)
    assert any(line.startswith("mesh: Poisson of the sparse points") for line in lines), lines
    assert city.shading == "lit"
    # the recovered metric frame: camera centres against the truth
    names, est = world_camera_centres(city, out)
    truth = poses[[int(n[6:12]) for n in names], :3, 3]
    scale_ratio = np.linalg.norm(est[-1] - est[0]) / np.linalg.norm(truth[-1] - truth[0])
    assert abs(scale_ratio - 1) < 0.02, scale_ratio  # target: scale within 2%
    assert city.alignment["residual_rms_m"] < 0.3  # seed residuals: under 0.3 m
    assert np.linalg.norm(est - truth, axis=1).max() < 0.5
    # rendering the built city works, and its depth agrees with the true city's on the same poses
    # where both have a surface: the CPU mesh (Poisson of sparse points) is coarse, so the stated
    # tolerance is a median relative difference under 0.10 on at least a quarter of the image
    code, lines = _run(["render-trajectory", "--city", str(out), "--all", "--out", str(root / "ds")])
    assert code == 0, lines
    keys = (12, 24, 36)
    with CityRenderer(load_city(tiny_city), RenderConfig()) as a:
        true_depth = [a.render(poses[k]).depth_m for k in keys]
    with CityRenderer(city, RenderConfig()) as b:
        built_depth = [b.render(poses[k]).depth_m for k in keys]
    for da, db in zip(true_depth, built_depth, strict=True):
        both = (da > 0) & (db > 0)
        rel = np.abs(db[both] - da[both]) / da[both]
        print(f"coverage {both.mean():.2f}, median relative depth difference {np.median(rel):.3f}")
        assert both.mean() > 0.25  # the sparse mesh has little road: mostly facades agree
        assert np.median(rel) < 0.10  # measured 0.009-0.032
    # a rerun reuses the finished stages
    code, lines = _run(
        [
            "build-city",
            "--video",
            str(video),
            "--fps",
            str(FLY_FPS),
            "--focal-px",
            str(FOCAL_PX),
            "--dense",
            "sparse",
            "--seeds",
            str(seeds),
            "--out",
            str(out),
        ]
    )
    assert code == 0 and "frames: unchanged, reused" in lines and "sfm: unchanged, reused" in lines
    # the same footage with a mesh beside it, into the same folder: the mesh route keeps the footage
    # route's frames and SfM (their keys are the same) and clears the rest, and the seeds, located
    # in the same frames, place the mesh (in the footage's model frame) where the first city was
    mesh = shutil.copy(out / "mesh.glb", root / "footage_mesh.glb")
    code, lines = _run(
        [
            "build-city",
            "--video",
            str(video),
            "--fps",
            str(FLY_FPS),
            "--focal-px",
            str(FOCAL_PX),
            "--mesh",
            str(mesh),
            "--seeds",
            str(seeds),
            "--out",
            str(out),
        ]
    )
    assert code == 0, lines
    assert "frames: unchanged, reused" in lines and "sfm: unchanged, reused" in lines, lines
    assert not (out / "mesh_work").exists()  # the footage route's mesh stage was cleared
    with_mesh = load_city(out)
    assert with_mesh.provenance["route"] == "mesh"
    assert with_mesh.reconstruction["registered"] == FLY_FRAMES
    np.testing.assert_allclose(with_mesh.model_to_world, city.model_to_world, atol=1e-6)
    assert any(line.startswith("mesh: imported footage_mesh.glb") for line in lines), lines


@pytest.mark.slow
def test_the_same_video_builds_the_same_city(fly_through, tmp_path):
    # pycolmap numbered the images in the order their features finished and seeded its RANSAC and
    # mappers from the clock: two builds of one video differed. With --reproducible every byte of
    # the city is the same.
    root, video, seeds, _ = fly_through
    built = []
    for name in ("a", "b"):
        args = ["build-city", "--video", str(video), "--fps", str(FLY_FPS), "--focal-px", str(FOCAL_PX)]
        args += ["--reproducible", "--dense", "sparse"]
        code, lines = _run([*args, "--seeds", str(seeds), "--out", str(tmp_path / name)])
        assert code == 0, lines
        built.append(tmp_path / name)
    a, b = built
    frames = sorted(p.relative_to(a) for p in (a / "frames").rglob("*") if p.is_file())
    assert frames
    for rel in [
        *frames,
        "sfm/sparse/images.bin",
        "sfm/sparse/points3D.bin",
        "mesh_work/poisson.ply",
        "mesh.glb",
    ]:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    ja, jb = (json.loads((d / "city.json").read_text()) for d in built)
    assert ja["provenance"]["config"]["sfm"]["reproducible"] is True
    for j in (ja, jb):
        j["provenance"].pop("versions", None)
    assert json.dumps(ja, sort_keys=True).replace(str(a), "") == json.dumps(jb, sort_keys=True).replace(
        str(b), ""
    )


@pytest.mark.slow
@pytest.mark.skipif(not LUND.exists(), reason="../shared/data/lund is not beside this checkout")
def test_real_photographs_of_lund(tmp_path):
    from farsight_data.geo.gps import read_exif_gps

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "lund"
    code, lines = _run(
        [
            "build-city",
            "--images",
            str(LUND),
            "--dense",
            "sparse",
            "--seeds",
            str(root / "city_seeds" / "lund.toml"),
            "--out",
            str(out),
        ]
    )
    assert code == 0, lines
    city = load_city(out)
    assert city.reconstruction["registered"] >= 27 and city.reconstruction["total"] == 29
    # the scale agrees with the whole GPS track to within 10%
    names, est = world_camera_centres(city, out)
    origin = GeoPoint(**city.geo_origin)
    gps = np.array([[g.lat, g.lon, g.alt] for g in (read_exif_gps(LUND / n) for n in names)])
    track = geodetic_to_enu(gps[:, 0], gps[:, 1], gps[:, 2], origin)
    assert abs(umeyama(est[:, :2], track[:, :2]).scale - 1) < 0.10
    assert (out / "sfm" / "undistorted" / "sparse").exists()  # exported for external densification


def test_imported_mesh_in_arbitrary_units(tiny_city, tmp_path):
    import trimesh

    scene = trimesh.load(tiny_city / "mesh.glb", force="scene")
    mesh = trimesh.util.concatenate(list(scene.geometry.values()))
    t = trimesh.transformations.rotation_matrix(0.7, [1, 0.2, 0.1])
    t[:3, :3] *= 0.01  # 1 model unit = 100 m
    t[:3, 3] = [3.0, -2.0, 1.0]
    mesh.apply_transform(t)
    mesh.export(tmp_path / "units.glb")
    seeds = {
        n: ((t @ np.array([*xy, 0.0, 1.0]))[:3], None, False)
        for n, xy in {"center": (0, 0), "west": (-110, 0), "east": (110, 0), "north": (0, 110)}.items()
    }
    # seeds in model coordinates, with the lat/lon of their true ENU positions
    path = tmp_path / "seeds.toml"
    lines = [
        'city = "units"',
        "[origin]",
        f"lat = {ORIGIN.lat}",
        f"lon = {ORIGIN.lon}",
        f"alt = {ORIGIN.alt}",
    ]
    for n, (model, _, _) in seeds.items():
        enu = np.linalg.inv(t) @ np.append(model, 1.0)
        lat, lon, _ = (float(v) for v in enu_to_geodetic(enu[None, :3], ORIGIN)[0])
        lines += [
            "[[seeds]]",
            f'name = "{n}"',
            f"lat = {lat!r}",
            f"lon = {lon!r}",
            f"model = [{', '.join(repr(float(v)) for v in model)}]",
        ]
    lines += ["[[trajectories]]", 'from = "west"', 'to = "center"', "frames = 2"]
    path.write_text("\n".join(lines) + "\n")
    code, out = _run(
        [
            "build-city",
            "--mesh",
            str(tmp_path / "units.glb"),
            "--seeds",
            str(path),
            "--out",
            str(tmp_path / "city"),
        ]
    )
    assert code == 0, out
    city = load_city(tmp_path / "city")
    # up comes from the mesh's ground plane (no cameras): exact to ~1e-6 rad, so the scale to 1e-5
    assert abs(city.scale_m_per_unit / 100.0 - 1) < 1e-5 and city.alignment["residual_rms_m"] < 0.01
    assert city.reconstruction is None and set(city.semantics["geometry_classes"]) <= {
        "ground",
        "building",
        "vegetation",
        "object",
    }
    code, out = _run(
        ["render-trajectory", "--city", str(tmp_path / "city"), "--all", "--out", str(tmp_path / "ds")]
    )
    assert code == 0, out


# -- bad input ------------------------------------------------------------------------------------


def _assert_failed(code, lines, *needles, out: Path | None = None):
    assert code == 2, lines
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for n in needles:
        assert n in lines[0], (n, lines[0])
    if out is not None:
        assert not (out / "city.json").exists()


@pytest.fixture()
def any_seeds(tmp_path):
    return _seeds_toml(
        tmp_path / "seeds.toml",
        {
            "a": (np.zeros(3), "frame_000000.jpg", True),
            "b": (np.array([10.0, 0, 0]), "frame_000001.jpg", True),
        },
        ("a", "b"),
    )


def test_missing_and_unreadable_video(tmp_path, any_seeds):
    out = tmp_path / "city"
    _assert_failed(
        *_run(
            [
                "build-city",
                "--video",
                str(tmp_path / "nope.mp4"),
                "--seeds",
                str(any_seeds),
                "--out",
                str(out),
            ]
        ),
        "does not exist",
        out=out,
    )
    (tmp_path / "bad.mp4").write_bytes(b"not a video at all" * 100)
    _assert_failed(
        *_run(
            ["build-city", "--video", str(tmp_path / "bad.mp4"), "--seeds", str(any_seeds), "--out", str(out)]
        ),
        "cannot be read",
        out=out,
    )
    assert not (out / "frames").exists()


def test_video_without_a_video_stream(tmp_path, any_seeds):
    import av

    path = tmp_path / "sound.wav"
    with av.open(str(path), "w") as c:
        s = c.add_stream("pcm_s16le", rate=8000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 800), np.int16), format="s16", layout="mono")
        frame.sample_rate = 8000
        for p in s.encode(frame):
            c.mux(p)
    _assert_failed(
        *_run(
            ["build-city", "--video", str(path), "--seeds", str(any_seeds), "--out", str(tmp_path / "city")]
        ),
        "no video stream",
        out=tmp_path / "city",
    )


def test_empty_and_mixed_image_folders(tmp_path, any_seeds):
    from PIL import Image

    (tmp_path / "empty").mkdir()
    _assert_failed(
        *_run(
            [
                "build-city",
                "--images",
                str(tmp_path / "empty"),
                "--seeds",
                str(any_seeds),
                "--out",
                str(tmp_path / "c1"),
            ]
        ),
        "has no .jpg",
        out=tmp_path / "c1",
    )
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    Image.new("RGB", (64, 48)).save(mixed / "a.jpg")
    Image.new("RGB", (80, 48)).save(mixed / "b.jpg")
    _assert_failed(
        *_run(
            ["build-city", "--images", str(mixed), "--seeds", str(any_seeds), "--out", str(tmp_path / "c2")]
        ),
        "mixes image sizes",
        out=tmp_path / "c2",
    )


def test_seeds_naming_frames_that_do_not_exist(tmp_path):
    from PIL import Image

    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        Image.new("RGB", (64, 48)).save(folder / f"{i}.jpg")
    seeds = _seeds_toml(
        tmp_path / "s.toml",
        {"a": (np.zeros(3), "0.jpg", True), "b": (np.ones(3), "frame_000099.jpg", True)},
        ("a", "b"),
    )
    _assert_failed(
        *_run(["build-city", "--images", str(folder), "--seeds", str(seeds), "--out", str(tmp_path / "c")]),
        "seed 'b'",
        "frame_000099.jpg",
        out=tmp_path / "c",
    )


def test_too_few_frames_register(tmp_path):
    """A video of noise: nothing matches, SfM cannot register it, the error says what to try."""
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(8)]
    video = encode_video(frames, tmp_path / "noise.mp4", 4)
    seeds = _seeds_toml(
        tmp_path / "s.toml",
        {"a": (np.zeros(3), "frame_000000.jpg", True), "b": (np.ones(3), "frame_000003.jpg", True)},
        ("a", "b"),
    )
    out = tmp_path / "c"
    code, lines = _run(
        ["build-city", "--video", str(video), "--fps", "4", "--seeds", str(seeds), "--out", str(out)]
    )
    _assert_failed(code, lines, "registered", "try", out=out)
    assert not (out / "sfm").exists()  # the partial stage is removed
    assert json.loads((out / "build.json").read_text())["complete"] is False


def test_mesh_that_does_not_load(tmp_path, any_seeds):
    (tmp_path / "m.obj").write_text("this is not an obj\n")
    seeds = _seeds_toml(
        tmp_path / "s.toml", {"a": (np.zeros(3), None, False), "b": (np.ones(3), None, False)}, ("a", "b")
    )
    _assert_failed(
        *_run(
            [
                "build-city",
                "--mesh",
                str(tmp_path / "m.obj"),
                "--seeds",
                str(seeds),
                "--out",
                str(tmp_path / "c"),
            ]
        ),
        "m.obj",
        out=tmp_path / "c",
    )
    shutil.rmtree(tmp_path / "c", ignore_errors=True)


def test_seeds_and_cameras_stand_on_the_same_ground(tmp_path):
    """A bridge deck (labelled ground) 8 m over a road: build-city places a lat/lon seed on the deck,
    where render-trajectory's ground probe stands its cameras (the topmost ground), not on the road
    under it (the lowest hit, which build-city took before)."""
    import trimesh
    from conftest import grid_quad

    from farsight_data.render.renderer import load_city_meshes
    from farsight_data.render.trajectory import GroundProbe

    road = grid_quad([-150, -150, 0], [300, 0, 0], [0, 300, 0])
    deck = grid_quad([-10, -150, 8], [20, 0, 0], [0, 300, 0], max_edge_m=5.0)
    block = trimesh.creation.box((30, 30, 20))
    block.apply_translation([80, 60, 10])
    scene = trimesh.Scene()
    for name, part in (("road", road), ("deck", deck), ("block", block)):
        scene.add_geometry(part, geom_name=name, node_name=name)
    scene.export(tmp_path / "bridge.glb")
    (tmp_path / "labels.json").write_text(json.dumps({"road": 1, "deck": 1, "block": 2}))
    lines = [
        'city = "bridge"',
        "[origin]",
        f"lat = {ORIGIN.lat}",
        f"lon = {ORIGIN.lon}",
        f"alt = {ORIGIN.alt}",
    ]
    for name, xyz in {"a": (-100.0, -100.0, 0.0), "b": (100.0, -100.0, 0.0), "c": (0.0, 50.0, None)}.items():
        lat, lon, _ = (float(v) for v in enu_to_geodetic(np.array([[xyz[0], xyz[1], 0.0]]), ORIGIN)[0])
        lines += ["[[seeds]]", f'name = "{name}"', f"lat = {lat!r}", f"lon = {lon!r}"]
        if xyz[2] is not None:
            lines.append(f"model = [{xyz[0]}, {xyz[1]}, {xyz[2]}]")
    lines += ["[[trajectories]]", 'from = "a"', 'to = "c"', "frames = 2"]
    (tmp_path / "seeds.toml").write_text("\n".join(lines) + "\n")
    out = tmp_path / "city"
    code, printed = _run(
        ["build-city", "--mesh", str(tmp_path / "bridge.glb"), "--seeds", str(tmp_path / "seeds.toml")]
        + ["--labels", str(tmp_path / "labels.json"), "--out", str(out)]
    )
    assert code == 0, printed
    city = load_city(out)
    seed = np.array(city.seeds["c"].world)
    probe = GroundProbe(city, load_city_meshes(city))
    assert np.isclose(seed[2], 8.0, atol=0.05), seed
    assert np.isclose(probe.heights(seed[None, :2])[0], seed[2], atol=1e-6)


def test_the_sfm_stage_is_keyed_by_the_frames_content(tmp_path):
    """New pixels under the old file names give the SfM stage a new key (it maps again); the same
    pixels give the same key (it is reused)."""
    from PIL import Image

    from farsight_data.fileio import content_key
    from farsight_data.reconstruct.build_city import BuildCityConfig, BuildSources
    from farsight_data.reconstruct.frames import list_image_folder
    from farsight_data.reconstruct.routes.footage import FootageRoute

    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)

    def key(seed_file):
        route = FootageRoute(BuildSources(seeds=seed_file, images=folder), BuildCityConfig())
        route._frames_dir = tmp_path / "out" / "frames"
        return content_key(route._sfm_identity(list_image_folder(folder, route._frames_dir)))

    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / f"{i}.jpg")
    seeds = tmp_path / "s.toml"
    first = key(seeds)
    assert key(seeds) == first
    Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / "1.jpg")
    assert key(seeds) != first
