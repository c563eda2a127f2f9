"""Calibration maths on synthetic board observations (projected with known cameras)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import no_gl

from constrained_servo import Camera, fundamental_matrix, load_robot
from constrained_servo.exceptions import CalibrationError, InvalidInputError
from constrained_servo.vision.calibration import (
    BoardObservation,
    board_corners_3d,
    board_image,
    board_size_m,
    calibrate_camera,
    calibrate_rig,
    calibrate_stereo,
    detect_board,
    epipolar_rms_px,
    hand_eye,
    make_board,
)
from constrained_servo.vision.synthetic import homography, render_textures

BOARD = make_board()
BW, BH = board_size_m(BOARD)
CORNERS = board_corners_3d(BOARD)


def rot_err_deg(A, B):
    return float(np.degrees(np.linalg.norm(pin.log3(A.T @ B))))


@pytest.fixture(scope="module")
def rig():
    return load_robot("panda").rig


@pytest.fixture(scope="module")
def tool_T_board():
    T = np.eye(4)
    T[:3, :3] = pin.exp3(np.array([0.1, -0.05, 0.2]))
    T[:3, 3] = [-0.5 * BW + 0.01, -0.5 * BH, 0.03]
    return T


def tool_poses(rng, rig, tool_T_board, n, target=(0.5, 0.0, 0.35)):
    """Tool poses holding the board, face towards the rig, tilted up to ~40 deg."""
    target = np.asarray(target)
    z = target - 0.5 * (rig.left.center + rig.right.center)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    base = np.column_stack([x, np.cross(z, x), z])  # board z away from the cameras
    out = []
    for _ in range(n):
        world_T_board = np.eye(4)
        world_T_board[:3, :3] = base @ pin.exp3(rng.normal(0.0, 0.35, 3))
        world_T_board[:3, 3] = (
            target + rng.normal(0.0, 0.08, 3) - world_T_board[:3, :3] @ [0.5 * BW, 0.5 * BH, 0.0]
        )
        out.append(world_T_board @ np.linalg.inv(tool_T_board))
    return out


def observe(rng, cam: Camera, world_T_tool, tool_T_board, noise):
    """The corners a camera sees (in the image, board facing it), with pixel noise."""
    wb = world_T_tool @ tool_T_board
    pw = CORNERS @ wb[:3, :3].T + wb[:3, 3]
    pr = cam.project(pw, check=False)
    ok = (pr.depths > 0) & cam.in_image(pr.pixels, 5.0)
    view = pw.mean(axis=0) - cam.center
    if wb[:3, 2] @ view / np.linalg.norm(view) < 0.3 or ok.sum() < 8:
        return None
    return BoardObservation(
        np.flatnonzero(ok).astype(np.int32),
        pr.pixels[ok] + rng.normal(0.0, noise, (ok.sum(), 2)),
        CORNERS[ok],
    )


def dataset(rig, tool_T_board, n=20, noise=0.1, seed=0):
    rng = np.random.default_rng(seed)
    W = tool_poses(rng, rig, tool_T_board, n)
    L = [observe(rng, rig.left, w, tool_T_board, noise) for w in W]
    R = [observe(rng, rig.right, w, tool_T_board, noise) for w in W]
    return W, L, R


def test_noise_free_stereo_and_hand_eye_exact(rig, tool_T_board):
    W, L, R = dataset(rig, tool_T_board, n=8, noise=0.0)
    cl = calibrate_camera(L, (640, 480), fix_distortion=True)
    # OpenCV takes the points as float32: pixels carry ~3e-5 px rounding.
    np.testing.assert_allclose(cl.K, rig.left.K, atol=2e-3)
    assert cl.rms_px < 1e-3
    st = calibrate_stereo(L, R, (640, 480), rig.left.K, rig.right.K)
    true_right_T_left = np.linalg.inv(rig.right.world_T_camera) @ rig.left.world_T_camera
    np.testing.assert_allclose(st.right_T_left, true_right_T_left, atol=1e-5)
    F_true = fundamental_matrix(rig.left, rig.right)
    assert min(np.linalg.norm(st.F - F_true), np.linalg.norm(st.F + F_true)) < 1e-5
    # Eye-to-hand closed form, fed with the exact board poses in the camera.
    exact = [np.linalg.inv(rig.left.world_T_camera) @ w @ tool_T_board for w in W]
    world_T_cam, t_T_b = hand_eye(exact, W)
    np.testing.assert_allclose(world_T_cam, rig.left.world_T_camera, atol=1e-8)
    np.testing.assert_allclose(t_T_b, tool_T_board, atol=1e-8)


def test_calibrate_rig_recovers_truth(rig, tool_T_board):
    noise = 0.1
    W, L, R = dataset(rig, tool_T_board, n=20, noise=noise, seed=1)
    cal = calibrate_rig(L, R, W, (640, 480), fix_distortion=True)  # the pinhole, as simulated
    assert not cal.rig().left.has_distortion and not np.any(cal.right.distortion)
    for est, cam, world_T in (
        (cal.left, rig.left, cal.world_T_left),
        (cal.right, rig.right, cal.world_T_right),
    ):
        assert abs(est.K[0, 0] / cam.K[0, 0] - 1) < 0.005  # focal length within 0.5 %
        assert abs(est.K[1, 1] / cam.K[1, 1] - 1) < 0.005
        assert np.linalg.norm(est.K[:2, 2] - cam.K[:2, 2]) < 1.5  # principal point [px]
        assert np.linalg.norm(world_T[:3, 3] - cam.center) < 5e-3  # position [m]
        assert rot_err_deg(world_T[:3, :3], cam.rotation) < 0.1  # rotation [deg]
        # calibrateCamera's RMS is the 2-D noise, sqrt(2) * sigma (less the fitted DOF).
        assert 0.8 * np.sqrt(2) * noise < est.rms_px < 1.2 * np.sqrt(2) * noise
    assert np.linalg.norm(cal.tool_T_board[:3, 3] - tool_T_board[:3, 3]) < 2e-3
    assert 0.8 * np.sqrt(2) * noise < cal.hand_eye_rms_px < 1.2 * np.sqrt(2) * noise
    F_true = fundamental_matrix(rig.left, rig.right)
    assert min(np.linalg.norm(cal.stereo.F - F_true), np.linalg.norm(cal.stereo.F + F_true)) < 1e-3
    # Held-out views: epipolar distances of the noisy corners are about the noise.
    _, Lh, Rh = dataset(rig, tool_T_board, n=6, noise=noise, seed=2)
    assert epipolar_rms_px(cal.stereo.F, Lh, Rh) < 2 * noise
    assert epipolar_rms_px(F_true, Lh, Rh) < 2 * noise
    rig_est = cal.rig()
    assert rig_est.left.width == 640 and rig_est.right.height == 480


LENSES = ([-0.18, 0.05, 8e-4, -6e-4, 0.0], [0.1, -0.04, -5e-4, 7e-4, 0.0])


def lens_rig(rig):
    from constrained_servo import StereoRig

    return StereoRig(rig.left.with_distortion(LENSES[0]), rig.right.with_distortion(LENSES[1]))


def lens_error_px(est, true, views):
    """Largest pixel difference between two lenses (both on the true K) over the rays of the
    corners a camera saw: where the board was, the lens is measured."""
    import cv2

    uv = np.concatenate([v.image_points for v in views if v is not None])
    und = cv2.undistortPoints(
        uv.reshape(-1, 1, 2),
        true.K,
        true.distortion,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14),
    ).reshape(-1, 2)
    pts = np.column_stack([und, np.ones(len(und))])
    a = Camera(true.K, np.eye(4), true.width, true.height, est.distortion).project(pts).pixels
    b = Camera(true.K, np.eye(4), true.width, true.height, true.distortion).project(pts).pixels
    return float(np.abs(a - b).max())


@pytest.mark.parametrize("k3", [False, True])
def test_calibrate_rig_recovers_lens_distortion(rig, tool_T_board, k3):
    noise = 0.1
    true = lens_rig(rig)
    W, L, R = dataset(true, tool_T_board, n=20, noise=noise, seed=11)
    cal = calibrate_rig(L, R, W, (640, 480), k3=k3)
    est = cal.rig()
    for e, t, c, obs in ((est.left, true.left, cal.left, L), (est.right, true.right, cal.right, R)):
        assert e.has_distortion and (c.distortion[4] != 0.0) == k3
        # k1 is well determined; k2 (and k3) trade off with it at the image corners, which
        # the board rarely covers: compare the lenses' effect where the board was seen.
        assert abs(c.distortion[0] - t.distortion[0]) < 0.03
        assert lens_error_px(e, t, obs) < 0.5
        assert abs(e.K[0, 0] / t.K[0, 0] - 1) < 0.005
        assert np.linalg.norm(e.center - t.center) < 5e-3
        assert rot_err_deg(e.rotation, t.rotation) < 0.15
        assert c.rms_px < 1.2 * np.sqrt(2) * noise
    assert cal.hand_eye_rms_px < 1.2 * np.sqrt(2) * noise
    # F of the undistorted pixels: the true (pinhole) F.
    F_true = fundamental_matrix(true.left, true.right)
    assert min(np.linalg.norm(cal.stereo.F - F_true), np.linalg.norm(cal.stereo.F + F_true)) < 2e-3
    # Fixing the distortion (a pinhole) on these views: larger residuals, a biased focal length.
    pin_cal = calibrate_rig(L, R, W, (640, 480), fix_distortion=True)
    assert pin_cal.hand_eye_rms_px > 1.5 * cal.hand_eye_rms_px
    assert abs(pin_cal.left.K[0, 0] / true.left.K[0, 0] - 1) > 0.005


def test_joint_refinement_beats_per_camera_intrinsics(rig, tool_T_board):
    W, L, R = dataset(rig, tool_T_board, n=20, noise=0.2, seed=3)
    fixed = calibrate_rig(L, R, W, (640, 480), refine_intrinsics=False, fix_distortion=True)
    joint = calibrate_rig(L, R, W, (640, 480), refine_intrinsics=True, fix_distortion=True)

    def err(c):
        return np.linalg.norm(c.world_T_left[:3, 3] - rig.left.center) + np.linalg.norm(
            c.world_T_right[:3, 3] - rig.right.center
        )

    assert err(joint) < err(fixed)
    assert joint.hand_eye_rms_px <= fixed.hand_eye_rms_px


def test_epipolar_rms_separates_right_and_wrong_F(rig, tool_T_board):
    _, L, R = dataset(rig, tool_T_board, n=6, noise=0.0, seed=4)
    F_true = fundamental_matrix(rig.left, rig.right)
    assert epipolar_rms_px(F_true, L, R) < 1e-6
    wrong = Camera(
        rig.right.K,
        pin.SE3(pin.exp3(np.array([0.0, 0.02, 0.0])), np.zeros(3)).homogeneous
        @ rig.right.world_T_camera,
        640,
        480,
    )
    assert epipolar_rms_px(fundamental_matrix(rig.left, wrong), L, R) > 1.0


def test_calibration_errors(rig, tool_T_board):
    W, L, R = dataset(rig, tool_T_board, n=3, noise=0.1, seed=5)
    with pytest.raises(CalibrationError, match="at least 4"):
        calibrate_camera(L, (640, 480))
    with pytest.raises(CalibrationError):
        calibrate_rig([None] * 3, [None] * 3, W, (640, 480))
    with pytest.raises(InvalidInputError):
        calibrate_rig(L, R[:2], W, (640, 480))
    with pytest.raises(CalibrationError, match="at least 3"):
        hand_eye([None, None], W[:2])
    with pytest.raises(CalibrationError):
        epipolar_rms_px(np.eye(3), [None], [None])
    with pytest.raises(InvalidInputError):
        make_board(marker_m=0.05, square_m=0.04)


def test_detect_board_on_synthetic_image(rig, tool_T_board):
    # Render the board image warped onto its projected outline; corners match the truth.
    rng = np.random.default_rng(6)
    img_board = board_image(BOARD, 64)
    h, w = img_board.shape
    tex_corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    outline = np.array([[0, 0, 0], [BW, 0, 0], [BW, BH, 0], [0, BH, 0]], float)
    errors = []
    for world_T_tool in tool_poses(rng, rig, tool_T_board, 3):
        wb = world_T_tool @ tool_T_board
        uv = rig.left.project(outline @ wb[:3, :3].T + wb[:3, 3]).pixels
        image = render_textures(
            [(img_board, homography(tex_corners, uv))],
            (640, 480),
            background=90,
            blur_sigma=0.6,
            noise_sigma=1.5,
            rng=rng,
        )
        obs = detect_board(np.repeat(image[:, :, None], 3, axis=2), BOARD)
        assert obs is not None and len(obs.ids) >= 0.8 * len(CORNERS)
        np.testing.assert_allclose(obs.object_points, CORNERS[obs.ids])
        truth = rig.left.project(obs.object_points @ wb[:3, :3].T + wb[:3, 3]).pixels
        errors.append(np.linalg.norm(obs.image_points - truth, axis=1))
    assert np.median(np.concatenate(errors)) < 0.2
    assert detect_board(np.full((480, 640), 200, np.uint8), BOARD) is None


def test_rig_toml_round_trip(rig, tool_T_board, tmp_path):
    from constrained_servo.robot.setup import load_rig
    from constrained_servo.setup.calibration import read_fundamental, write_rig_toml

    W, L, R = dataset(rig, tool_T_board, n=12, noise=0.1, seed=7)
    cal = calibrate_rig(L, R, W, (640, 480))
    path = write_rig_toml(
        tmp_path / "out" / "rig.toml", cal, F_estimated=-cal.stereo.F, header="test rig"
    )
    loaded = load_rig(path)
    est = cal.rig()
    for a, b in ((loaded.left, est.left), (loaded.right, est.right)):
        np.testing.assert_allclose(a.K, b.K, rtol=1e-15)
        np.testing.assert_allclose(a.world_T_camera, b.world_T_camera, atol=1e-15)
        assert (a.width, a.height) == (640, 480)
    np.testing.assert_allclose(read_fundamental(path), cal.stereo.F, rtol=1e-15)
    np.testing.assert_allclose(read_fundamental(path, "F_estimated"), -cal.stereo.F, rtol=1e-15)


def test_load_rig_pose_schemas(tmp_path, rig):
    from constrained_servo.exceptions import RobotConfigError
    from constrained_servo.robot.setup import load_rig

    T = rig.left.world_T_camera

    def fmt(M):
        return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in M) + "]"

    text = (
        f"[cameras.left]\nfov_deg = 45.0\nworld_T_camera = {fmt(T)}\n"
        "[cameras.right]\nfov_deg = 45.0\neye = [1.20, -0.35, 1.10]\ntarget = [0.5, 0.0, 0.35]\n"
    )
    (tmp_path / "a.toml").write_text(text)
    loaded = load_rig(tmp_path / "a.toml")
    np.testing.assert_allclose(loaded.left.world_T_camera, T, atol=1e-15)
    np.testing.assert_allclose(loaded.right.world_T_camera, rig.right.world_T_camera, atol=1e-12)
    # The robot file itself is a rig file.
    from constrained_servo.robot.setup import robot_file

    np.testing.assert_allclose(load_rig(robot_file("panda")).left.K, rig.left.K)
    bad = {
        "b.toml": "[cameras.left]\nfov_deg = 45.0\nposition = [0, 0, 1]\n"
        "[cameras.right]\nfov_deg = 45.0\nposition = [0, 0, 1]\n",
        "c.toml": "[cameras.left]\nfov_deg = 45.0\n",
        "d.toml": "[cameras.left]\nfov_deg = 45.0\nposition = [0, 0, 1]\n"
        "rotation = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]\n"
        "[cameras.right]\nfov_deg = 45.0\neye = [1, 0, 0]\ntarget = [0, 0, 0]\n",
        "e.toml": "[cameras.left]\nfov_deg = 45.0\n[cameras.right]\nfov_deg = 45.0\n",
        "f.toml": "not = [toml",
    }
    for name, body in bad.items():
        (tmp_path / name).write_text(body)
        with pytest.raises(RobotConfigError):
            load_rig(tmp_path / name)
    with pytest.raises(RobotConfigError, match="does not exist"):
        load_rig(tmp_path / "missing.toml")


@pytest.mark.parametrize(
    "argv",
    [
        ["calibrate", "--views", "3"],
        ["calibrate", "--robot", "no_such_robot"],
    ],
)
def test_cli_calibrate_bad_input(argv, tmp_path, capsys):
    from constrained_servo.cli import main

    assert main([*argv, "--out", str(tmp_path / "rig.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("constrained-servo: error:") and "\n" not in err
    assert not (tmp_path / "rig.toml").exists()


def test_calibrate_end_to_end_in_the_world(tmp_path, capsys):
    """Rendered ChArUco views in the MuJoCo world -> calibrated rig within tolerances."""
    pytest.importorskip("constrained_servo.world")
    from constrained_servo.cli import main
    from constrained_servo.exceptions import RenderError
    from constrained_servo.robot.setup import load_rig
    from constrained_servo.setup.calibration import (
        SIMULATED_BOARD_SPEC,
        read_fundamental,
        run_calibration,
    )
    from constrained_servo.setup.calibration_images import calibrate_from_images

    setup = load_robot("panda")
    try:
        # The simulated cameras are pinholes: with the distortion fixed, today's tolerances.
        report = run_calibration(
            setup, views=10, seed=3, fix_distortion=True, save_images=tmp_path / "views"
        )
    except RenderError as e:  # only when no offscreen GL at all
        no_gl(e)
    # The saved calibration views, calibrated as your own images, give the same rig; a view
    # without the board (a blank pair, index 900) is skipped and listed.
    import json

    import cv2

    views = tmp_path / "views"
    for side in ("left", "right"):
        cv2.imwrite(str(views / f"{side}_900.png"), np.full((480, 640), 90, np.uint8))
    doc = json.loads((views / "tool_poses.json").read_text())
    doc["poses"].append(np.eye(4).tolist())
    (views / "tool_poses.json").write_text(json.dumps(doc))
    own = calibrate_from_images(
        views, SIMULATED_BOARD_SPEC, views / "tool_poses.json", fix_distortion=True
    )
    assert len(own.views) == report.views_used and own.skipped == ["900"] and own.hand_eye
    assert "skipped (board not found): 900" in own.table()
    a, b = report.calibration.rig(), own.calibration.rig()
    for ca, cb in ((a.left, b.left), (a.right, b.right)):
        np.testing.assert_allclose(cb.K, ca.K, rtol=1e-9)
        np.testing.assert_allclose(cb.world_T_camera, ca.world_T_camera, atol=1e-9)
        np.testing.assert_array_equal(cb.distortion, np.zeros(5))
    np.testing.assert_allclose(own.calibration.stereo.F, report.calibration.stereo.F, atol=1e-9)
    # Without tool poses: the rig in the left camera's frame, the pair from stereoCalibrate.
    from constrained_servo.setup.calibration import write_rig_toml

    pair = calibrate_from_images(views, SIMULATED_BOARD_SPEC, fix_distortion=True)
    assert not pair.hand_eye and "left camera's frame" in pair.table()
    loaded = load_rig(write_rig_toml(tmp_path / "pair.toml", pair.calibration, pair.F_estimated))
    np.testing.assert_allclose(loaded.left.world_T_camera, np.eye(4), atol=1e-15)
    true_rel = np.linalg.inv(setup.rig.left.world_T_camera) @ setup.rig.right.world_T_camera
    # calibrateCamera alone on 8 views: K within ~0.5 %, the right camera within a few cm
    # (1.7 cm here); the tool poses' joint refinement is what brings it to a millimetre.
    assert np.linalg.norm(loaded.right.center - true_rel[:3, 3]) < 0.025
    assert "tool_T_board" not in (tmp_path / "pair.toml").read_text()
    assert report.views_used >= 6 and report.views_held_out >= 1
    for name in ("left", "right"):
        e = report.errors[name]
        assert e.focal_pct < 0.5 and e.principal_px < 2.0
        assert e.position_mm < 5.0 and e.rotation_deg < 0.2
        assert getattr(report.calibration, name).rms_px < 0.3
    assert report.epipolar_rms_px < 0.5
    F_true = fundamental_matrix(setup.rig.left, setup.rig.right)
    for F in (report.calibration.stereo.F, report.F_estimated):
        assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 0.01
    out = tmp_path / "rig.toml"
    views = tmp_path / "cli_views"
    assert (
        main(
            [
                "calibrate",
                "--robot",
                "panda",
                "--out",
                str(out),
                "--views",
                "8",
                "--seed",
                "1",
                "--save-images",
                str(views),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "held-out epipolar RMS" in text and "camera position error [mm]" in text
    rig = load_rig(out)
    assert rig.left.has_distortion  # estimated by default (near zero for these pinholes)
    assert np.linalg.norm(rig.left.center - setup.rig.left.center) < 5e-3
    assert read_fundamental(out).shape == (3, 3)
    # The CLI on the saved folder: the same rig file, but for its header line.
    out2 = tmp_path / "rig_images.toml"
    assert (
        main(
            [
                "calibrate",
                "--images",
                str(views),
                "--board",
                (views / "board.txt").read_text(),
                "--tool-poses",
                str(views / "tool_poses.json"),
                "--out",
                str(out2),
            ]
        )
        == 0
    )
    assert "0 skipped" in capsys.readouterr().out

    def strip(p):
        return [ln for ln in p.read_text().splitlines() if not ln.startswith("# ")]

    assert strip(out2) == strip(out)


# -- your own images: the folder, the board spec, the tool poses, bad input ------------------
def _write_views(folder, n, size=(64, 48), value=200):
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        for side in ("left", "right"):
            cv2.imwrite(str(folder / f"{side}_{k:03d}.png"), np.full(size[::-1], value, np.uint8))
    return folder


def _write_poses_json(path, n):
    import json

    path.write_text(json.dumps([np.eye(4).tolist()] * n))
    return path


def test_board_spec_parsing():
    from constrained_servo.vision.calibration import parse_board_spec

    b = parse_board_spec("charuco:7x5:0.04:0.03:DICT_4X4_50")
    assert (b.kind, b.size, b.square_m, b.marker_m, b.family) == (
        "charuco",
        (7, 5),
        0.04,
        0.03,
        "4x4_50",
    )
    assert parse_board_spec(b.text()) == b
    assert len(b.corners_3d()) == 6 * 4
    np.testing.assert_allclose(b.corners_3d(), board_corners_3d(make_board((7, 5), 0.04, 0.03)))
    assert parse_board_spec("charuco:6x4:0.04:0.03:tag36h11").family == "tag36h11"
    c = parse_board_spec("chessboard:9x6:0.025")
    assert (c.kind, c.size, c.square_m) == ("chessboard", (9, 6), 0.025)
    assert c.corners_3d().shape == (54, 3)
    np.testing.assert_allclose(c.corners_3d()[10], [0.025, 0.025, 0.0])  # row 1, column 1
    for bad in (
        "charuco:7x5:0.04",
        "circles:4x11:0.02",
        "chessboard:9by6:0.025",
        "chessboard:9x6:-1",
        "charuco:7x5:0.03:0.04:DICT_4X4_50",
        "charuco:7x5:0.04:0.03:DICT_99X99_1",
        "chessboard:1x6:0.02",
    ):
        with pytest.raises(InvalidInputError, match="board spec"):
            parse_board_spec(bad)


@pytest.mark.parametrize("turn", [0.0, np.pi])
def test_chessboard_detection_on_synthetic_image(rig, turn):
    """Corners match the truth, in the board's own order even when it is seen upside down."""
    import cv2

    from constrained_servo.vision.calibration import parse_board_spec
    from constrained_servo.vision.synthetic import homography, render_textures

    spec = parse_board_spec("chessboard:8x5:0.03")  # 9 x 6 squares: not 180-deg symmetric
    px = 40  # texture pixels per square
    tex = np.full((6 * px, 9 * px), 255, np.uint8)
    for r in range(6):
        for c in range(9):
            if (r + c) % 2 == 0:  # the top-left square is black
                tex[r * px : (r + 1) * px, c * px : (c + 1) * px] = 0
    tex = cv2.copyMakeBorder(tex, px, px, px, px, cv2.BORDER_CONSTANT, value=255)
    cam = rig.left
    world_T_board = np.eye(4)
    world_T_board[:3, :3] = (
        cam.rotation @ pin.exp3(np.array([0.3, -0.2, 0.1])) @ pin.exp3(np.array([0.0, 0.0, turn]))
    )
    sq = spec.square_m
    centre = np.array([3.5 * sq, 2.0 * sq, 0.0])  # of the inner corners, in the board frame
    world_T_board[:3, 3] = cam.center + 0.6 * cam.rotation[:, 2] - world_T_board[:3, :3] @ centre
    outline = np.array(
        [[-2 * sq, -2 * sq, 0], [9 * sq, -2 * sq, 0], [9 * sq, 6 * sq, 0], [-2 * sq, 6 * sq, 0]]
    )
    uv = cam.project(outline @ world_T_board[:3, :3].T + world_T_board[:3, 3]).pixels
    h, w = tex.shape
    src = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    image = render_textures(
        [(tex, homography(src, uv))],
        (640, 480),
        background=128,
        blur_sigma=0.6,
        noise_sigma=1.0,
        rng=np.random.default_rng(0),
    )
    obs = spec.detect(image)
    assert obs is not None and len(obs.ids) == 40
    truth = cam.project(obs.object_points @ world_T_board[:3, :3].T + world_T_board[:3, 3]).pixels
    assert np.median(np.linalg.norm(obs.image_points - truth, axis=1)) < 0.2
    assert spec.detect(np.full((480, 640), 128, np.uint8)) is None


def test_tool_pose_files(tmp_path):
    from constrained_servo.setup.calibration_images import read_tool_poses, write_tool_poses

    T = np.eye(4)
    T[:3, :3] = pin.exp3(np.array([0.1, 0.2, -0.3]))
    T[:3, 3] = [0.4, -0.1, 0.5]
    write_tool_poses(tmp_path / "p.json", [T, np.eye(4)], ["000", "001"])
    got = read_tool_poses(tmp_path / "p.json", 2)
    np.testing.assert_array_equal(got[0], T)  # full precision
    rows = "\n".join(",".join(repr(float(v)) for v in M.ravel()) for M in (T, np.eye(4)))
    header = "m00,m01,m02,m03,m10,m11,m12,m13,m20,m21,m22,m23,m30,m31,m32,m33\n"
    (tmp_path / "p.csv").write_text(header + rows + "\n")
    np.testing.assert_array_equal(read_tool_poses(tmp_path / "p.csv", 2)[0], T)
    (tmp_path / "short.csv").write_text(",".join(["1"] * 15) + "\n")
    (tmp_path / "shape.json").write_text("[[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]]")
    (tmp_path / "rot.json").write_text("[" + str((2 * np.eye(4)).tolist()) + "]")
    for name, pattern in (
        ("short.csv", "16 numbers"),
        ("shape.json", "4x4"),
        ("rot.json", "rotation"),
    ):
        with pytest.raises(InvalidInputError, match=pattern):
            read_tool_poses(tmp_path / name)
    with pytest.raises(InvalidInputError, match="2 tool poses for 3 views"):
        read_tool_poses(tmp_path / "p.json", 3)


def _bad_folders(tmp_path):
    """(name, argv tail, expected fragment of the one-line error)."""
    ok_board = "charuco:6x4:0.04:0.03:DICT_4X4_50"
    cases = []
    d = _write_views(tmp_path / "notimage", 2)
    (d / "left_001.png").write_text("not an image")
    cases.append((d, ok_board, None, "left_001.png is not an image"))
    d = _write_views(tmp_path / "sizes", 2)
    import cv2

    cv2.imwrite(str(d / "right_001.png"), np.zeros((50, 64), np.uint8))
    cases.append((d, ok_board, None, "a pair must have one size"))
    d = _write_views(tmp_path / "counts", 2)
    (d / "right_001.png").unlink()
    cases.append((d, ok_board, None, "2 left and 1 right"))
    d = _write_views(tmp_path / "poses", 3)
    cases.append((d, ok_board, _write_poses_json(tmp_path / "two.json", 2), "2 tool poses for 3"))
    (tmp_path / "bad.csv").write_text("1,2,3\n")
    cases.append((d, ok_board, tmp_path / "bad.csv", "16 numbers"))
    cases.append((d, "charuco:6x4", None, "does not parse"))
    cases.append((d, ok_board, None, "no view shows the board"))
    cases.append((tmp_path / "missing", ok_board, None, "is not a folder"))
    cases.append((tmp_path / "empty_dir", ok_board, None, "no image pairs"))
    (tmp_path / "empty_dir").mkdir()
    return cases


def test_cli_calibrate_images_bad_input(tmp_path, capsys):
    from constrained_servo.cli import main

    for folder, board, poses, fragment in _bad_folders(tmp_path):
        argv = [
            "calibrate",
            "--images",
            str(folder),
            "--board",
            board,
            "--out",
            str(tmp_path / "rig.toml"),
        ]
        if poses is not None:
            argv += ["--tool-poses", str(poses)]
        assert main(argv) == 2, fragment
        err = capsys.readouterr().err.strip()
        assert err.startswith("constrained-servo: error:") and "\n" not in err, err
        assert fragment in err, (fragment, err)
        assert not (tmp_path / "rig.toml").exists()
    # --board and --tool-poses belong to --images.
    assert (
        main(["calibrate", "--board", "chessboard:9x6:0.02", "--out", str(tmp_path / "r.toml")])
        == 2
    )
    assert "--images" in capsys.readouterr().err


def test_distortion_key_in_robot_and_rig_files(tmp_path, capsys, rig):
    from constrained_servo.cli import main
    from constrained_servo.exceptions import RobotConfigError
    from constrained_servo.robot.setup import load_rig, robot_file

    text = robot_file("panda").read_text()
    assert "[cameras.left]" in text
    good = text.replace("[cameras.left]", "[cameras.left]\ndistortion = [-0.2, 0.05, 0.001, 0, 0]")
    (tmp_path / "lens.toml").write_text(good)
    lens = load_robot(tmp_path / "lens.toml").rig
    np.testing.assert_array_equal(lens.left.distortion, [-0.2, 0.05, 0.001, 0, 0])
    assert not lens.right.has_distortion
    np.testing.assert_array_equal(
        load_rig(tmp_path / "lens.toml").left.distortion, lens.left.distortion
    )
    bad = text.replace("[cameras.left]", "[cameras.left]\ndistortion = [-0.2, 0.05, 0.001, 0]")
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(RobotConfigError, match=r"cameras\.left\.distortion: expected 5 .* got 4"):
        load_rig(tmp_path / "bad.toml")
    assert (
        main(
            [
                "calibrate",
                "--robot",
                str(tmp_path / "bad.toml"),
                "--out",
                str(tmp_path / "rig.toml"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "cameras.left.distortion" in err and "\n" not in err


def test_rig_toml_writes_distortion(rig, tool_T_board, tmp_path):
    from constrained_servo.robot.setup import load_rig
    from constrained_servo.setup.calibration import write_rig_toml

    W, L, R = dataset(lens_rig(rig), tool_T_board, n=12, noise=0.1, seed=8)
    cal = calibrate_rig(L, R, W, (640, 480))
    loaded = load_rig(write_rig_toml(tmp_path / "rig.toml", cal))
    np.testing.assert_array_equal(loaded.left.distortion, cal.left.distortion)
    np.testing.assert_array_equal(loaded.right.distortion, cal.right.distortion)
    assert loaded.left.has_distortion
