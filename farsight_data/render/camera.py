"""Pinhole cameras in the OpenCV convention (x right, y down, z forward) and the one conversion to
pyrender's OpenGL convention. A pixel (u, v) samples the ray through (u + 0.5, v + 0.5)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# OpenCV camera axes expressed in OpenGL camera axes: y and z flip.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
ROTATION_TOLERANCE = 1e-5
"""largest |R R^T - I| entry of a rotation a camera takes (a poses file's 4x4s in JSON decimals)"""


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


@dataclass(frozen=True, eq=False)
class PosedCamera:
    """A posed pinhole camera, the one camera type of the project: intrinsics and a pose in some
    frame (a reconstruction's model frame, or the world in metres), OpenCV axes. Checked when made:
    a proper rotation, a finite centre, positive focal lengths and size. Made from a COLMAP image
    (`from_colmap`), a cam_to_world pose (`from_cam_to_world`) or K and [R | t] (`from_K`)."""

    intrinsics: Intrinsics
    R: np.ndarray
    """(3, 3) world-to-camera rotation"""
    centre: np.ndarray
    """(3,) the camera centre"""
    name: str = ""

    def __post_init__(self) -> None:
        from ..errors import FarsightError

        R = np.asarray(self.R, dtype=np.float64)
        centre = np.asarray(self.centre, dtype=np.float64).reshape(-1)
        i = self.intrinsics
        where = f"camera {self.name!r}" if self.name else "camera"
        if R.shape != (3, 3) or centre.shape != (3,):
            raise FarsightError(f"{where}: rotation must be 3x3 and centre 3 numbers")
        if not (np.isfinite(R).all() and np.isfinite(centre).all()):
            raise FarsightError(f"{where}: pose is not finite")
        if np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
            raise FarsightError(f"{where}: rotation is not a proper rotation")
        if not (i.width > 0 and i.height > 0 and i.fx > 0 and i.fy > 0):
            raise FarsightError(f"{where}: size and focal lengths must be positive, got {i}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "centre", centre)

    @classmethod
    def from_cam_to_world(cls, intrinsics: Intrinsics, cam_to_world: np.ndarray, name: str = ""):
        pose = np.asarray(cam_to_world, dtype=np.float64)
        return cls(intrinsics, pose[:3, :3].T, pose[:3, 3].copy(), name)

    @classmethod
    def from_K(cls, K: np.ndarray, world_to_cam: np.ndarray, width: int, height: int, name: str = ""):
        """From a calibration matrix and a (3, 4) [R | t] world-to-camera transform."""
        w2c = np.asarray(world_to_cam, dtype=np.float64)
        return cls(intrinsics_from_K(K, width, height), w2c[:, :3], -w2c[:, :3].T @ w2c[:, 3], name)

    @classmethod
    def from_colmap(cls, rec, image):
        """A registered pycolmap image of `rec` (its camera's pinhole part: distortion ignored),
        in the reconstruction's frame. COLMAP puts pixel centres at +0.5, as we do."""
        cam = rec.cameras[image.camera_id]
        K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
        return cls(
            intrinsics_from_K(K, cam.width, cam.height),
            np.asarray(image.cam_from_world().rotation.matrix()),
            np.asarray(image.projection_center()),
            image.name,
        )

    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K

    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height

    @property
    def axis(self) -> np.ndarray:
        """(3,) the optical axis (viewing direction)"""
        return self.R[2]

    @property
    def world_to_cam(self) -> np.ndarray:
        """(3, 4) [R | t]"""
        return np.column_stack([self.R, -self.R @ self.centre])

    @property
    def cam_to_world(self) -> np.ndarray:
        """(4, 4) OpenCV cam_to_world"""
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = self.R.T, self.centre
        return pose

    def project(self, point: np.ndarray) -> np.ndarray:
        """(2,) continuous pixel coordinates of one point."""
        p = self.K @ (self.R @ (np.asarray(point, dtype=np.float64) - self.centre))
        return p[:2] / p[2]

    def transformed(self, similarity: np.ndarray) -> PosedCamera:
        """The same camera in the frame a 4x4 similarity (scale * rotation, translation) maps to."""
        m = np.asarray(similarity, dtype=np.float64)
        scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
        return PosedCamera(
            self.intrinsics, self.R @ (m[:3, :3] / scale).T, m[:3, :3] @ self.centre + m[:3, 3], self.name
        )


def intrinsics_from_K(K: np.ndarray, width: int, height: int) -> Intrinsics:
    """Intrinsics of a calibration matrix (no skew) and an image size."""
    K = np.asarray(K, dtype=np.float64)
    return Intrinsics(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) camera-frame directions K^-1 (u + 0.5, v + 0.5, 1) of every pixel centre (z = 1)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    uv1 = np.stack([u, v, np.ones_like(u)], axis=-1)
    return uv1 @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T


def ground_plane_depth(K: np.ndarray, cam_to_world: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) z-depth camera height / -(the ray's world-up component) of each pixel whose ray points
    down: where it meets the world plane z = 0 (a procedural city's ground); inf where the ray runs
    level or upwards. A camera below the plane gets negative depths (callers clip)."""
    pose = np.asarray(cam_to_world, dtype=np.float64)
    dz = (pixel_rays(K, width, height).reshape(-1, 3) @ pose[:3, :3].T)[:, 2]  # rays with z = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dz < -1e-6, pose[2, 3] / -dz, np.inf).reshape(height, width)


CAMERA_CHANNELS = 2
"""channels of camera_channels"""
GROUND_LOG10_SCALE = 3.0
"""camera_channels' second channel is log10(ground-plane depth) / this"""


def camera_channels(K: np.ndarray, cam_to_world: np.ndarray, width: int, height: int) -> np.ndarray:
    """(2, H, W) float32: what a camera's pose and intrinsics say about each pixel before the image
    is seen: the world-up component of its unit ray (the horizon and the roll), and
    log10(the depth of the plane z = 0 along it, clipped to 0.1-1000 m) / 3, 1 where the ray never
    meets it. The ground-plane baseline's knowledge (the camera's height and pitch), as a model's
    input (cnn camera_input)."""
    rays = pixel_rays(K, width, height) @ np.asarray(cam_to_world, dtype=np.float64)[:3, :3].T
    up = rays[..., 2] / np.linalg.norm(rays, axis=-1)
    ground = np.clip(ground_plane_depth(K, cam_to_world, width, height), 0.1, 1000.0)
    return np.stack([up, np.log10(ground) / GROUND_LOG10_SCALE]).astype(np.float32)


def ground_log_depth(channels):
    """ln of the ground-plane depth along each ray (0.1-1000 m; 1000 above the horizon) from
    camera_channels stacked as (..., 2, H, W), numpy or torch: (..., 1, H, W). The inverse of the
    second channel's scale, for the models' ground priors."""
    return channels[..., 1:2, :, :] * (GROUND_LOG10_SCALE * math.log(10.0))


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
