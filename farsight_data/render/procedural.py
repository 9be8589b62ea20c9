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
from ..city import City, ReferencePoint, TrajectorySpec, write_city
from ..config import to_dict
from ..errors import FarsightError
from ..fileio import atomic_dir, machine_info, package_versions
from ..geo.geodesy import GeoPoint, enu_to_geodetic
from . import textures as tex

log = logging.getLogger(__name__)

MAX_CELL_M = 35.0  # ground cell side; its diagonal stays under 50 m
StyleName = Literal["highrise", "sprawl", "garden", "oldtown"]
LayoutName = Literal["grid", "varied"]
LAYOUTS = ("grid", "varied")
MAX_BUILDING_M = 300.0  # varied layout: the tallest tower


@dataclass(frozen=True)
class CityStyle:
    """How one kind of city looks: street grid, building mix and greenery."""

    block_m: float
    """distance between street centre lines (the mean distance in a varied layout)"""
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
    pitched_fraction: float = 0.0
    """varied layout: share of low (< 30 m) box buildings with a gable roof"""
    plaza_fraction: float = 0.04
    """varied layout: share of blocks left open as paved plazas (besides those at the centre)"""


STYLES: dict[str, CityStyle] = {
    # dense high-rise grid, glass and concrete, little green (a Chicago / New York stand-in)
    "highrise": CityStyle(
        block_m=110,
        street_m=20,
        sidewalk_m=5,
        height_m=(25, 120),
        centre_boost=2.2,
        lots_per_block=(2, 4),
        setback_m=(0, 2),
        facades=("glass", "concrete"),
        tower_fraction=0.35,
        round_fraction=0.08,
        park_fraction=0.03,
        lawn=False,
        street_tree_prob=0.25,
        park_trees_per_ha=30,
        car_prob=0.45,
        geo_origin=(41.8781, -87.6298, 150.0),
        pitched_fraction=0.05,
    ),
    # low sprawl with wide roads, houses on lawns (a Salt Lake City stand-in)
    "sprawl": CityStyle(
        block_m=150,
        street_m=30,
        sidewalk_m=4,
        height_m=(4, 10),
        centre_boost=1.2,
        lots_per_block=(3, 5),
        setback_m=(5, 12),
        facades=("plaster", "brick"),
        tower_fraction=0.0,
        round_fraction=0.0,
        park_fraction=0.05,
        lawn=True,
        street_tree_prob=0.35,
        park_trees_per_ha=40,
        car_prob=0.35,
        geo_origin=(40.7608, -111.8910, 1290.0),
        pitched_fraction=0.85,
    ),
    # mid-rise mixed with parks and tree-lined streets (a Portland stand-in)
    "garden": CityStyle(
        block_m=120,
        street_m=14,
        sidewalk_m=5,
        height_m=(10, 40),
        centre_boost=1.5,
        lots_per_block=(2, 4),
        setback_m=(2, 6),
        facades=("brick", "concrete", "plaster"),
        tower_fraction=0.1,
        round_fraction=0.05,
        park_fraction=0.2,
        lawn=True,
        street_tree_prob=0.4,
        park_trees_per_ha=35,
        car_prob=0.35,
        geo_origin=(45.5152, -122.6784, 30.0),
        pitched_fraction=0.35,
    ),
    # narrow streets, continuous brick perimeter blocks (an old European town stand-in)
    "oldtown": CityStyle(
        block_m=70,
        street_m=10,
        sidewalk_m=3,
        height_m=(10, 24),
        centre_boost=1.1,
        lots_per_block=(3, 6),
        setback_m=(0, 0.5),
        facades=("brick", "plaster"),
        tower_fraction=0.0,
        round_fraction=0.0,
        park_fraction=0.06,
        lawn=False,
        street_tree_prob=0.15,
        park_trees_per_ha=60,
        car_prob=0.25,
        geo_origin=(55.7047, 13.1910, 80.0),
        pitched_fraction=0.6,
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
        "ground_water": sem.GROUND,  # rivers: ground, as in the paper's four classes
        "building_roof": sem.BUILDING,
        "building_roof_tiles": sem.BUILDING,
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
    frames: int = 100
    """frames of each trajectory written into city.json"""
    height_m: float = 1.7
    """camera height above the ground for the trajectories in city.json"""
    terrain_m: float = 0.0
    """relief of rolling hills under the city (0: flat ground, the default): streets follow the
    terrain, every building, tree and car stands on the lowest ground under its footprint"""
    layout: LayoutName = "grid"
    """'grid': one regular street grid (the paper's setup, the default); 'varied': irregular blocks,
    wide central avenues, a diagonal avenue, a river with bridges, plazas, gable roofs, towers
    capped at 300 m, and trajectories that turn a corner at the centre (all drawn from the seed)"""
    name: str | None = None
    """city name; default '<style>'"""

    def __post_init__(self) -> None:
        if self.style not in STYLES:
            raise FarsightError(f"unknown style {self.style!r}; choose one of {', '.join(STYLES)}")
        if self.layout not in LAYOUTS:
            raise FarsightError(f"unknown layout {self.layout!r}; choose one of {', '.join(LAYOUTS)}")
        from ..config import check_range

        check_range("size_m", self.size_m, 100.0, 20_000.0)
        check_range("frames", self.frames, 1, 100_000, integer=True)
        check_range("height_m", self.height_m, 0.01, 10_000.0)
        check_range("terrain_m", self.terrain_m, 0.0, 1_000.0)
        seed_layout(STYLES[self.style], self.size_m)  # too small a city for its blocks fails here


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
        solid_u: float | None = None,
    ) -> None:
        """A vertical prism over a convex counter-clockwise `polygon` (N, 2): walls and a flat roof
        (none when `roof` is None). `solid_u`: every vertex samples this one texture column (a solid
        colour from a swatch atlas) instead of tiling the texture."""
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
        if solid_u is not None:
            uv[:] = (solid_u, 0.5)
        self.add_quads(wall, corners, uv)
        if roof is None:
            return
        top = np.column_stack([polygon, np.full(n, z1)])
        fan = np.column_stack([np.zeros(n - 2, int), np.arange(1, n - 1), np.arange(2, n)])
        top_uv = polygon / roof_tile if solid_u is None else np.tile((solid_u, 0.5), (n, 1))
        self.add(roof, top, fan, top_uv)

    def add_gable_house(
        self,
        wall: str,
        roof: str,
        rect: tuple[float, float, float, float],
        z1: float,
        tile: tuple[float, float],
        u_offset: float = 0.0,
    ) -> None:
        """Walls to `z1` over the rectangle (x0, y0, x1, y1) and a gable roof whose ridge runs along
        the longer side, pitched at about 35 degrees (triangular gable ends in the wall material)."""
        x0, y0, x1, y1 = rect
        along_x = (x1 - x0) >= (y1 - y0)
        self.add_prism(wall, None, _rect(x0, y0, x1, y1), 0.0, z1, tile, u_offset)
        # built with the ridge along x in (a, b) coordinates, then mapped to (x, y)
        a0, a1, b0, b1 = (x0, x1, y0, y1) if along_x else (y0, y1, x0, x1)
        bm, zr = 0.5 * (b0 + b1), z1 + 0.35 * (b1 - b0)
        slopes = np.array(
            [
                [[a0, b0, z1], [a1, b0, z1], [a1, bm, zr], [a0, bm, zr]],
                [[a1, b1, z1], [a0, b1, z1], [a0, bm, zr], [a1, bm, zr]],
            ]
        )
        ends = np.array(
            [[[a0, b1, z1], [a0, b0, z1], [a0, bm, zr]], [[a1, b0, z1], [a1, b1, z1], [a1, bm, zr]]]
        )
        slope_uv = (
            np.concatenate(
                [slopes[..., :1], np.linalg.norm(slopes[..., 1:] - [bm, zr], axis=-1, keepdims=True)], -1
            )
            / 8.0
        )
        end_uv = np.stack([(ends[..., 1] + u_offset) / tile[0], ends[..., 2] / tile[1]], -1)
        if not along_x:  # swapping the axes mirrors the faces: reverse their winding
            slopes, slope_uv = slopes[:, ::-1][..., [1, 0, 2]], slope_uv[:, ::-1]
            ends, end_uv = ends[:, ::-1][..., [1, 0, 2]], end_uv[:, ::-1]
        self.add_quads(roof, slopes, slope_uv)
        faces = np.array([[0, 1, 2], [3, 4, 5]])
        self.add(wall, ends.reshape(-1, 3), faces, end_uv.reshape(-1, 2))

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
    # drawn last, so the textures above stay what they were before these two existed
    images["ground_water"] = tex.water(rng)
    images["building_roof_tiles"] = tex.roof_tiles(rng)
    return images


@dataclass(frozen=True)
class Terrain:
    """Rolling hills under a procedural city: heights at the ground grid's points, piecewise linear
    over each cell's two triangles (0-1-2 and 0-2-3, as the ground quads are split), so `at` is
    exactly the ground mesh's height."""

    x_cuts: np.ndarray
    """(n,) sorted grid lines on x, metres"""
    y_cuts: np.ndarray
    """(m,) sorted grid lines on y, metres"""
    heights: np.ndarray
    """(n, m) height at (x_cuts[i], y_cuts[j])"""

    @classmethod
    def hills(
        cls, x_cuts: np.ndarray, y_cuts: np.ndarray, relief_m: float, rng: np.random.Generator
    ) -> Terrain:
        """Three sinusoidal swells, wavelengths 500-1500 m in random directions, scaled to span
        `relief_m` over the grid, lowest point at 0."""
        x, y = np.meshgrid(x_cuts, y_cuts, indexing="ij")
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
        return cls(np.asarray(x_cuts, np.float64), np.asarray(y_cuts, np.float64), z)

    def at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) ground height under (N, 2) points (clamped to the grid)."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        cx, cy = self.x_cuts, self.y_cuts
        i = np.clip(np.searchsorted(cx, xy[:, 0], side="right") - 1, 0, len(cx) - 2)
        j = np.clip(np.searchsorted(cy, xy[:, 1], side="right") - 1, 0, len(cy) - 2)
        u = np.clip((xy[:, 0] - cx[i]) / (cx[i + 1] - cx[i]), 0, 1)
        v = np.clip((xy[:, 1] - cy[j]) / (cy[j + 1] - cy[j]), 0, 1)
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


@dataclass(frozen=True)
class StreetPlan:
    """Where one city's streets, river and diagonal avenue run (metres, world frame). The grid plan
    has the same evenly spaced streets on both axes; a varied plan draws all of it from its seed."""

    streets: tuple[np.ndarray, np.ndarray]
    """centre lines: x of the streets running north-south, y of those running east-west"""
    widths: tuple[np.ndarray, np.ndarray]
    """carriageway width of each street"""
    sidewalk_m: float
    river: tuple[int, float, float] | None = None
    """(axis, lo, hi): water where lo < coordinate `axis` < hi (axis 0: the river flows north-south);
    the streets across it are bridges"""
    avenue: tuple[float, float] | None = None
    """(heading from +x in radians, carriageway width): a diagonal avenue through the centre"""
    kind: LayoutName = "grid"
    """which constructor drew it ('varied' cities also get plazas, gable roofs, capped towers)"""

    @classmethod
    def grid(cls, style: CityStyle, size_m: float) -> StreetPlan:
        half, p = size_m / 2.0, style.block_m
        c = np.arange(np.ceil(-half / p), np.floor(half / p) + 1) * p
        w = np.full(len(c), float(style.street_m))
        return cls((c, c), (w, w), float(style.sidewalk_m))

    @classmethod
    def varied(cls, style: CityStyle, size_m: float, rng: np.random.Generator) -> StreetPlan:
        """Blocks 0.6-1.5x the style's, one street in four 1.5x wider, the two central streets 1.7x
        (avenues); with probability 0.8 each, a river 1-2 blocks (at least 100-200 m) wide across
        one axis (clear of the seeds' streets) and a diagonal avenue (1.5x wide, 25-65 degrees off
        an axis)."""
        half, p = size_m / 2.0, style.block_m
        streets, widths = [], []
        for _axis in (0, 1):
            c = [0.0]
            for sign in (1.0, -1.0):
                x = sign * p * rng.uniform(0.6, 1.5)
                while abs(x) <= half:
                    c.append(x)
                    x += sign * p * rng.uniform(0.6, 1.5)
            c = np.sort(c)
            w = style.street_m * rng.choice([1.0, 1.0, 1.0, 1.5], len(c))
            w[c == 0.0] = 1.7 * style.street_m
            streets.append(c)
            widths.append(w)
        plan = cls((streets[0], streets[1]), (widths[0], widths[1]), float(style.sidewalk_m))
        river = plan._draw_river(p, half, size_m, rng) if rng.random() < 0.8 else None
        if river is not None:
            axis, lo, hi = river
            c, w = plan.streets[axis], plan.widths[axis]
            reach = w / 2 + plan.sidewalk_m
            keep = (c + reach <= lo) | (c - reach >= hi)
            streets[axis], widths[axis] = c[keep], w[keep]
        avenue = None
        if rng.random() < 0.8:
            heading = rng.uniform(np.radians(25), np.radians(65)) + (np.pi / 2) * int(rng.integers(2))
            avenue = (float(heading), 1.5 * style.street_m)
        return cls((streets[0], streets[1]), (widths[0], widths[1]), plan.sidewalk_m, river, avenue, "varied")

    def _draw_river(
        self, block_m: float, half: float, size_m: float, rng: np.random.Generator
    ) -> tuple[int, float, float] | None:
        axis = int(rng.integers(2))
        c, w = self.streets[axis], self.widths[axis]
        arms = self.arm_positions(size_m)[axis]
        kept = np.isin(c, [0.0, *arms])
        candidates = np.flatnonzero(~kept & (np.abs(c) < half - block_m / 2))
        if len(candidates) == 0:
            return None
        centre = float(c[candidates[int(rng.integers(len(candidates)))]])
        width = max(block_m, 100.0) * rng.uniform(1.0, 2.0)
        lo, hi = centre - width / 2, centre + width / 2
        for k in np.flatnonzero(kept):  # stay clear of the seeds' streets
            margin = w[k] / 2 + self.sidewalk_m + 6.0
            if c[k] < centre:
                lo = max(lo, c[k] + margin)
            else:
                hi = min(hi, c[k] - margin)
        return (axis, lo, hi) if hi - lo > 0.3 * block_m else None

    def arm_positions(self, size_m: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """Per axis, the (negative, positive) street positions of the seeds: the farthest street out
        to 0.35 x size_m on each side (the nearest one when none is that close)."""
        out = []
        for axis in (0, 1):
            c, w = self.streets[axis], self.widths[axis]
            pair = []
            for sign in (-1.0, 1.0):
                side = c[(sign * c > 0) & (np.abs(c) < size_m / 2 - w)]
                if len(side) == 0:
                    raise FarsightError(
                        f"size_m={size_m:g} is too small for this city's blocks: no street between "
                        f"the centre and the edge"
                    )
                near = side[np.abs(side) <= 0.35 * size_m]
                pair.append(
                    float(near[np.argmax(np.abs(near))] if len(near) else side[np.argmin(np.abs(side))])
                )
            out.append(tuple(pair))
        return out[0], out[1]

    def seeds(self, size_m: float) -> dict[str, tuple[float, float]]:
        """Seed names and their (x, y): the centre and four intersections on the two central streets."""
        (w, e), (s, n) = self.arm_positions(size_m)
        return {
            "center": (0.0, 0.0),
            "west": (w, 0.0),
            "east": (e, 0.0),
            "south": (0.0, s),
            "north": (0.0, n),
        }


class _Layout:
    """Places everything for one city into a MeshBuilder."""

    AVENUE_LIFT_M = 0.12
    """the diagonal avenue lies this far above the ground it crosses (no z-fighting with it)"""

    def __init__(self, style: CityStyle, size_m: float, rng: np.random.Generator, plan: StreetPlan) -> None:
        self.s, self.half, self.rng, self.plan = style, size_m / 2.0, rng, plan
        self.varied = plan.kind == "varied"
        self.builder = MeshBuilder()

    # -- ground -----------------------------------------------------------------------------------
    def _bands(self, axis: int) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
        sw = self.s.sidewalk_m
        c, width = self.plan.streets[axis], self.plan.widths[axis]
        roads = [(x - w / 2, x + w / 2) for x, w in zip(c, width, strict=True)]
        walks = [(x - w / 2 - sw, x - w / 2) for x, w in zip(c, width, strict=True)] + [
            (x + w / 2, x + w / 2 + sw) for x, w in zip(c, width, strict=True)
        ]
        return roads, walks

    QUAY_M = 5.0
    """paved promenade between a river and the buildings"""

    def blocks(self, axis: int) -> list[tuple[float, float]]:
        """Intervals on `axis` between sidewalks (and clear of a river) that hold buildings."""
        sw = self.s.sidewalk_m
        c, width = self.plan.streets[axis], self.plan.widths[axis]
        edges = [-self.half]
        edges += [e for x, w in zip(c, width, strict=True) for e in (x - w / 2 - sw, x + w / 2 + sw)]
        edges += [self.half]
        pairs = list(zip(edges[0::2], edges[1::2], strict=True))
        river = self.plan.river
        if river is not None and river[0] == axis:
            lo, hi = river[1] - self.QUAY_M, river[2] + self.QUAY_M
            pairs = [q for a, b in pairs for q in ((a, min(b, lo)), (max(a, hi), b))]
        return [(a, b) for a, b in pairs if b - a > 12.0]

    def grid_lines(self) -> tuple[np.ndarray, np.ndarray]:
        """The ground grid's cut lines on x and on y: street, sidewalk and river edges, split into
        cells of at most MAX_CELL_M."""
        out = []
        for axis in (0, 1):
            roads, walks = self._bands(axis)
            edges = [e for band in roads + walks for e in band]
            river = self.plan.river
            if river is not None and river[0] == axis:
                edges += [river[1], river[2]]
            out.append(_breakpoints(edges, self.half))
        return out[0], out[1]

    def ground(self, park_blocks: set[tuple[int, int]], plazas: set[tuple[int, int]]) -> None:
        x_cuts, y_cuts = self.grid_lines()

        def in_bands(v: np.ndarray, bands) -> np.ndarray:
            return np.any([(v > a) & (v < b) for a, b in bands], axis=0)

        masks = []
        for axis, cuts in enumerate((x_cuts, y_cuts)):
            centres = 0.5 * (cuts[:-1] + cuts[1:])
            roads, walks = self._bands(axis)
            block_of = np.full(len(centres), -1)
            for i, (a, b) in enumerate(self.blocks(axis)):
                block_of[(centres > a) & (centres < b)] = i
            wet = np.zeros(len(centres), bool)
            if self.plan.river is not None and self.plan.river[0] == axis:
                wet = (centres > self.plan.river[1]) & (centres < self.plan.river[2])
            masks.append((in_bands(centres, roads), in_bands(centres, walks), block_of, wet))
        (road_x, walk_x, block_x, wet_x), (road_y, walk_y, block_y, wet_y) = masks
        X0, Y0 = np.meshgrid(x_cuts[:-1], y_cuts[:-1], indexing="ij")
        X1, Y1 = np.meshgrid(x_cuts[1:], y_cuts[1:], indexing="ij")
        road = road_x[:, None] | road_y[None, :]
        walk = ~road & (walk_x[:, None] | walk_y[None, :])
        bi, bj = np.meshgrid(block_x, block_y, indexing="ij")
        park = np.zeros_like(road)
        for i, j in park_blocks:
            park |= (bi == i) & (bj == j)
        plaza = np.zeros_like(road)
        for i, j in plazas:
            plaza |= (bi == i) & (bj == j)
        interior = ~road & ~walk
        water = interior & (wet_x[:, None] | wet_y[None, :])
        interior &= ~water
        grass = interior & (park | self.s.lawn) & ~plaza
        materials = {
            "ground_road": road,
            "ground_sidewalk": walk,
            "ground_grass": grass,
            "ground_paving": interior & ~grass,
        }
        if water.any():
            materials["ground_water"] = water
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
        if self.plan.avenue is not None:
            self.avenue(*self.plan.avenue)

    def avenue(self, heading: float, width: float, piece_m: float = 5.0) -> None:
        """The diagonal avenue: a strip of road through the centre, edge to edge, in pieces of
        `piece_m` (short, so that on hills it follows the ground closely)."""
        d = np.array([np.cos(heading), np.sin(heading)])
        n = np.array([-d[1], d[0]])
        reach = self.half / np.max(np.abs(d))
        t = np.linspace(-reach, reach, int(np.ceil(2 * reach / piece_m)) + 1)
        across = np.array([-width / 2, 0.0, width / 2])
        pts = t[:, None, None] * d + across[None, :, None] * n  # (T, 3, 2)
        quads = np.stack([pts[:-1, :-1], pts[1:, :-1], pts[1:, 1:], pts[:-1, 1:]], axis=2).reshape(-1, 4, 2)
        e1, e2 = quads[0, 1] - quads[0, 0], quads[0, 2] - quads[0, 0]
        if e1[0] * e2[1] - e1[1] * e2[0] < 0:
            quads = quads[:, ::-1]  # counter-clockwise seen from above
        corners = np.concatenate([quads, np.full(quads.shape[:2] + (1,), self.AVENUE_LIFT_M)], axis=2)
        self.builder.add_quads("ground_road", corners, quads / 16.0)

    def _clear(self, points: np.ndarray, margin: float, river: bool = True) -> bool:
        """No point of (N, 2) `points` within `margin` of the river (unless `river` is False) or the
        diagonal avenue (for a convex footprint: the footprint does not reach them)."""
        points = np.atleast_2d(points)
        river = self.plan.river if river else None
        if river is not None:
            v = points[:, river[0]]
            if v.max() > river[1] - margin and v.min() < river[2] + margin:
                return False
        if self.plan.avenue is not None:
            heading, width = self.plan.avenue
            dist = points @ np.array([-np.sin(heading), np.cos(heading)])
            reach = width / 2 + margin
            if dist.max() > -reach and dist.min() < reach:
                return False
        return True

    # -- buildings --------------------------------------------------------------------------------
    def buildings(self, park_blocks: set[tuple[int, int]], plazas: set[tuple[int, int]]) -> None:
        for i, (x0, x1) in enumerate(self.blocks(0)):
            for j, (y0, y1) in enumerate(self.blocks(1)):
                if (i, j) in plazas:
                    self.plaza(x0, y0, x1, y1)
                elif (i, j) in park_blocks:
                    self.park_trees(x0, y0, x1, y1)
                else:
                    self.block(x0, y0, x1, y1)

    def plaza(self, x0: float, y0: float, x1: float, y1: float) -> None:
        """An open paved square with a round fountain basin in the middle."""
        r = min(x1 - x0, y1 - y0) / 10
        a = np.arange(16) * 2 * np.pi / 16
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        ring = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])
        if self._clear(ring, 1.0):
            self.builder.add_prism("object_metal", "object_metal", ring, 0.0, 0.8, (1e3, 1e3), roof_tile=1e3)

    def _height(self, x: float, y: float) -> float:
        lo, hi = self.s.height_m
        h = np.exp(self.rng.uniform(np.log(lo), np.log(hi)))
        boost = 1.0 + (self.s.centre_boost - 1.0) * np.exp(-(x * x + y * y) / (2 * 600.0**2))
        return float(h * boost)

    def _top(self, z: float) -> float:
        """A building top: capped at MAX_BUILDING_M in the varied layout."""
        return min(z, MAX_BUILDING_M) if self.varied else z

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
        if self.varied and not self._clear(_rect(fx0, fy0, fx1, fy1), s.sidewalk_m + 1.0):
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
                self._top(h * 1.3),
                tile,
                u_off,
            )
        elif roll < s.round_fraction + s.tower_fraction and h > 30:
            # a podium and setback tiers
            z, rect = 0.0, (fx0, fy0, fx1, fy1)
            tiers = int(rng.integers(2, 4))
            for t in range(tiers):
                top = self._top(h * (t + 1) / tiers * (1.0 + 0.6 * t))
                if top <= z:
                    break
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
        elif self.varied and h < 30 and rng.random() < s.pitched_fraction:
            b.add_gable_house(wall, "building_roof_tiles", (fx0, fy0, fx1, fy1), h, tile, u_off)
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
            if not self.varied or self._clear(np.array([x, y]), 4.0):
                self.tree(float(x), float(y))

    def street_furniture(self) -> None:
        """Street trees, lamp posts and parked/driving cars along every street."""
        rng, s = self.rng, self.s
        for axis in (0, 1):
            # axis 0: the streets along x (at y = c), crossed by the north-south streets (at x = t)
            crossing = self.plan.streets[axis]
            crossing_reach = self.plan.widths[axis] / 2 + s.sidewalk_m + 2
            for c, width in zip(self.plan.streets[1 - axis], self.plan.widths[1 - axis], strict=True):
                w = width / 2
                along = np.arange(-self.half + 8.0, self.half - 8.0, 12.0)
                near_crossing = np.any(np.abs(along[:, None] - crossing[None, :]) < crossing_reach, axis=1)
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
        if self.varied:
            river = self.plan.river
            on_bridge = river is not None and river[1] < (x, y)[river[0]] < river[2]
            margin = 3.0 if what == "car" else 1.0
            if (what == "tree" and on_bridge) or not self._clear(np.array([x, y]), margin, river=False):
                return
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
            b.add_prism("object_car", "object_car", body, 0.15, 0.95, (1.0, 1.0), solid_u=u)
            b.add_prism("object_car", "object_car", cabin, 0.95, 1.5, (1.0, 1.0), solid_u=u)


def seed_layout(style: CityStyle, size_m: float) -> dict[str, tuple[float, float]]:
    """Seed names and their (x, y) at intersections of the two central streets."""
    p = style.block_m
    a = max(1, int(np.floor(0.35 * size_m / p))) * p
    if a >= size_m / 2 - style.street_m:
        raise FarsightError(
            f"size_m={size_m:g} is too small for this style's {p:g} m blocks: "
            f"use at least {2 * (p + style.street_m) + 1:g}"
        )
    return StreetPlan.grid(style, size_m).seeds(size_m)


TRAJECTORY_PAIRS = (("west", "center"), ("center", "east"), ("south", "center"), ("center", "north"))
ARMS = ("west", "east", "south", "north")


def _corner_trajectories(
    config: ProceduralCityConfig, rng: np.random.Generator
) -> tuple[TrajectorySpec, ...]:
    """Varied layout: from each arm seed through the centre to another arm drawn from the seed, so
    most paths turn a corner (one in three goes straight across)."""
    out = []
    for start in ARMS:
        others = [a for a in ARMS if a != start]
        end = others[int(rng.integers(len(others)))]
        out.append(TrajectorySpec(start, end, config.frames, config.height_m, via=("center",)))
    return tuple(out)


def _plazas(layout: _Layout, rng: np.random.Generator) -> set[tuple[int, int]]:
    """Varied layout: each of the four blocks at the centre crossing is a plaza with probability
    1/2, every other block with the style's plaza_fraction."""
    centre = []
    for axis in (0, 1):
        blocks = layout.blocks(axis)
        below = [i for i, (_, b) in enumerate(blocks) if b <= 0]
        above = [i for i, (a, _) in enumerate(blocks) if a >= 0]
        centre.append({i for i in (below[-1:] + above[:1])})
    out = set()
    for i in range(len(layout.blocks(0))):
        for j in range(len(layout.blocks(1))):
            p = 0.5 if (i in centre[0] and j in centre[1]) else layout.s.plaza_fraction
            if rng.random() < p:
                out.add((i, j))
    return out


@dataclass(frozen=True)
class CitySummary:
    """What generate_city made: the city (as written at its directory)."""

    city: City

    def lines(self) -> list[str]:
        c = self.city
        return [
            f"city {c.name}: {c.provenance['triangles']} triangles, seeds {', '.join(c.seeds)}, "
            f"{len(c.trajectories)} trajectories -> {c.directory}"
        ]


def generate_city(config: ProceduralCityConfig, out_dir: Path, overwrite: bool = False) -> CitySummary:
    """Build a procedural city directory at `out_dir` (written to a temporary directory, then renamed)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FarsightError(f"{out_dir} exists and is not empty (use --overwrite to replace it)")
    style = STYLES[config.style]
    seeds_xy = seed_layout(style, config.size_m)
    # later children for the terrain and the varied plan: the first two (and so every flat grid
    # city) stay what they were before those existed
    layout_seq, texture_seq, terrain_seq, plan_seq = np.random.SeedSequence(config.seed).spawn(4)
    plan_rng = np.random.default_rng(plan_seq)
    if config.layout == "varied":
        plan = StreetPlan.varied(style, config.size_m, plan_rng)
        seeds_xy = plan.seeds(config.size_m)
    else:
        plan = StreetPlan.grid(style, config.size_m)
    layout = _Layout(style, config.size_m, np.random.default_rng(layout_seq), plan)
    rng = layout.rng
    nx, ny = len(layout.blocks(0)), len(layout.blocks(1))
    park_blocks = {(i, j) for i in range(nx) for j in range(ny) if rng.random() < style.park_fraction}
    plazas = _plazas(layout, plan_rng) if layout.varied else set()
    layout.ground(park_blocks, plazas)
    layout.buildings(park_blocks, plazas)
    layout.street_furniture()
    terrain = None
    if config.terrain_m > 0:
        terrain = Terrain.hills(*layout.grid_lines(), config.terrain_m, np.random.default_rng(terrain_seq))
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
        n: ReferencePoint(
            n, tuple(map(float, world[i])), tuple(map(float, world[i])), float(geo[i, 0]), float(geo[i, 1])
        )
        for i, n in enumerate(names)
    }
    if layout.varied:
        trajectories = _corner_trajectories(config, plan_rng)
    else:
        trajectories = tuple(
            TrajectorySpec(a, b, config.frames, config.height_m) for a, b in TRAJECTORY_PAIRS
        )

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
                "machine": machine_info(),
            },
        )
        write_city(city)
    return CitySummary(dataclasses.replace(city, directory=out_dir, mesh_path=out_dir / "mesh.glb"))


def seeds_toml(style_name: str, size_m: float = 2400.0, frames: int = 100, height_m: float = 1.7) -> str:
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
            f"frames = {frames}",
            f"height_m = {height_m!r}",
        ]
    return "\n".join(lines) + "\n"
