import numpy as np

from farsight_data.render.camera import Intrinsics, look_pose, opencv_to_opengl, project


def test_look_pose_is_a_right_handed_opencv_frame():
    pose = look_pose(np.array([1.0, 2.0, 3.0]), yaw_rad=0.0)
    R = pose[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3))
    assert np.isclose(np.linalg.det(R), 1.0)
    # looking east: z forward = +x (east), x right = -y (south), y down = -z
    assert np.allclose(R[:, 2], [1, 0, 0])
    assert np.allclose(R[:, 0], [0, -1, 0])
    assert np.allclose(R[:, 1], [0, 0, -1])


def test_opencv_to_opengl_flips_y_and_z_only():
    pose = look_pose(np.array([0.0, 0.0, 0.0]), yaw_rad=0.7, pitch_rad=0.1)
    gl = opencv_to_opengl(pose)
    assert np.allclose(gl[:3, 0], pose[:3, 0])
    assert np.allclose(gl[:3, 1], -pose[:3, 1])
    assert np.allclose(gl[:3, 2], -pose[:3, 2])  # OpenGL looks down -z
    assert np.allclose(gl[:3, 3], pose[:3, 3])


def test_project_principal_point_and_pixel_rays_agree():
    intr = Intrinsics()
    pose = look_pose(np.array([0.0, 0.0, 1.0]), yaw_rad=np.pi / 2)
    uv, z = project(np.array([[0.0, 10.0, 1.0]]), intr.K, pose)
    assert np.allclose(uv, [[320.0, 240.0]]) and np.allclose(z, 10.0)
    rays = intr.pixel_rays()
    # the ray of pixel (u, v) passes through (u + 0.5, v + 0.5)
    p = np.array([*rays[10, 20] * 7.0, 1.0])
    uv2, _ = project((pose @ p)[None, :3], intr.K, pose)
    assert np.allclose(uv2, [[20.5, 10.5]])
