"""Alignment: model points + world points (ENU metres) -> the similarity model->world, with a report.

A pure library (numpy; scipy's KD-tree for the ground-plane searches). Which fit is used:

- two points: the paper's scale ratio (world distance / model distance, both measured horizontally),
  with "up" taken from the reconstruction and heading from the two points;
- three or more points that are not nearly collinear, all with known heights: least-squares
  similarity (Umeyama), with leave-one-out outlier flagging when there are four or more;
- nearly collinear points, or points without known heights: "up" first (from the reconstruction),
  then yaw, scale and translation only. A 7-parameter fit to points on a line leaves the roll about
  that line free, which would tilt the whole world;
- many weak correspondences (per-frame GPS): RANSAC over minimal samples, then the fit on the inliers,
  and a warning when the GPS error is comparable to the extent of the path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..errors import FarsightError

Robust = Literal["none", "loo", "ransac"]


@dataclass(frozen=True)
class Similarity:
    """x_world = scale * rotation @ x_model + translation."""

    scale: float
    rotation: np.ndarray
    """(3, 3) proper rotation"""
    translation: np.ndarray
    """(3,)"""

    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation


@dataclass
class AlignmentReport:
    method: str
    n_points: int
    residual_rms_m: float
    per_seed_residual_m: dict[str, float]
    scale_m_per_unit: float
    outliers: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    collinearity: float = 1.0
    """second / first singular value of the centred world points (0 = on a line)"""
    up_method: str | None = None
    """how the reconstruction's up was found (used when the seeds cannot fix it)"""
    up_roll_deg: float | None = None
    """median absolute camera roll that up implies (large: footage not upright)"""

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "n_points": self.n_points,
            "residual_rms_m": self.residual_rms_m,
            "per_seed_residual_m": self.per_seed_residual_m,
            "scale_m_per_unit": self.scale_m_per_unit,
            "outliers": self.outliers,
            "warnings": self.warnings,
            "collinearity": self.collinearity,
            "up_method": self.up_method,
            "up_roll_deg": self.up_roll_deg,
        }


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity mapping src (N, D) onto dst (N, D) (Umeyama 1991), no reflections."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    s = np.ones(len(d))
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[-1] = -1.0
    rotation = u @ np.diag(s) @ vt
    var_s = (a**2).sum() / len(src)
    scale = float((d * s).sum() / var_s) if with_scale else 1.0
    translation = mu_d - scale * rotation @ mu_s
    return Similarity(scale, rotation, translation)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction a onto direction b."""
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1.0 + 1e-12:  # opposite: turn half way round an axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def fit_up_first(
    model: np.ndarray, world: np.ndarray, up_model: np.ndarray, heights_known: np.ndarray | None = None
) -> Similarity:
    """Rotate the model's up onto world +z, then fit yaw, scale and horizontal translation in the
    plane; the vertical offset comes from the points with known heights (none: z = 0 on average)."""
    model, world = np.asarray(model, np.float64), np.asarray(world, np.float64)
    r_up = rotation_between(up_model, [0.0, 0.0, 1.0])
    levelled = model @ r_up.T
    plane = umeyama(levelled[:, :2], world[:, :2])
    yaw = np.eye(3)
    yaw[:2, :2] = plane.rotation
    rotation = yaw @ r_up
    known = np.ones(len(model), bool) if heights_known is None else np.asarray(heights_known, bool)
    tz = (
        float(np.mean(world[known, 2] - plane.scale * levelled[known, 2]))
        if known.any()
        else float(-np.mean(plane.scale * levelled[:, 2]))
    )
    return Similarity(plane.scale, rotation, np.array([*plane.translation, tz]))


def collinearity(points: np.ndarray) -> float:
    """Second / first singular value of the centred points: 0 for points on a line."""
    p = np.asarray(points, np.float64)
    s = np.linalg.svd(p - p.mean(0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def residuals(sim: Similarity, model: np.ndarray, world: np.ndarray, heights_known: np.ndarray | None = None):
    """Per-point residual in metres (horizontal only where the height is unknown)."""
    d = sim.apply(model) - np.asarray(world, np.float64)
    if heights_known is not None:
        d[~np.asarray(heights_known, bool), 2] = 0.0
    return np.linalg.norm(d, axis=1)


@dataclass(frozen=True)
class AlignConfig:
    robust: Robust = "loo"
    """outlier handling: none, leave-one-out (seeds) or ransac (many GPS points)"""
    collinear_below: float = 0.1
    """collinearity under which 'up' is fixed first (the points are nearly on a line)"""
    outlier_factor: float = 5.0
    """leave-one-out: the worst point is an outlier when its residual, left out of the fit, exceeds
    this many times the RMS residual of the fit without it (and outlier_min_m)"""
    outlier_min_m: float = 1.0
    ransac_threshold_m: float = 10.0
    """inlier distance for RANSAC (about 2x the GPS error)"""
    ransac_iterations: int = 500
    seed: int = 0


def align(
    names: list[str],
    model: np.ndarray,
    world: np.ndarray,
    up_model: np.ndarray | None = None,
    heights_known: np.ndarray | None = None,
    config: AlignConfig = AlignConfig(),
    what: str = "seeds",
) -> tuple[Similarity, AlignmentReport]:
    """Fit model->world for named corresponding points and report how good the fit is."""
    model, world = np.asarray(model, np.float64), np.asarray(world, np.float64)
    n = len(names)
    if n < 2 or model.shape != (n, 3) or world.shape != (n, 3):
        raise FarsightError(f"alignment needs at least two {what} with model and world positions, got {n}")
    if not (np.isfinite(model).all() and np.isfinite(world).all()):
        raise FarsightError(f"alignment: the {what}' positions are not all finite numbers")
    # coincident points fix no scale (0/0): the fit would be NaN, every output with it
    for label, pts in (("model", model), ("world", world)):
        spread = float(np.linalg.norm(pts - pts.mean(0), axis=1).max())
        if not spread > 1e-9 * max(1.0, float(np.abs(pts).max())):
            raise FarsightError(
                f"alignment: the {what} all lie at one {label} point, which fixes no scale; "
                f"give {what} at different places"
            )
    known = np.ones(n, bool) if heights_known is None else np.asarray(heights_known, bool)
    col = collinearity(world)
    warnings: list[str] = []
    up_first = n == 2 or col < config.collinear_below or not known.all()
    if up_first and up_model is None:
        raise FarsightError(
            f"aligning {n} {what} that are nearly collinear or without heights needs the "
            "reconstruction's up direction"
        )
    if n == 2:
        method = "two-point scale ratio, up from the reconstruction"
        warnings.append("two points: no redundancy, the residual is zero by construction")
    elif up_first:
        method = "up from the reconstruction, then yaw + scale + translation"
        if col < config.collinear_below:
            warnings.append(
                f"{what} nearly collinear (collinearity {col:.3f}): roll fixed from the reconstruction"
            )
    else:
        method = "similarity (Umeyama)"

    def fit(idx: np.ndarray) -> Similarity:
        if up_first:
            return fit_up_first(model[idx], world[idx], up_model, known[idx])
        return umeyama(model[idx], world[idx])

    minimal = 2 if up_first else 3
    inliers = np.ones(n, bool)
    if config.robust == "ransac" and n > minimal:
        inliers = _ransac(fit, model, world, known, minimal, config)
        method += f", RANSAC ({inliers.sum()} of {n} inliers)"
    elif config.robust == "loo" and n > minimal + 1:
        # leave-one-out, greedily: the point that fits worst when left out is an outlier if its
        # residual stands out against the residuals of the fit without it
        while inliers.sum() > minimal + 1:
            idx = np.flatnonzero(inliers)
            loo = [
                residuals(fit(idx[idx != i]), model[i : i + 1], world[i : i + 1], known[i : i + 1])[0]
                for i in idx
            ]
            worst = idx[int(np.argmax(loo))]
            rest = idx[idx != worst]
            rest_rms = float(
                np.sqrt(np.mean(residuals(fit(rest), model[rest], world[rest], known[rest]) ** 2))
            )
            if max(loo) > max(config.outlier_factor * rest_rms, config.outlier_min_m):
                inliers[worst] = False
            else:
                break
    elif config.robust == "loo" and n > 2:
        warnings.append(f"{n} points: too few to detect an outlier")
    sim = fit(np.flatnonzero(inliers))
    res = residuals(sim, model, world, known)
    outliers = [names[i] for i in np.flatnonzero(~inliers)]
    if outliers:
        warnings.append(f"outlier(s) left out of the fit: {', '.join(outliers)}")
    rms = float(np.sqrt(np.mean(res[inliers] ** 2)))
    extent = float(np.max(np.linalg.norm(world[inliers] - world[inliers].mean(0), axis=1)) * 2)
    if n > 2 and extent < 10.0 * rms:
        warnings.append(
            f"residual RMS {rms:.2f} m is comparable to the extent of the points ({extent:.1f} m): "
            "the geometry cannot determine the scale well"
        )
    report = AlignmentReport(
        method,
        n,
        rms,
        {nm: float(r) for nm, r in zip(names, res, strict=True)},
        sim.scale,
        outliers,
        warnings,
        col,
    )
    return sim, report


def _ransac(fit, model, world, known, minimal: int, config: AlignConfig) -> np.ndarray:
    rng = np.random.default_rng(config.seed)
    n = len(model)
    best = np.zeros(n, bool)
    best_err = np.inf
    for _ in range(config.ransac_iterations):
        idx = rng.choice(n, size=minimal, replace=False)
        if collinearity(model[idx]) < 1e-6 and minimal > 2:
            continue
        try:
            sim = fit(idx)
        except np.linalg.LinAlgError:
            continue
        r = residuals(sim, model, world, known)
        inl = r < config.ransac_threshold_m
        err = float(np.sum(np.minimum(r, config.ransac_threshold_m) ** 2))
        if inl.sum() > best.sum() or (inl.sum() == best.sum() and err < best_err):
            best, best_err = inl, err
    if best.sum() < minimal:
        raise FarsightError(
            f"RANSAC found no consistent set of {minimal} points within {config.ransac_threshold_m} m"
        )
    return best


def up_from_cameras(world_to_cam_rotations: np.ndarray) -> np.ndarray:
    """Up in the model frame as minus the cameras' mean down (OpenCV y) axis."""
    r = np.asarray(world_to_cam_rotations, np.float64)
    down = r[:, 1, :]  # row 1 of world_to_cam = the camera's y axis in model coordinates
    up = -down.mean(0)
    return up / np.linalg.norm(up)


IMAGE_AXES_MIN_SPREAD = 0.05
"""x-axes of the cameras must span a plane this well (second / first singular value, about 3
degrees of heading change) for the image-axes up to stand on its own"""


def up_from_image_axes(world_to_cam_rotations: np.ndarray) -> tuple[np.ndarray, float]:
    """(up, spread) in the model frame for upright footage (every image's x axis horizontal, the
    usual case: drone, Earth Studio and street video are shot with the horizon level): the direction
    most nearly perpendicular to all camera x-axes, the smallest singular vector of the stacked
    axes (COLMAP's "image orientation" alignment), signed to agree with the cameras' mean up.

    Unlike minus the mean down vector it is not tilted by the cameras' pitch (footage pitched 15
    degrees down puts that mean 15 degrees off). `spread` (second / first singular value) is near
    0 when every camera faces one way; the up is then taken in the plane perpendicular to their
    common x axis, nearest the cameras' mean up (the pitch is then unobservable from the axes)."""
    r = np.asarray(world_to_cam_rotations, np.float64)
    x = r[:, 0, :]  # row 0 of world_to_cam = the camera's x axis in model coordinates
    mean_up = up_from_cameras(r)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    spread = float(s[1] / s[0]) if len(s) > 1 and s[0] > 0 else 0.0
    if spread >= IMAGE_AXES_MIN_SPREAD:
        up = vt[-1]
    else:
        common = vt[0]
        up = mean_up - (mean_up @ common) * common
    up = up / np.linalg.norm(up)
    return (up if up @ mean_up >= 0 else -up), spread


def up_from_line_and_axes(
    model: np.ndarray,
    world: np.ndarray,
    x_axis: np.ndarray,
    mean_up: np.ndarray,
    min_angle_deg: float = 20.0,
) -> np.ndarray | None:
    """Up in the model frame of a straight path whose cameras all face one way (their image x-axes
    parallel: `x_axis`, model frame), from points along that path with known heights: (N, 3)
    `model` and `world` positions of the same points (seeds at camera centres, say).

    The x-axes of upright footage are level, so up is perpendicular to `x_axis`; the points' line
    has direction d in the model and direction e (unit) in the world, whose height component e_z
    is the line's slope, so up . d = e_z. Together these fix up up to the side of the line, taken
    as the one nearer the cameras' mean up. The cameras' mean up is never used on its own: a drone
    pitched 35 degrees down tilts it by 35 degrees. None when the points do not span a line, or
    the line runs within `min_angle_deg` of the x axis (both constraints then say the same)."""
    m = np.asarray(model, np.float64)
    w = np.asarray(world, np.float64)
    if len(m) < 2:
        return None
    dm = np.linalg.svd(m - m.mean(0), full_matrices=False)[2][0]
    dw = np.linalg.svd(w - w.mean(0), full_matrices=False)[2][0]
    # the same orientation along the points: their orders along both lines agree
    if np.dot((m - m.mean(0)) @ dm, (w - w.mean(0)) @ dw) < 0:
        dw = -dw
    x = np.asarray(x_axis, np.float64) / np.linalg.norm(x_axis)
    across = dm - (dm @ x) * x  # the line's part perpendicular to the x axis
    c = float(np.linalg.norm(across))
    if c < np.sin(np.radians(min_angle_deg)):
        return None
    across /= c
    other = np.cross(x, across)
    alpha = float(np.clip(dw[2] / c, -1.0, 1.0))  # up . dm = alpha * c = e_z
    beta = float(np.sqrt(max(0.0, 1.0 - alpha * alpha)))
    up = alpha * across + beta * other
    if up @ mean_up < 0:  # the other root, on the cameras' side of the line
        up = alpha * across - beta * other
    return up / np.linalg.norm(up)


def roll_deg(world_to_cam_rotations: np.ndarray, up: np.ndarray) -> float:
    """Median absolute roll of the cameras about their optical axes, degrees, given `up`: the angle
    of each image x axis out of the horizontal plane."""
    x = np.asarray(world_to_cam_rotations, np.float64)[:, 0, :]
    return float(np.degrees(np.median(np.abs(np.arcsin(np.clip(x @ up, -1.0, 1.0))))))


def up_from_ground(
    points: np.ndarray,
    camera_centres: np.ndarray,
    seed: int = 0,
    iterations: int = 300,
    threshold_frac: float = 0.01,
) -> np.ndarray:
    """Normal of the dominant plane of sparse points (RANSAC), oriented towards the cameras."""
    p = np.asarray(points, np.float64)
    rng = np.random.default_rng(seed)
    scale = float(np.linalg.norm(p.max(0) - p.min(0)))
    best, best_n = None, -1
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        if np.linalg.norm(normal) < 1e-12:
            continue
        normal /= np.linalg.norm(normal)
        count = int((np.abs((p - a) @ normal) < threshold_frac * scale).sum())
        if count > best_n:
            best, best_n = (a, normal), count
    a, normal = best
    inl = np.abs((p - a) @ normal) < threshold_frac * scale
    q = p[inl] - p[inl].mean(0)
    normal = np.linalg.svd(q)[2][-1]
    if (np.asarray(camera_centres).mean(0) - p[inl].mean(0)) @ normal < 0:
        normal = -normal
    return normal


def find_ground(
    points: np.ndarray,
    cameras: np.ndarray,
    up_hint: np.ndarray,
    tol: float,
    max_angle_deg: float = 20.0,
    clearance: float = 0.0,
    min_points: int = 30,
    seed: int = 0,
    iterations: int = 1000,
    radius: float | None = None,
):
    """The ground plane of a street-level or aerial reconstruction, in any frame.

    RANSAC over planes whose normal is within `max_angle_deg` of `up_hint` and that pass below every
    camera by more than `clearance`; the one with the most points within `tol` wins, refined by least
    squares. Returns (unit normal towards the cameras, a point on the plane) or None when fewer than
    `min_points` support it (and the number of supporting points, as the third value). Why: the
    cameras' mean down vector is biased by how the camera was held
    (a phone pitched 3 degrees on a one-way walk tilts the whole world 3 degrees); the road is not.
    Only points within `radius` of a camera take part (far points are the least accurate).
    """
    p = np.asarray(points, np.float64)
    cams = np.asarray(cameras, np.float64)
    if radius is not None:
        from scipy.spatial import cKDTree

        p = p[cKDTree(cams).query(p)[0] < radius]
    hint = np.asarray(up_hint, np.float64) / np.linalg.norm(up_hint)
    if len(p) < max(min_points, 3):
        return None
    rng = np.random.default_rng(seed)
    best, best_count = None, 0
    cos_max = np.cos(np.radians(max_angle_deg))
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if n @ hint < 0:
            n = -n
        if n @ hint < cos_max or np.any((cams - a) @ n <= clearance):
            continue
        inl = np.abs((p - a) @ n) < tol
        if inl.sum() > best_count:
            best, best_count = inl, int(inl.sum())
    if best is None or best_count < min_points:
        return None
    q = p[best]
    centre = q.mean(0)
    n = np.linalg.svd(q - centre)[2][-1]
    if n @ hint < 0:
        n = -n
    return n, centre, best_count


def plane_support(
    points: np.ndarray, cameras: np.ndarray, normal: np.ndarray, tol: float, radius: float | None = None
) -> int:
    """Most points within a slab of thickness 2 tol perpendicular to `normal`, below every camera."""
    p = np.asarray(points, np.float64)
    cams = np.asarray(cameras, np.float64)
    if radius is not None:
        from scipy.spatial import cKDTree

        p = p[cKDTree(cams).query(p)[0] < radius]
    h = np.sort(p @ normal)
    h = h[h < (cams @ normal).min()]
    if len(h) == 0:
        return 0
    right = np.searchsorted(h, h + 2 * tol, side="right")
    return int((right - np.arange(len(h))).max())
