"""Huge meshes: tiles cut by world position, drawn only where the frustum reaches, same pixels."""

from __future__ import annotations

import numpy as np

from farsight_data.city import load_city
from farsight_data.render.renderer import CityRenderer, RenderConfig, load_city_meshes, split_into_tiles
from farsight_data.render.trajectory import GroundProbe, trajectory_poses


def test_tiles_partition_the_triangles(tiny_city):
    city = load_city(tiny_city)
    meshes = load_city_meshes(city)
    tiles = split_into_tiles(meshes, city.model_to_world, 40.0)
    assert len(tiles) > 4 * len(meshes)
    assert sum(len(t.mesh.faces) for t in tiles) == sum(len(m.mesh.faces) for m in meshes)
    area = sum(m.mesh.area for m in meshes)
    assert np.isclose(sum(t.mesh.area for t in tiles), area, rtol=1e-9)
    assert {t.class_id for t in tiles} == {m.class_id for m in meshes}


def test_tiled_rendering_gives_the_untiled_depth_and_labels(tiny_city):
    city = load_city(tiny_city)
    meshes = load_city_meshes(city)
    probe = GroundProbe(city, meshes)
    poses = [p for t in city.trajectories for p in trajectory_poses(city, t, probe, 0)[::3]]
    with CityRenderer(city, RenderConfig(tile_m=0), meshes) as plain:
        reference = [plain.render(p) for p in poses]
    with CityRenderer(city, RenderConfig(tile_m=40.0), meshes) as tiled:
        frames = [tiled.render(p) for p in poses]
        assert tiled.tile_m == 40.0 and tiled.tiles > 4 * len(meshes)
        drawn = np.array(tiled.tiles_drawn)
    assert (drawn < tiled.tiles).all()  # the frustum cull leaves tiles out of every frame
    for ref, got in zip(reference, frames, strict=True):
        np.testing.assert_array_equal(got.depth_m, ref.depth_m)
        np.testing.assert_array_equal(got.semantics, ref.semantics)
        assert np.mean(np.any(got.rgb != ref.rgb, axis=-1)) < 1e-3
    # a short far plane makes the far-plane cull bite in a 300 m city
    with CityRenderer(city, RenderConfig(tile_m=40.0, far_m=60.0), meshes) as near:
        near.render(poses[0])
    assert near.tiles_drawn[0] < drawn[0]


def test_tiling_is_automatic_only_for_huge_meshes():
    config = RenderConfig()
    assert config.tile_size(320_000) == 0.0 and config.tile_size(20_000_000) == 500.0
    assert RenderConfig(tile_m=0).tile_size(20_000_000) == 0.0
    assert RenderConfig(tile_m=80).tile_size(10) == 80.0
