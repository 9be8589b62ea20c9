"""Dense build-city on aerial footage the test films itself; source-frame and poses-file datasets.

The scene: a procedural garden city (800 m, buildings 10-40 m, some towers), filmed like a Google
Earth tour: an orbit 220 m from the centre at 130 m, sideways baseline, looking at the centre,
encoded as H.264. One frame gets a "moving object" pasted in (a magenta block that no other frame
sees). Thresholds are a little looser than make bench's targets; measured values in the comments.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import encode_video

from farsight_data.city import load_city
from farsight_data.cli import main
from farsight_data.geo.geodesy import GeoPoint, enu_to_geodetic
from farsight_data.reconstruct.quality import depth_agreement, source_frame_psnr
from farsight_data.render.trajectory import orbit_poses

ORIGIN = GeoPoint(47.6, -122.3, 50.0)
N_FRAMES, FPS = 20, 10
MOVING = 9  # the frame with the pasted object
BLOCK = (slice(300, 340), slice(200, 260))  # rows, cols of the pasted object
GROUND_SEEDS = {"east": (150.0, 20.0), "west": (-50.0, 20.0)}  # world x, y (m)


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result.exit_code, [line for line in result.output.splitlines() if line.strip()]


def seeds_file(path: Path, poses: np.ndarray, picks) -> Path:
    """Seeds at four camera centres (they fix the similarity) and two on the ground (lat/lon only,
    placed on the mesh), with a trajectory between those two that looks where the orbit looked."""
    lines = ['city = "aerial"', "[origin]", f"lat = {ORIGIN.lat}", f"lon = {ORIGIN.lon}"]
    lines.append(f"alt = {ORIGIN.alt}")
    for k in picks:
        lat, lon, alt = (float(v) for v in enu_to_geodetic(poses[k, :3, 3][None], ORIGIN)[0])
        lines += ["[[seeds]]", f'name = "f{k}"', f"lat = {lat!r}", f"lon = {lon!r}", f"alt = {alt!r}"]
        lines.append(f'frame = "frame_{k:06d}.jpg"')
    for name, xy in GROUND_SEEDS.items():
        lat, lon, _ = (float(v) for v in enu_to_geodetic(np.array([[*xy, 0.0]]), ORIGIN)[0])
        lines += ["[[seeds]]", f'name = "{name}"', f"lat = {lat!r}", f"lon = {lon!r}"]
    lines += ["[[trajectories]]", 'from = "east"', 'to = "west"', "frames = 6", "height_m = 60.0"]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def aerial(tmp_path_factory):
    """(root, true city, poses, true depth per frame, built city) of the filmed orbit."""
    from farsight_data.render.procedural import ProceduralCityConfig, generate_city
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    root = tmp_path_factory.mktemp("aerial")
    truth = root / "truth"
    generate_city(ProceduralCityConfig(style="garden", size_m=800.0, seed=3, frames=4), truth)
    poses = orbit_poses(N_FRAMES, radius_m=220.0, height_m=130.0, arc_deg=100.0)
    with CityRenderer(load_city(truth), RenderConfig()) as r:
        frames = [r.render(p) for p in poses]
    rgb = [f.rgb.copy() for f in frames]
    rgb[MOVING][BLOCK] = (230, 20, 200)
    video = encode_video(rgb, root / "orbit.mp4", FPS)
    seeds = seeds_file(root / "seeds.toml", poses, (0, 6, 13, 19))
    out = root / "city"
    args = ["build-city", "--video", str(video), "--fps", str(FPS), "--focal-px", "420"]
    args += ["--up", "cameras", "--seeds", str(seeds), "--out", str(out), "--workers", "2", "--reproducible"]
    code, lines = _run(args)
    assert code == 0, lines
    return root, truth, poses, [f.depth_m for f in frames], out, lines


@pytest.mark.slow
def test_dense_aerial_city_matches_the_truth_at_the_source_cameras(aerial):
    from farsight_data.render.renderer import CityRenderer, RenderConfig

    root, truth, poses, true_depths, out, lines = aerial
    assert any(line.startswith("dense: 20/20 views") for line in lines), lines
    city = load_city(out)
    assert city.shading == "unlit" and city.reconstruction["registered"] == N_FRAMES
    # COLMAP's dense layout, readable by other tools
    stereo = out / "sfm" / "undistorted" / "stereo"
    assert len(list((stereo / "depth_maps").glob("*.geometric.bin"))) == N_FRAMES
    assert len(list((stereo / "normal_maps").glob("*.geometric.bin"))) == N_FRAMES
    assert len((stereo / "fusion.cfg").read_text().split()) == N_FRAMES
    keys = [k for k in range(N_FRAMES) if k != MOVING]
    with CityRenderer(city, RenderConfig()) as r:
        built = {k: r.render(poses[k]) for k in keys}
    at_sources = depth_agreement([true_depths[k] for k in keys], [built[k].depth_m for k in keys])
    print("source cameras:", at_sources.line())
    assert at_sources.coverage.mean() >= 0.88  # bench target 0.90
    assert at_sources.median_rel <= 0.02
    assert at_sources.within5 >= 0.85  # bench target 0.90
    assert at_sources.spurious < 0.03  # surfaces where the truth is sky
    # and at render-trajectory's own poses between the ground seeds (60 m above the mesh under them)
    from farsight_data.render.renderer import load_city_meshes
    from farsight_data.render.trajectory import GroundProbe, trajectory_poses

    probe = GroundProbe(city, load_city_meshes(city))
    path = trajectory_poses(city, city.trajectories[0], probe, 0)
    with CityRenderer(load_city(truth), RenderConfig()) as r:
        true_path = [r.render(p).depth_m for p in path]
    with CityRenderer(city, RenderConfig()) as r:
        built_path = [r.render(p).depth_m for p in path]
    on_path = depth_agreement(true_path, built_path)
    print("trajectory:", on_path.line())
    assert on_path.coverage.mean() >= 0.85 and on_path.median_rel <= 0.02 and on_path.within5 >= 0.8
    # the texture: rendered unlit at a source camera (as registered) it looks like that frame
    psnr = source_frame_psnr(city, skip=(f"frame_{MOVING:06d}.jpg",))
    print(f"PSNR mean {np.mean(psnr):.2f} dB, min {np.min(psnr):.2f}")
    assert np.mean(psnr) >= 23.0  # bench target 24


def _colmap_read_array(path: Path) -> np.ndarray:
    """A depth or normal map read the way COLMAP's scripts/python/read_write_dense.py reads one:
    "W&H&C&", then the floats in Fortran order over (W, H, C), transposed to (H, W, C)."""
    width, height, channels, body = path.read_bytes().split(b"&", 3)
    shape = (int(width), int(height), int(channels))
    return np.frombuffer(body, np.float32).reshape(shape, order="F").transpose(1, 0, 2).squeeze()


@pytest.mark.slow
def test_built_city_files_open_in_colmap_readers_and_open3d(aerial):
    import open3d as o3d
    import pycolmap

    from farsight_data.reconstruct.colmap_io import read_map

    root, truth, poses, true_depths, out, lines = aerial
    sparse = pycolmap.Reconstruction(out / "sfm" / "sparse")
    assert sparse.num_reg_images() == N_FRAMES and sparse.num_points3D() > 1000
    undistorted = pycolmap.Reconstruction(out / "sfm" / "undistorted" / "sparse")
    assert undistorted.num_reg_images() == N_FRAMES
    stereo = out / "sfm" / "undistorted" / "stereo"
    for kind in ("depth_maps", "normal_maps"):
        for path in sorted((stereo / kind).glob("*.geometric.bin"))[:3]:
            ours, colmaps = read_map(path), _colmap_read_array(path)
            assert colmaps.shape == ours.shape and np.array_equal(colmaps, ours)
            assert np.isfinite(ours).all() and (ours != 0).any()
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.glb"), enable_post_processing=True)
    assert mesh.has_textures() and mesh.has_triangle_uvs() and len(mesh.triangles) > 10_000
    assert np.asarray(mesh.textures[0]).std() > 0


@pytest.mark.slow
def test_dense_depth_maps_resume_per_view_and_match_one_process(aerial):
    from farsight_data.executors import Execution
    from farsight_data.reconstruct.colmap_io import DEPTH_DIR, map_name
    from farsight_data.reconstruct.dense import DenseConfig, depth_maps

    root, truth, poses, true_depths, out, lines = aerial
    workspace = out / "sfm" / "undistorted"
    name = "frame_000004.jpg"
    target = workspace / DEPTH_DIR / map_name(name)
    by_two = {p.name: p.read_bytes() for p in (workspace / DEPTH_DIR).glob("*.bin")}
    target.unlink()
    # the reconstruction's up, as build-city handed it over (the sweep's ground family uses it)
    up = np.linalg.inv(load_city(out).model_to_world[:3, :3]) @ np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    maps = depth_maps(workspace, DenseConfig(), Execution(workers=1, progress=False), up=up)
    assert (maps.computed, maps.reused) == (1, N_FRAMES - 1)  # a rerun recomputes only the missing view
    # one process gives the bytes that two worker processes gave
    assert target.read_bytes() == by_two[target.name]
    # and so do Ray tasks (a local 2-CPU cluster)
    import ray  # in requirements-dev.lock

    others = [workspace / DEPTH_DIR / map_name(f"frame_{k:06d}.jpg") for k in (7, 15)]
    for path in others:
        path.unlink()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        maps = depth_maps(workspace, DenseConfig(), Execution(backend="ray", progress=False), up=up)
    finally:
        ray.shutdown()
    assert maps.computed == 2
    assert all(p.read_bytes() == by_two[p.name] for p in others)
    # build-city rerun: every stage reused
    seeds = root / "seeds.toml"
    code, again = _run(
        ["build-city", "--video", str(root / "orbit.mp4"), "--fps", str(FPS), "--focal-px", "420"]
        + ["--up", "cameras", "--seeds", str(seeds), "--out", str(out), "--reproducible"]
    )
    assert code == 0, again
    assert "mesh: unchanged, reused" in again and "sfm: unchanged, reused" in again


@pytest.mark.slow
def test_source_frames_dataset_is_the_real_frames_with_metric_depth(aerial, tmp_path):
    from PIL import Image

    from farsight_data.dataset.shards import DatasetReader

    root, truth, poses, true_depths, out, lines = aerial
    ds = tmp_path / "frames"
    code, lines = _run(["render-trajectory", "--city", str(out), "--source-frames", "--out", str(ds)])
    assert code == 0, lines
    samples = {s.meta["frame"]: s for s in DatasetReader(ds)}
    assert len(samples) == N_FRAMES  # one sample per registered frame
    for name, s in samples.items():
        with Image.open(out / "sfm" / "undistorted" / "images" / name) as im:
            assert np.array_equal(s.rgb, np.asarray(im.convert("RGB")))  # the frame itself
        assert s.meta["rgb_source"] == "frame"
        assert np.allclose(s.meta["K"], [[420.0, 0, 320.0], [0, 420.0, 240.0], [0, 0, 1]])
    moving = samples[f"frame_{MOVING:06d}.jpg"]
    masked = moving.depth_m[BLOCK] == 0
    print(
        f"pasted object: {masked.mean():.3f} of its pixels masked; "
        f"{moving.meta['photometric_masked_px']} px masked in the frame"
    )
    assert masked.mean() >= 0.9
    assert (moving.semantics[BLOCK] == 255).mean() >= 0.9
    # elsewhere the photo and the textured mesh agree: little is masked
    others = [s for n, s in samples.items() if n != f"frame_{MOVING:06d}.jpg"]
    fractions = [s.meta["photometric_masked_px"] / s.depth_m.size for s in others]
    assert max(fractions) < 0.05, fractions


@pytest.mark.slow
def test_a_recipe_scores_a_procedural_model_on_the_real_frames(aerial, tmp_path, monkeypatch):
    """Issue 32's question: a model trained on a procedural city, scored on the footage's own
    frames (real RGB, metric depth where the built city agrees with the photo, 0 elsewhere)."""
    from farsight_data.dataset.shards import DatasetReader
    from farsight_data.pipeline import run_recipe

    root, truth, poses, true_depths, out, lines = aerial
    (tmp_path / "footage").symlink_to(out, target_is_directory=True)
    (tmp_path / "real.toml").write_text(
        "\n".join(
            [
                'name = "real_frames"',
                'split = "city:aerial"',  # the built city's name (its seeds file's)
                "[[cities]]",
                'name = "train"',
                "[cities.procedural]",
                'style = "garden"',
                "size_m = 300.0",
                "seed = 1",
                "[[cities]]",
                'name = "footage"',
                'dir = "footage"',
                "source_frames = true",
                "[render]",
                "frames_per_trajectory = 3",
                "[[models]]",
                'model = "cnn"',
                "max_steps = 3",
                "[eval]",
                'baselines = ["median"]',
            ]
        )
        + "\n"
    )
    monkeypatch.chdir(tmp_path)
    said = []
    run_recipe(Path("real.toml"), echo=said.append)
    work = tmp_path / "out" / "real_frames"
    real = list(DatasetReader(work / "datasets" / "footage"))
    assert len(real) == N_FRAMES and all(s.meta["rgb_source"] == "frame" for s in real)
    metrics = json.loads((work / "reports" / "cnn" / "metrics.json").read_text())
    cnn = next(name for name in metrics["methods"] if name.startswith("cnn"))  # "cnn (cnn)": run (model)
    for name in (cnn, "median"):
        m = metrics["methods"][name]
        assert m["n_images"] == N_FRAMES  # the test split is the real frames, every one
        # the masked share is the share of the frames without depth (measured 0.192 at the run's
        # 160x120 against 0.190 at 640x480: the sky over the horizon, what the city has no surface
        # for, the pasted object), and those pixels are not scored
        native = np.mean([(s.depth_m == 0).mean() for s in real])
        assert abs(m["masked_share"] - native) < 0.01, (m["masked_share"], native)
        w, h = metrics["resolution"]
        assert m["n_pixels"] + m["n_excluded_pred_le_0"] == N_FRAMES * w * h - m["n_pixels_without_truth"]
        assert np.isfinite(m["images"]["abs_rel"])
    report = (work / "reports" / "cnn" / "report.md").read_text()
    assert f"({100 * metrics['methods'][cnn]['masked_share']:.1f}% of the test pixels here" in report
    assert (work / "reports" / "cnn" / "examples.png").exists()
    # a rerun renders nothing again
    said.clear()
    run_recipe(Path("real.toml"), echo=said.append)
    assert "skip  render footage (unchanged)" in said


def test_poses_file_renders_the_bytes_of_the_same_trajectory(tiny_city, tiny_dataset, tmp_path):
    from farsight_data.dataset.shards import DatasetReader

    reference = sorted(DatasetReader(tiny_dataset), key=lambda s: s.key)[:6]
    poses = {
        "poses": [
            {"name": f"p{i:03d}", "cam_to_world": s.meta["cam_to_world"]} for i, s in enumerate(reference)
        ]
    }
    path = tmp_path / "poses.json"
    path.write_text(json.dumps(poses))
    ds = tmp_path / "ds"
    code, lines = _run(
        ["render-trajectory", "--city", str(tiny_city), "--poses", str(path), "--out", str(ds)]
    )
    assert code == 0, lines
    got = {s.key: s for s in DatasetReader(ds)}
    assert sorted(got) == [f"{load_city(tiny_city).name}-poses-p{i:03d}" for i in range(6)]
    for i, ref in enumerate(reference):
        s = got[f"{load_city(tiny_city).name}-poses-p{i:03d}"]
        assert np.array_equal(s.rgb, ref.rgb)
        assert np.array_equal(s.depth_m, ref.depth_m)
        assert np.array_equal(s.semantics, ref.semantics)
        assert s.meta["rgb_source"] == "render"


def test_poses_file_with_its_own_camera(tiny_city, tmp_path):
    from farsight_data.dataset.shards import DatasetReader
    from farsight_data.render.camera import look_pose

    K = [[200.0, 0, 160.0], [0, 200.0, 120.0], [0, 0, 1]]
    pose = look_pose(np.array([0.0, 0.0, 1.7]), 0.3).tolist()
    path = tmp_path / "poses.json"
    entries = [
        {"name": "small", "cam_to_world": pose, "K": K, "width": 320, "height": 240},
        {"name": "default", "cam_to_world": pose},  # the render config's camera: a second renderer
    ]
    path.write_text(json.dumps({"poses": entries}))
    code, lines = _run(
        ["render-trajectory", "--city", str(tiny_city), "--poses", str(path), "--out", str(tmp_path / "ds")]
    )
    assert code == 0, lines
    samples = {s.key.rsplit("-", 1)[1]: s for s in DatasetReader(tmp_path / "ds")}
    small, default = samples["small"], samples["default"]
    assert small.rgb.shape == (240, 320, 3) and small.depth_m.shape == (240, 320)
    assert small.meta["K"] == K and (small.depth_m > 0).mean() > 0.3
    assert default.rgb.shape == (480, 640, 3)
    # the same pose: the small camera (half the focal, half the size) sees what the default sees
    assert (
        abs(np.median(small.depth_m[small.depth_m > 0]) / np.median(default.depth_m[default.depth_m > 0]) - 1)
        < 0.05
    )


@pytest.mark.parametrize(
    "content, needle",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"poses": [{"cam_to_world": (2 * np.eye(4)).tolist()}]}), "not rigid"),
        (
            json.dumps(
                {"poses": [{"cam_to_world": [[1, 0, 0, 5000.0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]}]}
            ),
            "outside the city",
        ),
        (json.dumps({"frames": []}), "non-empty list 'poses'"),
    ],
)
def test_bad_poses_files(tiny_city, tmp_path, content, needle):
    path = tmp_path / "poses.json"
    path.write_text(content)
    out = tmp_path / "ds"
    result = CliRunner().invoke(
        main, ["render-trajectory", "--city", str(tiny_city), "--poses", str(path), "--out", str(out)]
    )
    assert result.exit_code == 2
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and needle in errors[0], result.output
    assert not out.exists()  # nothing written


def test_source_frames_on_a_mesh_only_city(tiny_city, tmp_path):
    out = tmp_path / "ds"
    result = CliRunner().invoke(
        main, ["render-trajectory", "--city", str(tiny_city), "--source-frames", "--out", str(out)]
    )
    assert result.exit_code == 2
    assert "has no reconstruction" in result.output and not out.exists()


def test_frames_too_close_for_stereo_have_no_partner():
    from farsight_data.reconstruct.stereo import StereoConfig, choose_neighbours
    from farsight_data.render.camera import PosedCamera

    rng = np.random.default_rng(0)
    points = np.column_stack(
        [rng.uniform(-50, 50, 400), rng.uniform(-30, 30, 400), rng.uniform(150, 250, 400)]
    )
    K = np.array([[420.0, 0, 320], [0, 420.0, 240], [0, 0, 1]])

    def views(step_m):
        return {
            f"v{i}": PosedCamera.from_K(
                K, np.column_stack([np.eye(3), [-i * step_m, 0.0, 0.0]]), 640, 480, f"v{i}"
            )
            for i in range(4)
        }

    visible = {f"v{i}": np.arange(400) for i in range(4)}
    config = StereoConfig()
    # 0.3 m steps at ~200 m depth: baselines of at most 0.9 m, under the documented minimum 0.005 x depth
    assert all(not p for p in choose_neighbours(views(0.3), points, visible, config).values())
    # 5 m steps: a partner on each side where there is one, preferring baselines of >= 3% of the depth
    partners = choose_neighbours(views(5.0), points, visible, config)
    assert partners["v1"] == ["v3", "v0"]
    assert partners["v0"] == ["v2", "v3"]


def test_colmap_map_layout(tmp_path):
    from farsight_data.reconstruct.colmap_io import read_map, write_map

    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_map(tmp_path / "d.bin", depth)
    raw = (tmp_path / "d.bin").read_bytes()
    assert raw.startswith(b"4&3&1&")
    assert np.array_equal(np.frombuffer(raw[6:], "<f4"), depth.ravel())  # (C, H, W) order
    normals = np.stack([depth, -depth, 2 * depth], -1)
    write_map(tmp_path / "n.bin", normals)
    raw = (tmp_path / "n.bin").read_bytes()
    assert np.array_equal(np.frombuffer(raw[6:], "<f4")[:12], depth.ravel())  # first channel first
    assert np.array_equal(read_map(tmp_path / "n.bin"), normals)


def test_surface_labels_of_a_reconstructed_scene():
    """Flat ground, a box building, a rough steep hill and a green tree: one class per surface."""
    import trimesh
    from conftest import grid_quad

    from farsight_data import semantics as sem
    from farsight_data.reconstruct.labels import heuristic_labels

    rng = np.random.default_rng(0)
    ground = grid_quad([-150, -150, 0], [300, 0, 0], [0, 150, 0], max_edge_m=5.0)
    building = trimesh.creation.box((20, 20, 30))
    building.apply_translation([60, 0, 15])
    building = building.subdivide().subdivide()
    # a steep hill (slopes to 55 degrees) with a rough surface: a height field, as terrain reconstructs
    hill = grid_quad([-100, 0, 0], [80, 0, 0], [0, 80, 0], max_edge_m=2.0)
    r2 = ((hill.vertices[:, :2] - [-60, 40]) ** 2).sum(1)
    hill.vertices[:, 2] = 35 * np.exp(-r2 / 500.0) + rng.normal(0, 0.4, len(hill.vertices))
    tree = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    tree.apply_translation([0, -60, 8])
    parts = [ground, building, hill, tree]
    colours = [(120, 120, 120), (180, 160, 140), (150, 130, 100), (40, 140, 40)]
    mesh = trimesh.util.concatenate(parts)
    face_colours = np.concatenate(
        [np.tile(c, (len(p.faces), 1)) for p, c in zip(parts, colours, strict=True)]
    )
    labels = heuristic_labels(mesh, face_colours)
    bounds = np.cumsum([0] + [len(p.faces) for p in parts])
    part = {
        name: labels[bounds[i] : bounds[i + 1]]
        for i, name in enumerate(["ground", "building", "hill", "tree"])
    }
    assert (part["ground"] == sem.GROUND).all()
    outside = building.face_normals[:, 2] > -0.5  # not the box's bottom (reconstructions have none)
    assert (part["building"][outside] == sem.BUILDING).all()  # walls and roof alike
    slope = np.abs(hill.face_normals[:, 2]) < 0.85  # steeper than 32 degrees
    share = (part["hill"][slope] == sem.GROUND).mean()
    print(f"hill: {share:.3f} of its slopes ground, {(part['hill'] == sem.GROUND).mean():.3f} of it all")
    assert share > 0.85  # steep rough terrain is ground (measured 0.879; its up-facing top is not: a roof)
    assert (part["tree"] == sem.VEGETATION).all()


def test_user_labels_per_face_and_per_part(tmp_path):
    import trimesh

    from farsight_data import semantics as sem
    from farsight_data.errors import FarsightError
    from farsight_data.reconstruct.labels import user_labels
    from farsight_data.reconstruct.mesh import face_labels, load_mesh_file

    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((10, 10, 10)), geom_name="tower", node_name="tower")
    scene.add_geometry(trimesh.creation.box((100, 100, 1)), geom_name="plaza", node_name="plaza")
    scene.export(tmp_path / "mine.glb", file_type="glb")
    mesh = load_mesh_file(tmp_path / "mine.glb")
    parts = dict(mesh.metadata["parts"])
    assert mesh.metadata["parts"] == [("plaza", 12), ("tower", 12)]  # by node name
    (tmp_path / "parts.json").write_text(json.dumps({"tower": sem.BUILDING, "plaza": sem.GROUND}))
    by_part = face_labels(mesh, user=user_labels(tmp_path / "parts.json", parts))
    assert (by_part[:12] == sem.GROUND).all() and (by_part[12:] == sem.BUILDING).all()
    ids = np.array([sem.OBJECT] * 12 + [sem.VEGETATION] * 12)
    np.save(tmp_path / "faces.npy", ids)
    assert np.array_equal(face_labels(mesh, user=user_labels(tmp_path / "faces.npy", parts)), ids)
    np.save(tmp_path / "short.npy", ids[:5])
    with pytest.raises(FarsightError, match="5 labels for a mesh of 24 faces"):
        user_labels(tmp_path / "short.npy", parts)
    (tmp_path / "bad.json").write_text(json.dumps({"roof": 2}))
    with pytest.raises(FarsightError, match="no part"):
        user_labels(tmp_path / "bad.json", parts)


def test_labelled_scene_gives_the_bytes_of_trimesh_submesh():
    """mesh.labelled_scene cuts each class's part from the mesh itself (Trimesh.submesh's working
    copies took 1.1 GB more on a 3.2M-face city); the GLB must stay what submesh gave, for a
    textured mesh (one shared texture) and for one coloured per vertex."""
    import io

    import trimesh
    from PIL import Image

    from farsight_data.reconstruct.mesh import CLASS_GEOMETRY, labelled_scene

    rng = np.random.default_rng(3)
    sphere = trimesh.creation.icosphere(subdivisions=2)
    # per-face vertices, as a textured city's atlas has them
    vertices = sphere.vertices[sphere.faces].reshape(-1, 3)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    uv = rng.random((len(vertices), 2))
    image = Image.fromarray(rng.integers(0, 255, (16, 16, 3), dtype=np.uint8))
    material = trimesh.visual.material.SimpleMaterial(image=image)
    textured = trimesh.Trimesh(
        vertices, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=material), process=False
    )
    coloured = trimesh.Trimesh(sphere.vertices, sphere.faces, process=False)
    coloured.visual.vertex_colors = rng.integers(0, 255, (len(sphere.vertices), 4), dtype=np.uint8)
    classes = sorted(CLASS_GEOMETRY)[:3]
    for mesh in (textured, coloured):
        labels = rng.choice(classes, len(mesh.faces))
        scene, names = labelled_scene(mesh, labels)
        reference = trimesh.Scene()
        for c in sorted(set(labels.tolist())):
            part = mesh.submesh([np.flatnonzero(labels == c)], append=True, copy_material=False)
            reference.add_geometry(part, geom_name=CLASS_GEOMETRY[c], node_name=CLASS_GEOMETRY[c])
        assert names == {CLASS_GEOMETRY[c]: int(c) for c in set(labels.tolist())}
        ours, theirs = io.BytesIO(), io.BytesIO()
        scene.export(ours, file_type="glb")
        reference.export(theirs, file_type="glb")
        assert ours.getvalue() == theirs.getvalue()


def test_image_folders_that_are_sequences_are_matched_sequentially():
    from farsight_data.reconstruct.sfm import choose_matcher, looks_like_sequence

    earth_studio = [f"flyby_{i:03d}.jpeg" for i in range(61)]
    assert looks_like_sequence(earth_studio)
    assert choose_matcher("auto", "images", earth_studio) == "sequential"
    # every other frame exported, one dropped: still a sequence
    assert looks_like_sequence([f"f{i:04d}.png" for i in range(0, 200, 2) if i != 50])
    assert not looks_like_sequence(["a1.jpg", "b2.jpg", "c3.jpg"])  # no common prefix
    assert not looks_like_sequence([f"IMG_{i}.jpg" for i in (1, 2, 3, 10, 40, 41, 90)])  # uneven steps
    # small folders are matched exhaustively whatever their names (cheap, and more robust)
    assert choose_matcher("auto", "images", [f"{i:02d}.jpg" for i in range(1, 30)]) == "exhaustive"
    assert choose_matcher("exhaustive", "images", earth_studio) == "exhaustive"
    assert choose_matcher("auto", "video", ["x.jpg"]) == "sequential"
    # an unordered set past RETRIEVAL_MIN_IMAGES: retrieval (exhaustive pairs grow with the square)
    unordered = [f"{h:08x}.jpg" for h in np.random.default_rng(0).integers(0, 2**32, 101)]
    assert choose_matcher("auto", "images", unordered) == "retrieval"
    assert choose_matcher("auto", "images", unordered[:100]) == "exhaustive"
