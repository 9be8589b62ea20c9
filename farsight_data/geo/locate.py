"""Locating seeds in the reconstruction: explicit model coordinates, the camera centre of a named
frame, or pixel observations in two or more frames triangulated with the reconstruction's cameras.

Pixel coordinates are continuous (the top-left pixel's centre is (0.5, 0.5)), as in COLMAP.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import FarsightError
from .seeds import ReferencePointSpec

if TYPE_CHECKING:
    from ..render.camera import PosedCamera


@dataclass(frozen=True)
class LocatedPoint:
    name: str
    model: np.ndarray
    method: str
    reprojection_error_px: float | None = None


def triangulate(views: list[PosedCamera], uvs: list[tuple[float, float]]) -> tuple[np.ndarray, float]:
    """Linear (DLT) triangulation refined by Gauss-Newton; returns the point and RMS reprojection error."""
    rows = []
    for v, (u, w) in zip(views, uvs, strict=True):
        p = v.K @ v.world_to_cam
        rows += [u * p[2] - p[0], w * p[2] - p[1]]
    x = np.linalg.svd(np.asarray(rows))[2][-1]
    if abs(x[3]) < 1e-12:
        raise FarsightError("pixel observations do not triangulate (rays parallel)")
    x = x[:3] / x[3]
    for _ in range(10):
        jac, res = [], []
        for v, uv in zip(views, uvs, strict=True):
            r, t = v.world_to_cam[:, :3], v.world_to_cam[:, 3]
            pc = r @ x + t
            f = v.K @ pc
            proj = f[:2] / f[2]
            res.append(proj - uv)
            dproj_df = np.array([[1 / f[2], 0, -f[0] / f[2] ** 2], [0, 1 / f[2], -f[1] / f[2] ** 2]])
            jac.append(dproj_df @ v.K @ r)
        jac, res = np.vstack(jac), np.concatenate(res)
        step = np.linalg.lstsq(jac, -res, rcond=None)[0]
        x = x + step
        if np.linalg.norm(step) < 1e-12 * max(1.0, np.linalg.norm(x)):
            break
    err = np.sqrt(
        np.mean([np.sum((v.project(x) - np.asarray(uv)) ** 2) for v, uv in zip(views, uvs, strict=True)])
    )
    return x, float(err)


def locate_point(seed: ReferencePointSpec, views: Mapping[str, PosedCamera] | None) -> LocatedPoint | None:
    """The seed's model position, or None for a lat/lon-only seed (placed later from GPS)."""
    kind = seed.location
    if kind == "model":
        return LocatedPoint(seed.name, np.asarray(seed.model, np.float64), "model")
    if kind is None:
        return None
    if views is None:
        raise FarsightError(f"seed '{seed.name}' is located by {kind}, which needs a reconstruction")
    if kind == "frame":
        if seed.frame not in views:
            raise FarsightError(
                f"seed '{seed.name}': frame {seed.frame!r} is not registered in the reconstruction"
            )
        return LocatedPoint(seed.name, views[seed.frame].centre, "frame")
    missing = [p.frame for p in seed.pixels if p.frame not in views]
    if missing:
        raise FarsightError(
            f"seed '{seed.name}': frame(s) {', '.join(missing)} are not registered in the reconstruction"
        )
    point, err = triangulate([views[p.frame] for p in seed.pixels], [p.uv for p in seed.pixels])
    return LocatedPoint(seed.name, point, "pixels", err)
