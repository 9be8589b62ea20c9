"""Shared fixtures: tiny procedural cities and hand-made city directories with known geometry."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from farsight_data.city import City, ReferencePoint, TrajectorySpec, write_city  # noqa: E402
from farsight_data.reconstruct.frames import encode_video  # noqa: E402, F401  (the tests' films)

LONGEST_FIRST = (
    "test_dense",
    "test_sfm_chunks",
    "test_train",
    "test_build_city",
    "test_dense_motion",
    "test_earth_studio",
    "test_hostile",
    "test_tiles",
    "test_pipeline",
)
"""the test files that take longest on the 2-core machine (pytest --durations, 2026-12-24: 420 s
down to 95 s of the suite's 2210), run first. `make test` gives each xdist worker whole files
(--dist loadfile, in collection order: --no-loadscope-reorder), and a long file started last
leaves the other worker idle at the end: on the measured times the two workers' loads come out
1102 / 1108 s this way, 1152 s at worst in xdist's own order (most tests first). Only the order
of files changes; a file's tests keep theirs."""


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: the rest as collected


def grid_quad(origin, edge_u, edge_v, max_edge_m: float = 25.0):
    """A planar quad origin + s*edge_u + t*edge_v (s, t in [0, 1]) cut into cells of at most max_edge_m."""
    import trimesh

    origin, edge_u, edge_v = (np.asarray(a, dtype=np.float64) for a in (origin, edge_u, edge_v))
    nu = max(1, int(np.ceil(np.linalg.norm(edge_u) / max_edge_m)))
    nv = max(1, int(np.ceil(np.linalg.norm(edge_v) / max_edge_m)))
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = origin + s.reshape(-1, 1) * edge_u + t.reshape(-1, 1) * edge_v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def make_city_dir(
    directory: Path,
    geometries: dict[str, tuple[object, int]],
    seeds: dict[str, tuple[float, float, float]],
    trajectories: list[tuple[str, str, int]],
    model_to_world: np.ndarray | None = None,
    name: str = "testcity",
) -> City:
    """Write a city directory whose geometries are given in world metres (stored in the model frame).

    geometries: name -> (trimesh.Trimesh in world coordinates, semantic class id).
    """
    import trimesh

    m2w = np.eye(4) if model_to_world is None else np.asarray(model_to_world, dtype=np.float64)
    w2m = np.linalg.inv(m2w)
    directory.mkdir(parents=True, exist_ok=True)
    scene = trimesh.Scene()
    for gname, (mesh, _cls) in geometries.items():
        m = mesh.copy()
        m.apply_transform(w2m)
        m.visual = trimesh.visual.ColorVisuals(
            m, face_colors=np.tile([180, 170, 160, 255], (len(m.faces), 1))
        )
        scene.add_geometry(m, geom_name=gname, node_name=gname)
    mesh_path = directory / "mesh.glb"
    scene.export(mesh_path, file_type="glb")
    scale = float(np.cbrt(abs(np.linalg.det(m2w[:3, :3]))))
    seed_objs = {}
    for sname, world in seeds.items():
        model = (w2m @ np.array([*world, 1.0]))[:3]
        seed_objs[sname] = ReferencePoint(sname, tuple(map(float, world)), tuple(map(float, model)))
    city = City(
        directory=directory,
        name=name,
        mesh_path=mesh_path,
        model_to_world=m2w,
        scale_m_per_unit=scale,
        geo_origin=None,
        seeds=seed_objs,
        trajectories=tuple(TrajectorySpec(a, b, n, 1.7) for a, b, n in trajectories),
        alignment={
            "method": "test",
            "n_points": len(seeds),
            "residual_rms_m": 0.0,
            "per_seed_residual_m": {},
        },
        semantics={
            "source": "geometry-names",
            "geometry_classes": {g: c for g, (_, c) in geometries.items()},
        },
        provenance={"generator": "tests"},
    )
    write_city(city)
    return city


@pytest.fixture(scope="session")
def tiny_city(tmp_path_factory) -> Path:
    from farsight_data.render.procedural import ProceduralCityConfig, generate_city

    out = tmp_path_factory.mktemp("cities") / "tiny"
    generate_city(ProceduralCityConfig(style="highrise", size_m=300.0, seed=3, frames=6), out)
    return out


@pytest.fixture(scope="session")
def tiny_dataset(tiny_city, tmp_path_factory) -> Path:
    from farsight_data.render.render_trajectory import Execution, RenderTrajectoryConfig, render_trajectories

    out = tmp_path_factory.mktemp("datasets") / "tiny"
    # rendered serially in this process: the reference that parallel and distributed runs must match
    render_trajectories(
        tiny_city,
        out,
        None,
        RenderTrajectoryConfig(samples_per_shard=4, seed=1),
        progress=False,
        execution=Execution(workers=1),
    )
    return out


@pytest.fixture(scope="session")
def learning_datasets(tmp_path_factory) -> list[Path]:
    """Two small cities of different styles (64 frames at 160x120), camera heights from 1.5 to 150 m
    and a sun, sky and haze per trajectory: enough variety that one depth template does not explain
    the frames (test_look checks the figure), so a model has to look at the image to beat the
    per-pixel median of the training depth."""
    from farsight_data.render.camera import Intrinsics
    from farsight_data.render.look import LookConfig
    from farsight_data.render.procedural import ProceduralCityConfig, generate_city
    from farsight_data.render.render_trajectory import Execution, RenderTrajectoryConfig, render_trajectories
    from farsight_data.render.renderer import RenderConfig
    from farsight_data.render.trajectory import JitterConfig

    root = tmp_path_factory.mktemp("learning")
    small = RenderConfig(Intrinsics(160, 120, 105.0, 105.0, 80.0, 60.0))
    out = []
    for style, seed in (("highrise", 3), ("garden", 4)):
        generate_city(ProceduralCityConfig(style=style, size_m=800.0, seed=seed, frames=8), root / style)
        render_trajectories(
            root / style,
            root / f"{style}-frames",
            None,
            RenderTrajectoryConfig(
                render=small,
                jitter=JitterConfig(pitch_deg=4.0, height_m=(1.5, 150.0)),
                look=LookConfig(vary_light=True, haze_per_km=(0.0, 2.0)),
                samples_per_shard=50,
                seed=1,
            ),
            progress=False,
            execution=Execution(workers=1),
        )
        out.append(root / f"{style}-frames")
    return out
