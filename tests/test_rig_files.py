"""Calibration files in and out: camera_info YAML, OpenCV FileStorage, URDF and static TFs,
and ``calibrate --images ... --intrinsics`` keeping the intrinsics fixed."""

from __future__ import annotations

import json
import shlex

import cv2
import numpy as np
import pinocchio as pin
import pytest
import yaml

from constrained_servo.cli import main
from constrained_servo.exceptions import InvalidInputError
from constrained_servo.geometry.camera import Camera
from constrained_servo.geometry.stereo import StereoRig
from constrained_servo.robot.setup import load_rig, load_robot
from constrained_servo.setup.calibration import rig_toml
from constrained_servo.setup.calibration_images import calibrate_from_images
from constrained_servo.setup.rig_files import (
    TF_FILE,
    URDF_FILE,
    export_rig,
    read_intrinsics,
)
from constrained_servo.vision.calibration import board_image, board_size_m, parse_board_spec
from constrained_servo.vision.synthetic import homography, render_textures

LENS = np.array([-0.21, 0.07, 4e-4, -3e-4, 0.012])


@pytest.fixture(scope="module")
def rig():
    """The Panda's rig, the left camera given a lens (exercises every coefficient)."""
    r = load_robot("panda").rig
    left = Camera(r.left.K, r.left.world_T_camera, r.left.width, r.left.height, LENS)
    return StereoRig(left, r.right)


# -- out and back in -----------------------------------------------------------------------
def test_camera_info_round_trip(rig, tmp_path):
    files = export_rig(rig, tmp_path / "out", "panda_link0")
    for name in ("left", "right"):
        cam = getattr(rig, name)
        path = files.camera_info[name]
        assert path.name == f"{name}.yaml"
        intr = read_intrinsics(path)
        assert intr.format == "camera_info" and intr.name == f"{name}_camera"
        np.testing.assert_array_equal(intr.K, cam.K)  # full precision, bit for bit
        np.testing.assert_array_equal(intr.distortion, cam.distortion)
        assert (intr.width, intr.height) == (cam.width, cam.height)
        doc = yaml.safe_load(path.read_text())  # plain YAML, the camera_calibration fields
        assert list(doc) == [
            "image_width",
            "image_height",
            "camera_name",
            "camera_matrix",
            "distortion_model",
            "distortion_coefficients",
            "rectification_matrix",
            "projection_matrix",
        ]
        assert doc["distortion_model"] == "plumb_bob"
        P = np.reshape(doc["projection_matrix"]["data"], (3, 4))
        np.testing.assert_array_equal(P[:, :3], cam.K)
        np.testing.assert_array_equal(P[:, 3], 0.0)
        np.testing.assert_array_equal(
            np.reshape(doc["rectification_matrix"]["data"], (3, 3)), np.eye(3)
        )
    np.testing.assert_array_equal(read_intrinsics(files.camera_info["left"]).distortion, LENS)


@pytest.mark.parametrize("ext", [".yaml", ".xml", ".json"])
@pytest.mark.parametrize(
    "keys, d_shape",
    [
        (("camera_matrix", "distortion_coefficients", "image_width", "image_height"), (5, 1)),
        (("K", "D", "width", "height"), (1, 5)),
        (("cameraMatrix", "distCoeffs", None, None), (1, 8)),
        (("camera_matrix", "dist_coeffs", "image_size", None), (4, 1)),
    ],
)
def test_filestorage_written_by_opencv(rig, tmp_path, ext, keys, d_shape):
    cam = rig.left
    n = d_shape[0] * d_shape[1]
    D = np.zeros(n)
    D[: min(n, 5)] = LENS[: min(n, 5)]
    path = tmp_path / f"cam{ext}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write(keys[0], cam.K)
    fs.write(keys[1], D.reshape(d_shape))
    if keys[2] == "image_size":
        fs.write("image_size", np.array([[cam.width, cam.height]], np.int32))
    elif keys[2] is not None:
        fs.write(keys[2], cam.width)
        fs.write(keys[3], cam.height)
    fs.write("avg_reprojection_error", 0.21)  # other keys are ignored
    fs.release()
    intr = read_intrinsics(path)
    assert intr.format == "FileStorage"
    np.testing.assert_array_equal(intr.K, cam.K)
    expect = np.zeros(5)
    expect[: min(n, 5)] = LENS[: min(n, 5)]
    np.testing.assert_array_equal(intr.distortion, expect)
    if keys[2] is None:
        assert intr.width is None and intr.height is None
        intr.check_size((12, 34))  # no size in the file: nothing to check
    else:
        assert (intr.width, intr.height) == (cam.width, cam.height)
        with pytest.raises(InvalidInputError, match=rf"{path.name}: intrinsics for 640x480"):
            intr.check_size((1280, 720))


def test_urdf_and_static_transforms(rig, tmp_path):
    files = export_rig(rig, tmp_path, "panda_link0")
    assert files.urdf.name == URDF_FILE and files.static_transforms.name == TF_FILE
    model = pin.buildModelFromXML(files.urdf.read_text())
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    base = data.oMf[model.getFrameId("panda_link0")]
    lines = [ln for ln in files.static_transforms.read_text().splitlines() if ln.startswith("ros2")]
    assert len(lines) == 2
    for name, line in zip(("left", "right"), lines):
        T = getattr(rig, name).world_T_camera
        frame = f"{name}_camera_optical_frame"
        M = base.inverse() * data.oMf[model.getFrameId(frame)]
        np.testing.assert_allclose(M.homogeneous, T, atol=1e-12)
        words = shlex.split(line)
        assert words[:4] == ["ros2", "run", "tf2_ros", "static_transform_publisher"]
        args = dict(zip(words[4::2], words[5::2]))
        assert args["--frame-id"] == "panda_link0" and args["--child-frame-id"] == frame
        xyz = [float(args[k]) for k in ("--x", "--y", "--z")]
        q = pin.Quaternion(*(float(args[k]) for k in ("--qw", "--qx", "--qy", "--qz")))
        np.testing.assert_allclose(xyz, T[:3, 3], atol=1e-15)
        np.testing.assert_allclose(q.toRotationMatrix(), T[:3, :3], atol=1e-12)


def test_cli_export_rig(tmp_path, capsys):
    setup = load_robot("panda")
    out = tmp_path / "robot"
    assert main(["export-rig", "panda", "--out", str(out)]) == 0
    assert "'panda_link0'" in capsys.readouterr().out
    assert 'parent link="panda_link0"' in (out / URDF_FILE).read_text()
    np.testing.assert_array_equal(read_intrinsics(out / "right.yaml").K, setup.rig.right.K)
    # A rig file (calibrate's output) has no URDF: base_link unless told.
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(_rig_file_text(setup.rig))
    assert main(["export-rig", str(rig_file), "--out", str(tmp_path / "r")]) == 0
    assert "--frame-id base_link" in (tmp_path / "r" / TF_FILE).read_text()
    argv = ["export-rig", str(rig_file), "--out", str(tmp_path / "w"), "--base-frame", "world"]
    assert main(argv) == 0
    assert "--frame-id world" in (tmp_path / "w" / TF_FILE).read_text()
    loaded = load_rig(rig_file)
    np.testing.assert_array_equal(read_intrinsics(tmp_path / "w" / "left.yaml").K, loaded.left.K)
    assert "warning" not in capsys.readouterr().err
    # A rig in the left camera's frame (calibrated without tool poses): said in one warning.
    pair = StereoRig(
        Camera(setup.rig.left.K, np.eye(4), 640, 480),
        Camera(
            setup.rig.right.K,
            np.linalg.inv(setup.rig.left.world_T_camera) @ setup.rig.right.world_T_camera,
            640,
            480,
        ),
    )
    (tmp_path / "pair.toml").write_text(_rig_file_text(pair))
    assert main(["export-rig", str(tmp_path / "pair.toml"), "--out", str(tmp_path / "p")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "left camera's frame" in err[0]
    assert main(["export-rig", str(tmp_path / "none.toml"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.toml" in err[0] and not (tmp_path / "x").exists()


def _rig_file_text(rig):
    """A rig file as calibrate writes it, from a rig (via a RigCalibration-like object)."""
    from constrained_servo.vision.calibration import (
        CameraCalibration,
        RigCalibration,
        StereoCalibration,
    )

    cams = [CameraCalibration(c.K, 0.1, [], c.distortion) for c in (rig.left, rig.right)]
    st = StereoCalibration(np.eye(4), np.eye(3) / np.sqrt(3), 0.1, 3)
    cal = RigCalibration(
        cams[0],
        cams[1],
        st,
        rig.left.world_T_camera,
        rig.right.world_T_camera,
        np.full((4, 4), np.nan),
        np.nan,
        (rig.left.width, rig.left.height),
    )
    return rig_toml(cal)


# -- bad input -----------------------------------------------------------------------------
def _fs(path, **entries):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        fs.write(k, v)
    fs.release()
    return path


def test_bad_intrinsics_files(rig, tmp_path):
    good = export_rig(rig, tmp_path / "good", "b").camera_info["left"]
    doc = yaml.safe_load(good.read_text())

    def info(name, **change):
        d = {**doc, **change}
        for k in [k for k, v in change.items() if v is None]:
            del d[k]
        p = tmp_path / name
        p.write_text(yaml.safe_dump(d, sort_keys=False))
        return p

    cases = [
        (tmp_path / "missing.yaml", "missing.yaml: no such file"),
        (_fs(tmp_path / "other.xml", M1=np.eye(3), D1=np.zeros(5)), "keys found: M1, D1"),
        (_fs(tmp_path / "nolens.yml", K=rig.left.K), "no distortion coefficients"),
        (info("noK.yaml", camera_matrix=None), "camera_info field camera_matrix is missing"),
        (info("fish.yaml", distortion_model="equidistant"), "distortion_model 'equidistant'"),
        (
            info("bad_rows.yaml", camera_matrix={"rows": 3, "cols": 3, "data": [1, 2, 3]}),
            "camera_matrix has 3 numbers",
        ),
        (
            info(
                "rational.yaml",
                distortion_model="rational_polynomial",
                distortion_coefficients={
                    "rows": 1,
                    "cols": 8,
                    "data": [0.1, 0, 0, 0, 0, 0.3, 0, 0],
                },
            ),
            "past (k1, k2, p1, p2, k3) are non-zero",
        ),
        (info("skew.yaml", image_width=-3), "image_width must be a positive whole number"),
    ]
    plain = tmp_path / "plain.yaml"
    plain.write_text("fx: 500\nfy: 500\n")
    cases.append((plain, "found: fx, fy"))
    text = tmp_path / "cam.txt"
    text.write_text("K = 1")
    cases.append((text, "cam.txt: intrinsics must be a camera_info YAML"))
    for path, message in cases:
        with pytest.raises(InvalidInputError, match=None) as e:
            read_intrinsics(path)
        assert message in str(e.value), (path.name, str(e.value))
        assert str(path.name) in str(e.value)


# -- calibrate with the intrinsics kept fixed ----------------------------------------------
SPEC = "charuco:6x4:0.04:0.03:DICT_4X4_50"


def _render_folder(folder, rig, n=9, seed=4):
    """Rendered ChArUco views of the Panda's (pinhole) rig and their tool poses."""
    board = parse_board_spec(SPEC).board()
    bw, bh = board_size_m(board)
    tex = board_image(board, 48)
    h, w = tex.shape
    tex_corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    outline = np.array([[0, 0, 0], [bw, 0, 0], [bw, bh, 0], [0, bh, 0]], float)
    rng = np.random.default_rng(seed)
    tool_T_board = np.eye(4)
    tool_T_board[:3, :3] = pin.exp3(np.array([0.1, -0.05, 0.2]))
    tool_T_board[:3, 3] = [-0.5 * bw + 0.01, -0.5 * bh, 0.03]
    target = np.array([0.5, 0.0, 0.35])
    z = target - 0.5 * (rig.left.center + rig.right.center)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    base = np.column_stack([x, np.cross(z, x), z])
    folder.mkdir()
    poses = []
    for k in range(n):
        wb = np.eye(4)
        wb[:3, :3] = base @ pin.exp3(rng.normal(0.0, 0.3, 3))
        wb[:3, 3] = target + rng.normal(0.0, 0.05, 3) - wb[:3, :3] @ [0.5 * bw, 0.5 * bh, 0.0]
        poses.append((wb @ np.linalg.inv(tool_T_board)).tolist())
        for name in ("left", "right"):
            cam = getattr(rig, name)
            uv = cam.project(outline @ wb[:3, :3].T + wb[:3, 3], check=False).pixels
            img = render_textures(
                [(tex, homography(tex_corners, uv))],
                (cam.width, cam.height),
                background=90,
                blur_sigma=0.5,
                noise_sigma=1.0,
                rng=rng,
            )
            cv2.imwrite(str(folder / f"{name}_{k:03d}.png"), img)
    (folder / "tool_poses.json").write_text(json.dumps(poses))
    return folder


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    pinhole = load_robot("panda").rig
    return _render_folder(tmp_path_factory.mktemp("views") / "v", pinhole), pinhole


def test_calibrate_with_fixed_intrinsics(views, tmp_path, capsys):
    folder, true = views
    # Intrinsics 1.5 % off in focal length: kept as given (not re-estimated).
    off = StereoRig(
        Camera(true.left.K @ np.diag([1.015, 1.015, 1.0]), true.left.world_T_camera, 640, 480),
        true.right,
    )
    files = export_rig(off, tmp_path / "intr", "b").camera_info
    fixed = calibrate_from_images(
        folder, SPEC, folder / "tool_poses.json", intrinsics=(files["left"], files["right"])
    )
    c = fixed.calibration
    np.testing.assert_array_equal(c.left.K, off.left.K)
    np.testing.assert_array_equal(c.right.K, true.right.K)
    np.testing.assert_array_equal(c.left.distortion, np.zeros(5))
    assert fixed.intrinsics == (files["left"], files["right"])
    assert "intrinsics kept fixed" in fixed.table()
    # The true intrinsics: the cameras within a millimetre and 0.05 deg of the truth.
    exact = export_rig(true, tmp_path / "exact", "b").camera_info
    good = calibrate_from_images(
        folder, SPEC, folder / "tool_poses.json", intrinsics=(exact["left"], exact["right"])
    ).calibration
    for T, cam in ((good.world_T_left, true.left), (good.world_T_right, true.right)):
        assert np.linalg.norm(T[:3, 3] - cam.center) < 1e-3
        dR = np.degrees(np.linalg.norm(pin.log3(T[:3, :3].T @ cam.rotation)))
        assert dR < 0.05
    # The focal length 1.5 % long moves the left camera along its axis, and fits worse.
    assert good.hand_eye_rms_px < c.hand_eye_rms_px
    assert np.linalg.norm(c.world_T_left[:3, 3] - true.left.center) > 5e-3
    # Without tool poses: the pair in the left camera's frame.
    pair = calibrate_from_images(folder, SPEC, intrinsics=(exact["left"], exact["right"]))
    rel = np.linalg.inv(true.left.world_T_camera) @ true.right.world_T_camera
    assert np.linalg.norm(pair.calibration.world_T_right[:3, 3] - rel[:3, 3]) < 1e-3
    # The CLI, and the rig it writes reads back with the given intrinsics.
    out = tmp_path / "rig.toml"
    argv = ["calibrate", "--images", str(folder), "--board", SPEC, "--out", str(out)]
    argv += ["--tool-poses", str(folder / "tool_poses.json")]
    assert main([*argv, "--intrinsics", f"{exact['left']},{exact['right']}"]) == 0
    assert "solvePnP, fixed intrinsics" in capsys.readouterr().out
    np.testing.assert_array_equal(load_rig(out).left.K, true.left.K)


def test_calibrate_intrinsics_bad_input(views, tmp_path, capsys):
    folder, true = views
    small = StereoRig(
        Camera(true.left.K, true.left.world_T_camera, 320, 240), true.right
    )  # a camera_info of another size
    files = export_rig(small, tmp_path / "small", "b").camera_info
    fs = _fs(tmp_path / "wrong.xml", M1=np.eye(3))
    out = tmp_path / "rig.toml"
    base = ["calibrate", "--images", str(folder), "--board", SPEC, "--out", str(out)]
    cases = [
        ([f"{files['left']},{files['right']}"], "left.yaml: intrinsics for 320x240"),
        ([f"{files['right']},{tmp_path / 'nope.yaml'}"], "nope.yaml: no such file"),
        ([f"{fs},{files['right']}"], "wrong.xml: no camera matrix"),
        ([str(files["left"])], "--intrinsics: expected two files"),
        ([f"{files['right']},{files['right']}", "--k3"], "--k3"),
    ]
    for extra, message in cases:
        assert main([*base, "--intrinsics", *extra]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (extra, err)
        assert not out.exists()
    assert main(["calibrate", "--out", str(out), "--intrinsics", "a,b"]) == 2
    assert "--intrinsics needs --images" in capsys.readouterr().err
