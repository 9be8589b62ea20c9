import numpy as np

from farsight_data.render.camera import Intrinsics, camera_channels, look_pose, opencv_to_opengl, project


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


def test_a_posed_camera_is_one_camera_whichever_way_it_is_made():
    """cam_to_world, K + [R | t] and a similarity-moved copy describe the same camera: the same
    projection as render.camera.project, and a moved camera projects moved points to the same
    pixels (the source-frame cameras are moved from the model frame to the world this way)."""
    import pytest

    from farsight_data.errors import FarsightError
    from farsight_data.render.camera import PosedCamera

    intr = Intrinsics(320, 240, 210.0, 205.0, 161.0, 119.5)
    pose = look_pose(np.array([3.0, -2.0, 40.0]), yaw_rad=0.4, pitch_rad=-0.6)
    a = PosedCamera.from_cam_to_world(intr, pose, "a")
    b = PosedCamera.from_K(intr.K, np.linalg.inv(pose)[:3], intr.width, intr.height, "a")
    points = np.array([[30.0, 10.0, 0.0], [50.0, -20.0, 5.0]])
    uv, _ = project(points, intr.K, pose)
    for cam in (a, b):
        assert np.allclose([cam.project(p) for p in points], uv, atol=1e-9)
        assert np.allclose(cam.cam_to_world, pose) and np.allclose(cam.centre, pose[:3, 3])
    angle = 0.3
    sim = np.eye(4)
    sim[:3, :3] = 2.5 * np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    sim[:3, 3] = [100.0, -50.0, 7.0]
    moved = a.transformed(sim)
    moved_points = points @ sim[:3, :3].T + sim[:3, 3]
    assert np.allclose([moved.project(p) for p in moved_points], uv, atol=1e-9)
    bad = pose.copy()
    bad[:3, 0] *= -1  # a reflection
    with pytest.raises(FarsightError, match="proper rotation"):
        PosedCamera.from_cam_to_world(intr, bad)
    with pytest.raises(FarsightError, match="not finite"):
        PosedCamera(intr, np.eye(3), np.array([0.0, np.nan, 0.0]))
    with pytest.raises(FarsightError, match="positive"):
        PosedCamera(Intrinsics(320, 240, 0.0, 205.0, 160.0, 120.0), np.eye(3), np.zeros(3))


def test_colmap_images_become_posed_cameras():
    """The one COLMAP reader (colmap_io.registered_cameras): each registered image of a synthetic
    pycolmap reconstruction becomes the camera that projects its 3D points where COLMAP observed
    them."""
    import pycolmap

    from farsight_data.reconstruct.colmap_io import registered_cameras

    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 4, 50
    options.camera_model_id = pycolmap.CameraModelId.PINHOLE
    options.camera_width, options.camera_height = 320, 240
    options.camera_params = [210.0, 205.0, 161.0, 119.5]
    rec = pycolmap.synthesize_dataset(options)
    cameras = registered_cameras(rec)
    assert len(cameras) == 4
    checked = 0
    for image in rec.images.values():
        camera = cameras[image.name]
        assert camera.width == 320 and camera.height == 240 and camera.K[1, 1] == 205.0
        for p in image.points2D:
            if p.has_point3D():
                uv = camera.project(rec.points3D[p.point3D_id].xyz)
                assert np.allclose(uv, p.xy, atol=1e-6), (uv, p.xy)
                checked += 1
    assert checked > 50


def test_camera_channels_by_hand():
    # 64x48, f = 100 px, the axis through the centre of pixel (31, 23); 10 m up, pitched 10 deg down
    K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]])
    pitch = np.radians(-10.0)
    ch = camera_channels(K, look_pose(np.array([5.0, -3.0, 10.0]), 0.7, pitch), 64, 48)
    assert ch.shape == (2, 48, 64) and ch.dtype == np.float32
    up, ground = ch[0], 10.0 ** (3.0 * ch[1].astype(np.float64))
    # on the axis: the ray 10 deg below the horizon, the plane z = 0 at 10 / sin(10 deg) along it
    assert np.isclose(up[23, 31], np.sin(pitch), atol=1e-6)
    assert np.isclose(ground[23, 31], 10.0 / np.sin(np.radians(10.0)), rtol=1e-5)
    # the bottom row (centres at v = 47.5): 10 deg + atan(24 / 100) below the horizon; z-depth =
    # range x cos(the angle off the axis)
    off = np.arctan(24.0 / 100.0)
    assert np.isclose(ground[47, 31], 10.0 / np.sin(np.radians(10.0) + off) * np.cos(off), rtol=1e-5)
    # the top row (v = 0.5) looks atan(23 / 100) - 10 deg = 2.95 deg above the horizon: no ground
    assert up[0, 31] > 0 and ch[1, 0, 31] == 1.0
    assert np.isclose(up[0, 31], np.sin(np.arctan(23.0 / 100.0) + pitch), atol=1e-6)
    # no roll: left and right mirror each other
    assert np.allclose(ch[:, :, :31], ch[:, :, 32:63][:, :, ::-1], atol=1e-6)
