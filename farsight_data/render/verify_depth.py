"""`farsight verify-depth`: re-compute the depth of some frames by an independent method and compare.

The independent method is ray casting: Embree (through trimesh and embreex) finds the triangle hit
by each pixel-centre ray of the written K and cam_to_world, and the z-depth is then intersected with
that triangle's plane in float64 from the world-frame vertices. The comparison is made on interior
pixels: those whose 3x3 neighbourhood is hit on one geometry without a depth jump (at silhouettes a
ray and a rasteriser may pick different surfaces by a hair). A frame disagrees when an interior pixel
errs beyond `rel_tol` or has depth in one method and none in the other.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..city import City, load_city
from ..dataset.shards import DatasetReader, Sample
from ..errors import FarsightError
from ..fileio import sha256_file
from .camera import pixel_rays
from .renderer import load_city_meshes, world_mesh

log = logging.getLogger(__name__)

RANGE_BINS_M = ((0.0, 10.0), (10.0, 100.0), (100.0, 250.0), (250.0, 500.0), (500.0, 1000.0))


@dataclass(frozen=True)
class VerifyDepthConfig:
    frames: int = 5
    """number of frames to check, drawn at random with `seed`"""
    seed: int = 0
    rel_tol: float = 3e-5
    """largest relative depth error allowed on an interior pixel (the precise-depth target)"""
    jump: float = 0.02
    """relative depth change between neighbours that marks a silhouette"""

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise FarsightError(f"--frames must be >= 1, got {self.frames}")


@dataclass
class FrameCheck:
    key: str
    interior_pixels: int
    presence_mismatch: int
    """interior pixels with depth in one method and none in the other"""
    bins: dict[str, dict[str, float]] = field(default_factory=dict)
    max_rel_error: float = 0.0

    def ok(self, rel_tol: float) -> bool:
        return self.presence_mismatch == 0 and self.max_rel_error <= rel_tol


class RayCaster:
    """Pixel-centre rays against the city mesh in world metres (Embree hits, float64 plane refinement)."""

    def __init__(self, city: City) -> None:
        meshes = load_city_meshes(city)
        self.geometry_of_face = np.concatenate([np.full(len(m.mesh.faces), i) for i, m in enumerate(meshes)])
        self.mesh = world_mesh(city, meshes)
        try:
            from trimesh.ray.ray_pyembree import RayMeshIntersector
        except ImportError as exc:  # embreex is a pinned dependency
            raise FarsightError(f"verify-depth needs embreex for ray casting ({exc})") from None
        self.intersector = RayMeshIntersector(self.mesh)
        tri = self.mesh.vertices[self.mesh.faces]  # (F, 3, 3) float64
        self.v0 = tri[:, 0]
        self.normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])

    def zdepth(self, K: np.ndarray, cam_to_world: np.ndarray, shape: tuple[int, int]):
        """(H, W) z-depth (inf = miss) and (H, W) geometry index (-1 = miss)."""
        h, w = shape
        rays_cam = pixel_rays(K, w, h).reshape(-1, 3)
        dirs = rays_cam @ cam_to_world[:3, :3].T  # camera z = 1: ray parameter = z-depth
        origin = cam_to_world[:3, 3]
        unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        tri = self.intersector.intersects_first(np.tile(origin, (len(unit), 1)), unit)
        depth = np.full(len(unit), np.inf)
        geometry = np.full(len(unit), -1)
        hit = tri >= 0
        n = self.normal[tri[hit]]
        depth[hit] = np.einsum("ij,ij->i", self.v0[tri[hit]] - origin, n) / np.einsum(
            "ij,ij->i", dirs[hit], n
        )
        geometry[hit] = self.geometry_of_face[tri[hit]]
        return depth.reshape(h, w), geometry.reshape(h, w)


def _interior(geometry: np.ndarray, depth: np.ndarray, jump: float) -> np.ndarray:
    h, w = geometry.shape
    g = np.pad(geometry, 1, mode="edge")
    d = np.pad(np.where(np.isfinite(depth), depth, -1.0), 1, mode="edge")
    centre = np.where(np.isfinite(depth), depth, -1.0)
    ok = np.ones((h, w), dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            gn = g[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            dn = d[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            ok &= gn == geometry
            ok &= np.abs(dn - centre) <= jump * np.abs(centre)
    return ok


def check_frame(sample: Sample, caster: RayCaster, config: VerifyDepthConfig) -> FrameCheck:
    near, far = float(sample.meta["near"]), float(sample.meta["far"])
    ray_depth, geometry = caster.zdepth(sample.K, sample.cam_to_world, sample.depth_m.shape)
    inside = _interior(geometry, ray_depth, config.jump)
    inside &= ~(ray_depth < near)  # closer than near: the render shows what lies behind; not comparable
    expected = np.where((ray_depth >= near) & (ray_depth <= far), ray_depth, 0.0)
    got = sample.depth_m.astype(np.float64)
    presence = inside & ((expected > 0) != (got > 0))
    both = inside & (expected > 0) & (got > 0)
    rel = np.abs(got[both] - expected[both]) / expected[both]
    check = FrameCheck(
        sample.key,
        int(inside.sum()),
        int(presence.sum()),
        max_rel_error=float(rel.max()) if rel.size else 0.0,
    )
    z = expected[both]
    for lo, hi in RANGE_BINS_M:
        m = (z >= lo) & (z < hi)
        if m.any():
            check.bins[f"{lo:g}-{hi:g}"] = {
                "pixels": int(m.sum()),
                "median": float(np.median(rel[m])),
                "p99": float(np.percentile(rel[m], 99)),
                "max": float(rel[m].max()),
            }
    return check


@dataclass(frozen=True)
class DepthCheckSummary:
    """The frames verify-depth checked, against the tolerance it checked them with."""

    checks: list[FrameCheck]
    rel_tol: float

    @property
    def disagreeing(self) -> list[str]:
        return [c.key for c in self.checks if not c.ok(self.rel_tol)]

    def lines(self) -> list[str]:
        bad = self.disagreeing
        verdict = (
            f"{len(bad)} of {len(self.checks)} frames disagree with ray casting: {', '.join(bad)}"
            if bad
            else f"all {len(self.checks)} frames agree with ray casting"
        )
        return [*report(self.checks, self.rel_tol).splitlines(), verdict]


def verify_depth(
    dataset_dir: Path, city_dir: Path, config: VerifyDepthConfig = VerifyDepthConfig()
) -> DepthCheckSummary:
    """Check `config.frames` random frames of a dataset against ray casting on its city."""
    reader = DatasetReader(dataset_dir)
    city = load_city(city_dir)
    recorded = reader.info.get("identity", {}).get("city", {}).get("mesh_sha256")
    if recorded and recorded != sha256_file(city.mesh_path):
        raise FarsightError(
            f"{city_dir} is not the city {dataset_dir} was rendered from (mesh sha256 differs)"
        )
    keys = sorted(reader.keys())
    rng = np.random.default_rng(config.seed)
    chosen = sorted(rng.choice(len(keys), size=min(config.frames, len(keys)), replace=False))
    caster = RayCaster(city)
    return DepthCheckSummary(
        [check_frame(reader.get(keys[i]), caster, config) for i in chosen], config.rel_tol
    )


def report(checks: list[FrameCheck], rel_tol: float) -> str:
    lines = [f"{'frame':40s} {'interior px':>11s} {'mismatch':>8s} {'max rel err':>11s}  verdict"]
    for c in checks:
        verdict = "ok" if c.ok(rel_tol) else "DISAGREES"
        lines.append(
            f"{c.key:40s} {c.interior_pixels:11d} {c.presence_mismatch:8d} {c.max_rel_error:11.2e}  {verdict}"
        )
    lines.append("relative error by true depth (all checked frames):")
    merged: dict[str, list] = {}
    for c in checks:
        for name, b in c.bins.items():
            merged.setdefault(name, []).append(b)
    for lo, hi in RANGE_BINS_M:
        name = f"{lo:g}-{hi:g}"
        if name in merged:
            bs = merged[name]
            px = sum(b["pixels"] for b in bs)
            med = float(np.median([b["median"] for b in bs]))
            lines.append(
                f"  {name:>9s} m  {px:9d} px  median of frame medians {med:.2e}  "
                f"worst frame p99 {max(b['p99'] for b in bs):.2e}  "
                f"max {max(b['max'] for b in bs):.2e}"
            )
    lines.append(
        f"tolerance: {rel_tol:g} relative on interior pixels; silhouettes (3x3 with another surface "
        "or a depth jump) are not compared"
    )
    return "\n".join(lines)
