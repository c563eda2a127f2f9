"""Calibrate a stereo rig from your own images: a folder of left/right pairs of a board.

The folder (see ``docs/calibration.md``)::

    DIR/left_000.png   DIR/right_000.png
    DIR/left_001.png   DIR/right_001.png
    ...

``left_<index>.<ext>`` and ``right_<index>.<ext>`` with the same index make a view (any
digits; ``.png``, ``.jpg``, ``.jpeg``, ``.bmp``, ``.tif``, ``.tiff``); views are taken in
the order of their indices (numerically). Other files in the folder are ignored.

The tool-pose file gives, per view in that order, the robot's tool pose in its base frame
(``world_T_tool``, forward kinematics of the encoders when the pair was taken) as a 4x4
homogeneous matrix [m]: JSON (a list of 4x4 nested lists, or ``{"poses": [...]}``) or CSV
(one row of 16 numbers per view, the matrix row by row; a header row is allowed). With it,
both cameras are placed in the robot's base frame (eye-to-hand); without it, the rig is
given in the left camera's frame.

Every input is checked before any detection: the folder, the pairing and the counts,
that each file is an image and that each pair has one size, the tool-pose file's count and
shape, the board spec.
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from ..exceptions import CalibrationError, InvalidInputError
from ..vision.calibration import (
    MIN_CORNERS,
    BoardObservation,
    BoardSpec,
    CameraCalibration,
    RigCalibration,
    calibrate_camera,
    calibrate_rig,
    calibrate_stereo,
    hand_eye,
    parse_board_spec,
    refine_rig,
    undistort_observation,
)
from ..vision.fundamental import estimate_fundamental
from .rig_files import Intrinsics, read_intrinsics

FloatArray = NDArray[np.float64]

#: Image file extensions a view may use.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: File names in a saved folder besides the images.
TOOL_POSES_FILE = "tool_poses.json"
BOARD_FILE = "board.txt"
_NAME = re.compile(r"^(left|right)_(\d+)(\.[A-Za-z0-9]+)$")


class ImageFolder(NamedTuple):
    """The views of an image folder, checked and loaded."""

    names: list[str]
    """Per view, its index as written in the file names ("000")."""
    left: list[NDArray[np.uint8]]
    """Per view, the left image (grey or BGR, as read by OpenCV)."""
    right: list[NDArray[np.uint8]]
    """Per view, the right image."""
    image_size: tuple[int, int]
    """(width, height) [px], the same for every image."""


class ImageCalibrationReport(NamedTuple):
    """A calibration from an image folder."""

    calibration: RigCalibration
    F_estimated: FloatArray
    """(3, 3) F from the corner correspondences alone (undistorted), paper convention."""
    views: list[str]
    """Indices of the views used (the board found in at least one camera)."""
    skipped: list[str]
    """Indices of the views skipped: the board found in neither camera."""
    one_sided: list[str]
    """Indices of the views where only one camera found the board (used for that camera)."""
    hand_eye: bool
    """True when the rig is in the robot's base frame (tool poses given)."""
    intrinsics: tuple[Path, Path] | None = None
    """The intrinsics files kept fixed (``--intrinsics``), or None when estimated."""

    def table(self) -> str:
        """The report as text."""
        c = self.calibration
        frame = (
            "the robot's base frame (eye-to-hand through the tool poses)"
            if self.hand_eye
            else "the left camera's frame (no tool poses)"
        )
        lines = [
            f"views: {len(self.views)} used, {len(self.skipped)} skipped (board not found)"
            + (f": {', '.join(self.skipped)}" if self.skipped else ""),
        ]
        if self.one_sided:
            lines.append(f"board found in one camera only: {', '.join(self.one_sided)}")
        source = "calibrateCamera"
        if self.intrinsics is not None:
            lines.append(
                f"intrinsics kept fixed, from {self.intrinsics[0]} and {self.intrinsics[1]}"
            )
            source = "solvePnP, fixed intrinsics"
        lines += [
            f"rig in {frame}",
            "",
            "| quantity | left | right |",
            "|---|---:|---:|",
            f"| reprojection RMS, {source} [px] | {c.left.rms_px:.3f} | {c.right.rms_px:.3f} |",
            (
                f"| focal lengths (f_x, f_y) [px] | {c.left.K[0, 0]:.2f}, {c.left.K[1, 1]:.2f} | "
                f"{c.right.K[0, 0]:.2f}, {c.right.K[1, 1]:.2f} |"
            ),
            (
                f"| principal point [px] | {c.left.K[0, 2]:.2f}, {c.left.K[1, 2]:.2f} | "
                f"{c.right.K[0, 2]:.2f}, {c.right.K[1, 2]:.2f} |"
            ),
            "| distortion (k1, k2, p1, p2, k3) | "
            + " | ".join(
                ", ".join(f"{v:.4g}" for v in d) for d in (c.left.distortion, c.right.distortion)
            )
            + " |",
            "",
            f"stereo reprojection RMS (stereoCalibrate): {c.stereo.rms_px:.3f} px",
        ]
        if self.hand_eye:
            lines.append(
                f"hand-eye reprojection RMS (through the tool poses): {c.hand_eye_rms_px:.3f} px"
            )
        return "\n".join(lines)


# -- the folder --------------------------------------------------------------------------
def list_views(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """The (index, left file, right file) of each view, sorted by index.

    Raises:
        InvalidInputError: not a folder, no image pair, unequal counts of left and right
            images, an index used twice, or a left image without its right one (or back).
    """
    d = Path(folder)
    if not d.is_dir():
        raise InvalidInputError(f"--images: {d} is not a folder")
    found: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    for f in sorted(d.iterdir()):
        m = _NAME.match(f.name)
        if m is None or not f.is_file():
            continue
        side, index = m.group(1), m.group(2)
        if index in found[side]:
            raise InvalidInputError(
                f"{d}: two {side} images of view {index}: {found[side][index].name} and {f.name}"
            )
        found[side][index] = f
    n_l, n_r = len(found["left"]), len(found["right"])
    if n_l == 0 and n_r == 0:
        raise InvalidInputError(f"{d}: no image pairs named left_NNN.png / right_NNN.png")
    if n_l != n_r:
        raise InvalidInputError(
            f"{d}: {n_l} left and {n_r} right images; need one right_NNN per left_NNN"
        )
    unmatched = sorted(set(found["left"]) ^ set(found["right"]))
    if unmatched:
        raise InvalidInputError(
            f"{d}: views without both a left and a right image: {', '.join(unmatched)}"
        )
    order = sorted(found["left"], key=lambda i: (int(i), i))
    return [(i, found["left"][i], found["right"][i]) for i in order]


def _read_image(path: Path) -> NDArray[np.uint8]:
    raw = (
        cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if path.suffix.lower() in IMAGE_EXTENSIONS
        else None
    )
    if raw is None:
        raise InvalidInputError(
            f"{path} is not an image (OpenCV cannot read it; expected "
            f"{', '.join(IMAGE_EXTENSIONS)})"
        )
    img = np.asarray(raw)
    if img.dtype == np.uint16:  # 16-bit images: keep the top 8 bits
        img = np.right_shift(img.astype(np.uint16), 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InvalidInputError(f"{path}: only 8- and 16-bit images are supported")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    return img.astype(np.uint8, copy=False)


def read_image_folder(folder: str | Path) -> ImageFolder:
    """Load and check every view of a folder (see the module docstring for the names).

    Raises:
        InvalidInputError: see :func:`list_views`; a file that is not an image; the two
            images of a pair of different sizes, or a view of another size than the first.
    """
    views = list_views(folder)
    left, right = [], []
    size: tuple[int, int] | None = None
    for index, fl, fr in views:
        a, b = _read_image(fl), _read_image(fr)
        sa, sb = (a.shape[1], a.shape[0]), (b.shape[1], b.shape[0])
        if sa != sb:
            raise InvalidInputError(
                f"view {index}: {fl.name} is {sa[0]}x{sa[1]} but {fr.name} is "
                f"{sb[0]}x{sb[1]}; a pair must have one size"
            )
        if size is None:
            size = sa
        elif sa != size:
            raise InvalidInputError(
                f"view {index}: {fl.name} is {sa[0]}x{sa[1]}, the first view "
                f"is {size[0]}x{size[1]}; every image must have one size"
            )
        left.append(a)
        right.append(b)
    if size is None:
        raise InvalidInputError(f"{folder}: no image pairs")
    return ImageFolder([v[0] for v in views], left, right, size)


# -- tool poses ------------------------------------------------------------------------------
def _pose_matrix(value: object, where: str) -> FloatArray:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{where}: expected a 4x4 matrix of numbers") from None
    if T.shape == (16,):
        T = T.reshape(4, 4)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InvalidInputError(
            f"{where}: expected a finite 4x4 matrix (or 16 numbers), got shape {T.shape}"
        )
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InvalidInputError(f"{where}: the rotation block is not a rotation matrix")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise InvalidInputError(f"{where}: the last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def read_tool_poses(path: str | Path, count: int | None = None) -> list[FloatArray]:
    """Per view, the tool pose world_T_tool (4, 4) [m], from JSON or CSV.

    Args:
        path: ``.json`` (a list of 4x4 matrices, or ``{"poses": [...]}``) or ``.csv`` (one
            row of 16 numbers per view, row-major; a non-numeric first row is a header).
        count: The number of views the file must give.

    Raises:
        InvalidInputError: a missing or unreadable file, a wrong count or shape.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidInputError(f"--tool-poses: {p} does not exist")
    suffix = p.suffix.lower()
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InvalidInputError(f"--tool-poses: cannot read {p}: {e}") from e
    if suffix == ".json":
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as e:
            raise InvalidInputError(f"{p}: invalid JSON: {e}") from e
        if isinstance(raw, dict):
            if "poses" not in raw:
                raise InvalidInputError(
                    f'{p}: expected a list of 4x4 matrices or {{"poses": [...]}}'
                )
            raw = raw["poses"]
        if not isinstance(raw, list):
            raise InvalidInputError(f"{p}: expected a list of 4x4 matrices")
        rows = raw
    elif suffix == ".csv":
        lines = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
        rows = []
        for k, r in enumerate(lines):
            try:
                rows.append([float(c) for c in r])
            except ValueError:
                if k == 0:
                    continue  # a header
                raise InvalidInputError(f"{p}: row {k + 1} is not 16 numbers: {r}") from None
        for k, r in enumerate(rows):
            if len(r) != 16:
                raise InvalidInputError(
                    f"{p}: each row must hold 16 numbers (a 4x4 matrix row "
                    f"by row), row {k + 1} has {len(r)}"
                )
    else:
        raise InvalidInputError(f"--tool-poses: {p} must be a .json or .csv file")
    poses = [_pose_matrix(r, f"{p}: pose {k}") for k, r in enumerate(rows)]
    if count is not None and len(poses) != count:
        raise InvalidInputError(
            f"{p}: {len(poses)} tool poses for {count} views; need one per "
            "view, in the order of the view indices"
        )
    return poses


def write_tool_poses(path: str | Path, poses: list[FloatArray], names: list[str]) -> Path:
    """Write tool poses as JSON (``{"poses": [...]}``, full precision); returns the path."""
    p = Path(path)
    doc = {
        "frame": "world_T_tool: the robot's tool pose in its base frame, 4x4 [m], per view",
        "views": list(names),
        "poses": [np.asarray(T, float).tolist() for T in poses],
    }
    p.write_text(json.dumps(doc, indent=1) + "\n")
    return p


def save_image_folder(
    folder: str | Path,
    frames: list[tuple[NDArray[np.uint8], NDArray[np.uint8]]],
    poses: list[FloatArray],
    board_spec: str,
) -> Path:
    """Write views as a calibration folder: ``left_NNN.png``/``right_NNN.png`` (RGB frames,
    lossless), ``tool_poses.json`` and ``board.txt`` (the board spec)."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    names = [f"{k:03d}" for k in range(len(frames))]
    for name, (left, right) in zip(names, frames):
        for side, img in (("left", left), ("right", right)):
            bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
            if not cv2.imwrite(str(d / f"{side}_{name}.png"), bgr):
                raise InvalidInputError(f"cannot write {d / f'{side}_{name}.png'}")
    write_tool_poses(d / TOOL_POSES_FILE, poses, names)
    (d / BOARD_FILE).write_text(board_spec + "\n")
    return d


# -- the calibration -------------------------------------------------------------------------
def calibrate_from_images(
    folder: str | Path,
    board: str | BoardSpec,
    tool_poses: str | Path | None = None,
    fix_distortion: bool = False,
    k3: bool = False,
    intrinsics: tuple[str | Path | Intrinsics, str | Path | Intrinsics] | None = None,
) -> ImageCalibrationReport:
    """Calibrate the rig from a folder of left/right images of a board.

    Args:
        folder: The image folder (``left_NNN.png``/``right_NNN.png``).
        board: The board spec (:func:`~constrained_servo.vision.calibration.parse_board_spec`).
        tool_poses: The tool-pose file (JSON or CSV, one pose per view); None: no eye-to-hand
            step, the rig is in the left camera's frame.
        fix_distortion: Keep the lens coefficients at zero.
        k3: Also estimate k3.
        intrinsics: The (left, right) intrinsics, files (:func:`~.rig_files.read_intrinsics`:
            camera_info YAML or OpenCV FileStorage) or read already: kept fixed, only the
            pair and (with tool poses) the cameras in the base frame are solved for;
            ``fix_distortion`` and ``k3`` do not apply.

    Raises:
        InvalidInputError: bad input (before any detection), an intrinsics file that does
            not read or is for another image size than the folder's.
        CalibrationError: no view shows the board, too few views, or OpenCV fails.
    """
    spec = board if isinstance(board, BoardSpec) else parse_board_spec(board)
    fixed = None
    if intrinsics is not None:
        if len(intrinsics) != 2:
            raise InvalidInputError(
                f"--intrinsics: expected two files (left, right), got {len(intrinsics)}"
            )
        fixed = tuple(i if isinstance(i, Intrinsics) else read_intrinsics(i) for i in intrinsics)
    views = list_views(folder)
    poses = None if tool_poses is None else read_tool_poses(tool_poses, len(views))
    images = read_image_folder(folder)
    if fixed is not None:
        for intr in fixed:
            intr.check_size(images.image_size)
    left: list[BoardObservation | None] = []
    right: list[BoardObservation | None] = []
    used: list[str] = []
    skipped: list[str] = []
    one_sided: list[str] = []
    kept_poses: list[FloatArray] = []
    for k, name in enumerate(images.names):
        a, b = spec.detect(images.left[k]), spec.detect(images.right[k])
        if a is None and b is None:
            skipped.append(name)
            continue
        if a is None or b is None:
            one_sided.append(name)
        used.append(name)
        left.append(a)
        right.append(b)
        if poses is not None:
            kept_poses.append(poses[k])
    if not used:
        raise CalibrationError(
            f"{folder}: no view shows the board {spec.text()} (in "
            f"{len(images.names)} views); check --board"
        )
    size = images.image_size
    if fixed is not None:
        cal = calibrate_rig_fixed_intrinsics(
            left, right, kept_poses if poses is not None else None, size, fixed[0], fixed[1]
        )
    elif poses is not None:
        cal = calibrate_rig(left, right, kept_poses, size, fix_distortion=fix_distortion, k3=k3)
    else:
        cal = _stereo_only(left, right, size, fix_distortion, k3)
    F_est = estimated_fundamental(cal, left, right)
    files = None if fixed is None else (fixed[0].path, fixed[1].path)
    return ImageCalibrationReport(cal, F_est, used, skipped, one_sided, poses is not None, files)


def board_poses(
    views: list[BoardObservation | None], K: FloatArray, distortion: FloatArray
) -> CameraCalibration:
    """The board's pose in each view through known intrinsics (``cv2.solvePnP``).

    Returns:
        A :class:`CameraCalibration` holding ``K`` and ``distortion`` as given, the RMS of
        every corner's reprojection error [px] and the per-view poses (None where unused).

    Raises:
        CalibrationError: fewer than 4 views with enough corners, or OpenCV fails.
    """
    poses: list[FloatArray | None] = [None] * len(views)
    errors = []
    for i, v in enumerate(views):
        if v is None or len(v.ids) < MIN_CORNERS:
            continue
        obj = v.object_points.astype(np.float64)
        img = v.image_points.astype(np.float64)
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, distortion, flags=cv2.SOLVEPNP_ITERATIVE)
            if ok:
                rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, distortion, rvec, tvec)
        except cv2.error as e:
            raise CalibrationError(f"OpenCV solvePnP failed: {e}") from e
        if not ok:
            continue
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = np.ravel(tvec)
        poses[i] = T
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, distortion)
        errors.append(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))
    if sum(p is not None for p in poses) < 4:
        raise CalibrationError(
            f"only {sum(p is not None for p in poses)} views with at least {MIN_CORNERS} board "
            "corners; at least 4 are needed"
        )
    rms = float(np.sqrt(np.mean(np.concatenate(errors))))
    return CameraCalibration(np.asarray(K, np.float64).copy(), rms, poses, distortion.copy())


def calibrate_rig_fixed_intrinsics(
    left_views: list[BoardObservation | None],
    right_views: list[BoardObservation | None],
    world_T_tool: list[FloatArray] | None,
    image_size: tuple[int, int],
    left: Intrinsics,
    right: Intrinsics,
) -> RigCalibration:
    """The rig with both cameras' intrinsics and lenses kept as given.

    The pair from ``cv2.stereoCalibrate`` with ``CALIB_FIX_INTRINSIC``; with tool poses,
    each camera in the base frame by the eye-to-hand closed form on ``solvePnP`` board poses,
    then the joint refinement of the camera poses and the board-on-tool pose only
    (:func:`~constrained_servo.vision.calibration.refine_rig` with the intrinsics fixed).
    Without tool poses the rig is in the left camera's frame.

    Raises:
        CalibrationError: too few usable views, or an OpenCV routine fails.
    """
    for intr in (left, right):
        intr.check_size(image_size)
    cl = board_poses(left_views, left.K, left.distortion)
    cr = board_poses(right_views, right.K, right.distortion)
    st = calibrate_stereo(
        left_views,
        right_views,
        image_size,
        left.K,
        right.K,
        distortion_left=left.distortion,
        distortion_right=right.distortion,
    )
    size = (int(image_size[0]), int(image_size[1]))
    if world_T_tool is None:
        world_T_right = np.asarray(np.linalg.inv(st.right_T_left), np.float64)
        return RigCalibration(
            cl, cr, st, np.eye(4), world_T_right, np.full((4, 4), math.nan), math.nan, size
        )
    world_T_left, tool_T_board = hand_eye(cl.camera_T_board, world_T_tool)
    world_T_right, _ = hand_eye(cr.camera_T_board, world_T_tool)
    (world_T_left, world_T_right), _, tool_T_board, rms, _ = refine_rig(
        [left_views, right_views],
        [left.K, right.K],
        world_T_tool,
        [world_T_left, world_T_right],
        tool_T_board,
        refine_intrinsics=False,
        distortions=[left.distortion, right.distortion],
    )
    return RigCalibration(cl, cr, st, world_T_left, world_T_right, tool_T_board, rms, size)


def _stereo_only(
    left: list[BoardObservation | None],
    right: list[BoardObservation | None],
    size: tuple[int, int],
    fix_distortion: bool,
    k3: bool,
) -> RigCalibration:
    """Intrinsics, lenses and the pair, the left camera at the origin (no tool poses)."""
    cl = calibrate_camera(left, size, fix_distortion=fix_distortion, k3=k3)
    cr = calibrate_camera(right, size, fix_distortion=fix_distortion, k3=k3)
    st = calibrate_stereo(
        left, right, size, cl.K, cr.K, distortion_left=cl.distortion, distortion_right=cr.distortion
    )
    world_T_right = np.asarray(np.linalg.inv(st.right_T_left), np.float64)
    return RigCalibration(
        cl,
        cr,
        st,
        np.eye(4),
        world_T_right,
        np.full((4, 4), math.nan),
        math.nan,
        (int(size[0]), int(size[1])),
    )


def estimated_fundamental(
    cal: RigCalibration, left: list[BoardObservation | None], right: list[BoardObservation | None]
) -> FloatArray:
    """F from the corner correspondences alone, undistorted with the calibrated lenses."""
    pl, pr = [], []
    for a, b in zip(left, right):
        a = undistort_observation(a, cal.left.K, cal.left.distortion)
        b = undistort_observation(b, cal.right.K, cal.right.distortion)
        if a is not None and b is not None:
            _, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
            pl.append(a.image_points[ia])
            pr.append(b.image_points[ib])
    pts = sum(len(p) for p in pl)
    if pts < 8:
        raise CalibrationError(
            f"only {pts} board corners are seen in both cameras; at least 8 are needed for F"
        )
    return estimate_fundamental(np.concatenate(pl), np.concatenate(pr))


__all__ = [
    "BOARD_FILE",
    "IMAGE_EXTENSIONS",
    "TOOL_POSES_FILE",
    "ImageCalibrationReport",
    "ImageFolder",
    "board_poses",
    "calibrate_from_images",
    "calibrate_rig_fixed_intrinsics",
    "estimated_fundamental",
    "list_views",
    "read_image_folder",
    "read_tool_poses",
    "save_image_folder",
    "write_tool_poses",
]
