"""Calibrate the stereo rig from images: the arm shows a ChArUco board to both cameras.

Tool layer: drives the simulated world (:mod:`constrained_servo.world`) through a set of arm
poses, renders both cameras, detects the board and hands corners plus the robot's own tool
poses (forward kinematics of the joint encoders) to :mod:`constrained_servo.vision.calibration`.
Writes the rig as TOML in the robot file's camera schema (``run --rig FILE`` reads it with
:func:`constrained_servo.robot.setup.load_rig`), and, since this is a simulation, compares it with
the true rig the world rendered with.

Lens distortion is estimated (k1, k2, p1, p2; ``fix_distortion`` keeps the pinhole), and the
world renders through the true rig's lens when it has one. The same calibration runs on a
folder of your own images with :func:`calibrate_from_images`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .. import toml_io
from .._checks import in_range, positive_int
from .._types import FloatArray
from ..exceptions import (
    BackendNotInstalledError,
    CalibrationError,
    InvalidInputError,
    RobotConfigError,
)
from ..geometry.stereo import StereoRig
from ..robot.kinematics import KinematicState
from ..robot.schema import ROBOT_SCHEMA
from ..robot.setup import RobotSetup
from ..toml_io import Section
from ..vision.calibration import (
    BoardObservation,
    RigCalibration,
    board_corners_3d,
    board_image,
    board_size_m,
    calibrate_rig,
    detect_board,
    epipolar_rms_px,
    parse_board_spec,
    undistort_observation,
)
from .calibration_images import estimated_fundamental, save_image_folder

#: The board the simulated calibration shows (a ChArUco spec, see ``docs/calibration.md``).
SIMULATED_BOARD_SPEC = "charuco:6x4:0.04:0.03:DICT_4X4_50"


#: Fewest views the driver accepts (calibrateCamera needs several tilted views).
MIN_VIEWS = 6


class CameraErrors(NamedTuple):
    """Calibrated camera against the true one."""

    focal_pct: float
    """Largest relative focal-length error over f_x, f_y [%]."""
    principal_px: float
    """Principal-point error [px]."""
    position_mm: float
    """Camera-centre error [mm]."""
    rotation_deg: float
    """Camera-orientation error (angle of R_true^T R_est) [deg]."""


class CalibrationReport(NamedTuple):
    """A calibration run: the estimate, its residuals and its errors against the truth."""

    calibration: RigCalibration
    F_estimated: FloatArray
    """(3, 3) F from :func:`estimate_fundamental` on every calibration corner pair."""
    views_tried: int
    views_used: int
    views_held_out: int
    epipolar_rms_px: float
    """Held-out views: RMS distance of corners to the stereoCalibrate F's epipolar lines [px]."""
    epipolar_rms_true_px: float
    """The same with the true rig's F (the detector's own contribution) [px]."""
    errors: dict[str, CameraErrors]
    """"left"/"right" -> errors against the true rig."""

    def table(self) -> str:
        """The report as Markdown."""
        c = self.calibration
        lines = [
            f"views: {self.views_used} for calibration, {self.views_held_out} held out "
            f"({self.views_tried} poses tried); {_lens_text(c)}",
            "",
            "| quantity | left | right |",
            "|---|---:|---:|",
            f"| reprojection RMS, calibrateCamera [px] | {c.left.rms_px:.3f} "
            f"| {c.right.rms_px:.3f} |",
            f"| focal length error [%] | {self.errors['left'].focal_pct:.3f} | "
            f"{self.errors['right'].focal_pct:.3f} |",
            f"| principal point error [px] | {self.errors['left'].principal_px:.2f} | "
            f"{self.errors['right'].principal_px:.2f} |",
            f"| camera position error [mm] | {self.errors['left'].position_mm:.2f} | "
            f"{self.errors['right'].position_mm:.2f} |",
            f"| camera rotation error [deg] | {self.errors['left'].rotation_deg:.3f} | "
            f"{self.errors['right'].rotation_deg:.3f} |",
            "",
            f"stereo reprojection RMS (stereoCalibrate): {c.stereo.rms_px:.3f} px; "
            f"hand-eye reprojection RMS (through the tool poses): {c.hand_eye_rms_px:.3f} px",
            f"held-out epipolar RMS: {self.epipolar_rms_px:.3f} px "
            f"(true F: {self.epipolar_rms_true_px:.3f} px)",
        ]
        return "\n".join(lines)


def _numbers(v: ArrayLike, fmt: str) -> str:
    """Numbers for a report line (not a file: the files are written by toml_io)."""
    return "[" + ", ".join(f"{x:{fmt}}" for x in np.asarray(v).ravel()) + "]"


def _lens_text(c: RigCalibration) -> str:
    if not (np.any(c.left.distortion) or np.any(c.right.distortion)):
        return "distortion fixed to zero"
    return (
        "distortion (k1, k2, p1, p2, k3): left "
        + _numbers(c.left.distortion, ".4g")
        + ", right "
        + _numbers(c.right.distortion, ".4g")
    )


def camera_errors(estimated: StereoRig, true: StereoRig) -> dict[str, CameraErrors]:
    """Per camera, the errors of a calibrated rig against the true rig."""
    out = {}
    for name in ("left", "right"):
        e, t = getattr(estimated, name), getattr(true, name)
        focal = 100.0 * float(np.max(np.abs(np.diag(e.K)[:2] / np.diag(t.K)[:2] - 1.0)))
        dR = pin.log3(t.rotation.T @ e.rotation)
        out[name] = CameraErrors(
            focal,
            float(np.linalg.norm(e.K[:2, 2] - t.K[:2, 2])),
            1e3 * float(np.linalg.norm(e.center - t.center)),
            math.degrees(float(np.linalg.norm(dR))),
        )
    return out


def board_plate_pose(setup: RobotSetup, board: Any) -> tuple[pin.SE3, FloatArray]:
    """Where the board sits on the tool: (tool_T_plate, plate_T_board (4, 4)).

    The plate is centred on the control points, its textured face turned towards the
    rig at the start configuration.
    """
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_start)
    world_T_tool = kin.tool_pose()
    centre = np.asarray(setup.points_tool, float).mean(axis=0)
    rig_mid = 0.5 * (setup.rig.left.center + setup.rig.right.center)
    z = world_T_tool.rotation.T @ (rig_mid - world_T_tool.act(centre))
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    tool_T_plate = pin.SE3(np.column_stack([x, np.cross(z, x), z]), centre)
    # Plate frame (world branch): image top-left at (-w/2, +h/2), x right, y up, z out.
    # Board frame (OpenCV): origin at the image's top-left, x right, y down, z into the board.
    w, h = board_size_m(board)
    plate_T_board = np.eye(4)
    plate_T_board[:3, :3] = np.diag([1.0, -1.0, -1.0])
    plate_T_board[:3, 3] = [-0.5 * w, 0.5 * h, 0.0]
    return tool_T_plate, plate_T_board


def _candidate_poses(
    setup: RobotSetup,
    rig: StereoRig,
    tool_T_board: FloatArray,
    board: Any,
    count: int,
    rng: np.random.Generator,
) -> list[FloatArray]:
    # Random joint perturbations around start and goal, kept when the nominal rig would
    # see the whole board, tilted by less than 60 deg, in both cameras.
    kin = KinematicState(setup.model, setup.tool_frame)
    lo, hi = kin.lower, kin.upper  # per velocity index (a continuous joint: ±inf)
    corners = board_corners_3d(board)
    out: list[FloatArray] = []
    for k in range(60 * count):
        if len(out) == count:
            break
        q0 = setup.q_start if k % 2 == 0 else setup.q_goal
        q = setup.configuration(np.clip(setup.angles(q0) + rng.normal(0.0, 0.25, kin.nv), lo, hi))
        kin.update(q)
        wb = kin.tool_pose().homogeneous @ tool_T_board
        pts = corners @ wb[:3, :3].T + wb[:3, 3]
        ok = True
        for cam in (rig.left, rig.right):
            view = pts.mean(axis=0) - cam.center
            facing = wb[:3, 2] @ view / np.linalg.norm(view)  # board z points away from the camera
            if facing < 0.5 or not np.all(cam.visible(pts, margin=20.0)):
                ok = False
                break
        if ok:
            out.append(q)
    return out


def run_calibration(
    setup: RobotSetup,
    views: int = 20,
    seed: int = 0,
    rig: StereoRig | None = None,
    holdout: float = 0.25,
    noise_std: float = 2.0,
    fix_distortion: bool = False,
    k3: bool = False,
    save_images: str | Path | None = None,
) -> CalibrationReport:
    """Calibrate the rig from rendered images of a ChArUco board held by the arm.

    Args:
        setup: The robot setup (its rig is the nominal one used to choose poses).
        views: Number of arm poses to show the board in (calibration + held-out).
        seed: Seed of the pose sampler and the sensor noise.
        rig: The true rig the world renders with (default ``setup.rig``).
        holdout: Fraction of the views kept out of the calibration to measure the
            epipolar error (at least one view).
        noise_std: Sensor noise of the rendered images [grey levels].
        fix_distortion: Keep the lens coefficients at zero (a pinhole); default: estimate
            k1, k2, p1, p2 (and k3 with ``k3``).
        k3: Also estimate k3.
        save_images: Write the calibration views (not the held-out ones) to this folder as
            ``left_NNN.png``/``right_NNN.png`` with ``tool_poses.json`` and ``board.txt``:
            the input of :func:`calibrate_from_images`, which then gives the same rig.

    Raises:
        InvalidInputError: ``views`` too small or ``holdout`` outside (0, 1).
        CalibrationError: too few views with the board detected, or OpenCV fails.
        RenderError: no offscreen OpenGL (from the world).
    """
    if positive_int(views, "views") < MIN_VIEWS + 1:
        raise InvalidInputError(f"views must be at least {MIN_VIEWS + 1}, got {views}")
    in_range(holdout, "holdout", 0.0, 1.0, low_open=True, high_open=True)
    try:
        from ..world import MujocoWorld, Plate, WorldOptions
    except ImportError as e:
        raise BackendNotInstalledError(
            f"the simulated world is unavailable ({e}); install the 'mujoco' package"
        ) from e
    true_rig = setup.rig if rig is None else rig
    rng = np.random.default_rng(seed)
    board = parse_board_spec(SIMULATED_BOARD_SPEC).board()
    tool_T_plate, plate_T_board = board_plate_pose(setup, board)
    tool_T_board = tool_T_plate.homogeneous @ plate_T_board
    plate = Plate(image=board_image(board, 96), size=board_size_m(board), tool_T_plate=tool_T_plate)
    poses = _candidate_poses(setup, setup.rig, tool_T_board, board, int(views), rng)
    kin = KinematicState(setup.model, setup.tool_frame)
    left_obs: list[BoardObservation | None] = []
    right_obs: list[BoardObservation | None] = []
    tool_poses: list[FloatArray] = []
    frames: list[tuple[NDArray[np.uint8], NDArray[np.uint8]]] = []
    world = MujocoWorld(
        setup, rig=true_rig, options=WorldOptions(noise_std=noise_std, seed=seed), plate=plate
    )
    try:
        for q in poses:
            world.reset(q)
            frame = world.render()
            a, b = detect_board(frame.left, board), detect_board(frame.right, board)
            if a is None and b is None:
                continue
            kin.update(world.q)  # the robot's own (encoder) tool pose
            left_obs.append(a)
            right_obs.append(b)
            tool_poses.append(kin.tool_pose().homogeneous.copy())
            if save_images is not None:
                frames.append((frame.left, frame.right))
    finally:
        close = getattr(world, "close", None)
        if close is not None:
            close()
    n = len(tool_poses)
    n_out = max(1, int(round(holdout * n)))
    if n - n_out < MIN_VIEWS:
        raise CalibrationError(
            f"the board was detected in {n} of {len(poses)} views ({views} requested); "
            f"at least {MIN_VIEWS + 1} are needed, ask for more --views"
        )
    size = (true_rig.left.width, true_rig.left.height)
    if save_images is not None:
        save_image_folder(save_images, frames[:-n_out], tool_poses[:-n_out], SIMULATED_BOARD_SPEC)
    cal = calibrate_rig(
        left_obs[:-n_out],
        right_obs[:-n_out],
        tool_poses[:-n_out],
        size,
        fix_distortion=fix_distortion,
        k3=k3,
    )
    F_est = estimated_fundamental(cal, left_obs[:-n_out], right_obs[:-n_out])
    from ..geometry.epipolar import fundamental_matrix

    held_l, held_r = left_obs[-n_out:], right_obs[-n_out:]
    est_l = [undistort_observation(v, cal.left.K, cal.left.distortion) for v in held_l]
    est_r = [undistort_observation(v, cal.right.K, cal.right.distortion) for v in held_r]
    true_l = [undistort_observation(v, true_rig.left.K, true_rig.left.distortion) for v in held_l]
    true_r = [undistort_observation(v, true_rig.right.K, true_rig.right.distortion) for v in held_r]
    return CalibrationReport(
        calibration=cal,
        F_estimated=F_est,
        views_tried=len(poses),
        views_used=n - n_out,
        views_held_out=n_out,
        epipolar_rms_px=epipolar_rms_px(cal.stereo.F, est_l, est_r),
        epipolar_rms_true_px=epipolar_rms_px(
            fundamental_matrix(true_rig.left, true_rig.right), true_l, true_r
        ),
        errors=camera_errors(cal.rig(), true_rig),
    )


def rig_toml(
    calibration: RigCalibration, F_estimated: FloatArray | None = None, header: str = ""
) -> str:
    """The calibrated rig as TOML: ``[cameras.left]``/``[cameras.right]`` (robot schema,
    explicit pose) and ``[fundamental]`` (F from stereoCalibrate, paper convention); numbers
    in full precision (the shortest repr that reads back the same float)."""
    w, h = calibration.image_size
    sections = []
    for name, cam, T in (
        ("left", calibration.left, calibration.world_T_left),
        ("right", calibration.right, calibration.world_T_right),
    ):
        sections.append(
            Section(
                f"cameras.{name}",
                {
                    "width": w,
                    "height": h,
                    "K": cam.K,
                    "distortion": cam.distortion,
                    "position": T[:3, 3],
                    "rotation": T[:3, :3],
                },
            )
        )
    fundamental: dict[str, Any] = {"F": calibration.stereo.F}
    notes = {}
    if F_estimated is not None:
        fundamental["F_estimated"] = F_estimated
        notes["F_estimated"] = "from the corner correspondences alone (estimate_fundamental)"
    sections.append(
        Section(
            "fundamental",
            fundamental,
            "[u_l v_l 1] F [u_r v_r 1]^T = 0, unit Frobenius norm (stereoCalibrate).",
            notes,
        )
    )
    residuals: dict[str, Any] = {
        "reprojection_rms_px": [calibration.left.rms_px, calibration.right.rms_px],
        "stereo_rms_px": calibration.stereo.rms_px,
    }
    if np.all(np.isfinite(calibration.tool_T_board)):  # no tool poses: no eye-to-hand step
        residuals["hand_eye_rms_px"] = calibration.hand_eye_rms_px
        residuals["tool_T_board"] = calibration.tool_T_board
    sections.append(Section("calibration", residuals))
    lines = header.splitlines() + [
        "Stereo rig calibrated from ChArUco views (constrained-servo calibrate).",
        "Poses in the robot's base frame [m]; rotation columns = camera axes (x right,",
        "y down, z forward) in the world. distortion = OpenCV's [k1, k2, p1, p2, k3];",
        "K, F and the laws are those of the undistorted (pinhole) pixels.",
    ]
    return toml_io.dumps(sections, "\n".join(lines))


def write_rig_toml(
    path: str | Path,
    calibration: RigCalibration,
    F_estimated: FloatArray | None = None,
    header: str = "",
) -> Path:
    """Write :func:`rig_toml` to ``path`` (folders created); returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(rig_toml(calibration, F_estimated, header))
    return p


def read_fundamental(path: str | Path, key: str = "F") -> FloatArray:
    """The ``[fundamental]`` matrix ``key`` ("F" or "F_estimated") of a rig file.

    The file is checked against the robot file's schema (a rig file is one, without the
    robot's required tables), so a malformed matrix is an error naming its line.

    Raises:
        RobotConfigError: a missing file, table or key, or a malformed matrix.
    """
    p = Path(path)
    raw, _ = toml_io.read(p, ROBOT_SCHEMA, error=RobotConfigError, required=False, what="rig file")
    F = raw.get("fundamental", {}).get(key)
    if F is None:
        raise RobotConfigError(f"{p}: no [fundamental] {key} (calibrate writes it)")
    return np.asarray(F, dtype=np.float64)
