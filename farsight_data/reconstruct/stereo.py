"""Per-view depth on the CPU: OpenCV semi-global matching on pose-rectified pairs.

For a reference view and a neighbour, both images are rotated (a homography each, the cameras stay
where they are) into a common orientation whose x axis runs along the baseline, so that epipolar
lines are image rows; `cv2.stereoRectify` is not used because it degenerates when the motion has a
component along the view direction. The rectified canvas is padded on the left by the largest
disparity: without it the left-most columns of the reference image have no search range. The
disparity range comes from the sparse points the view sees. Depth is mapped back to the reference
view's map grid (nearest rectified pixel; no value is interpolated across an edge), in COLMAP's
convention: map[row, col] is the depth along the ray through the point (col, row) of K.

A view's depth is the mean of its two pair estimates where they agree within `agree` (relative);
with one neighbour, the pair estimate with OpenCV's left-right check. Units are the model's.
Measured (docs/architecture.md): precise for sideways baselines (aerial orbits, fly-bys), poor for
motion along the view direction, where pairs are skipped (`max_forward_deg`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..render.camera import PosedCamera


@dataclass(frozen=True)
class StereoConfig:
    neighbours: int = 2
    """neighbour views per reference view (1 or 2; with 2, kept where both pairs agree)"""
    agree: float = 0.03
    """two pair estimates agree when they differ by at most this fraction of the depth"""
    keep_single: bool = True
    """keep a pixel that only one of the two pairs measured (the other view is occluded there)"""
    block_size: int = 5
    """SGBM matching block, pixels (odd)"""
    max_disparities: int = 256
    """cap on the disparity search range, pixels"""
    min_baseline_ratio: float = 0.005
    """a pair needs baseline / median scene depth at least this (below: too close for stereo)"""
    max_baseline_ratio: float = 0.35
    """and at most this (above: the views differ too much to match)"""
    min_side_angle_deg: float = 50.0
    """a pair's baseline must make at least this angle with the reference view's optical axis
    (motion along the view direction rectifies to a useless canvas)"""
    max_canvas_scale: float = 2.5
    """a rectified canvas may hold at most this many times the image's pixels"""
    min_texture: float = 2.0
    """pixels whose mean gradient magnitude over a 9x9 window is below this (grey levels per pixel)
    get no depth: matching is guesswork on a flat sky or a blank wall"""


def choose_neighbours(
    views: dict[str, PosedCamera],
    points: np.ndarray,
    visible: dict[str, np.ndarray],
    config: StereoConfig,
) -> dict[str, list[str]]:
    """For every view, up to `config.neighbours` partners: the views sharing the most sparse points
    whose baseline is usable for stereo (ratio to the scene depth and angle to the optical axis in
    range), one on each side when both sides have one.

    points: (P, 3) sparse points (model frame); visible: view name -> indices of the points it sees."""
    out: dict[str, list[str]] = {}
    sets = {n: set(v.tolist()) for n, v in visible.items()}
    for name, view in views.items():
        seen = visible.get(name, np.zeros(0, int))
        if len(seen) < 10:
            out[name] = []
            continue
        depths = (points[seen] - view.centre) @ view.axis
        z_med = float(np.median(depths[depths > 0])) if (depths > 0).any() else 0.0
        sides: dict[int, list[tuple[float, str]]] = {1: [], -1: []}
        for other, ov in views.items():
            if other == name:
                continue
            baseline = ov.centre - view.centre
            b = float(np.linalg.norm(baseline))
            if z_med <= 0 or b <= 0:
                continue
            ratio = b / z_med
            if not config.min_baseline_ratio <= ratio <= config.max_baseline_ratio:
                continue
            side_angle = np.degrees(np.arccos(min(1.0, abs(baseline @ view.axis) / b)))
            if side_angle < config.min_side_angle_deg:
                continue
            shared = len(sets[name] & sets.get(other, set()))
            if shared < 10:
                continue
            # prefer many shared points and a baseline of a few per cent of the depth
            score = shared * min(1.0, ratio / 0.03)
            side = 1 if baseline @ view.R[0] > 0 else -1
            sides[side].append((score, other))
        for s in sides.values():
            s.sort(key=lambda t: (-t[0], t[1]))
        picks: list[str] = []
        if config.neighbours >= 2 and sides[1] and sides[-1]:
            picks = [sides[1][0][1], sides[-1][0][1]]
        else:
            ranked = sorted(sides[1] + sides[-1], key=lambda t: (-t[0], t[1]))
            picks = [o for _, o in ranked[: config.neighbours]]
        out[name] = picks
    return out


def _rectifying_rotation(a: PosedCamera, b: PosedCamera) -> np.ndarray:
    """World-to-rectified rotation: x along the baseline a -> b, z the mean optical axis made
    orthogonal to it."""
    x = b.centre - a.centre
    x = x / np.linalg.norm(x)
    z = a.axis + b.axis
    z = z - (z @ x) * x
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def _warp_corners(H: np.ndarray, w: int, h: int) -> np.ndarray:
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64)
    p = c @ H.T
    return p[:, :2] / p[:, 2:3]


def pair_depth(
    ref: PosedCamera,
    nbr: PosedCamera,
    ref_image: np.ndarray,
    nbr_image: np.ndarray,
    depth_range: tuple[float, float],
    config: StereoConfig,
) -> np.ndarray | None:
    """(H, W) float32 depth of `ref` (model units, 0 = none) from one rectified pair, or None when
    the pair cannot be rectified into a usable canvas. depth_range: (near, far) scene depth in
    `ref`'s frame, from its sparse points."""
    import cv2

    R_rect = _rectifying_rotation(ref, nbr)
    f = float(ref.K[0, 0])
    # homographies with a principal point at 0; the canvas offset is chosen next
    K0 = np.array([[f, 0, 0], [0, f, 0], [0, 0, 1.0]])
    H_ref0 = K0 @ R_rect @ ref.R.T @ np.linalg.inv(ref.K)
    H_nbr0 = K0 @ R_rect @ nbr.R.T @ np.linalg.inv(nbr.K)
    # every corner must stay in front of the rectified camera
    for H, v in ((H_ref0, ref), (H_nbr0, nbr)):
        c = np.array([[0, 0, 1], [v.width, 0, 1], [v.width, v.height, 1], [0, v.height, 1]], float)
        if ((c @ H.T)[:, 2] <= 0).any():
            return None
    baseline = float(np.linalg.norm(nbr.centre - ref.centre))
    near, far = depth_range
    d_max = min(f * baseline / max(near, 1e-9) * 1.25, float(config.max_disparities) * 4)
    d_min = max(0.0, f * baseline / far * 0.8)
    num = int(np.ceil((d_max - d_min) / 16.0)) * 16
    num = max(16, min(num, config.max_disparities))
    min_disp = int(np.floor(d_min))
    cr = _warp_corners(H_ref0, ref.width, ref.height)
    cn = _warp_corners(H_nbr0, nbr.width, nbr.height)
    # the canvas spans the reference image; the neighbour may sit up to the disparity range left of it
    x0 = cr[:, 0].min() - num - min_disp
    x1 = cr[:, 0].max()
    y0 = max(cr[:, 1].min(), cn[:, 1].min())
    y1 = min(cr[:, 1].max(), cn[:, 1].max())
    width, height = int(np.ceil(x1 - x0)), int(np.ceil(y1 - y0))
    if height < 16 or width < 32 or width * height > config.max_canvas_scale * ref.width * ref.height:
        return None
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    H_ref, H_nbr = T @ H_ref0, T @ H_nbr0
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im for im in (ref_image, nbr_image)]
    left = cv2.warpPerspective(gray[0], H_ref, (width, height), flags=cv2.INTER_LINEAR)
    right = cv2.warpPerspective(gray[1], H_nbr, (width, height), flags=cv2.INTER_LINEAR)
    valid_left = cv2.warpPerspective(
        np.full(gray[0].shape, 255, np.uint8), H_ref, (width, height), flags=cv2.INTER_NEAREST
    )
    bs = config.block_size
    sgbm = cv2.StereoSGBM_create(
        minDisparity=min_disp,
        numDisparities=num,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disp = sgbm.compute(left, right).astype(np.float32) / 16.0
    disp[(disp <= max(min_disp, 0) - 0.0) | (valid_left == 0)] = np.nan
    # each map pixel -> its rectified position -> disparity there. The map is in COLMAP's convention
    # (colmap_io): [row, col] holds the depth along the ray through the point (col, row) of K
    u, v = np.meshgrid(np.arange(ref.width, dtype=np.float64), np.arange(ref.height, dtype=np.float64))
    p = np.stack([u, v, np.ones_like(u)], -1) @ H_ref.T
    xr, yr = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    # rectified pixel (col, row) has its centre at (col + 0.5, row + 0.5)
    d = cv2.remap(
        disp,
        (xr - 0.5).astype(np.float32),
        (yr - 0.5).astype(np.float32),
        interpolation=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=np.nan,
    )
    # rectified depth from disparity, then the point on the reference pixel's own ray
    z_rect = f * baseline / d
    ray = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(ref.K).T  # camera frame, z = 1
    ray_rect = ray @ (R_rect @ ref.R.T).T
    depth = z_rect / ray_rect[..., 2]
    depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
    return depth.astype(np.float32)


def view_depth(
    ref: PosedCamera,
    ref_image: np.ndarray,
    neighbours: list[tuple[PosedCamera, np.ndarray]],
    depth_range: tuple[float, float],
    config: StereoConfig,
) -> np.ndarray:
    """(H, W) float32 depth of the reference view (model units, 0 = none)."""
    estimates = [pair_depth(ref, v, ref_image, im, depth_range, config) for v, im in neighbours]
    estimates = [e for e in estimates if e is not None]
    if not estimates:
        return np.zeros((ref.height, ref.width), np.float32)
    if len(estimates) == 1:
        out = estimates[0]
    else:
        a, b = estimates[0], estimates[1]
        both = (a > 0) & (b > 0)
        agree = both & (np.abs(a - b) <= config.agree * np.minimum(a, b))
        out = np.where(agree, 0.5 * (a + b), 0.0).astype(np.float32)
        if config.keep_single:
            # seen by one pair only (occluded in the other view, beside silhouettes): fusion's
            # multi-view agreement is the check these pixels get
            one = (a > 0) != (b > 0)
            out[one] = (a + b)[one]
    out[texture(ref_image) < config.min_texture] = 0.0
    return out


def texture(image: np.ndarray, window: int = 9) -> np.ndarray:
    """(H, W) mean gradient magnitude (grey levels per pixel) over a window around each pixel."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    gray = gray.astype(np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return cv2.blur(np.sqrt(gx * gx + gy * gy), (window, window))


def depth_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame unit normals facing the camera from a depth map (0 where undefined)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))  # COLMAP's grid
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    P = rays * depth[..., None]
    valid = depth > 0
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    ok = valid.copy()
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[1:-1] &= valid[2:] & valid[:-2]
    ok[:, [0, -1]] = False
    ok[[0, -1]] = False
    n = np.cross(dv, du)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok &= norm[..., 0] > 0
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-12), 0.0)
    facing = np.einsum("hwc,hwc->hw", n, P) > 0
    n[facing] *= -1
    return n.astype(np.float32)
