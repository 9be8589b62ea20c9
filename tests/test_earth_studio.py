"""build-city --earth-studio: an Earth Studio camera export fixes the cameras exactly.

The test films a procedural city along an orbit, writes the export Earth Studio would have written
for those frames (global and local variants) and builds the city from the frames and the export:
every camera must come back where it was filmed from.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from farsight_data.city import load_city
from farsight_data.cli import main
from farsight_data.errors import FarsightError
from farsight_data.geo.geodesy import GeoPoint, enu_rotation
from farsight_data.reconstruct import earth_studio
from farsight_data.reconstruct.earth_studio import degrees_from_rotation, load_export, rotation_from_degrees
from farsight_data.render.camera import Intrinsics, PosedCamera
from farsight_data.render.trajectory import orbit_poses

ORIGIN = GeoPoint(47.3769, 8.5417, 408.0)
N_FRAMES = 12
FOV_DEG = 2 * math.degrees(math.atan(240 / 420))  # the renderer's fy = 420 at 480 rows


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result.exit_code, [line for line in result.output.splitlines() if line.strip()]


def cameras(poses_enu: np.ndarray) -> list[PosedCamera]:
    """The renderer's cameras (fy 420 at 480 rows: FOV_DEG) at `poses_enu`."""
    return [PosedCamera.from_cam_to_world(Intrinsics(), p) for p in poses_enu]


def write_export(path: Path, poses_enu: np.ndarray, local: bool, tracks: dict[str, np.ndarray]) -> Path:
    """The export Earth Studio would have written for cameras at `poses_enu` (ENU at ORIGIN)."""
    return earth_studio.write_export(path, cameras(poses_enu), ORIGIN, local=local, track_points=tracks)


@pytest.fixture(scope="module")
def filmed(tiny_city, tmp_path_factory):
    """(images dir, poses, true depth per pose)"""
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    root = tmp_path_factory.mktemp("earth-studio")
    poses = orbit_poses(N_FRAMES, radius_m=160.0, height_m=90.0, arc_deg=80.0)
    images = root / "images"
    images.mkdir()
    depths = []
    with CityRenderer(load_city(tiny_city), RenderConfig()) as r:
        for k, pose in enumerate(poses):
            frame = r.render(pose)
            Image.fromarray(frame.rgb).save(images / f"tour_{k:04d}.jpeg", quality=95)
            depths.append(frame.depth_m.copy())
    return root, images, poses, depths


def test_rotation_convention_nadir_and_heading():
    """Rx(x) Ry(y) Rz(z) on cameras whose directions are known by construction."""
    up, north, east = enu_rotation(ORIGIN)[2], enu_rotation(ORIGIN)[1], enu_rotation(ORIGIN)[0]
    # nadir (Earth Studio tilt 0), image top to the north: forward = down, right = east, down = south
    nadir = np.column_stack([east, -north, -up])
    r = rotation_from_degrees(*degrees_from_rotation(nadir))
    assert np.allclose(r @ [0, 0, 1], -up, atol=1e-12) and np.allclose(r @ [1, 0, 0], east, atol=1e-12)
    # level, heading 90 (east): forward = east, right = south, down = -up
    level_east = np.column_stack([-north, -up, east])
    r = rotation_from_degrees(*degrees_from_rotation(level_east))
    assert np.allclose(r @ [0, 0, 1], east, atol=1e-12) and np.allclose(r @ [0, 1, 0], -up, atol=1e-12)
    # the composition order: Rx(90) alone turns the forward axis (z) onto -y
    assert np.allclose(rotation_from_degrees(90, 0, 0) @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    assert np.allclose(rotation_from_degrees(0, 0, 90) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_full_vertical_field_of_view(tmp_path, filmed):
    _, _, poses, _ = filmed
    path = write_export(tmp_path / "e.json", poses, False, {})
    assert json.loads(path.read_text())["cameraFrames"][0]["fovVertical"] == pytest.approx(FOV_DEG, abs=1e-12)
    export = load_export(path)
    assert np.isclose(export.fy, 420.0) and (export.intrinsics().cx, export.intrinsics().cy) == (320.0, 240.0)
    back = export.cameras(ORIGIN)
    assert [c.intrinsics for c in back] == [Intrinsics()] * len(poses)
    np.testing.assert_allclose([c.cam_to_world for c in back], poses, atol=1e-6)


@pytest.mark.parametrize(
    "camera, message",
    [
        (Intrinsics(640, 480, 420.0, 400.0, 320.0, 240.0), "square pixels"),
        (Intrinsics(640, 480, 420.0, 420.0, 300.0, 240.0), "principal point at the centre"),
        (Intrinsics(320, 240, 210.0, 210.0, 160.0, 120.0), "640x480 like the first"),
    ],
)
def test_an_export_holds_only_cameras_earth_studio_has(tmp_path, camera, message):
    poses = orbit_poses(2, radius_m=160.0, height_m=90.0, arc_deg=20.0)
    mixed = [
        PosedCamera.from_cam_to_world(Intrinsics(), poses[0]),
        PosedCamera.from_cam_to_world(camera, poses[1]),
    ]
    with pytest.raises(FarsightError, match=message):
        earth_studio.write_export(tmp_path / "e.json", mixed, ORIGIN)
    assert not (tmp_path / "e.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("local", [False, True], ids=["global", "local"])
def test_cameras_come_back_exactly(filmed, tiny_city, tmp_path, local):
    from farsight_data.reconstruct.sfm import load_views
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    root, images, poses, depths = filmed
    tracks = {"plaza": np.array([0.0, 0.0, 0.0]), "tower": np.array([60.0, 40.0, 0.0])}
    export = write_export(tmp_path / "export.json", poses, local, tracks)
    out = tmp_path / "city"
    args = ["build-city", "--images", str(images), "--earth-studio", str(export), "--dense", "sparse"]
    if local:
        args += ["--origin", f"{ORIGIN.lat},{ORIGIN.lon},{ORIGIN.alt}"]
    else:  # seeds become checks: one at a camera centre (frame), with its lat/lon/alt
        from farsight_data.geo.geodesy import enu_to_geodetic

        text = 'city = "tour"\n'
        for k in (3, 8):
            lat, lon, alt = (float(v) for v in enu_to_geodetic(poses[k][:3, 3][None], ORIGIN)[0])
            text += f'[[seeds]]\nname = "cam{k}"\nlat = {lat!r}\nlon = {lon!r}\nalt = {alt!r}\n'
            text += f'frame = "tour_{k:04d}.jpeg"\n'
        seeds = tmp_path / "seeds.toml"
        seeds.write_text(text)
        args += ["--seeds", str(seeds)]
    code, lines = _run(args + ["--out", str(out)])
    assert code == 0, lines
    print("\n".join(lines))
    city = load_city(out)
    assert city.alignment["method"].startswith("earth-studio") and np.array_equal(
        city.model_to_world, np.eye(4)
    )
    assert set(city.seeds) == ({"plaza", "tower"} if local else {"plaza", "tower", "cam3", "cam8"})
    if not local:
        assert city.alignment["per_seed_residual_m"]["cam3"] < 0.01
    assert np.allclose(city.seeds["tower"].world, [60.0, 40.0, 0.0], atol=1e-6)
    views, rec = load_views(out / "sfm" / "sparse")
    assert len(views) == N_FRAMES and rec.num_points3D() > 500
    with CityRenderer(load_city(tiny_city), RenderConfig()) as r:
        for k, pose in enumerate(poses):
            view = views[f"tour_{k:04d}.jpeg"]
            assert np.linalg.norm(view.centre - pose[:3, 3]) < 0.01  # 1 cm
            registered = np.linalg.inv(np.vstack([view.world_to_cam, [0, 0, 0, 1]]))
            depth = r.render(registered).depth_m
            valid = depths[k] > 0
            assert np.array_equal(depth > 0, valid)
            assert np.max(np.abs(depth[valid] - depths[k][valid]) / depths[k][valid]) < 1e-3


def test_a_tour_that_zooms_keeps_each_frames_lens(filmed, tiny_city, tmp_path):
    """Earth Studio animates the field of view: frames 6-11 filmed at fy 560 (the first six at 420)
    come back from the export with their own lens, and fixed-pose triangulation holds each image at
    its own: the points reproject within a pixel and the model's depth is the true depth."""
    from farsight_data.reconstruct.sfm import SfmConfig, load_views, run_sfm_fixed_poses
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    _, images, poses, _ = filmed
    zoomed = Intrinsics(640, 480, 560.0, 560.0, 320.0, 240.0)
    lenses = [Intrinsics()] * 6 + [zoomed] * (N_FRAMES - 6)
    frames, depths = tmp_path / "frames", []
    frames.mkdir()
    for lens in (Intrinsics(), zoomed):
        with CityRenderer(load_city(tiny_city), RenderConfig(intrinsics=lens)) as r:
            for k in [k for k in range(N_FRAMES) if lenses[k] == lens]:
                frame = r.render(poses[k])
                Image.fromarray(frame.rgb).save(frames / f"tour_{k:04d}.jpeg", quality=95)
                depths.append((k, frame.depth_m.copy()))
    tour = [PosedCamera.from_cam_to_world(lens, p) for lens, p in zip(lenses, poses, strict=True)]
    export = load_export(earth_studio.write_export(tmp_path / "zoom.json", tour, ORIGIN))
    back = export.cameras(ORIGIN)
    assert [c.intrinsics.fy for c in back] == pytest.approx([lens.fy for lens in lenses], abs=1e-9)
    names = sorted(p.name for p in frames.iterdir())
    result = run_sfm_fixed_poses(
        frames, names, tmp_path / "sfm", "images", SfmConfig(), dict(zip(names, back, strict=True))
    )
    assert result.registered == N_FRAMES and result.mean_reprojection_error_px < 1.0, result
    views, rec = load_views(tmp_path / "sfm" / "sparse")
    assert rec.num_cameras() == N_FRAMES and rec.num_points3D() > 500
    for k, true_depth in depths:
        view = views[f"tour_{k:04d}.jpeg"]
        assert view.intrinsics.fy == pytest.approx(lenses[k].fy, abs=1e-9)
        # every point this image sees reprojects where it was found, at this image's own focal length
        image = rec.images[next(i for i, im in rec.images.items() if im.name == f"tour_{k:04d}.jpeg")]
        seen = [p for p in image.points2D if p.has_point3D()]
        pixels = np.array([p.xy for p in seen])
        world = np.array([rec.points3D[p.point3D_id].xyz for p in seen])
        cam = world @ view.world_to_cam[:, :3].T + view.world_to_cam[:, 3]
        projected = cam[:, :2] / cam[:, 2:] * view.intrinsics.fy + [320.0, 240.0]
        assert np.median(np.linalg.norm(projected - pixels, axis=1)) < 1.0, k
        rows, cols = (pixels[:, 1]).astype(int), (pixels[:, 0]).astype(int)
        truth = true_depth[rows, cols]
        ok = truth > 0
        assert np.median(np.abs(cam[ok, 2] - truth[ok]) / truth[ok]) < 0.01, k


def test_bad_exports(filmed, tmp_path):
    root, images, poses, _ = filmed
    base = ["build-city", "--images", str(images), "--dense", "sparse", "--out", str(tmp_path / "c")]
    local = write_export(tmp_path / "local.json", poses, True, {})
    code, lines = _run(base + ["--earth-studio", str(local)])
    assert code == 2 and "local export" in lines[-1] and "--origin" in lines[-1], lines
    short = write_export(tmp_path / "short.json", poses[:-3], False, {})
    code, lines = _run(base + ["--earth-studio", str(short)])
    assert code == 2 and f"{N_FRAMES} images" in lines[-1] and "numFrames = 8" in lines[-1], lines
    doc = json.loads(write_export(tmp_path / "rot.json", poses, False, {}).read_text())
    del doc["cameraFrames"][3]["rotation"]
    (tmp_path / "rot.json").write_text(json.dumps(doc))
    code, lines = _run(base + ["--earth-studio", str(tmp_path / "rot.json")])
    assert code == 2 and "cameraFrames[3]: no rotation" in lines[-1], lines
    doc["numFrames"] = 20
    (tmp_path / "rot.json").write_text(json.dumps(doc))
    code, lines = _run(base + ["--earth-studio", str(tmp_path / "rot.json")])
    assert code == 2 and "camera frames for numFrames = 20" in lines[-1], lines
    (tmp_path / "bad.json").write_text("{")
    code, lines = _run(base + ["--earth-studio", str(tmp_path / "bad.json")])
    assert code == 2 and "not valid JSON" in lines[-1], lines
    assert not (tmp_path / "c" / "city.json").exists()


@pytest.mark.slow
def test_video_frames_match_camera_frames_by_timestamp(filmed, tmp_path):
    """A 10 fps video of the export's frames (frameRate 10), decoded at 10 fps: each decoded frame
    is the camera frame of its timestamp."""
    from farsight_data.reconstruct.frames import encode_video
    from farsight_data.reconstruct.sfm import load_views

    root, images, poses, _ = filmed
    frames = [np.asarray(Image.open(images / f"tour_{k:04d}.jpeg")) for k in range(N_FRAMES)]
    video = encode_video(frames, tmp_path / "tour.mp4", 10)
    export = earth_studio.write_export(tmp_path / "export.json", cameras(poses), ORIGIN, frame_rate=10.0)
    out = tmp_path / "city"
    args = [
        "build-city",
        "--video",
        str(video),
        "--fps",
        "10",
        "--origin",
        f"{ORIGIN.lat},{ORIGIN.lon},{ORIGIN.alt}",
    ]
    args += ["--earth-studio", str(export)]  # a global export: --origin sets the city's ENU origin
    code, lines = _run(args + ["--dense", "sparse", "--out", str(out)])
    assert code == 0, lines
    views, _ = load_views(out / "sfm" / "sparse")
    assert len(views) == N_FRAMES
    for name, view in views.items():
        k = int(name.split("_")[-1].split(".")[0])  # frame_000003.jpg: decoded frame 3, at t = 0.3 s
        assert np.linalg.norm(view.centre - poses[k][:3, 3]) < 0.01, name
    few = earth_studio.write_export(tmp_path / "few.json", cameras(poses[:4]), ORIGIN, frame_rate=10.0)
    code, lines = _run(args[:-1] + [str(few), "--dense", "sparse", "--out", str(tmp_path / "c2")])
    assert code == 2 and "camera frames 0..3" in lines[-1], lines


def test_timestamps_pick_camera_frames(tmp_path, filmed):
    _, _, poses, _ = filmed
    export = load_export(
        earth_studio.write_export(tmp_path / "e.json", cameras(poses), ORIGIN, frame_rate=24.0)
    )
    names = [f"frame_{k:06d}.jpg" for k in range(4)]
    assert export.frame_for(names, [0.0, 0.125, 0.25, 0.4583], "video") == [0, 3, 6, 11]
    folder = [f"tour_{k:04d}.jpeg" for k in range(N_FRAMES)][::-1]  # listed in any order
    assert export.frame_for(folder, None, "folder") == list(range(N_FRAMES))[::-1]


@pytest.mark.slow
def test_seeds_on_a_smooth_path_align_by_the_image_axes(tmp_path):
    """Footage without an export: a 400 m fly-by 130 m up, 220 m from the centre of an 800 m city,
    gently curved, pitched down to keep the centre in view, horizon level, 24 frames; three seeds
    at camera centres along it are nearly collinear, so the roll about their line comes from the
    reconstruction's up. From the image x-axes: centres within 0.1% of the range (measured 0.043%,
    0.08 degrees; 0.025% with 48 frames); the cameras' mean down vector put them 0.85% off (2.3 m)
    and 24 degrees (48 frames)."""
    from farsight_data.geo.geodesy import enu_to_geodetic
    from farsight_data.reconstruct.sfm import load_views
    from farsight_data.render.camera import look_pose
    from farsight_data.render.procedural import ProceduralCityConfig, generate_city
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    truth = tmp_path / "garden"
    generate_city(ProceduralCityConfig(style="garden", size_m=800.0, seed=3, frames=4), truth)
    poses = []
    for x in np.linspace(-200.0, 200.0, 24):
        centre = np.array([x, -220.0 + 0.0004 * x * x, 130.0])
        yaw = math.atan2(-centre[1], -centre[0])
        poses.append(look_pose(centre, yaw, -math.atan2(120.0, np.hypot(centre[0], centre[1]))))
    images = tmp_path / "images"
    images.mkdir()
    with CityRenderer(load_city(truth), RenderConfig()) as r:
        for k, pose in enumerate(poses):
            Image.fromarray(r.render(pose).rgb).save(images / f"pass_{k:04d}.jpeg", quality=95)
    text = 'city = "pass"\n[origin]\n' + f"lat = {ORIGIN.lat}\nlon = {ORIGIN.lon}\nalt = {ORIGIN.alt}\n"
    for k in (1, 12, 22):
        lat, lon, alt = (float(v) for v in enu_to_geodetic(poses[k][:3, 3][None], ORIGIN)[0])
        text += f'[[seeds]]\nname = "c{k}"\nlat = {lat!r}\nlon = {lon!r}\nalt = {alt!r}\n'
        text += f'frame = "pass_{k:04d}.jpeg"\n'
    (tmp_path / "seeds.toml").write_text(text)
    out = tmp_path / "city"
    args = [
        "build-city",
        "--images",
        str(images),
        "--seeds",
        str(tmp_path / "seeds.toml"),
        "--focal-px",
        "420",
    ]
    code, lines = _run(args + ["--dense", "sparse", "--out", str(out)])
    assert code == 0, lines
    city = load_city(out)
    assert city.alignment["up_method"].startswith("image x-axes") and city.alignment["up_roll_deg"] < 0.5
    views, _ = load_views(out / "sfm" / "sparse")
    m2w = city.model_to_world
    rotation = m2w[:3, :3] / np.cbrt(np.linalg.det(m2w[:3, :3]))
    centre_err, angle_err = [], []
    for k, pose in enumerate(poses):
        view = views[f"pass_{k:04d}.jpeg"]
        centre_err.append(np.linalg.norm(m2w[:3, :3] @ view.centre + m2w[:3, 3] - pose[:3, 3]))
        r = rotation @ view.world_to_cam[:, :3].T
        angle_err.append(np.degrees(np.arccos(np.clip((np.trace(pose[:3, :3].T @ r) - 1) / 2, -1, 1))))
    range_m = float(np.median(np.linalg.norm(np.array(poses)[:, :3, 3], axis=1)))
    median = float(np.median(centre_err))
    print(f"centres {median:.3f} m ({median / range_m:.4%}), {np.median(angle_err):.3f} deg")
    assert np.median(centre_err) <= 0.001 * range_m and np.median(angle_err) < 0.5


@pytest.mark.slow
def test_a_recipe_city_from_earth_studio_footage(filmed, tmp_path, monkeypatch):
    """A recipe city of images and their (local) export, with build settings: built at the export's
    cameras, its source frames rendered as a dataset (issue 32's recipe source for real frames)."""
    from farsight_data.dataset.shards import DatasetReader
    from farsight_data.pipeline import run_recipe
    from farsight_data.reconstruct.sfm import load_views

    _, images, poses, _ = filmed
    monkeypatch.chdir(tmp_path)
    (tmp_path / "frames").symlink_to(images, target_is_directory=True)
    write_export(tmp_path / "tour.json", poses, True, {})
    (tmp_path / "es.toml").write_text(
        'name = "es"\nsplit = "random:0.5"\n[[cities]]\nname = "tour"\nimages = "frames"\n'
        f'earth_studio = "tour.json"\norigin = [{ORIGIN.lat}, {ORIGIN.lon}, {ORIGIN.alt}]\n'
        'source_frames = true\n[cities.build.dense]\nmethod = "sparse"\n'
        '[[models]]\nmodel = "cnn"\nmax_steps = 1\nwidth = 64\nheight = 48\n[eval]\nbaselines = ["median"]\n'
    )
    said = []
    run_recipe(Path("es.toml"), echo=said.append)
    work = tmp_path / "out" / "es"
    city = load_city(work / "cities" / "tour")
    assert city.alignment["method"].startswith("earth-studio (local export"), city.alignment["method"]
    views, _ = load_views(work / "cities" / "tour" / "sfm" / "sparse")
    assert len(views) == N_FRAMES
    for name, view in views.items():
        assert np.linalg.norm(view.centre - poses[int(name.split("_")[1].split(".")[0])][:3, 3]) < 0.01
    real = list(DatasetReader(work / "datasets" / "tour"))
    assert len(real) == N_FRAMES and all(s.meta["rgb_source"] == "frame" for s in real)
    assert (work / "reports" / "cnn" / "metrics.json").exists()
