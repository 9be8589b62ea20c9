"""Per-view depth for any camera motion: plane-sweep multi-view stereo on the CPU (numpy + OpenCV).

Forward flight, driving and Earth Studio approaches put the epipole inside the image, where pair
rectification to rows (stereo.py's SGBM route) degenerates. A plane sweep needs no rectification:
for a plane of the reference camera, every source image maps into the reference view by one
homography, whatever the relative motion.

For a reference view and its source views (`source_plan`):

1. coarse sweep at `coarse_scale` of the working size, one per plane family (`families`): planes
   n.X = 1 / sigma of the reference camera, fronto-parallel by default (sigma = inverse depth),
   evenly spaced in sigma over the range its sparse points give, so that no source moves a pixel
   by more than `plane_step_px` from one plane to the next (where the plane lands inside that
   source). Each source is warped by the plane's homography H = K_s (R + sigma t n^T) K_r^-1 and
   compared with the reference by windowed ZNCC; a pixel's score at a plane is the mean of its
   best `best_of` sources (a surface occluded in one source still matches in the others),
   box-filtered over `aggregate` pixels (and, as an option, `shift_window`: the best over the
   pixels around, shiftable windows). The best plane of the best family wins. A view that
   sweeps the ground or side family (the road under a car-height camera) matches with wider
   windows (`plane_view_window`, `plane_view_aggregate`, and `plane_aggregate` over the pixels a
   ground or side plane holds): weakly textured asphalt at a grazing angle needs them, and one
   plane of those families is exact over a whole road.
2. refinement up a pyramid, each level twice the last and the working size last: per pixel,
   `refine_samples` inverse depths spanning the level below's uncertainty either side of its answer
   (per-pixel hypotheses: each source is sampled by `cv2.remap` at the pixel's own projection, so
   neighbouring pixels follow the coarse surface, slanted or not), scored the same way; a parabola
   through the best score and its neighbours places the depth between samples.
3. silhouettes (`silhouette_radii`, `silhouette_rounds` times): a pixel near a depth jump that no
   ground or side plane holds tries the depths of the pixels a few pixels left, right, up and down,
   scored by the view's own window alone, and keeps the best: the coarse support draws a
   foreground edge out over the background by up to its half-width, and the refinement keeps what
   the coarse level chose.
4. kept where the best score is at least `min_score`, the texture is not flat (`min_texture`) and the
   coarse answer is not at an end of its range (no minimum inside it).

Depth is z along the optical axis in the model's units, on COLMAP's map grid (colmap_io): map[row,
col] holds the depth of the ray through the point (col, row) of K, so the reference image is sampled
half a pixel off its pixel centres. Frames larger than `max_size` are matched at that working size
and the map is written at the working size (COLMAP's fusion scales K to each map's size).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..render.camera import PosedCamera
from .stereo import texture


@dataclass(frozen=True)
class SweepConfig:
    sources: int = 4
    """source views per reference view"""
    best_of: int = 2
    """a pixel's score at a depth: the mean of its best this-many source ZNCC scores"""
    min_triangulation_deg: float = 1.0
    """a source's median triangulation angle with the reference over their shared sparse points
    must be at least this (below: too little parallax)"""
    good_triangulation_deg: float = 2.0
    """the triangulation angle preferred: a source's score (its shared points) falls in proportion
    below and above it"""
    max_triangulation_deg: float = 30.0
    """and at most this (above: the views differ too much to match)"""
    max_scale_change: float = 1.3
    """a source's median distance to the shared points at most this many times the reference's,
    and at least its inverse (forward motion: a frame far behind sees the surface much smaller)"""
    max_scale_change_alone: float = 2.0
    """a view with no source within max_scale_change takes its sources up to this ratio instead:
    the last frames of an approach close in faster than their spacing (the homography warp maps
    the scale; the match is softer, but the view gets a map)"""
    max_view_angle_deg: float = 60.0
    """a source's optical axis at most this far from the reference's"""
    coarse_scale: float = 0.5
    """the coarse sweep's image scale, relative to the working size"""
    plane_step_px: float = 1.0
    """largest image motion of a source from one coarse plane to the next, coarse pixels"""
    min_planes: int = 32
    max_planes: int = 192
    window: int = 5
    """ZNCC window, pixels (odd), at each scale"""
    aggregate: int = 5
    """box filter over the score at each depth, pixels (odd; 1 = none)"""
    plane_view_window: int = 7
    plane_view_aggregate: int = 9
    """ZNCC window and score box filter, at each scale (odd), of a view that sweeps a ground or
    side family (a road under a car-height camera): weakly textured asphalt seen at a grazing
    angle needs wider ones than `window` and `aggregate` (which keep the edges of an aerial view
    sharp)"""
    plane_aggregate: int = 15
    """box filter over the score of the pixels a ground or side plane holds (odd; 1 = none): one
    plane of those families is exact over a whole road, so a wide filter costs no detail there"""
    shift_window: int = 1
    """shiftable windows in the coarse sweep (odd; 1 = none, the default): a pixel's aggregated
    fronto score at a plane is the best of those of the pixels up to (shift_window - 1) / 2 away,
    whose supports (window + aggregate) still hold it, so a pixel beside a foreground edge is
    scored by a support on its own side rather than one straddling the edge (which the textured
    foreground wins). Off by default: at 5 it gained the Earth Studio approach's raw maps 0.5-1.8
    points within 5% and cost slanted surfaces (a facade along a street seen at a grazing angle
    takes a neighbour's depth): street drive median 1.02% -> 1.09%, within 5% 0.889 -> 0.881"""
    refine_samples: int = 7
    """per-pixel depth samples of the refinement (odd), over one coarse plane step either side"""
    silhouette_radii: tuple[int, ...] = (3, 6, 10)
    """the working-size pixels a pixel near a depth jump looks left, right, up and down for its
    neighbours' depths (_silhouettes: the fattening of foreground edges, up to the coarse support's
    half-width, 9 pixels at the defaults); () turns the pass off"""
    silhouette_rounds: int = 2
    """times the silhouette pass runs (each round, a pixel whose neighbour took the background's
    depth back in the last can take it in turn: a fattened band wider than the radii shrinks from
    its edge); 0 turns it off"""
    min_score: float = 0.3
    """a pixel's best (aggregated) score must be at least this"""
    min_texture: float = 1.0
    """pixels whose mean gradient magnitude over 9x9 is below this (grey levels per pixel) get none"""
    max_size: int | None = None
    """working size, the longer side in pixels: frames are matched and mapped at this size (it may
    not exceed the frames'); None: the frames' own size, capped at WORKING_SIZE"""
    families: tuple[str, ...] = ("fronto", "ground")
    """plane families swept (fronto-parallel always; ground and side need the reconstruction's up)"""

    def __post_init__(self):
        from ..errors import FarsightError

        odd = (
            "window",
            "aggregate",
            "plane_view_window",
            "plane_view_aggregate",
            "plane_aggregate",
            "shift_window",
        )
        for name in (*odd, "refine_samples"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1 and v % 2 == 1):
                raise FarsightError(f"sweep {name} must be an odd positive integer (got {v!r})")
        if not all(isinstance(r, int) and r >= 1 for r in self.silhouette_radii):
            raise FarsightError(
                f"sweep silhouette_radii must be positive integers (got {self.silhouette_radii!r})"
            )
        if not (isinstance(self.silhouette_rounds, int) and self.silhouette_rounds >= 0):
            raise FarsightError(
                f"sweep silhouette_rounds must be a non-negative integer (got {self.silhouette_rounds!r})"
            )
        if not (1 <= self.best_of <= self.sources):
            raise FarsightError(f"sweep best_of must be between 1 and sources (got {self.best_of})")
        if not (0.1 <= self.coarse_scale <= 1.0):
            raise FarsightError(f"sweep coarse_scale must be in [0.1, 1] (got {self.coarse_scale})")
        if not (2 <= self.min_planes <= self.max_planes):
            raise FarsightError("sweep planes: need 2 <= min_planes <= max_planes")
        if not (self.plane_step_px > 0 and np.isfinite(self.plane_step_px)):
            raise FarsightError(f"sweep plane_step_px must be positive (got {self.plane_step_px})")
        if not (-1.0 <= self.min_score <= 1.0):
            raise FarsightError(f"sweep min_score must be in [-1, 1] (got {self.min_score})")
        if self.max_size is not None and not (isinstance(self.max_size, int) and self.max_size >= 64):
            raise FarsightError(
                f"stereo working size must be an integer of at least 64 px (got {self.max_size!r})"
            )
        if not (self.max_scale_change >= 1.0 and self.max_scale_change_alone >= 1.0):
            raise FarsightError("sweep scale changes must be at least 1 (a ratio of distances)")
        if not (0 <= self.min_triangulation_deg < self.max_triangulation_deg <= 90):
            raise FarsightError("sweep triangulation angles: need 0 <= min < max <= 90 degrees")
        if "fronto" not in self.families or not set(self.families) <= {"fronto", "ground", "side"}:
            raise FarsightError(
                f"sweep families: fronto and optionally ground, side (got {', '.join(self.families)})"
            )


WORKING_SIZE = 1024
"""the default working size (longer side, pixels): Earth Studio's 1920x1080 frames are matched at
1024x576, 4K drone video at 1024x576; 640x480 frames at their own size"""


def working_scale(view: PosedCamera, max_size: int | None) -> float:
    """The factor from a view's frame size to its working size (1 when it fits)."""
    return min(1.0, (max_size or WORKING_SIZE) / max(view.width, view.height))


def working_size(view: PosedCamera, max_size: int | None) -> tuple[int, int]:
    """(width, height) of the view's working size and so of its depth map."""
    s = working_scale(view, max_size)
    return max(1, int(round(view.width * s))), max(1, int(round(view.height * s)))


def choose_sources(
    views: dict[str, PosedCamera],
    points: np.ndarray,
    visible: dict[str, np.ndarray],
    config: SweepConfig,
) -> dict[str, list[str]]:
    """For every view, up to `config.sources` source views (source_plan without its near-field
    views)."""
    return source_plan(views, points, visible, config)[0]


def source_plan(
    views: dict[str, PosedCamera],
    points: np.ndarray,
    visible: dict[str, np.ndarray],
    config: SweepConfig,
) -> tuple[dict[str, list[str]], set[str]]:
    """For every view, up to `config.sources` source views, any direction of motion: the views
    sharing the most sparse points at a useful triangulation angle (median over the shared points
    in [min, max]_triangulation_deg, the score highest at good_triangulation_deg), at a similar distance
    from them (max_scale_change; max_scale_change_alone for a view with none within that) and
    facing roughly the same way. A view with none gets an empty list. A view whose near field
    those sources all see at another scale (a camera close above the road, moving ahead) takes
    its nearest neighbours for it (_near_field_sources); the second value names those views.

    points: (P, 3) sparse points (model frame); visible: view name -> indices of the points it sees."""
    out: dict[str, list[str]] = {}
    near_views: set[str] = set()
    names = sorted(views)
    layout = (names, np.array([views[n].centre for n in names]).reshape(-1, 3))
    sets = {n: np.asarray(visible.get(n, np.zeros(0, np.int64)), np.int64) for n in names}
    cos_view = np.cos(np.radians(config.max_view_angle_deg))
    for name in names:
        view = views[name]
        seen = sets[name]
        ranked: list[tuple[float, str]] = []
        farther: list[tuple[float, str]] = []  # within max_scale_change_alone only
        for other in names:
            if other == name:
                continue
            ov = views[other]
            if float(view.axis @ ov.axis) < cos_view:
                continue
            shared = np.intersect1d(seen, sets[other], assume_unique=True)
            if len(shared) < 10:
                continue
            a = points[shared] - view.centre
            b = points[shared] - ov.centre
            cos = np.einsum("ij,ij->i", a, b) / np.maximum(
                np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12
            )
            angle = float(np.degrees(np.arccos(np.clip(np.median(cos), -1.0, 1.0))))
            if not config.min_triangulation_deg <= angle <= config.max_triangulation_deg:
                continue
            # a source much nearer or farther sees the surface at another scale (forward motion)
            scale = float(np.median(np.linalg.norm(b, axis=1) / np.maximum(np.linalg.norm(a, axis=1), 1e-12)))
            change = max(scale, 1.0 / max(scale, 1e-12))
            if change > max(config.max_scale_change, config.max_scale_change_alone):
                continue
            good = config.good_triangulation_deg
            baseline = ov.centre - view.centre
            behind = float(baseline @ view.axis) < -0.5 * float(np.linalg.norm(baseline))
            scored = (len(shared) * min(angle / good, good / angle), other, behind)
            (ranked if change <= config.max_scale_change else farther).append(scored)
        ranked = ranked or farther
        ranked.sort(key=lambda t: (-t[0], t[1]))
        out[name] = _with_views_behind(ranked, config)
        if not out[name]:
            continue
        near = _near_field_sources(
            view, _nearest_points(view, points), points[seen], views, layout, out[name], config
        )
        if near:
            near_views.add(name)
            ahead = [o for _, o, b in ranked if not b and o not in near][:1]
            rest = ahead + [o for _, o, _ in ranked if o not in near and o not in ahead]
            out[name] = near + rest[: config.sources - len(near)]
    return out, near_views


NEAR_FIELD_POINTS = 10
"""a view's near field: the nearest this many sparse points in its frustum"""
NEAR_FIELD_DEPTH = 0.5
"""a near field takes sources of its own only where its median depth is below this share of the
median depth of what the view sees: measured 0.04-0.44 on the street drive (the road 4-10 m
ahead of a car, the facades 20-200 m away) and 0.10-0.49 on the forward drone flight (the
ground under the lower edge); an approach towards a block (tests/test_sweep.py) sees its
nearest points at 0.73-0.94 of the rest, where the ranking's sources see them at their scale"""


def _nearest_points(view: PosedCamera, points: np.ndarray) -> np.ndarray:
    """The view's near field: the nearest NEAR_FIELD_POINTS sparse points inside its frustum (none
    with fewer), whichever views found them (SIFT finds little on the road under a car in the view
    itself, more in the frames before it; a share of them would lie on the facades beyond)."""
    p = (points - view.centre) @ view.R.T
    ahead = p[:, 2] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[ahead] @ view.K.T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    framed = (u >= 0) & (u < view.width) & (v >= 0) & (v < view.height)
    inside = points[ahead][framed]
    if len(inside) < NEAR_FIELD_POINTS:
        return inside[:0]
    z = p[ahead][framed, 2]
    return inside[np.argsort(z, kind="stable")[:NEAR_FIELD_POINTS]]


def _near_field_sources(
    view: PosedCamera,
    near: np.ndarray,
    seen_points: np.ndarray,
    views: dict[str, PosedCamera],
    layout: tuple[list[str], np.ndarray],
    chosen: list[str],
    config,
) -> list[str]:
    """The `best_of` views nearest in scale to `view` over its near field (`near`), where that
    lies nearer than NEAR_FIELD_DEPTH of the median depth of the points the view sees
    (`seen_points`) and fewer than `best_of` of its `chosen` sources see it within
    max_scale_change; else [] (the ranking serves it). layout: every view's name, sorted, and
    (N, 3) centre.

    Under a car-height camera moving ahead the near field is the road a few metres in front, and
    the sources the ranking prefers (the views that share the most facade points at a good angle,
    5-10 frames behind) see it at a third of the size, or not at all: the nearest frames behind
    see it at nearly its own scale, at a wide angle. A candidate must face the same way
    (max_view_angle_deg), frame at least half the near points, and see them at a triangulation
    angle in [min, max]_triangulation_deg and a scale change within max_scale_change_alone;
    those farther from the near points first (they frame all of the near field that the view
    does: one nearer has lost its lower edge), each the nearest in scale."""
    if len(near) == 0 or len(seen_points) == 0:
        return []
    depth = float(np.median((near - view.centre) @ view.axis))
    if depth > NEAR_FIELD_DEPTH * float(np.median((seen_points - view.centre) @ view.axis)):
        return []  # the near field lies with the rest of the scene: the ranking's scale serves it
    a = near - view.centre
    da = np.linalg.norm(a, axis=1)

    def measure(other: PosedCamera) -> tuple[float, float, float, bool]:
        """(share of the near points framed by `other`, median scale change, median angle,
        whether `other` is nearer to them)."""
        b = near - other.centre
        db = np.linalg.norm(b, axis=1)
        cam = b @ other.R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = cam @ other.K.T
            u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        framed = (cam[:, 2] > 0) & (u >= 0) & (u < other.width) & (v >= 0) & (v < other.height)
        ratio = float(np.median(db / np.maximum(da, 1e-12)))
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(da * db, 1e-12)
        angle = float(np.degrees(np.arccos(np.clip(np.median(cos), -1.0, 1.0))))
        return float(framed.mean()), max(ratio, 1.0 / max(ratio, 1e-12)), angle, ratio < 1.0

    served = 0
    for o in chosen:
        framed, change, _, _ = measure(views[o])
        served += framed >= 0.5 and change <= config.max_scale_change
    if served >= config.best_of:
        return []
    cos_view = np.cos(np.radians(config.max_view_angle_deg))
    names, centres = layout
    # a view farther from this one's centre than (1 + max_scale_change_alone) x its farthest near
    # point sees every near point (and so their median) beyond that scale change: only the views
    # within are measured
    reach = (1.0 + config.max_scale_change_alone) * float(da.max())
    close = np.flatnonzero(np.linalg.norm(centres - view.centre, axis=1) <= reach)
    candidates = []
    for other in (names[i] for i in close):
        ov = views[other]
        if ov is view or float(view.axis @ ov.axis) < cos_view:
            continue
        framed, change, angle, nearer = measure(ov)
        if (
            framed >= 0.5
            and change <= config.max_scale_change_alone
            and config.min_triangulation_deg <= angle <= config.max_triangulation_deg
        ):
            candidates.append((nearer, change, other))
    candidates.sort()
    return [o for _, _, o in candidates[: config.best_of]]


def _with_views_behind(ranked: list[tuple[float, str, bool]], config: SweepConfig) -> list[str]:
    """The best `config.sources` of the ranked (score, name, behind) candidates, at least
    max(best_of, sources // 2) of them from behind the view (moved back along its axis) where
    there are that many: in forward motion what is nearest the camera (the road under a car, the
    ground under a drone's lower edge) has left the frames ahead, and a pixel's score is the mean
    of its best `best_of` sources, so a view with fewer sources behind matches it against sources
    that cannot see it. Sideways motion (an orbit) has no view behind and keeps the ranking."""
    want = min(sum(b for _, _, b in ranked), max(config.best_of, config.sources // 2), config.sources)
    chosen = [o for _, o, b in ranked if b][:want]
    chosen += [o for _, o, _ in ranked if o not in chosen][: config.sources - len(chosen)]
    return [o for _, o, _ in ranked if o in chosen]


def _grey(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """float32 grey image resized (area averaging) to size (W, H)."""
    import cv2

    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    if (g.shape[1], g.shape[0]) != size:
        g = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
    return g.astype(np.float32)


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy): continuous coordinates scale exactly (pixel centres at +0.5)."""
    return np.diag([sx, sy, 1.0]) @ K


# array index -> continuous point is +0.5; the map grid point (col, row) is the continuous point
# (col, row) (COLMAP's convention), so an image is sampled at index (col - 0.5, row - 0.5)
_HALF = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])


VARIANCE_FLOOR = 1.0
"""ZNCC's window variances (grey levels squared, 0-255 images) are taken as at least this: a window
whose intensities vary by under a grey level carries nothing to match, and its variance, E[x^2] -
E[x]^2 in float32 box sums, is within rounding of zero at bright levels (a flat sky near 230 grey
levels with a third of a level of noise scored up to +-14 with a floor of 1e-6)"""


class _Zncc:
    """Windowed ZNCC of a reference image against images sampled on its grid, in [-1, 1]. Samples
    from outside the source are -1 in the image (OpenCV's box filter runs sums along rows, so one
    NaN would spoil the rest of the row): a pixel whose own sample is outside scores -1. Window
    variances are floored at VARIANCE_FLOOR, so a flat window scores near 0."""

    def __init__(self, ref: np.ndarray, window: int):
        import cv2

        self.cv2 = cv2
        self.k = (window, window)
        self.ref = ref
        self.mean = cv2.blur(ref, self.k)
        var = cv2.blur(ref * ref, self.k) - self.mean * self.mean
        self.std = np.sqrt(np.maximum(var, VARIANCE_FLOOR)).astype(np.float32)

    def __call__(self, img: np.ndarray) -> np.ndarray:
        blur = self.cv2.blur
        outside = img < 0
        img = np.maximum(img, 0.0)
        m = blur(img, self.k)
        var = blur(img * img, self.k)
        var -= m * m
        cov = blur(img * self.ref, self.k)
        cov -= m * self.mean
        np.maximum(var, VARIANCE_FLOOR, out=var)
        np.sqrt(var, out=var)
        var *= self.std
        cov /= var
        np.clip(cov, -1.0, 1.0, out=cov)  # the box sums' rounding, left at a window's edge of the floor
        cov[outside] = -1.0
        return cov


class _Scorer:
    """A pixel's matching score at one level: the mean of its best `best_of` source ZNCCs over a
    window, box-filtered (over plane_aggregate where a ground or side plane holds the pixel)."""

    def __init__(self, ref_grid: np.ndarray, plane_view: bool, best_of: int, config: SweepConfig):
        """plane_view: the view sweeps a ground or side family (its wider window and filter)."""
        self.zncc = _Zncc(ref_grid, config.plane_view_window if plane_view else config.window)
        self.best_of = best_of
        self.aggregate = config.plane_view_aggregate if plane_view else config.aggregate
        self.plane_aggregate = config.plane_aggregate
        self.shift = np.ones((config.shift_window,) * 2, np.uint8) if config.shift_window > 1 else None

    def __call__(self, warped: list[np.ndarray], planar: bool | np.ndarray = False) -> np.ndarray:
        """planar: whether (per pixel, or for all) a ground or side plane holds the pixel. For all
        (one plane of the coarse sweep for every pixel), a fronto plane's score is taken over
        shiftable windows (SweepConfig.shift_window); per pixel (the refinement's hypotheses, which
        differ from pixel to pixel), never."""
        import cv2

        s = _best_of([self.zncc(w) for w in warped], self.best_of)

        def box(k: int) -> np.ndarray:
            return cv2.blur(s, (k, k)) if k > 1 else s

        if isinstance(planar, bool):
            if planar:
                return box(self.plane_aggregate)
            narrow = box(self.aggregate)
            return cv2.dilate(narrow, self.shift) if self.shift is not None else narrow
        narrow = box(self.aggregate)
        return np.where(planar, box(self.plane_aggregate), narrow) if planar.any() else narrow


def _best_of(scores: list[np.ndarray], k: int) -> np.ndarray:
    """Per pixel, the mean of the k largest of the arrays (a running top-k by min/max: a sort or
    np.partition of the stack costs more than the matching)."""
    top = [np.full_like(scores[0], -np.inf) for _ in range(k)]
    for s in scores:
        for i in range(k):
            hi = np.maximum(top[i], s)
            s = np.minimum(top[i], s)
            top[i] = hi
    out = top[0]
    for t in top[1:]:
        out = out + t
    return out / np.float32(k) if k > 1 else out


def _relative(ref: PosedCamera, src: PosedCamera) -> tuple[np.ndarray, np.ndarray]:
    """(R, t): x_src = R x_ref + t for camera-frame points."""
    R = src.R @ ref.R.T
    t = src.R @ (ref.centre - src.centre)
    return R, t


GROUND_BAND_PERCENTILE = 90.0
"""the ground family's planes span the heights below the camera from 0.7 x this percentile of the
sparse points' to 1.3 x their 99.5th"""


def ground_heights(points_rel: np.ndarray, down: np.ndarray) -> tuple[float, float] | None:
    """(lo, hi): the heights under a camera (along the unit vector `down`, units of points_rel)
    that its ground family spans, from the sparse points it sees relative to its centre (any
    frame, `down` in the same): GROUND_BAND_PERCENTILE's of those below it x 0.7 to the 99.5th x
    1.3; None with fewer than 10 below the camera. The ground is the lowest of what lies below the
    camera (facade points between it and the camera are the fronto family's)."""
    delta = np.asarray(points_rel, np.float64) @ np.asarray(down, np.float64)
    below = delta[delta > 0]
    if len(below) < 10:
        return None
    lo, hi = np.percentile(below, [GROUND_BAND_PERCENTILE, 99.5])
    return float(lo * 0.7), float(hi * 1.3)


def shared_ground_heights(own: tuple[float, float] | None, others) -> tuple[float, float] | None:
    """A view's ground heights widened to span its sources' too (cameras at about its height: a
    car, a drone at one altitude). A view sees 10-20 sparse points below it, and one or two of
    them lower than the road (a point misplaced, the street falling away far ahead) or none as low
    put its band's near end below the road or its far end above it: the road plane is then
    never swept (or only at the band's edge, where no minimum counts) and the view's near road
    matches the far planes (measured on a street drive: 5 of 24 views, 2 more at the edge). None
    where the view has no band of its own (too few points below it: no ground to look for)."""
    if own is None:
        return None
    bands = [own] + [o for o in others if o is not None]
    return min(b[0] for b in bands), max(b[1] for b in bands)


def _plane_families(
    ref: PosedCamera,
    points_cam: np.ndarray,
    up: np.ndarray | None,
    depth_range,
    config: SweepConfig,
    ground: tuple[float, float] | None = None,
) -> list[tuple[str, np.ndarray, float, float]]:
    """(name, unit normal n in the reference camera frame, sigma_lo, sigma_hi) of each plane family
    to sweep: planes n.X = 1 / sigma (X in the camera frame), so a pixel with ray r (z = 1) has
    inverse depth rho = sigma (n . r) on the plane sigma. fronto: n = the optical axis, sigma the
    inverse depth itself; ground: n = down (the reconstruction's up, turned into the camera),
    sigma = 1 / height of the plane under the camera, over `ground` (heights under the camera;
    None: ground_heights of points_cam); side: n = the camera's x axis made level (facades along
    a street seen from it), sigma of either sign (both sides of the street)."""
    near, far = depth_range
    out = [("fronto", np.array([0.0, 0.0, 1.0]), 1.0 / far, 1.0 / near)]
    if up is None or len(points_cam) < 10:
        return out
    up_cam = ref.R @ (np.asarray(up, np.float64) / np.linalg.norm(up))
    if "ground" in config.families:
        if ground is None:
            ground = ground_heights(points_cam, -up_cam)
        if ground is not None:
            lo, hi = ground
            out.append(("ground", -up_cam, 1.0 / hi, 1.0 / max(lo, 1e-9)))
    if "side" in config.families:
        x = ref.R[0] - (ref.R[0] @ up) * np.asarray(up) / (np.linalg.norm(up) ** 2)
        if np.linalg.norm(x) > 0.5:
            n = ref.R @ (x / np.linalg.norm(x))
            delta = points_cam @ n
            reach = []
            for side in (delta[delta > 0], -delta[delta < 0]):
                reach.append(1.0 / max(np.percentile(side, 5) * 0.5, 1e-9) if len(side) >= 10 else 0.0)
            if max(reach) > 0:
                out.append(("side", n, -reach[1], reach[0]))
    return out


def _sigmas(
    n: np.ndarray,
    lo: float,
    hi: float,
    rel: list[tuple[np.ndarray, np.ndarray]],
    Kr: np.ndarray,
    Ks: list[np.ndarray],
    size: tuple[int, int],
    near: float,
    config: SweepConfig,
    source_sizes: list[tuple[int, int]],
) -> np.ndarray:
    """The family's planes, evenly spaced in sigma from lo to hi so that no source pixel moves by
    more than plane_step_px from one plane to the next (checked on a 5x5 grid of pixels, where the
    plane's point lands inside the source image: the road under a car-height camera leaves the
    frames ahead of it, and its motion there, out of sight, asks for thousands of planes)."""
    w, h = size
    gu, gv = np.meshgrid(np.linspace(0, w, 5), np.linspace(0, h, 5))
    rays = np.column_stack([gu.ravel(), gv.ravel(), np.ones(gu.size)]) @ np.linalg.inv(Kr).T
    nr = rays @ n
    motion = 0.0
    for (R, t), Ks_, (sw, sh) in zip(rel, Ks, source_sizes, strict=True):
        a = rays @ R.T @ Ks_.T
        b = Ks_ @ t
        for sigma in (lo, hi):
            rho = sigma * nr
            p = a + rho[:, None] * b
            z = p[:, 2:3]
            ok = (z[:, 0] > 1e-9) & (rho > 0) & (rho <= 1.0 / near)
            xy = p[:, :2] / np.where(z > 1e-9, z, 1.0)
            ok &= (xy[:, 0] >= 0) & (xy[:, 0] <= sw) & (xy[:, 1] >= 0) & (xy[:, 1] <= sh)
            if not ok.any():
                continue
            # source pixel motion per unit rho: d(p_xy / z)/d rho = (b_xy z - p_xy b_z) / z^2
            d = (b[:2] * z - p[:, :2] * b[2]) / (z * z)
            motion = max(motion, float((np.linalg.norm(d, axis=1) * np.abs(nr))[ok].max()))
    count = int(np.ceil(motion * (hi - lo) / config.plane_step_px)) + 1
    return np.linspace(lo, hi, int(np.clip(count, config.min_planes, config.max_planes)))


def sweep_depth(
    ref: PosedCamera,
    ref_image: np.ndarray,
    sources: list[tuple[PosedCamera, np.ndarray]],
    depth_range: tuple[float, float],
    config: SweepConfig,
    points: np.ndarray | None = None,
    up: np.ndarray | None = None,
    ground: tuple[float, float] | None = None,
    near_field: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(depth (h, w) float32 at the working size, model units, 0 = none; score (h, w) float32).

    depth_range: (near, far) scene depth of `ref` (its sparse points'); images (H, W[, 3]) uint8;
    points: (P, 3) the sparse points `ref` sees (model frame) and up: (3,) the reconstruction's up
    (model frame), which place the ground and side plane families (fronto only without them);
    ground: the heights under `ref` its ground family spans (shared_ground_heights; None: from
    `points`); near_field: the view's near field took sources of its own (source_plan: a camera
    close above the ground), so its ground and side families are swept whatever their reach."""
    import cv2

    W, H = working_size(ref, config.max_size)
    if not sources:
        return np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    best_of = min(config.best_of, len(sources))
    far = depth_range[1]
    cw, ch = max(8, int(round(W * config.coarse_scale))), max(8, int(round(H * config.coarse_scale)))
    rel = [_relative(ref, v) for v, _ in sources]

    def level(width: int, height: int):
        """K of the reference and of each source, the sources' grey images and the reference's
        sampled on the map grid, at a scale of the reference's width."""
        s = width / ref.width
        Ks, imgs = [], []
        for v, im in sources:
            sw, sh = max(1, int(round(v.width * s))), max(1, int(round(v.height * s)))
            Ks.append(_scaled_K(v.K, sw / v.width, sh / v.height))
            imgs.append(_grey(im, (sw, sh)))
        on_grid = cv2.warpAffine(
            _grey(ref_image, (width, height)),
            _HALF[:2],
            (width, height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        return _scaled_K(ref.K, width / ref.width, height / ref.height), Ks, imgs, on_grid

    # 1. coarse sweeps, one per plane family; per pixel the best plane of the best family
    Kr, Ks, imgs, ref_grid = level(cw, ch)
    points_cam = np.zeros((0, 3)) if points is None else (points - ref.centre) @ ref.R.T
    best, rho0, drho0, planar, plane_view, nearest = _coarse_sweep(
        ref,
        (Kr, Ks, imgs, ref_grid),
        (cw, ch),
        rel,
        best_of,
        points_cam,
        up,
        depth_range,
        config,
        ground,
        near_field,
    )
    # 2. refinement up the pyramid (each level twice the last, the working size last): per-pixel
    # hypotheses around the level below's answer, brought up nearest (no value between surfaces)
    ok0 = drho0 > 0
    best_score = best  # the coarse score, where the coarse level is the working size itself
    size, working = (cw, ch), (Kr, Ks, imgs, ref_grid)
    while size != (W, H):
        size = (W, H) if size[0] * 2 >= W else (size[0] * 2, int(round(size[1] * 2)))
        ok0 = cv2.resize(ok0.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        rho0 = cv2.resize(rho0, size, interpolation=cv2.INTER_NEAREST)
        drho0 = cv2.resize(drho0, size, interpolation=cv2.INTER_NEAREST)
        planar = cv2.resize(planar.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        working = level(*size)
        warp = _PixelWarp(working, rel, size)
        rho0, best_score, drho0 = _refine(working[3], warp, rho0, drho0, planar, plane_view, best_of, config)
    # 3. silhouettes: the background next to a foreground edge takes its own depth back (the
    # last refinement's warp where there was one: the same level)
    if size == (cw, ch):
        warp = _PixelWarp(working, rel, size)
    for _ in range(config.silhouette_rounds):
        rho0 = _silhouettes(working[3], warp, rho0, ok0 & (rho0 > 0), planar, plane_view, best_of, config)
    image = (
        ref_image
        if (W, H) == (ref.width, ref.height)
        else cv2.resize(ref_image, (W, H), interpolation=cv2.INTER_AREA)
    )
    keep = ok0 & (best_score >= config.min_score) & (rho0 > 0) & (texture(image) >= config.min_texture)
    with np.errstate(divide="ignore"):
        depth = np.where(keep, 1.0 / rho0, 0.0).astype(np.float32)
    depth[(depth < nearest) | (depth > far)] = 0.0
    return depth, best_score.astype(np.float32)


def _coarse_sweep(
    ref,
    level,
    size,
    rel,
    best_of,
    points_cam,
    up,
    depth_range,
    config: SweepConfig,
    ground=None,
    near_field: bool = False,
):
    """(best score, inverse depth, its step, whether a ground or side plane won: per pixel of the
    coarse level; whether the view sweeps a ground or side family; the nearest depth swept).
    Every plane family is swept (fronto, and the ground and sides where they reach nearer or the
    view is a near-field one: a camera close above a road sees it at a grazing angle, which one
    ground plane fits over a whole window and no fronto plane does), each
    pixel taking the best plane of the best family, strictly inside that family's range. A view
    that sweeps a ground or side family (a road under a car-height camera) is matched with the
    wider plane_view_window and plane_view_aggregate throughout: its families' scores are
    compared with one another, so they share one window."""
    import cv2

    Kr, Ks, imgs, ref_grid = level
    near, far = depth_range
    cw, ch = size
    Kr_inv = np.linalg.inv(Kr)
    u, v = np.meshgrid(np.arange(cw, dtype=np.float64), np.arange(ch, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ Kr_inv.T
    best = np.full((ch, cw), -np.inf, np.float32)
    rho0 = np.zeros((ch, cw), np.float32)
    drho0 = np.zeros((ch, cw), np.float32)
    planar = np.zeros((ch, cw), bool)
    families = []
    for name, n, lo, hi in _plane_families(ref, points_cam, up, depth_range, config, ground):
        nr = (rays @ n).astype(np.float32)
        # a ground or side family reaches as near as its planes come inside the image: the road
        # under a car-height camera is nearer than any sparse point (those lie on the facades)
        fam_near = near if name == "fronto" else _family_near(nr, lo, hi, near)
        if name != "fronto" and not near_field and fam_near > FAMILY_REACH * near:
            continue  # the fronto planes already reach all it would: sweeping it costs and gains little
        families.append((name, n, lo, hi, nr, fam_near))
    plane_view = len(families) > 1
    scorer = _Scorer(ref_grid, plane_view, best_of, config)
    nearest = min(f[-1] for f in families)
    for name, n, lo, hi, nr, fam_near in families:
        sigmas = _sigmas(
            n, lo, hi, rel, Kr, Ks, (cw, ch), fam_near, config, [(i.shape[1], i.shape[0]) for i in imgs]
        )
        fam_best = np.full((ch, cw), -np.inf, np.float32)
        fam_k = np.zeros((ch, cw), np.int32)
        for k, sigma in enumerate(sigmas):
            warped = [
                cv2.warpPerspective(
                    img,
                    _HALF @ Ks_ @ (R + sigma * np.outer(t, n)) @ Kr_inv,
                    (cw, ch),
                    flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=-1.0,
                )
                for (R, t), Ks_, img in zip(rel, Ks, imgs, strict=True)
            ]
            s = scorer(warped, name != "fronto")
            better = s > fam_best
            fam_best[better] = s[better]
            fam_k[better] = k
        fam_rho = sigmas[fam_k].astype(np.float32) * nr
        # a best plane at either end of the family's range is no minimum inside it
        inside = (
            (fam_k > 0) & (fam_k < len(sigmas) - 1) & (fam_rho >= 1.0 / far) & (fam_rho <= 1.0 / fam_near)
        )
        take = inside & (fam_best > best)
        best[take] = fam_best[take]
        rho0[take] = fam_rho[take]
        drho0[take] = (abs(sigmas[1] - sigmas[0]) * np.abs(nr))[take]
        planar[take] = name != "fronto"
    return best, rho0, drho0, planar, plane_view, nearest


FAMILY_REACH = 0.5
"""a ground or side family is swept in a view only where it reaches nearer than this fraction of
the fronto family's near bound (the road under a car-height camera, nearer than every sparse
point); elsewhere (a drone over the city, an orbit) the fronto planes cover what it would"""
FAMILY_NEAR_FLOOR = 0.01
"""a ground or side family reaches no nearer than this fraction of the fronto near bound"""


def _family_near(nr: np.ndarray, lo: float, hi: float, near: float) -> float:
    """The nearest depth a plane family (sigma in [lo, hi], n . r per pixel) reaches inside the
    image, if nearer than the fronto bound `near` (at most FAMILY_NEAR_FLOOR x nearer)."""
    rho = np.maximum(lo * nr, hi * nr)
    top = float(rho.max()) if rho.size else 0.0
    if top <= 0:
        return near
    return float(np.clip(1.0 / top, near * FAMILY_NEAR_FLOOR, near))


class _PixelWarp:
    """The sources sampled on the reference's grid at a per-pixel inverse depth (each by cv2.remap
    at the pixel's own projection; outside a source or behind it: -1, as _Zncc expects)."""

    def __init__(self, level, rel, size: tuple[int, int]):
        Kr, Ks, imgs, _ = level
        W, H = size
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(Kr).T
        self.imgs = imgs
        self.proj = []
        for (R, t), Ks_ in zip(rel, Ks, strict=True):
            # source pixel of inverse depth rho: (a_xy + rho b_xy) / (a_z + rho b_z)
            a = (rays @ (Ks_ @ R).T).astype(np.float32)
            b = (Ks_ @ t).astype(np.float32)
            self.proj.append(
                (np.ascontiguousarray(a[..., 0]), np.ascontiguousarray(a[..., 1]), a[..., 2].copy(), b)
            )

    def __call__(self, rho: np.ndarray) -> list[np.ndarray]:
        import cv2

        warped = []
        for (ax, ay, az, b), img in zip(self.proj, self.imgs, strict=True):
            z = az + rho * b[2]
            behind = z <= 1e-6
            with np.errstate(divide="ignore", invalid="ignore"):  # z = 0: behind, set below
                mx = (ax + rho * b[0]) / z - 0.5
                my = (ay + rho * b[1]) / z - 0.5
            mx[behind] = -1e4  # behind the source camera: outside
            my[behind] = -1e4
            warped.append(
                cv2.remap(
                    img,
                    mx,
                    my,
                    interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=-1.0,
                )
            )
        return warped


def _refine(ref_grid, warp, rho0, drho0, planar, plane_view: bool, best_of: int, config: SweepConfig):
    """One refinement level: `refine_samples` inverse depths per pixel over rho0 +- drho0 (each
    source sampled at the pixel's own projection by `warp`, the level's _PixelWarp), the best by
    score against `ref_grid` (with the coarse sweep's window, `plane_view`, aggregated over
    plane_aggregate where `planar`: a ground or side plane won there), a parabola through it and
    its neighbours. Returns (rho, its score, the next level's half-range: two sample spacings)."""
    H, W = rho0.shape
    scorer = _Scorer(ref_grid, plane_view, best_of, config)
    offsets = np.linspace(-1.0, 1.0, config.refine_samples).astype(np.float32)
    m = len(offsets)
    samples = np.empty((m, H, W), np.float32)
    for j, off in enumerate(offsets):
        samples[j] = scorer(warp(rho0 + off * drho0), planar)
    j = np.argmax(samples, axis=0)
    jj = np.clip(j, 1, m - 2)
    rows, cols = np.indices((H, W))
    s0, s1, s2 = samples[jj - 1, rows, cols], samples[jj, rows, cols], samples[jj + 1, rows, cols]
    denom = s0 - 2 * s1 + s2
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(denom < 0, 0.5 * (s0 - s2) / denom, 0.0)
    pos = jj + np.clip(delta, -0.5, 0.5)
    rho = rho0 + (pos / (m - 1) * 2.0 - 1.0).astype(np.float32) * drho0
    return rho, samples[j, rows, cols], drho0 * np.float32(4.0 / (m - 1))


SILHOUETTE_JUMP = 0.1
"""a pixel is near a silhouette where the inverse depths within the largest of
`silhouette_radii` of it differ by more than this share"""


def _silhouettes(ref_grid, warp, rho, ok, planar, plane_view: bool, best_of: int, config: SweepConfig):
    """Undo the fattening of foreground silhouettes (a tower's edge drawn over the street or the
    tower behind it). A window straddling an edge matches the textured foreground best, so the
    coarse sweep's support (window + aggregate at half the working size: 9 working pixels either
    side at the defaults) carries the foreground's depth out over the background, and refinement,
    which searches around that depth, keeps it. Each pixel near a depth jump (SILHOUETTE_JUMP over
    the largest radius), not held by a ground or side plane (those fit a whole window exactly),
    tries the inverse depths of the pixels `silhouette_radii` away left, right, up and down, each
    scored by the view's own ZNCC window without aggregation (a window centred on a background
    pixel a few pixels from the edge lies mostly on the background), and keeps the best of its own
    and theirs. rho: (H, W) at the working size; ok: where it holds a depth; warp: the working
    level's _PixelWarp, ref_grid its reference image. A pixel's score stays the refinement's (its
    min_score test too)."""
    import cv2

    radii = config.silhouette_radii
    if not radii or not ok.any():
        return rho
    H, W = rho.shape
    zncc = _Zncc(ref_grid, config.plane_view_window if plane_view else config.window)

    def score(r: np.ndarray) -> np.ndarray:
        return _best_of([zncc(w) for w in warp(r)], best_of)

    kernel = np.ones((2 * max(radii) + 1,) * 2, np.uint8)
    top = cv2.dilate(np.where(ok, rho, 0.0).astype(np.float32), kernel)
    bottom = cv2.erode(np.where(ok, rho, 1e30).astype(np.float32), kernel)  # 1e30: no depth
    change = ok & ~planar & (top > bottom * (1.0 + SILHOUETTE_JUMP))
    if not change.any():
        return rho
    held = np.where(ok, rho, 0.0).astype(np.float32)  # scored: no stray value beside a depth
    best = score(held)
    out = rho.copy()
    for r in radii:
        for dx, dy in ((r, 0), (-r, 0), (0, r), (0, -r)):
            if abs(dx) >= W or abs(dy) >= H:
                continue
            # candidate[y, x] = held[y + dy, x + dx] (0 beyond the map)
            candidate = np.zeros_like(held)
            candidate[max(-dy, 0) : H - max(dy, 0), max(-dx, 0) : W - max(dx, 0)] = held[
                max(dy, 0) : H - max(-dy, 0), max(dx, 0) : W - max(-dx, 0)
            ]
            tried = change & (candidate > 0)
            s = score(np.where(tried, candidate, held))
            take = tried & (s > best)
            best[take] = s[take]
            out[take] = candidate[take]
    return out
