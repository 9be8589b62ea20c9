"""Procedural cities: textured, labelled stand-ins for the paper's four cities, built with trimesh.

A city is a square of `size_m` metres in the local ENU frame (model frame = world frame, scale 1):
a ground cut into cells no larger than `MAX_CELL_M` (so no triangle edge exceeds ~50 m, which keeps
depth interpolation precise), a grid of streets with sidewalks, buildings of varied footprints and
heights, trees, cars and lamp posts. Every geometry in the GLB is named after its material, and
city.json maps each name to its semantic class. Seeds sit at street intersections on the two central
streets, so trajectories between them run down the middle of a street and see far along it.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .. import semantics as sem
from ..city import City, Seed, TrajectorySpec, write_city
from ..config import to_dict
from ..errors import FarsightError
from ..fileio import atomic_dir, package_versions
from ..geo.geodesy import GeoPoint, enu_to_geodetic
from . import textures as tex

log = logging.getLogger(__name__)

MAX_CELL_M = 35.0  # ground cell side; its diagonal stays under 50 m
StyleName = Literal["highrise", "sprawl", "garden", "oldtown"]


@dataclass(frozen=True)
class CityStyle:
    """How one kind of city looks: street grid, building mix and greenery."""

    block_m: float
    """distance between street centre lines"""
    street_m: float
    """carriageway width"""
    sidewalk_m: float
    height_m: tuple[float, float]
    """building heights are log-uniform in this range (before the centre boost)"""
    centre_boost: float
    """extra height factor at the city centre, fading with a 600 m scale (a downtown)"""
    lots_per_block: tuple[int, int]
    setback_m: tuple[float, float]
    facades: tuple[str, ...]
    tower_fraction: float
    round_fraction: float
    park_fraction: float
    lawn: bool
    """block interiors are grass (True) or paving (False)"""
    street_tree_prob: float
    park_trees_per_ha: float
    car_prob: float
    geo_origin: tuple[float, float, float]
    """lat, lon, ellipsoidal height of the world origin"""


STYLES: dict[str, CityStyle] = {
    # dense high-rise grid, glass and concrete, little green (a Chicago / New York stand-in)
    "highrise": CityStyle(
        110,
        20,
        5,
        (25, 120),
        2.2,
        (2, 4),
        (0, 2),
        ("glass", "concrete"),
        0.35,
        0.08,
        0.03,
        False,
        0.25,
        30,
        0.45,
        (41.8781, -87.6298, 150.0),
    ),
    # low sprawl with wide roads, houses on lawns (a Salt Lake City stand-in)
    "sprawl": CityStyle(
        150,
        30,
        4,
        (4, 10),
        1.2,
        (3, 5),
        (5, 12),
        ("plaster", "brick"),
        0.0,
        0.0,
        0.05,
        True,
        0.35,
        40,
        0.35,
        (40.7608, -111.8910, 1290.0),
    ),
    # mid-rise mixed with parks and tree-lined streets (a Portland stand-in)
    "garden": CityStyle(
        120,
        14,
        5,
        (10, 40),
        1.5,
        (2, 4),
        (2, 6),
        ("brick", "concrete", "plaster"),
        0.1,
        0.05,
        0.2,
        True,
        0.4,
        35,
        0.35,
        (45.5152, -122.6784, 30.0),
    ),
    # narrow streets, continuous brick perimeter blocks (an old European town stand-in)
    "oldtown": CityStyle(
        70,
        10,
        3,
        (10, 24),
        1.1,
        (3, 6),
        (0, 0.5),
        ("brick", "plaster"),
        0.0,
        0.0,
        0.06,
        False,
        0.15,
        60,
        0.25,
        (55.7047, 13.1910, 80.0),
    ),
}

# geometry (material) name -> semantic class; one GLB geometry per material
FACADE_VARIANTS = 3
_FACADE_TILE_M = {
    "brick": (16.0, 12.8),
    "concrete": (16.0, 14.0),
    "glass": (16.0, 14.0),
    "plaster": (9.0, 6.0),
}


def _material_classes() -> dict[str, int]:
    classes = {
        "ground_road": sem.GROUND,
        "ground_sidewalk": sem.GROUND,
        "ground_grass": sem.GROUND,
        "ground_paving": sem.GROUND,
        "building_roof": sem.BUILDING,
        "vegetation_leaves": sem.VEGETATION,
        "vegetation_bark": sem.VEGETATION,
        "object_car": sem.OBJECT,
        "object_metal": sem.OBJECT,
    }
    for kind in _FACADE_TILE_M:
        for v in range(FACADE_VARIANTS):
            classes[f"building_{kind}_{v}"] = sem.BUILDING
    return classes


MATERIAL_CLASSES = _material_classes()
_CAR_COLOURS = np.array(
    [
        (0.8, 0.1, 0.1),
        (0.1, 0.2, 0.6),
        (0.9, 0.9, 0.9),
        (0.1, 0.1, 0.1),
        (0.6, 0.6, 0.62),
        (0.9, 0.7, 0.1),
        (0.2, 0.5, 0.3),
        (0.45, 0.3, 0.2),
    ]
)
_METAL_COLOURS = np.array([(0.35, 0.36, 0.38), (0.95, 0.95, 0.8)])


@dataclass(frozen=True)
class ProceduralCityConfig:
    style: StyleName = "highrise"
    """look and structure of the city (see STYLES)"""
    size_m: float = 2400.0
    """side of the square city, metres; 2 km or more gives depth to 1000 m, ~300 m is the tiny test city"""
    seed: int = 0
    """seed of every random choice (layout and textures)"""
    steps: int = 100
    """steps of each trajectory written into city.json"""
    height_m: float = 1.7
    """camera height above the ground for the trajectories in city.json"""
    terrain_m: float = 0.0
    """relief of rolling hills under the city (0: flat ground, the default): streets follow the
    terrain, every building, tree and car stands on the lowest ground under its footprint"""
    name: str | None = None
    """city name; default '<style>'"""


class MeshBuilder:
    """Accumulates textured triangles per material (vertices are never shared across flat faces)."""

    def __init__(self) -> None:
        self._parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}

    def add(self, material: str, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> None:
        if material not in MATERIAL_CLASSES:
            raise KeyError(material)
        self._parts.setdefault(material, []).append(
            (np.asarray(vertices, np.float64), np.asarray(faces, np.int64), np.asarray(uv, np.float64))
        )

    def add_quads(self, material: str, corners: np.ndarray, uv: np.ndarray) -> None:
        """corners: (N, 4, 3) counter-clockwise seen from the side the face looks at; uv: (N, 4, 2)."""
        n = len(corners)
        if n == 0:
            return
        base = (np.arange(n) * 4)[:, None]
        faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
        self.add(material, corners.reshape(-1, 3), faces, uv.reshape(-1, 2))

    def add_prism(
        self,
        wall: str,
        roof: str,
        polygon: np.ndarray,
        z0: float,
        z1: float,
        tile: tuple[float, float],
        u_offset: float = 0.0,
        roof_tile: float = 16.0,
    ) -> None:
        """A vertical prism over a convex counter-clockwise `polygon` (N, 2): walls and a flat roof."""
        p0, p1 = polygon, np.roll(polygon, -1, axis=0)
        n = len(polygon)
        lengths = np.linalg.norm(p1 - p0, axis=1)
        u0 = u_offset + np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        corners = np.zeros((n, 4, 3))
        corners[:, 0, :2], corners[:, 1, :2], corners[:, 2, :2], corners[:, 3, :2] = p0, p1, p1, p0
        corners[:, :2, 2], corners[:, 2:, 2] = z0, z1
        uv = np.zeros((n, 4, 2))
        uv[:, 0, 0], uv[:, 3, 0] = u0 / tile[0], u0 / tile[0]
        uv[:, 1, 0], uv[:, 2, 0] = (u0 + lengths) / tile[0], (u0 + lengths) / tile[0]
        uv[:, :2, 1], uv[:, 2:, 1] = z0 / tile[1], z1 / tile[1]
        self.add_quads(wall, corners, uv)
        top = np.column_stack([polygon, np.full(n, z1)])
        fan = np.column_stack([np.zeros(n - 2, int), np.arange(1, n - 1), np.arange(2, n)])
        self.add(roof, top, fan, polygon / roof_tile)

    def drape(self, terrain: Terrain) -> None:
        """Put everything on `terrain`: ground vertices (grid points) take its height, every other
        part (one building's walls or roof, a trunk, a car body) is lifted whole by the lowest
        ground under its vertices, so nothing floats above a slope."""
        for material, parts in self._parts.items():
            ground = MATERIAL_CLASSES[material] == sem.GROUND
            for i, (v, f, uv) in enumerate(parts):
                h = terrain.at(v[:, :2])
                v = v.copy()
                v[:, 2] += h if ground else h.min()
                parts[i] = (v, f, uv)

    def triangle_count(self) -> int:
        return sum(len(f) for parts in self._parts.values() for _, f, _ in parts)

    def build(self, images: dict[str, np.ndarray]):
        """A trimesh.Scene with one textured geometry per material, named after the material."""
        import trimesh
        from PIL import Image

        scene = trimesh.Scene()
        for material in sorted(self._parts):
            parts = self._parts[material]
            offsets = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
            vertices = np.concatenate([v for v, _, _ in parts])
            faces = np.concatenate([f + o for (_, f, _), o in zip(parts, offsets, strict=True)])
            uv = np.concatenate([t for _, _, t in parts])
            pbr = trimesh.visual.material.PBRMaterial(
                name=material,
                baseColorTexture=Image.fromarray(images[material]),
                metallicFactor=0.0,
                roughnessFactor=1.0,
            )
            mesh = trimesh.Trimesh(
                vertices=vertices,
                faces=faces,
                process=False,
                visual=trimesh.visual.TextureVisuals(uv=uv, material=pbr),
            )
            scene.add_geometry(mesh, geom_name=material, node_name=material)
        return scene


def _material_images(rng: np.random.Generator) -> dict[str, np.ndarray]:
    images = {
        "ground_road": tex.asphalt(rng),
        "ground_sidewalk": tex.paving(rng, tiles=8),
        "ground_grass": tex.grass(rng),
        "ground_paving": tex.paving(rng, tiles=16, base=(0.62, 0.58, 0.50)),
        "building_roof": tex.gravel_roof(rng),
        "vegetation_leaves": tex.leaves(rng),
        "vegetation_bark": tex.bark(rng),
        "object_car": tex.swatches(_CAR_COLOURS, rng),
        "object_metal": tex.swatches(_METAL_COLOURS, rng),
    }
    makers = {
        "brick": tex.brick_facade,
        "concrete": tex.concrete_facade,
        "glass": tex.glass_facade,
        "plaster": tex.plaster_facade,
    }
    for kind, make in makers.items():
        for v in range(FACADE_VARIANTS):
            images[f"building_{kind}_{v}"] = make(rng)
    return images


@dataclass(frozen=True)
class Terrain:
    """Rolling hills under a procedural city: heights at the ground grid's points (the same cut
    lines on both axes), piecewise linear over each cell's two triangles (0-1-2 and 0-2-3, as the
    ground quads are split), so `at` is exactly the ground mesh's height."""

    cuts: np.ndarray
    """(n,) sorted grid lines, metres (both axes)"""
    heights: np.ndarray
    """(n, n) height at (cuts[i], cuts[j])"""

    @classmethod
    def hills(cls, cuts: np.ndarray, relief_m: float, rng: np.random.Generator) -> Terrain:
        """Three sinusoidal swells, wavelengths 500-1500 m in random directions, scaled to span
        `relief_m` over the grid, lowest point at 0."""
        x, y = np.meshgrid(cuts, cuts, indexing="ij")
        z = np.zeros_like(x)
        for _ in range(3):
            angle, wavelength, phase = (
                rng.uniform(0, np.pi),
                rng.uniform(500, 1500),
                rng.uniform(0, 2 * np.pi),
            )
            z += np.sin(2 * np.pi * (x * np.cos(angle) + y * np.sin(angle)) / wavelength + phase)
        span = np.ptp(z)
        z = (z - z.min()) * (relief_m / span if span > 0 else 0.0)
        return cls(np.asarray(cuts, np.float64), z)

    def at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) ground height under (N, 2) points (clamped to the grid)."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        c = self.cuts
        i = np.clip(np.searchsorted(c, xy[:, 0], side="right") - 1, 0, len(c) - 2)
        j = np.clip(np.searchsorted(c, xy[:, 1], side="right") - 1, 0, len(c) - 2)
        u = np.clip((xy[:, 0] - c[i]) / (c[i + 1] - c[i]), 0, 1)
        v = np.clip((xy[:, 1] - c[j]) / (c[j + 1] - c[j]), 0, 1)
        h = self.heights
        z00, z10, z11, z01 = h[i, j], h[i + 1, j], h[i + 1, j + 1], h[i, j + 1]
        # corners 0 (x0,y0), 1 (x1,y0), 2 (x1,y1), 3 (x0,y1); triangle 0-1-2 where u >= v
        lower = z00 + u * (z10 - z00) + v * (z11 - z10)
        upper = z00 + v * (z01 - z00) + u * (z11 - z01)
        return np.where(u >= v, lower, upper)


def _breakpoints(edges: list[float], half: float) -> np.ndarray:
    """Sorted cut positions on one axis: street and sidewalk edges, then split to <= MAX_CELL_M."""
    cuts = np.unique(np.clip(np.array(edges + [-half, half]), -half, half))
    out = [cuts[0]]
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        k = int(np.ceil((b - a) / MAX_CELL_M - 1e-9))
        out.extend(a + (b - a) * np.arange(1, k + 1) / k)
    return np.array(out)


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _oriented_rect(cx: float, cy: float, length: float, width: float, heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    local = np.array(
        [
            [-length / 2, -width / 2],
            [length / 2, -width / 2],
            [length / 2, width / 2],
            [-length / 2, width / 2],
        ]
    )
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


class _Layout:
    """Places everything for one city into a MeshBuilder."""

    def __init__(self, style: CityStyle, size_m: float, rng: np.random.Generator) -> None:
        self.s, self.half, self.rng = style, size_m / 2.0, rng
        p = style.block_m
        k = np.arange(np.ceil(-self.half / p), np.floor(self.half / p) + 1)
        self.streets = k * p  # centre lines, the same on both axes
        self.builder = MeshBuilder()

    # -- ground -----------------------------------------------------------------------------------
    def _bands(self) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
        w, sw = self.s.street_m / 2, self.s.sidewalk_m
        roads = [(c - w, c + w) for c in self.streets]
        walks = [(c - w - sw, c - w) for c in self.streets] + [(c + w, c + w + sw) for c in self.streets]
        return roads, walks

    def blocks(self) -> list[tuple[float, float]]:
        """Intervals (on either axis) between sidewalks that hold buildings."""
        w, sw = self.s.street_m / 2, self.s.sidewalk_m
        edges = [-self.half] + [e for c in self.streets for e in (c - w - sw, c + w + sw)] + [self.half]
        return [(a, b) for a, b in zip(edges[0::2], edges[1::2], strict=True) if b - a > 12.0]

    def grid_lines(self) -> np.ndarray:
        """The ground grid's cut lines (the same on both axes): street and sidewalk edges, split
        into cells of at most MAX_CELL_M."""
        roads, walks = self._bands()
        return _breakpoints([e for band in roads + walks for e in band], self.half)

    def ground(self, park_blocks: set[tuple[int, int]]) -> None:
        roads, walks = self._bands()
        cuts = self.grid_lines()
        cx = 0.5 * (cuts[:-1] + cuts[1:])

        def in_bands(v: np.ndarray, bands) -> np.ndarray:
            return np.any([(v > a) & (v < b) for a, b in bands], axis=0)

        road_1d, walk_1d = in_bands(cx, roads), in_bands(cx, walks)
        blocks = self.blocks()
        block_of = np.full(len(cx), -1)
        for i, (a, b) in enumerate(blocks):
            block_of[(cx > a) & (cx < b)] = i
        X0, Y0 = np.meshgrid(cuts[:-1], cuts[:-1], indexing="ij")
        X1, Y1 = np.meshgrid(cuts[1:], cuts[1:], indexing="ij")
        road = road_1d[:, None] | road_1d[None, :]
        walk = ~road & (walk_1d[:, None] | walk_1d[None, :])
        bi, bj = np.meshgrid(block_of, block_of, indexing="ij")
        park = np.zeros_like(road)
        for i, j in park_blocks:
            park |= (bi == i) & (bj == j)
        interior = ~road & ~walk
        materials = {
            "ground_road": road,
            "ground_sidewalk": walk,
            "ground_grass": interior & (park | self.s.lawn),
            "ground_paving": interior & ~(park | self.s.lawn),
        }
        for material, mask in materials.items():
            x0, y0, x1, y1 = X0[mask], Y0[mask], X1[mask], Y1[mask]
            corners = np.stack(
                [
                    np.stack([x0, y0], -1),
                    np.stack([x1, y0], -1),
                    np.stack([x1, y1], -1),
                    np.stack([x0, y1], -1),
                ],
                axis=1,
            )
            corners = np.concatenate([corners, np.zeros(corners.shape[:2] + (1,))], axis=2)
            tile = 4.0 if material == "ground_sidewalk" else 16.0
            # a random texture offset per cell: identical tiles repeating down a street make feature
            # matchers pair the wrong repetitions, which triangulate to phantom planes in SfM
            offset = self.rng.uniform(0.0, 1.0, (len(corners), 1, 2))
            self.builder.add_quads(material, corners, corners[..., :2] / tile + offset)

    # -- buildings --------------------------------------------------------------------------------
    def buildings(self, park_blocks: set[tuple[int, int]]) -> None:
        blocks = self.blocks()
        for i, (x0, x1) in enumerate(blocks):
            for j, (y0, y1) in enumerate(blocks):
                if (i, j) in park_blocks:
                    self.park_trees(x0, y0, x1, y1)
                else:
                    self.block(x0, y0, x1, y1)

    def _height(self, x: float, y: float) -> float:
        lo, hi = self.s.height_m
        h = np.exp(self.rng.uniform(np.log(lo), np.log(hi)))
        boost = 1.0 + (self.s.centre_boost - 1.0) * np.exp(-(x * x + y * y) / (2 * 600.0**2))
        return float(h * boost)

    def block(self, x0: float, y0: float, x1: float, y1: float) -> None:
        rng, s = self.rng, self.s
        n_lots = int(rng.integers(s.lots_per_block[0], s.lots_per_block[1] + 1))
        rows = 2 if (y1 - y0) > 30 else 1
        for r in range(rows):
            ly0 = y0 + (y1 - y0) * r / rows
            ly1 = y0 + (y1 - y0) * (r + 1) / rows
            cuts = np.sort(rng.uniform(0.2, 0.8, n_lots - 1)) if n_lots > 1 else np.array([])
            xs = np.concatenate([[x0], x0 + (x1 - x0) * cuts, [x1]])
            for lx0, lx1 in zip(xs[:-1], xs[1:], strict=True):
                if lx1 - lx0 > 6 and ly1 - ly0 > 6:
                    self.lot(lx0, ly0, lx1, ly1, street_side_low=(r == 0))

    def lot(self, x0: float, y0: float, x1: float, y1: float, street_side_low: bool) -> None:
        rng, s = self.rng, self.s
        back = rng.uniform(*s.setback_m)
        # front setback faces the street; a small gap elsewhere separates neighbours
        gap = rng.uniform(0.0, 1.5) if s.setback_m[1] < 1 else rng.uniform(1.0, 4.0)
        fx0, fx1 = x0 + gap, x1 - gap
        fy0, fy1 = (y0 + back, y1 - gap) if street_side_low else (y0 + gap, y1 - back)
        if fx1 - fx0 < 4 or fy1 - fy0 < 4:
            return
        cx, cy = 0.5 * (fx0 + fx1), 0.5 * (fy0 + fy1)
        h = self._height(cx, cy)
        kind = s.facades[int(rng.integers(len(s.facades)))]
        wall = f"building_{kind}_{int(rng.integers(FACADE_VARIANTS))}"
        tile = _FACADE_TILE_M[kind]
        u_off = float(rng.uniform(0, tile[0]))
        b = self.builder
        roll = rng.random()
        if roll < s.round_fraction:
            r = 0.5 * min(fx1 - fx0, fy1 - fy0)
            n = 16
            a = np.arange(n) * 2 * np.pi / n
            b.add_prism(
                wall,
                "building_roof",
                np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)]),
                0.0,
                h * 1.3,
                tile,
                u_off,
            )
        elif roll < s.round_fraction + s.tower_fraction and h > 30:
            # a podium and setback tiers
            z, rect = 0.0, (fx0, fy0, fx1, fy1)
            tiers = int(rng.integers(2, 4))
            for t in range(tiers):
                top = h * (t + 1) / tiers * (1.0 + 0.6 * t)
                b.add_prism(wall, "building_roof", _rect(*rect), z, top, tile, u_off)
                z = top
                dx, dy = 0.15 * (rect[2] - rect[0]), 0.15 * (rect[3] - rect[1])
                rect = (rect[0] + dx, rect[1] + dy, rect[2] - dx, rect[3] - dy)
        elif rng.random() < 0.3 and fx1 - fx0 > 12 and fy1 - fy0 > 12:
            # L-shape: two overlapping boxes of different heights
            mx = fx0 + (fx1 - fx0) * rng.uniform(0.4, 0.6)
            my = fy0 + (fy1 - fy0) * rng.uniform(0.4, 0.6)
            b.add_prism(wall, "building_roof", _rect(fx0, fy0, fx1, my), 0.0, h, tile, u_off)
            b.add_prism(
                wall,
                "building_roof",
                _rect(fx0, my - 0.01, mx, fy1),
                0.0,
                h * rng.uniform(0.6, 1.2),
                tile,
                u_off,
            )
        else:
            b.add_prism(wall, "building_roof", _rect(fx0, fy0, fx1, fy1), 0.0, h, tile, u_off)

    # -- vegetation and objects -------------------------------------------------------------------
    def tree(self, x: float, y: float) -> None:
        import trimesh

        rng = self.rng
        trunk_h, r = rng.uniform(2.0, 4.0), rng.uniform(1.8, 3.5)
        self.builder.add_prism(
            "vegetation_bark",
            "vegetation_bark",
            _rect(x - 0.15, y - 0.15, x + 0.15, y + 0.15),
            0.0,
            trunk_h + r * 0.5,
            (2.0, 2.0),
            roof_tile=2.0,
        )
        crown = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
        v = crown.vertices * [r, r, r * rng.uniform(0.9, 1.4)] + [x, y, trunk_h + r]
        uv = np.column_stack(
            [np.arctan2(crown.vertices[:, 1], crown.vertices[:, 0]) * r / 4.0, v[:, 2] / 4.0]
        )
        self.builder.add("vegetation_leaves", v, crown.faces, uv)

    def park_trees(self, x0: float, y0: float, x1: float, y1: float) -> None:
        n = self.rng.poisson(self.s.park_trees_per_ha * (x1 - x0) * (y1 - y0) / 1e4)
        for x, y in zip(
            self.rng.uniform(x0 + 3, x1 - 3, n), self.rng.uniform(y0 + 3, y1 - 3, n), strict=True
        ):
            self.tree(float(x), float(y))

    def street_furniture(self) -> None:
        """Street trees, lamp posts and parked/driving cars along every street."""
        rng, s = self.rng, self.s
        w = s.street_m / 2
        for axis in (0, 1):
            for c in self.streets:
                along = np.arange(-self.half + 8.0, self.half - 8.0, 12.0)
                near_crossing = (
                    np.min(np.abs(along[:, None] - self.streets[None, :]), axis=1) < w + s.sidewalk_m + 2
                )
                for t in along[~near_crossing]:
                    for side in (-1.0, 1.0):
                        offset = side * (w + s.sidewalk_m / 2)
                        roll = rng.random()
                        if roll < s.street_tree_prob * 0.5:
                            self._place(axis, c, t, offset, "tree")
                        elif roll < s.street_tree_prob * 0.5 + 0.12:
                            self._place(axis, c, t, side * (w + 0.6), "lamp")
                        if rng.random() < s.car_prob * 0.5:
                            self._place(axis, c, t + rng.uniform(-3, 3), side * w / 2, "car")

    def _place(self, axis: int, c: float, t: float, offset: float, what: str) -> None:
        x, y = (t, c + offset) if axis == 0 else (c + offset, t)
        heading = 0.0 if axis == 0 else np.pi / 2
        if what == "tree":
            self.tree(x, y)
        elif what == "lamp":
            b = self.builder
            b.add_prism(
                "object_metal",
                "object_metal",
                _oriented_rect(x, y, 0.2, 0.2, heading),
                0.0,
                6.0,
                (1e3, 1e3),
                roof_tile=1e3,
            )
            # the lamp head reaches over the carriageway, away from the sidewalk
            toward = -np.sign(offset) * 0.6
            hx, hy = (x, y + toward) if axis == 0 else (x + toward, y)
            b.add_prism(
                "object_metal",
                "object_metal",
                _oriented_rect(hx, hy, 0.4, 1.4, heading),
                5.8,
                6.1,
                (1e3, 1e3),
                roof_tile=1e3,
            )
        else:
            k = int(self.rng.integers(len(_CAR_COLOURS)))
            u = (k + 0.5) / len(_CAR_COLOURS)
            b = self.builder
            body = _oriented_rect(x, y, 4.4, 1.8, heading)
            cabin = _oriented_rect(x, y, 2.3, 1.6, heading)
            self._solid(b, "object_car", body, 0.15, 0.95, u)
            self._solid(b, "object_car", cabin, 0.95, 1.5, u)

    @staticmethod
    def _solid(b: MeshBuilder, material: str, polygon: np.ndarray, z0: float, z1: float, u: float) -> None:
        """A prism whose every vertex samples one texture column (a solid colour from a swatch atlas)."""
        start = len(b._parts.get(material, []))
        b.add_prism(material, material, polygon, z0, z1, (1.0, 1.0))
        for i in range(start, len(b._parts[material])):
            v, f, uv = b._parts[material][i]
            b._parts[material][i] = (v, f, np.column_stack([np.full(len(uv), u), np.full(len(uv), 0.5)]))


def seed_layout(style: CityStyle, size_m: float) -> dict[str, tuple[float, float]]:
    """Seed names and their (x, y) at intersections of the two central streets."""
    p = style.block_m
    a = max(1, int(np.floor(0.35 * size_m / p))) * p
    if a >= size_m / 2 - style.street_m:
        raise FarsightError(
            f"size_m={size_m:g} is too small for this style's {p:g} m blocks: "
            f"use at least {2 * (p + style.street_m) + 1:g}"
        )
    return {"center": (0.0, 0.0), "west": (-a, 0.0), "east": (a, 0.0), "south": (0.0, -a), "north": (0.0, a)}


TRAJECTORY_PAIRS = (("west", "center"), ("center", "east"), ("south", "center"), ("center", "north"))


def generate_city(config: ProceduralCityConfig, out_dir: Path, overwrite: bool = False) -> City:
    """Build a procedural city directory at `out_dir` (written to a temporary directory, then renamed)."""
    out_dir = Path(out_dir)
    if config.style not in STYLES:
        raise FarsightError(f"unknown style {config.style!r}; choose one of {', '.join(STYLES)}")
    if config.size_m < 100:
        raise FarsightError(f"size_m must be at least 100 m, got {config.size_m}")
    if config.steps < 1:
        raise FarsightError(f"steps must be >= 1, got {config.steps}")
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FarsightError(f"{out_dir} exists and is not empty (use --overwrite to replace it)")
    style = STYLES[config.style]
    seeds_xy = seed_layout(style, config.size_m)
    if config.terrain_m < 0:
        raise FarsightError(f"terrain_m must be >= 0, got {config.terrain_m}")
    # a third child for the terrain: the first two (and so every flat city) stay what they were
    layout_seq, texture_seq, terrain_seq = np.random.SeedSequence(config.seed).spawn(3)
    layout = _Layout(style, config.size_m, np.random.default_rng(layout_seq))
    rng = layout.rng
    n_blocks = len(layout.blocks())
    park_blocks = {
        (i, j) for i in range(n_blocks) for j in range(n_blocks) if rng.random() < style.park_fraction
    }
    layout.ground(park_blocks)
    layout.buildings(park_blocks)
    layout.street_furniture()
    terrain = None
    if config.terrain_m > 0:
        terrain = Terrain.hills(layout.grid_lines(), config.terrain_m, np.random.default_rng(terrain_seq))
        layout.builder.drape(terrain)
    images = _material_images(np.random.default_rng(texture_seq))
    scene = layout.builder.build(images)
    n_tris = layout.builder.triangle_count()
    log.info("procedural city %s: %d triangles", config.style, n_tris)

    origin = GeoPoint(*style.geo_origin)
    names = list(seeds_xy)
    world = np.array([[*seeds_xy[n], 0.0] for n in names])
    if terrain is not None:
        world[:, 2] = terrain.at(world[:, :2])
    geo = enu_to_geodetic(world, origin)
    seeds = {
        n: Seed(
            n, tuple(map(float, world[i])), tuple(map(float, world[i])), float(geo[i, 0]), float(geo[i, 1])
        )
        for i, n in enumerate(names)
    }
    trajectories = tuple(TrajectorySpec(a, b, config.steps, config.height_m) for a, b in TRAJECTORY_PAIRS)

    with atomic_dir(out_dir, overwrite=True) as tmp:
        mesh_path = tmp / "mesh.glb"
        scene.export(mesh_path, file_type="glb")
        city = City(
            directory=tmp,
            name=config.name or config.style,
            mesh_path=mesh_path,
            model_to_world=np.eye(4),
            scale_m_per_unit=1.0,
            geo_origin={"lat": origin.lat, "lon": origin.lon, "alt": origin.alt},
            seeds=seeds,
            trajectories=trajectories,
            alignment={
                "method": "exact (procedural)",
                "n_points": len(seeds),
                "residual_rms_m": 0.0,
                "per_seed_residual_m": {n: 0.0 for n in seeds},
            },
            reconstruction=None,
            semantics={"source": "geometry-names", "geometry_classes": dict(MATERIAL_CLASSES)},
            provenance={
                "generator": "farsight_data.render.procedural",
                "config": to_dict(config),
                "seed": config.seed,
                "triangles": n_tris,
                "inputs": [],
                "versions": package_versions(),
            },
        )
        write_city(city)
    return dataclasses.replace(city, directory=out_dir, mesh_path=out_dir / "mesh.glb")


def seeds_toml(style_name: str, size_m: float = 2400.0, steps: int = 100, height_m: float = 1.7) -> str:
    """The city_seeds/<style>.toml text of a procedural city: exact by construction (model = world)."""
    style = STYLES[style_name]
    origin = GeoPoint(*style.geo_origin)
    seeds_xy = seed_layout(style, size_m)
    world = np.array([[*xy, 0.0] for xy in seeds_xy.values()])
    geo = enu_to_geodetic(world, origin)
    lines = [
        f"# Seeds of the procedural {style_name!r} city (farsight procedural-city --style {style_name}"
        f" --size-m {size_m:g}).",
        "# Exact by construction: the model frame is the ENU frame, so `model` = ENU metres, and lat/lon",
        "# come from the style's geographic origin through pyproj (ellipsoidal heights).",
        f'city = "{style_name}"',
        "",
        "[origin]",
        f"lat = {origin.lat!r}",
        f"lon = {origin.lon!r}",
        f"alt = {origin.alt!r}",
    ]
    for (name, _), (lat, lon, _alt), w in zip(seeds_xy.items(), geo, world, strict=True):
        lines += [
            "",
            "[[seeds]]",
            f'name = "{name}"',
            f"lat = {round(float(lat), 9)!r}",
            f"lon = {round(float(lon), 9)!r}",
            f"model = [{float(w[0])!r}, {float(w[1])!r}, {float(w[2])!r}]",
        ]
    for a, b in TRAJECTORY_PAIRS:
        lines += [
            "",
            "[[trajectories]]",
            f'from = "{a}"',
            f'to = "{b}"',
            f"steps = {steps}",
            f"height_m = {height_m!r}",
        ]
    return "\n".join(lines) + "\n"
