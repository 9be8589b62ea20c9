"""The alignment stage of build-city: the similarity from a route's model frame to the world
(ENU metres at the seeds' origin), with its up direction and a report.

- A source that carries its frame (an Earth Studio export, a tileset: routes.FixedAlignment): the
  identity; the seeds are checks, their residuals the distances from where their lat/lon/alt put
  them.
- Otherwise the seeds located in the model (geo.locate: model positions, a frame's centre,
  triangulated pixels), else per-frame GPS, fitted by geo.align.align with the up found from the
  cameras' image axes, the ground of the sparse points, a straight path's seed line, or the
  mesh's dominant plane.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..config import to_dict
from ..errors import FarsightError
from ..geo.align import (
    IMAGE_AXES_MIN_SPREAD,
    AlignConfig,
    AlignmentReport,
    Similarity,
    align,
    collinearity,
    find_ground,
    plane_support,
    roll_deg,
    up_from_cameras,
    up_from_ground,
    up_from_image_axes,
    up_from_line_and_axes,
)
from ..geo.geodesy import GeoPoint, geodetic_to_enu
from ..geo.locate import locate_point
from ..geo.seeds import ReferencePoints
from .routes import FixedAlignment, PlacedMesh, PosedFrames

if TYPE_CHECKING:
    from .build_city import BuildCityConfig


def align_city(
    got: PosedFrames | PlacedMesh, seeds: ReferencePoints | None, located, config: BuildCityConfig
):
    """(Similarity, AlignmentReport, up in the model frame) of what a route yielded."""
    frames = got if isinstance(got, PosedFrames) else got.frames
    if got.fixed is not None:
        return fixed_alignment(got.fixed, seeds, located)
    views = None if frames is None else frames.views
    rec = None if frames is None else frames.rec
    frame_set = None if frames is None else frames.frame_set
    mesh = got.mesh if isinstance(got, PlacedMesh) else None
    return _align(seeds, located, views, rec, frame_set, config, mesh)


def fixed_alignment(fixed: FixedAlignment, seeds: ReferencePoints | None, located):
    """The identity (the model is in ENU metres at the fixed origin) and a report whose residuals
    are the located seeds' distances from where their lat/lon/alt put them (checks, not the fit)."""
    residuals = {}
    for name, loc in located.items():
        s = seeds.seeds[name]
        if s.lat is None:
            continue
        truth = geodetic_to_enu(s.lat, s.lon, s.alt if s.alt is not None else 0.0, fixed.origin)[0]
        d = np.asarray(loc.model, dtype=np.float64) - truth
        residuals[name] = float(np.linalg.norm(d if s.alt is not None else d[:2]))
    rms = float(np.sqrt(np.mean(np.square(list(residuals.values()))))) if residuals else 0.0
    report = AlignmentReport(
        method=fixed.method,
        n_points=len(residuals),
        residual_rms_m=rms,
        per_seed_residual_m=residuals,
        scale_m_per_unit=1.0,
    )
    return Similarity(1.0, np.eye(3), np.zeros(3)), report, np.array([0.0, 0.0, 1.0])


def _up(rec, views, mode: str) -> tuple[np.ndarray, str]:
    """The reconstruction's up and how it was found: the image x-axes of upright footage (auto, when
    the cameras turn enough for the axes to fix it; image-axes), the ground plane under the cameras
    (auto otherwise, or ground), or minus the cameras' mean down vector (cameras, and the last
    resort of auto)."""
    rotations = np.array([v.world_to_cam[:, :3] for v in views.values()])
    cams = up_from_cameras(rotations)
    if mode == "cameras":
        return cams, "cameras' mean down vector"
    axes, spread = up_from_image_axes(rotations)
    if mode == "image-axes" or (mode == "auto" and spread >= IMAGE_AXES_MIN_SPREAD):
        return axes, f"image x-axes (spread {spread:.2f})"
    cams = axes  # the pitch-free estimate where the axes fix only the roll
    points = np.array([p.xyz for p in rec.points3D.values()])
    centres = np.array([v.centre for v in views.values()])
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0))) or float(np.ptp(points, axis=0).max())
    tol, radius = 0.002 * extent, 0.3 * extent
    # auto: street footage is held within a few degrees of level, so the road may correct the cameras
    # by at most 5 degrees (a narrow strip of road along a straight path cannot fix the roll better
    # than that); --up ground allows 60 degrees, for aerial footage pitched towards the ground
    max_angle = 60.0 if mode == "ground" else 5.0
    found = find_ground(points, centres, cams, tol=tol, radius=radius, max_angle_deg=max_angle)
    if found is not None and found[2] > 1.5 * plane_support(points, centres, cams, tol, radius):
        return found[0], "ground plane under the cameras"
    if mode == "ground":
        raise FarsightError.about(
            "up", 'up "ground": no ground plane found under the cameras; use up "cameras"'
        )
    return cams, f"image x-axes, cameras' mean up in their plane (spread {spread:.2f})"


def _mesh_up(mesh) -> np.ndarray:
    """Up of a mesh without cameras: the normal of its dominant plane (the ground), turned so that
    most of the mesh lies above it (buildings rise from the ground)."""
    rng = np.random.default_rng(0)
    pts = mesh.sample(20000, seed=0) if len(mesh.faces) else mesh.vertices
    normal = up_from_ground(pts, pts.mean(0, keepdims=True), seed=int(rng.integers(1 << 30)))
    base = np.percentile(pts @ normal, 50)
    if np.mean(pts @ normal > base + 1e-9) < np.mean(pts @ normal < base - 1e-9):
        normal = -normal
    return normal


def locate_points(seeds: ReferencePoints, views) -> dict[str, object]:
    """Model positions of the seeds that can be placed in the reconstruction (by name, file order)."""
    located = {}
    for s in seeds.seeds.values():
        loc = locate_point(s, views)
        if loc is not None:
            located[s.name] = loc
    return located


def _align(seeds: ReferencePoints, located_seeds, views, rec, frame_set, config: BuildCityConfig, mesh=None):
    up_method, roll = "mesh's dominant plane", None
    if views is not None:
        up, up_method = _up(rec, views, config.up)
        if config.up in ("auto", "image-axes") and seeds is not None:
            on_line = _up_from_seed_line(seeds, located_seeds, views, config)
            if on_line is not None:
                up, up_method = on_line, "image x-axes and the seeds' line with its heights (a straight path)"
        roll = roll_deg(np.array([v.world_to_cam[:, :3] for v in views.values()]), up)
    elif mesh is not None:
        up = _mesh_up(mesh)
    else:
        up, up_method = np.array([0.0, 0.0, 1.0]), "none"
    sim, report = _fit(seeds, located_seeds, views, frame_set, config, up)
    report.up_method, report.up_roll_deg = up_method, roll
    return sim, report, up


def _up_from_seed_line(seeds: ReferencePoints, located_seeds, views, config: BuildCityConfig):
    """Up of a straight path (cameras facing one way: their x-axes fix only the roll) from seeds
    with heights that lie on a line, which the alignment would otherwise level with a tilted up
    (align.up_from_line_and_axes); None where it does not apply."""
    rotations = np.array([v.world_to_cam[:, :3] for v in views.values()])
    _, spread = up_from_image_axes(rotations)
    names = [n for n in located_seeds if seeds.has_height(n)]
    if spread >= IMAGE_AXES_MIN_SPREAD or len(names) < 2:
        return None
    world = np.array([seeds.world(n) for n in names])
    if len(names) > 2 and collinearity(world) >= config.align.collinear_below:
        return None  # seeds off the line fix the whole rotation in the fit itself
    model = np.array([located_seeds[n].model for n in names])
    x_axis = np.linalg.svd(rotations[:, 0, :], full_matrices=False)[2][0]
    return up_from_line_and_axes(model, world, x_axis, up_from_cameras(rotations))


def _fit(seeds: ReferencePoints, located_seeds, views, frame_set, config: BuildCityConfig, up: np.ndarray):
    located = list(located_seeds.items())
    if len(located) >= 2:
        names = [n for n, _ in located]
        model = np.array([loc.model for _, loc in located])
        world = np.array([seeds.world(n) for n in names])
        known = np.array([seeds.has_height(n) for n in names])
        return align(names, model, world, up, known, config.align)
    if frame_set is not None and views is not None:
        fixes = [(f.file, f.gps) for f in frame_set.frames if f.gps is not None and f.file in views]
        if len(fixes) >= 3:
            origin = seeds.origin or GeoPoint(*fixes[0][1])
            geo = np.array([g for _, g in fixes])
            world = geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], origin)
            model = np.array([views[n].centre for n, _ in fixes])
            cfg = AlignConfig(**{**to_dict(config.align), "robust": "ransac"})
            sim, report = align([n for n, _ in fixes], model, world, up, None, cfg, what="GPS fixes")
            report.method = "per-frame GPS: " + report.method
            return sim, report
    raise FarsightError(
        f"{seeds.path}: need two seeds located in the model (model, frame or pixels) or "
        f"per-frame GPS to fix the scale; {len(located)} seed(s) could be located"
    )
