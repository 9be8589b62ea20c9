"""Camera paths between seeds: a fixed number of frames from A towards B at a height above the ground.

Step i of N sits at A + (i / N) (B - A), for i = 0 .. N-1: B itself is not included, so the paths
A->B and B->C chain without a duplicate frame. The camera's height is `height_m` above the ground
under it, found by casting a ray straight down onto the mesh (onto the ground class when the city
has labels). It looks horizontally from A towards B; optional yaw and pitch jitter (degrees, normal
with that standard deviation) comes from an explicit generator seeded by the trajectory's seed.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from ..city import City, TrajectorySpec
from ..errors import FarsightError
from ..semantics import GROUND
from .camera import look_pose

PROBE_TOP_M = 10_000.0
RING_RADII_M = (2.0, 5.0, 10.0, 20.0)


@dataclass(frozen=True)
class JitterConfig:
    yaw_deg: float = 0.0
    """standard deviation of heading jitter, degrees"""
    pitch_deg: float = 0.0
    """standard deviation of pitch jitter, degrees"""
    height_m: tuple[float, float] | None = None
    """camera height above the ground drawn per trajectory, log-uniform in [low, high] metres (1.5 to
    150: street level to drone); None: the trajectory's own height"""
    climb: bool = False
    """with height_m: the camera climbs or descends along each trajectory instead of holding one
    height, log-linearly between a height drawn in the lowest third of the log range and one drawn in
    the highest third (1.5-150 m: from 1.5-4.6 m to 48-150 m), so that every trajectory has frames
    from the street and frames from above the roofs"""

    def __post_init__(self) -> None:
        if not (0 <= self.yaw_deg <= 180 and 0 <= self.pitch_deg <= 90):
            raise FarsightError(
                "jitter yaw_deg (0 to 180) and pitch_deg (0 to 90) are standard deviations in degrees, "
                f"got {self.yaw_deg} and {self.pitch_deg}"
            )
        if self.height_m is not None and not 0 < self.height_m[0] <= self.height_m[1] <= 10_000.0:
            raise FarsightError(
                "jitter height_m must be [low, high] with 0 < low <= high <= 10000, "
                f"got {list(self.height_m)}"
            )
        if self.climb and self.height_m is None:
            raise FarsightError("jitter climb needs height_m, the range it climbs through")

    def heights(self, frames: int, rng: np.random.Generator) -> float | np.ndarray | None:
        """The camera height above the ground: None (the trajectory's own), one height for the
        whole trajectory, or (frames,) heights when it climbs."""
        if self.height_m is None:
            return None
        lo, hi = np.log(self.height_m[0]), np.log(self.height_m[1])
        if not self.climb:
            return float(np.exp(rng.uniform(lo, hi)))
        third = (hi - lo) / 3
        low, high = rng.uniform(lo, lo + third), rng.uniform(hi - third, hi)
        start, end = (high, low) if rng.random() < 0.5 else (low, high)
        return np.exp(np.linspace(start, end, frames))


class GroundProbe:
    """Height of the ground under (x, y) world points, by ray casting down onto the mesh.

    The topmost hit on the ground-class geometry counts; where that misses (reconstructed meshes have
    patchy ground labels) or the city has no labels, the topmost hit on the whole mesh; where that
    misses too, the city's fitted ground plane (if it has one) within the mesh's extent; and where
    there is none, the ground found on the nearest ring of probes around the point (holes of a
    reconstructed mesh), inside the mesh's footprint.
    """

    def __init__(self, city: City, meshes) -> None:
        from .renderer import world_mesh

        ground = world_mesh(city, [m for m in meshes if m.class_id == GROUND])
        self._setup(world_mesh(city, meshes), ground, city.ground_plane)

    @classmethod
    def of_mesh(cls, mesh_world, ground_faces: np.ndarray, plane=None) -> GroundProbe:
        """The same probe over a mesh in world metres and a (F,) mask of its ground-class faces:
        build-city places lat/lon seeds with it before the city exists, so seeds and cameras stand
        on the same ground."""
        probe = cls.__new__(cls)
        faces = np.flatnonzero(np.asarray(ground_faces, dtype=bool))
        ground = mesh_world.submesh([faces], append=True) if len(faces) else None
        probe._setup(mesh_world, ground, plane)
        return probe

    def _setup(self, mesh, ground, plane) -> None:
        self.ground, self.mesh, self.plane = ground, mesh, plane
        lo, hi = self.mesh.bounds
        margin = 25.0  # metres: a reconstructed mesh stops short of where the cameras stood
        self._extent = (lo[:2] - margin, hi[:2] + margin)

    @staticmethod
    def _topmost(mesh, xy: np.ndarray) -> np.ndarray:
        origins = np.column_stack([xy, np.full(len(xy), PROBE_TOP_M)])
        dirs = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
        locations, index_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
        z = np.full(len(xy), np.nan)
        if len(index_ray):
            order = np.lexsort((-locations[:, 2], index_ray))
            first = np.unique(index_ray[order], return_index=True)[1]
            z[index_ray[order][first]] = locations[order][first, 2]
        return z

    def heights(self, xy: np.ndarray) -> np.ndarray:
        """(N,) ground z under (N, 2) points; NaN where the ray misses the mesh."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        z = self._topmost(self.ground, xy) if self.ground is not None else np.full(len(xy), np.nan)
        miss = np.isnan(z)
        if miss.any():
            z[miss] = self._topmost(self.mesh, xy[miss])
        miss = np.isnan(z)
        if miss.any() and self.plane is not None:
            # holes of a reconstructed mesh: the fitted ground plane, within the mesh's extent
            lo, hi = self._extent
            inside = miss & np.all((xy >= lo) & (xy <= hi), axis=1)
            a, b, c = self.plane
            z[inside] = a * xy[inside, 0] + b * xy[inside, 1] + c
        miss = np.isnan(z)
        if miss.any():
            z[miss] = self._around(xy[miss])
        return z

    def _around(self, xy: np.ndarray) -> np.ndarray:
        """Holes with no plane (a street the footage never saw into): the median height found on the
        nearest ring of probes around the point (RING_RADII_M, 8 directions), inside the mesh's
        footprint only; NaN where no ring finds ground."""
        lo, hi = self.mesh.bounds[0][:2], self.mesh.bounds[1][:2]
        z = np.full(len(xy), np.nan)
        angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        ring = np.column_stack([np.cos(angles), np.sin(angles)])
        for i, p in enumerate(xy):
            if not np.all((p >= lo) & (p <= hi)):
                continue
            for radius in RING_RADII_M:
                probes = p + radius * ring
                found = (
                    self._topmost(self.ground, probes) if self.ground is not None else probes[:, 0] * np.nan
                )
                if np.isnan(found).all():
                    found = self._topmost(self.mesh, probes)
                if not np.isnan(found).all():
                    z[i] = float(np.nanmedian(found))
                    break
        return z


def trajectory_seed(seed: int, city_name: str, trajectory: str) -> np.random.SeedSequence:
    """A generator seed per (run seed, city, trajectory), stable across processes and orderings."""
    return np.random.SeedSequence([seed, zlib.crc32(city_name.encode()), zlib.crc32(trajectory.encode())])


def trajectory_poses(
    city: City, spec: TrajectorySpec, probe: GroundProbe, seed: int, jitter: JitterConfig = JitterConfig()
) -> np.ndarray:
    """(frames, 4, 4) OpenCV cam_to_world poses in world metres."""
    if spec.frames < 1:
        raise FarsightError(f"trajectory {spec.name}: frames must be >= 1, got {spec.frames}")
    for name in spec.seeds:
        if name not in city.seeds:
            raise FarsightError(
                f"unknown seed {name!r} in city {city.name}; seeds are: {', '.join(sorted(city.seeds))}"
            )
    points = [np.asarray(city.seeds[n].world) for n in spec.seeds]
    for p, q in zip(points, points[1:], strict=False):
        if np.linalg.norm((q - p)[:2]) < 1e-6:
            raise FarsightError(f"trajectory {spec.name}: two consecutive seeds are at the same place")
    for name, p in zip(spec.seeds, points, strict=True):
        if np.isnan(probe.heights(p[None, :2]))[0]:
            raise FarsightError(
                f"seed {name!r} is outside the mesh: no ground under ({p[0]:.1f}, {p[1]:.1f})"
            )
    xy, heading = _path(points, spec.frames)
    ground = probe.heights(xy)
    missing = np.flatnonzero(np.isnan(ground))
    if len(missing):
        raise FarsightError(
            f"trajectory {spec.name}: no ground under frame {missing[0]} at ({xy[missing[0], 0]:.1f}, "
            f"{xy[missing[0], 1]:.1f}); the path leaves the mesh"
        )
    rng = np.random.default_rng(trajectory_seed(seed, city.name, spec.name))
    yaw = heading + np.radians(jitter.yaw_deg) * rng.standard_normal(spec.frames)
    pitch = np.radians(jitter.pitch_deg) * rng.standard_normal(spec.frames)
    drawn = jitter.heights(spec.frames, rng)  # after the angles: their draws stay what they were
    height = spec.height_m if drawn is None else drawn
    positions = np.column_stack([xy, ground + height])
    return np.stack([look_pose(p, y, q) for p, y, q in zip(positions, yaw, pitch, strict=True)])


def _path(points: list[np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) positions and (n,) headings of n frames along the polyline through `points`: spread
    evenly over its length from the first point (the last not included), each frame heading along
    its own segment (so the camera turns at a via seed)."""
    a, b = points[0], points[-1]
    if len(points) == 2:  # one straight segment, computed exactly as it always was
        t = np.arange(n) / n
        return a[:2] + t[:, None] * (b - a)[:2], np.full(n, np.arctan2(*(b - a)[1::-1]))
    legs = np.array([np.linalg.norm((q - p)[:2]) for p, q in zip(points, points[1:], strict=False)])
    starts = np.concatenate([[0.0], np.cumsum(legs)[:-1]])
    s = np.arange(n) / n * legs.sum()
    leg = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(legs) - 1)
    xy, heading = np.empty((n, 2)), np.empty(n)
    for i, k in enumerate(leg):
        p, q = points[k], points[k + 1]
        xy[i] = p[:2] + (s[i] - starts[k]) / legs[k] * (q - p)[:2]
        heading[i] = np.arctan2(*(q - p)[1::-1])
    return xy, heading


def orbit_poses(
    n: int, radius_m: float, height_m: float, arc_deg: float, look_at_height_m: float = 10.0
) -> np.ndarray:
    """(n, 4, 4) OpenCV cam_to_world of an aerial orbit around the world origin: `arc_deg` of a
    circle of `radius_m` at `height_m`, each camera looking at the point `look_at_height_m` above
    the origin (how Google Earth tours and drone orbits film a city)."""
    poses = []
    for a in np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, n)):
        c = np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m])
        d = np.array([-c[0], -c[1], look_at_height_m - height_m])
        poses.append(look_pose(c, np.arctan2(d[1], d[0]), np.arctan2(d[2], np.linalg.norm(d[:2]))))
    return np.array(poses)
