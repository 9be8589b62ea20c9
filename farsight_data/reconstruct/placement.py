"""Where a city's seeds and cameras stand, the last stage before the city files: the ground plane
under posed frames (for the parts of the world the mesh has no ground in), and every seed placed
once, whatever the route: at its located model position, else on the ground at its lat/lon, with
the points a source names itself (an Earth Studio export's track points) and the default seeds of a
source that has none (a tileset's west-east pair)."""

from __future__ import annotations

import numpy as np

from ..city import ReferencePoint, TrajectorySpec
from ..errors import FarsightError
from ..geo.align import find_ground
from ..geo.geodesy import GeoPoint, enu_to_geodetic, geodetic_to_enu
from ..geo.seeds import ReferencePoints
from .routes import FixedAlignment, PosedFrames

ASSUMED_CAMERA_HEIGHT_M = 1.7  # eye height of street footage, when the road did not reconstruct


def place_seeds(
    seeds: ReferencePoints | None,
    located: dict,
    similarity,
    probe,
    origin: GeoPoint | None,
    fixed: FixedAlignment | None,
) -> tuple[dict[str, ReferencePoint], tuple[TrajectorySpec, ...]]:
    """(seeds by name, trajectories) of the city. A seed located in the model keeps that position;
    one that is not stands on the ground (`probe`: render-trajectory's GroundProbe) at its lat/lon,
    or, in a source's fixed frame, at its alt where it has one. Trajectories: the seeds file's, else
    between the source's first two landmarks, else between its default pair."""
    out: dict[str, ReferencePoint] = {}
    inv = np.linalg.inv(similarity.matrix)
    for name, world in (fixed.landmarks if fixed is not None else {}).items():
        out[name] = _seed(name, np.asarray(world, np.float64), inv, None, None, origin)
    for s in seeds.seeds.values() if seeds is not None else ():
        loc = located.get(s.name)
        if loc is not None:
            world = similarity.apply(np.asarray(loc.model, np.float64)[None])[0]
        elif fixed is not None:
            if s.lat is None:
                raise FarsightError(
                    f"{seeds.path}: seed '{s.name}' has no lat/lon to place it by in the source's own frame"
                )
            world = geodetic_to_enu(s.lat, s.lon, s.alt if s.alt is not None else 0.0, fixed.origin)[0]
            if s.alt is None:
                world[2] = ground_height(probe, world[:2], s.name)
        else:
            world = seeds.world(s.name)
            world[2] = ground_height(probe, world[:2], s.name)
        model = None if loc is None else loc.model
        out[s.name] = _seed(s.name, world, inv, model, (s.lat, s.lon), origin)
    if seeds is not None and seeds.trajectories:
        return out, seeds.trajectories
    names = list(fixed.landmarks) if fixed is not None else []
    if len(names) >= 2:
        return out, (TrajectorySpec(names[0], names[1], fixed.default_steps),)
    if seeds is None and fixed is not None and fixed.default_pair_m is not None:
        return default_pair(probe, fixed.origin, fixed.default_pair_m, fixed.default_steps)
    return out, seeds.trajectories if seeds is not None else ()


def _seed(
    name: str, world: np.ndarray, inv: np.ndarray, model, latlon, origin: GeoPoint | None
) -> ReferencePoint:
    if model is None:
        model = (inv @ np.append(world, 1.0))[:3]
    lat, lon = latlon if latlon is not None else (None, None)
    if lat is None and origin is not None:
        lat, lon, _ = enu_to_geodetic(world[None], origin)[0]
    return ReferencePoint(
        name,
        tuple(map(float, world)),
        tuple(map(float, model)),
        None if lat is None else float(lat),
        None if lon is None else float(lon),
    )


def default_pair(probe, origin: GeoPoint, across_m: float, steps: int):
    """A west-east pair of seeds `across_m` apart through the origin (within the mesh's extent,
    pulled in until there is ground under both) and the trajectory between them."""
    lo, hi = probe.mesh.bounds[0][0], probe.mesh.bounds[1][0]
    west, east = max(-0.5 * across_m, 0.8 * min(lo, 0.0)), min(0.5 * across_m, 0.8 * max(hi, 0.0))
    for fraction in (1.0, 0.7, 0.4, 0.2):
        try:
            out = {}
            for name, x in (("west", fraction * west), ("east", fraction * east)):
                world = np.array([x, 0.0, 0.0])
                world[2] = ground_height(probe, world[:2], name)
                out[name] = _seed(name, world, np.eye(4), world, None, origin)
            return out, (TrajectorySpec("west", "east", steps),)
        except FarsightError:
            continue
    raise FarsightError("no ground under a west-east pair of seeds near the centre; give seeds")


def ground_height(probe, xy: np.ndarray, name: str) -> float:
    """The ground under a lat/lon seed, by render-trajectory's GroundProbe (topmost ground-class
    hit, then topmost hit, then the fitted plane or the ground around a hole)."""
    z = float(probe.heights(np.asarray(xy, dtype=np.float64)[None, :2])[0])
    if np.isnan(z):
        raise FarsightError(f"seed '{name}' is outside the mesh: no ground under it")
    return z


def city_ground_plane(frames: PosedFrames, similarity, shading: str, lines: list[str], seed: int = 0):
    """The ground plane z = a x + b y + c of posed frames' sparse points in the world frame (used
    where the mesh has no ground), or None: the dense mesh carries the ground, or aerial footage
    with a fixed frame has no eye height to assume; street footage without a road in its points
    stands on level ground at eye height below the median camera."""
    pts = similarity.apply(np.array([p.xyz for p in frames.rec.points3D.values()]))
    cams = similarity.apply(np.array([v.centre for v in frames.views.values()]))
    plane = fit_ground_plane(pts, cams, seed=seed)
    if plane is not None:
        a, b, c = plane
        lines.append(f"ground plane: z = {a:.4f} x + {b:.4f} y + {c:.2f} (used where the mesh has no ground)")
    elif shading == "unlit":
        lines.append("ground plane: none in the sparse points (the dense mesh carries the ground)")
    elif frames.fixed is not None:
        lines.append("ground plane: none in the sparse points (aerial footage: no eye height to assume)")
    else:
        plane = (0.0, 0.0, float(np.median(cams[:, 2]) - ASSUMED_CAMERA_HEIGHT_M))
        lines.append(
            f"  warning: no ground plane in the sparse points; assuming level ground "
            f"{ASSUMED_CAMERA_HEIGHT_M} m below the median camera (z = {plane[2]:.2f})"
        )
    return plane


def fit_ground_plane(points_world: np.ndarray, cameras_world: np.ndarray, seed: int = 0, tol_m: float = 0.3):
    """(a, b, c) of the ground z = a x + b y + c in the world frame (see geo.align.find_ground), or None."""
    found = find_ground(
        points_world,
        cameras_world,
        np.array([0.0, 0.0, 1.0]),
        tol_m,
        clearance=0.5,
        seed=seed,
        radius=30.0,
        max_angle_deg=5.0,
    )
    if found is None:
        return None
    n, centre, _ = found
    a, b = -n[0] / n[2], -n[1] / n[2]
    return (float(a), float(b), float(centre[2] - a * centre[0] - b * centre[1]))
