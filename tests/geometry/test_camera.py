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
    [
        np.zeros((3, 3)),
        np.diag([500.0, 0.0, 1.0]),
        np.array([[500, 0, 1], [0, 500, 1], [1, 0, 1.0]]),
    ],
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


LENS = [-0.21, 0.06, 1.2e-3, -8e-4, 0.01]


def _opencv_project(cam, pts):
    camera_T_world = pin.SE3(cam.world_T_camera).inverse()
    rvec, _ = cv2.Rodrigues(camera_T_world.rotation)
    ref, _ = cv2.projectPoints(pts, rvec, camera_T_world.translation, cam.K, cam.distortion)
    return ref.reshape(-1, 2)


def test_distorted_projection_matches_opencv(rng):
    K = np.array([[600.0, 0.0, 330.0], [0.0, 590.0, 250.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, look_at([1.0, 0.4, 0.9], [0.0, 0.0, 0.2]), 640, 480, LENS)
    assert cam.has_distortion and cam.distortion.tolist() == LENS
    pts = rng.normal(scale=0.25, size=(50, 3)) + [0.0, 0.0, 0.2]
    uv = cam.project(pts).pixels
    np.testing.assert_allclose(uv, _opencv_project(cam, pts), atol=1e-9)
    # The lens moves the pixels (by many px off-centre), the pinhole twin does not have it.
    pinhole = cam.pinhole()
    assert not pinhole.has_distortion and pinhole.pinhole() is pinhole
    shift = np.linalg.norm(uv - pinhole.project(pts).pixels, axis=1)
    assert shift.max() > 5.0
    np.testing.assert_allclose(
        pinhole.project(pts).pixels, _opencv_project(pinhole, pts), atol=1e-9
    )
    # The image Jacobian is the pinhole one: the laws work on undistorted pixels.
    o = np.zeros(3)
    np.testing.assert_array_equal(
        cam.point_jacobian(pts[:3], o), pinhole.point_jacobian(pts[:3], o)
    )


def test_zero_distortion_is_the_pinhole(rng):
    K = np.array([[600.0, 0.0, 330.0], [0.0, 590.0, 250.0], [0.0, 0.0, 1.0]])
    pose = look_at([1.0, 0.4, 0.9], [0.0, 0.0, 0.2])
    a = Camera(K, pose, 640, 480)
    b = Camera(K, pose, 640, 480, [0.0] * 5)
    assert not a.has_distortion and not b.has_distortion
    np.testing.assert_array_equal(a.distortion, np.zeros(5))
    pts = rng.normal(scale=0.1, size=(10, 3))
    np.testing.assert_array_equal(a.project(pts).pixels, b.project(pts).pixels)
    c = Camera.from_fov(50.0, 640, 480, pose, distortion=LENS)
    np.testing.assert_array_equal(c.distortion, LENS)
    np.testing.assert_array_equal(c.with_distortion(None).distortion, np.zeros(5))


@pytest.mark.parametrize(
    "bad", [[0.1, 0.2], [0.0] * 4, [0.0] * 8, [[0.0] * 5], [np.nan] * 5, "abc"]
)
def test_bad_distortion_raises(bad):
    with pytest.raises(CameraError, match="distortion"):
        Camera(np.diag([500.0, 500.0, 1.0]), np.eye(4), 640, 480, bad)


def test_undistortion_recovers_pinhole_features(rng):
    """Distorted tag corners -> stereo_features with the cameras = the pinhole features."""
    from constrained_servo import StereoRig
    from constrained_servo.vision import stereo_features, undistort_pixels

    K = np.array([[610.0, 0.0, 322.0], [0.0, 605.0, 241.0], [0.0, 0.0, 1.0]])
    left = Camera(K, look_at([1.2, 0.35, 1.1], [0.5, 0.0, 0.35]), 640, 480, LENS)
    right = Camera(
        K, look_at([1.2, -0.35, 1.1], [0.5, 0.0, 0.35]), 640, 480, [0.12, -0.03, -5e-4, 6e-4, 0.0]
    )
    # Four 6 cm squares around the target, their corners in both cameras.
    h = 0.03
    square = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    centres = np.array([[0.3, -0.22, 0.3], [0.3, 0.22, 0.3], [0.7, 0.22, 0.4], [0.7, -0.22, 0.4]])
    corners = [square @ pin.exp3(rng.normal(0, 0.2, 3)).T + c for c in centres]
    tags_l = {i: left.project(c).pixels for i, c in enumerate(corners)}
    tags_r = {i: right.project(c).pixels for i, c in enumerate(corners)}
    rig = StereoRig(left, right)
    for cam in (left, right):
        cam.check_visible(np.concatenate(corners))
    ids = [0, 1, 2, 3]
    got = stereo_features(tags_l, tags_r, ids, point="corners", cameras=(left, right))
    truth = rig.features(np.concatenate(corners))  # the rig's features are pinhole
    # cv2.undistortImagePoints' 5 fixed-point iterations: well below detection accuracy.
    np.testing.assert_allclose(got.s, truth, atol=2e-3)
    centre = stereo_features(tags_l, tags_r, ids, cameras=(left, right))
    assert centre.valid.all()
    np.testing.assert_allclose(centre.s, rig.features(centres), atol=2e-3)
    # Without undistortion the features are off by pixels.
    raw = stereo_features(tags_l, tags_r, ids, point="corners")
    assert np.abs(raw.s - truth).max() > 2.0
    # Against OpenCV's own iterative undistortion, run to convergence.
    uv = tags_l[0]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, left.distortion, None, K, criteria=crit)
    np.testing.assert_allclose(undistort_pixels(uv, left), ref.reshape(-1, 2), atol=2e-3)
    # Pinhole cameras: the corners pass unchanged.
    same = stereo_features(
        tags_l, tags_r, ids, point="corners", cameras=(left.pinhole(), right.pinhole())
    )
    np.testing.assert_array_equal(same.s, raw.s)


def test_pinhole_pixels_is_the_projection_of_every_layer(rng):
    from constrained_servo.geometry.camera import pinhole_pixels
    from constrained_servo.geometry.stereo import StereoRig

    cam = _camera(rng)
    pts = rng.normal(scale=0.1, size=(7, 3)) + [0.0, 0.0, 0.2]
    pc = cam.to_camera(pts)
    by_hand = pc[:, :2] / pc[:, 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]
    np.testing.assert_allclose(pinhole_pixels(pc, cam.K), by_hand, rtol=0, atol=1e-12)
    assert np.array_equal(pinhole_pixels(pc, cam.K), cam.project(pts).pixels)
    lens = cam.with_distortion([0.1, -0.05, 0.001, 0.002, 0.01])
    assert np.array_equal(pinhole_pixels(pc, cam.K, lens.distortion), lens.project(pts).pixels)
    other = Camera(cam.K, look_at([1.1, -0.3, 0.8], [0.0, 0.0, 0.2]), 640, 480)
    rig = StereoRig(cam, other)
    stacked = pinhole_pixels(np.stack([pc, other.to_camera(pts)]), np.stack([cam.K, other.K]))
    np.testing.assert_array_equal(
        stacked.transpose(1, 0, 2).reshape(-1), rig.features(pts)
    )  # (2, m, 2) -> the stereo feature order


def test_point_twist_map_moves_points_rigidly(rng):
    from constrained_servo.geometry.camera import point_twist_map

    r = rng.normal(size=(5, 3))
    twist = rng.normal(size=6)
    velocity = point_twist_map(r) @ twist
    np.testing.assert_allclose(velocity, twist[:3] + np.cross(twist[3:], r), atol=1e-15)


def test_joint_image_jacobian_matches_finite_differences(panda, rng):
    from constrained_servo.robot.kinematics import KinematicState

    kin = KinematicState(panda.model, panda.tool_frame)
    q = panda.q_goal + rng.normal(scale=0.05, size=panda.model.nq)
    qdot = rng.normal(scale=0.2, size=panda.model.nv)
    kin.update(q)
    Jq = kin.joint_image_jacobian(panda.rig, panda.points_tool)
    assert Jq.shape == (4 * len(panda.points_tool), panda.model.nv)
    np.testing.assert_allclose(
        kin.image_motion(panda.rig, panda.points_tool, qdot), Jq @ qdot, rtol=1e-12, atol=1e-9
    )
    h = 1e-6
    s = [panda.rig.features(kin.points_world(panda.points_tool))]
    for sign in (1.0, -1.0):
        kin.update(pin.integrate(panda.model, q, sign * h * qdot))
        s.append(panda.rig.features(kin.points_world(panda.points_tool)))
    np.testing.assert_allclose((s[1] - s[2]) / (2 * h), Jq @ qdot, rtol=1e-5, atol=1e-4)
