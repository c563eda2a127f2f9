import cv2
import numpy as np
import pinocchio as pin
import pytest
from jacobian_check import assert_jacobian

from constrained_servo import Camera, CameraError, VisibilityError, look_at


def _camera(rng):
    K = np.array([[600.0, 1.0, 330.0], [0.0, 590.0, 250.0], [0.0, 0.0, 1.0]])
    return Camera(K, look_at([1.0, 0.4, 0.9], [0.0, 0.0, 0.2]), 640, 480)


def test_look_at_optical_frame(rng):
    pose = look_at([1.0, 0.0, 0.0], [0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0])
    R = pose.rotation
    np.testing.assert_allclose(R[:, 2], [-1, 0, 0], atol=1e-12)  # z toward the target
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # y down in the image = -up
    assert np.isclose(np.linalg.det(R), 1.0)


def test_projection_matches_opencv(rng):
    base = _camera(rng)
    K = base.K.copy()
    K[0, 1] = 0.0  # projectPoints ignores skew
    cam = Camera(K, base.world_T_camera, 640, 480)
    pts = rng.normal(scale=0.1, size=(10, 3)) + [0.0, 0.0, 0.2]
    camera_T_world = pin.SE3(cam.world_T_camera).inverse()
    rvec, _ = cv2.Rodrigues(camera_T_world.rotation)
    ref, _ = cv2.projectPoints(pts, rvec, camera_T_world.translation, cam.K, None)
    np.testing.assert_allclose(cam.project(pts).pixels, ref.reshape(-1, 2), atol=1e-9)


def test_point_jacobian_finite_differences(rng):
    cam = _camera(rng)
    p = rng.normal(scale=0.05, size=(3, 3)) + [0.0, 0.0, 0.2]
    o = np.array([0.02, -0.01, 0.25])

    def pixels_after(screw):
        R = pin.exp3(screw[3:])
        return cam.project(o + (p - o) @ R.T + screw[:3]).pixels.reshape(-1)

    assert_jacobian(pixels_after, np.zeros(6), cam.point_jacobian(p, o).reshape(-1, 6))


def test_behind_camera_raises(rng):
    cam = _camera(rng)
    with pytest.raises(VisibilityError, match="behind"):
        cam.project([[2.0, 0.8, 1.8]])


def test_outside_image_detected(rng):
    cam = _camera(rng)
    far_side = cam.center + 1.0 * cam.rotation[:, 2] + 5.0 * cam.rotation[:, 0]
    assert not cam.visible([far_side]).any()
    with pytest.raises(VisibilityError, match="outside"):
        cam.check_visible([far_side])


@pytest.mark.parametrize(
    "K",
    [np.zeros((3, 3)), np.diag([500.0, 0.0, 1.0]), np.array([[500, 0, 1], [0, 500, 1], [1, 0, 1.0]])],
)
def test_bad_intrinsics_raise(K):
    with pytest.raises(CameraError):
        Camera(K, np.eye(4), 640, 480)


def test_bad_pose_and_size_raise():
    K = np.diag([500.0, 500.0, 1.0])
    with pytest.raises(CameraError, match="rotation"):
        Camera(K, np.diag([2.0, 1.0, 1.0, 1.0]), 640, 480)
    with pytest.raises(CameraError, match="size"):
        Camera(K, np.eye(4), 0, 480)
    with pytest.raises(ValueError, match="NaN"):
        Camera(K * np.nan, np.eye(4), 640, 480)
