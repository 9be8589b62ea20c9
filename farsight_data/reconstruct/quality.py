"""How close a built city is to the truth and to its footage (closed-loop tests and make bench).

Cameras: camera centres against others after the best similarity (centre_agreement).
Depth: coverage of the true surface (pixels with true depth that the built city also covers),
median relative error and the share within 5% on the pixels both cover. Colour: PSNR of the city
rendered (unlit) at each registered camera against that undistorted frame, over covered pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DepthAgreement:
    coverage: np.ndarray
    """(N,) per frame: covered true-surface pixels / true-surface pixels"""
    median_rel: float
    within5: float
    spurious: float
    """share of all pixels where the built city has a surface and the truth has none (sky)"""

    def line(self) -> str:
        return (
            f"coverage mean {self.coverage.mean():.3f} min {self.coverage.min():.3f}, "
            f"median {self.median_rel:.4f}, within 5% {self.within5:.3f}, spurious {self.spurious:.4f}"
        )


def depth_agreement(true_depths, built_depths) -> DepthAgreement:
    """Compare (H, W) depth maps (metres, 0 = none) frame by frame; pixels pooled for the errors."""
    coverage, rel, spurious, pixels = [], [], 0, 0
    for t, d in zip(true_depths, built_depths, strict=True):
        both = (t > 0) & (d > 0)
        coverage.append(both.sum() / max(1, (t > 0).sum()))
        rel.append(np.abs(d[both] - t[both]) / t[both])
        spurious += int(((t == 0) & (d > 0)).sum())
        pixels += t.size
    rel = np.concatenate(rel)
    return DepthAgreement(
        np.array(coverage), float(np.median(rel)), float(np.mean(rel < 0.05)), spurious / pixels
    )


def source_frame_psnr(city, every: int = 1, skip: tuple[str, ...] = ()) -> list[float]:
    """PSNR (dB) of the city rendered at its registered cameras against their undistorted frames,
    over the pixels the mesh covers; every `every`-th camera, frames named in `skip` left out."""
    import itertools
    from pathlib import Path

    from PIL import Image

    from ..render.pose_sources import source_frame_set
    from ..render.renderer import CityRenderer, RenderConfig

    frames = source_frame_set(city)
    picked = [
        (camera, photo)
        for camera, photo in zip(frames.cameras, frames.photos, strict=True)
        if Path(photo).name not in skip
    ][::every]
    out = []
    # each frame at its own camera (its size and K): one renderer per run of frames sharing one
    for intrinsics, group in itertools.groupby(picked, key=lambda t: t[0].intrinsics):
        with CityRenderer(city, RenderConfig(intrinsics)) as r:
            for camera, photo in group:
                built = r.render(camera.cam_to_world)
                with Image.open(photo) as im:
                    real = np.asarray(im.convert("RGB")).astype(np.float64)
                covered = built.depth_m > 0
                mse = ((built.rgb.astype(np.float64) - real)[covered] ** 2).mean()
                out.append(float(10 * np.log10(255**2 / mse)))
    return out


def centre_agreement(a: dict, b: dict) -> tuple[float, float]:
    """(median, max) distance between two sets of camera centres (by frame name, the frames both
    have) after the best similarity taking `a` onto `b`, as a share of `b`'s extent."""
    from ..geo.align import umeyama

    names = sorted(set(a) & set(b))
    src = np.array([a[k] for k in names], dtype=np.float64)
    dst = np.array([b[k] for k in names], dtype=np.float64)
    error = np.linalg.norm(umeyama(src, dst).apply(src) - dst, axis=1)
    extent = float(np.linalg.norm(dst.max(0) - dst.min(0)))
    return float(np.median(error) / extent), float(error.max() / extent)
