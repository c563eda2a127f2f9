"""The MuJoCo world: FK against Pinocchio, velocity tracking, camera model, tags, noise, errors."""

from __future__ import annotations

import dataclasses
import shutil

import cv2
import numpy as np
import pinocchio as pin
import pytest
from conftest import no_gl

from constrained_servo import Camera, StereoRig, load_robot
from constrained_servo.exceptions import (
    ConstrainedServoError,
    NonFiniteError,
    RobotDataNotFoundError,
    ShapeError,
)

world_mod = pytest.importorskip("constrained_servo.world")
from constrained_servo.world import MujocoWorld, Plate, StereoFrame, WorldOptions, tag_plate  # noqa: E402
from constrained_servo.world.plate import tag_corners  # noqa: E402

ROBOTS = ["panda", "ur5"]


def _off_centre(cam: Camera, fx_scale: float, dcx: float, dcy: float) -> Camera:
    K = cam.K.copy()
    K[0, 0] *= fx_scale
    K[0, 2] += dcx
    K[1, 2] += dcy
    return Camera(K, cam.world_T_camera, cam.width, cam.height)


def _make_world(setup, **kw):
    try:
        return MujocoWorld(setup, **kw)
    except world_mod._gl.RenderError as e:  # only when no GL at all
        no_gl(e)


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request):
    """A setup and its world whose rig has fx != fy and principal points off the centre."""
    setup = load_robot(request.param)
    rig = StereoRig(
        _off_centre(setup.rig.left, 1.08, 23.3, -17.6),
        _off_centre(setup.rig.right, 0.93, -31.7, 12.2),
    )
    world = _make_world(setup, rig=rig)
    yield setup, world
    world.close()


def _detector(method):
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    p = det.getDetectorParameters()
    p.cornerRefinementMethod = method
    det.setDetectorParameters(p)
    return det


def _detect(img, method):
    corners, ids, _ = _detector(method).detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    return {} if ids is None else {int(i): c[0].astype(float) for c, i in zip(corners, ids.ravel())}


def _corner_errors(setup, world, q, method, shift):
    """Detected minus projected true tag corners (n, 2) [px], over both cameras."""
    world.reset(q)
    frame = world.render()
    T = world.tool_pose()
    truth = tag_corners(setup)
    errs = []
    for img, cam in ((frame.left, world.rig.left), (frame.right, world.rig.right)):
        found = _detect(img, method)
        assert sorted(found) == sorted(setup.tags.ids)
        for tag_id, c in found.items():
            errs.append(
                c - shift - cam.project(truth[tag_id] @ T.rotation.T + T.translation).pixels
            )
    return np.concatenate(errs)


def test_joints_and_forward_kinematics_match_pinocchio(robot):
    setup, world = robot
    m = world.model
    assert [m.joint(j).name for j in range(m.njnt)] == setup.joint_names
    assert world.nq == setup.model.nq and m.nq == setup.model.nq
    data = setup.model.createData()
    fid = setup.model.getFrameId(setup.tool_frame)
    pin.seed(1)
    for q in [setup.q_start, setup.q_goal] + [
        pin.randomConfiguration(setup.model) for _ in range(5)
    ]:
        world.reset(q)
        np.testing.assert_array_equal(world.q, q)
        pin.framesForwardKinematics(setup.model, data, q)
        np.testing.assert_allclose(
            world.tool_pose().homogeneous, data.oMf[fid].homogeneous, atol=1e-9
        )
        pts = setup.points_tool @ data.oMf[fid].rotation.T + data.oMf[fid].translation
        np.testing.assert_allclose(world.points_world(), pts, atol=1e-9)
    assert world.time == 0.0


def test_constant_velocity_is_tracked_dynamically(robot):
    setup, world = robot
    qdot = np.linspace(-0.3, 0.3, world.nv + 1)
    qdot = qdot[qdot != 0][: world.nv]
    world.reset(setup.q_start)
    world.command(qdot)
    world.advance(0.005)
    # A dynamic plant: the velocity lags the command at first (not q += qdot dt).
    assert np.abs(world.qdot - qdot).max() > 0.05 * np.abs(qdot).max()
    world.advance(0.395)
    np.testing.assert_allclose(world.time, 0.4, atol=1e-12)
    np.testing.assert_allclose(world.qdot, qdot, rtol=0.03)
    world.advance(0.6)
    np.testing.assert_allclose(world.q - setup.q_start, qdot * world.time, rtol=0.01, atol=2e-4)
    # poses are those of the current joint positions, not of the last step's start
    data = setup.model.createData()
    pin.framesForwardKinematics(setup.model, data, world.q)
    T = data.oMf[setup.model.getFrameId(setup.tool_frame)]
    np.testing.assert_allclose(world.tool_pose().homogeneous, T.homogeneous, atol=1e-9)
    world.command(np.zeros(world.nv))  # held until the next command: the arm stops
    world.advance(0.5)
    assert np.abs(world.qdot).max() < 1e-3


def test_rendered_tag_corners_land_where_camera_project_puts_them(robot):
    """Intrinsics with fx != fy and an off-centre principal point map exactly to MuJoCo.

    AprilTag refinement reports corners with pixel centres at +0.5 (AprilRobotics/apriltag
    issue #121), OpenCV's convention (and Camera.project's) has them at integers: shift by 0.5.
    Sub-pixel refinement, which uses OpenCV's convention, must show no systematic offset.
    """
    setup, world = robot
    for q in (setup.q_start, setup.q_goal):
        e = _corner_errors(setup, world, q, cv2.aruco.CORNER_REFINE_APRILTAG, 0.5)
        n = np.linalg.norm(e, axis=1)
        assert np.median(n) <= 0.3 and n.max() <= 0.5, (np.median(n), n.max())
        bias = _corner_errors(setup, world, q, cv2.aruco.CORNER_REFINE_SUBPIX, 0.0).mean(axis=0)
        assert np.all(np.abs(bias) < 0.1), bias


def test_all_tags_detected_with_their_ids_at_start_and_goal(robot):
    setup, world = robot
    for q in (setup.q_start, setup.q_goal):
        world.reset(q)
        frame = world.render()
        assert isinstance(frame, StereoFrame)
        for img, cam in ((frame.left, world.rig.left), (frame.right, world.rig.right)):
            assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.uint8
            found = _detect(img, cv2.aruco.CORNER_REFINE_APRILTAG)
            assert sorted(found) == sorted(setup.tags.ids)
            # tag ids[i] is centred on control point i
            centres = cam.project(world.points_world()).pixels
            for i, tag_id in enumerate(setup.tags.ids):
                np.testing.assert_allclose(found[tag_id].mean(axis=0) - 0.5, centres[i], atol=1.0)


def test_tag_plate_geometry():
    setup = load_robot("panda")
    plate = tag_plate(setup)
    corners = tag_corners(setup)
    spec = setup.tags
    for i, tag_id in enumerate(spec.ids):
        c = corners[tag_id]
        np.testing.assert_allclose(c.mean(axis=0), setup.points_tool[i], atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(c[1] - c[0]), spec.size_m, rtol=1e-12)
        np.testing.assert_allclose((c - setup.points_tool[i]) @ spec.normal, 0.0, atol=1e-12)
        np.testing.assert_allclose((c[0] - c[3]) / spec.size_m, spec.up, atol=1e-12)  # top edge up
    # the plate's face is the points' plane, facing the tags' normal
    np.testing.assert_allclose(plate.tool_T_plate.rotation[:, 2], spec.normal, atol=1e-12)
    np.testing.assert_allclose(
        (setup.points_tool - plate.tool_T_plate.translation) @ spec.normal, 0, atol=1e-12
    )
    # Texture convention: a texel's centre maps to the point of the docstring's formula.
    H, W = plate.image.shape
    side_px = round(spec.size_m / plate.size[0] * W)
    for tag_id, c in corners.items():
        local = (c - plate.tool_T_plate.translation) @ plate.tool_T_plate.rotation
        u = (local[0, 0] + plate.size[0] / 2) * W / plate.size[0]
        v = (plate.size[1] / 2 - local[0, 1]) * H / plate.size[1]
        r0, c0 = round(v), round(u)
        np.testing.assert_allclose([u, v], [c0, r0], atol=1e-9)  # corners on the texel grid
        from constrained_servo.world import tag_image

        np.testing.assert_array_equal(
            plate.image[r0 : r0 + side_px, c0 : c0 + side_px],
            tag_image("tag36h11", tag_id, side_px // 8),
        )


def test_noise_option_has_the_stated_std():
    setup = load_robot("panda")
    clean = _make_world(setup)
    noisy = _make_world(setup, options=WorldOptions(noise_std=4.0, seed=3))
    again = _make_world(setup, options=WorldOptions(noise_std=4.0, seed=3))
    try:
        a, b, c = clean.render(), noisy.render(), again.render()
        d = b.left.astype(float) - a.left.astype(float)
        mid = (a.left > 20).all(axis=2) & (a.left < 235).all(axis=2)  # unclipped pixels
        assert abs(d[mid].std() - 4.0) < 0.2 and abs(d[mid].mean()) < 0.1
        # the same grey-level noise on the three channels
        np.testing.assert_array_equal(d[mid][:, 0], d[mid][:, 1])
        np.testing.assert_array_equal(b.left, c.left)  # seeded
        assert not np.array_equal(b.left, b.right)
    finally:
        clean.close(), noisy.close(), again.close()


def test_motion_blur_averages_the_exposure():
    setup = load_robot("panda")
    qdot = np.full(setup.model.nv, 0.8)
    with _make_world(setup, options=WorldOptions(exposure_s=0.02, blur_samples=5)) as blur:
        assert blur.render().time_s == pytest.approx(-0.01)
        blur.command(qdot)
        blur.advance(0.2)
        q, t = blur.q, blur.time
        frame = blur.render()
        np.testing.assert_array_equal(blur.q, q)  # rendering advances no time
        assert blur.time == t and frame.time_s == pytest.approx(t - 0.01)
    # The same run without blur, rendered at the sub-frames' instants (k + 1/2) / 5 of the
    # exposure [t - 0.02, t], then averaged.
    with _make_world(setup) as sharp:
        sharp.command(qdot)
        subs = []
        for dt in (0.182, 0.004, 0.004, 0.004, 0.004):
            sharp.advance(dt)
            subs.append(sharp.render().left.astype(float))
        sharp.advance(0.002)
        np.testing.assert_allclose(sharp.q, q, atol=1e-12)
        last = sharp.render().left.astype(float)
    mean = np.mean(subs, axis=0)
    assert np.abs(frame.left - mean).max() <= 0.5 + 1e-9
    assert np.abs(frame.left - last).max() > 50  # moving edges are smeared


def test_plate_accepts_any_image_and_checks_inputs():
    rng = np.random.default_rng(0)
    Plate(rng.integers(0, 256, (30, 50, 3), dtype=np.uint8), (0.1, 0.06), pin.SE3.Identity())
    with pytest.raises(ConstrainedServoError):
        Plate(np.zeros((30, 50), np.float32), (0.1, 0.06), pin.SE3.Identity())
    with pytest.raises(ConstrainedServoError):
        Plate(np.zeros((30, 50), np.uint8), (0.0, 0.06), pin.SE3.Identity())


def test_bad_inputs_raise_project_errors(robot):
    setup, world = robot
    with pytest.raises(ShapeError):
        world.reset(np.zeros(world.nq + 1))
    with pytest.raises(ShapeError):
        world.command(np.zeros(world.nv - 1))
    bad = np.zeros(world.nv)
    bad[0] = np.nan
    with pytest.raises(NonFiniteError):
        world.command(bad)
    with pytest.raises(ConstrainedServoError):
        world.advance(-1.0)


def test_urdf_with_a_missing_mesh_names_the_file(tmp_path):
    setup = load_robot("ur5")
    text = setup.urdf_path.read_text()
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(text.replace("collision/wrist3.stl", "collision/nope.stl"))
    broken = dataclasses.replace(setup, urdf_path=urdf)
    with pytest.raises(RobotDataNotFoundError, match="nope.stl"):
        MujocoWorld(broken)
    # a mesh file that exists but MuJoCo cannot read
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "junk.stl").write_text("not an STL file")
    urdf.write_text(
        text.replace(
            "package://example-robot-data/robots/ur_description/meshes/ur5/collision/wrist3.stl",
            str(meshes / "junk.stl"),
        )
    )
    with pytest.raises(ConstrainedServoError, match="junk.stl"):
        MujocoWorld(broken)
    shutil.rmtree(meshes)


def test_light_option_dims_the_images_and_is_checked():
    from constrained_servo.world import WorldOptions

    with pytest.raises(ValueError, match="light"):
        WorldOptions(light=0.0)
    setup = load_robot("panda")
    means = []
    for light in (1.0, 0.25):
        w = _make_world(setup, options=WorldOptions(light=light))
        try:
            w.reset(setup.q_start)
            means.append(w.render().left.mean())
        finally:
            w.close()
    assert means[1] < 0.6 * means[0]
