"""Pinhole cameras in the OpenCV convention (x right, y down, z forward) and the one conversion to
pyrender's OpenGL convention. A pixel (u, v) samples the ray through (u + 0.5, v + 0.5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# OpenCV camera axes expressed in OpenGL camera axes: y and z flip.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; (cx, cy) in continuous image coordinates (pixel centres at +0.5)."""

    width: int = 640
    height: int = 480
    fx: float = 420.0
    fy: float = 420.0
    cx: float = 320.0
    cy: float = 240.0

    @property
    def K(self) -> np.ndarray:
        """(3, 3) calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) ray directions in the camera frame through pixel centres, scaled so z = 1."""
        return pixel_rays(self.K, self.width, self.height)


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) camera-frame directions K^-1 (u + 0.5, v + 0.5, 1) of every pixel centre (z = 1)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    uv1 = np.stack([u, v, np.ones_like(u)], axis=-1)
    return uv1 @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T


def opencv_to_opengl(cam_to_world: np.ndarray) -> np.ndarray:
    """(4, 4) OpenCV cam_to_world -> the OpenGL/pyrender camera pose (looks down -z, y up)."""
    return np.asarray(cam_to_world, dtype=np.float64) @ _CV_TO_GL


def project(
    points_world: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) world points; returns (N, 2) continuous pixel coordinates and (N,) z-depth."""
    world_to_cam = np.linalg.inv(cam_to_world)
    p = np.asarray(points_world, dtype=np.float64) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    uv = p @ np.asarray(K).T
    return uv[:, :2] / uv[:, 2:3], p[:, 2]


def look_pose(position: np.ndarray, yaw_rad: float, pitch_rad: float = 0.0) -> np.ndarray:
    """OpenCV cam_to_world at `position` looking at heading `yaw_rad` (from east, counter-clockwise
    seen from above) and `pitch_rad` above the horizon, with no roll (world z is up)."""
    forward = np.array(
        [np.cos(yaw_rad) * np.cos(pitch_rad), np.sin(yaw_rad) * np.cos(pitch_rad), np.sin(pitch_rad)]
    )
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
    return pose
