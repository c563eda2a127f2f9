r"""Stereo-rig calibration from ChArUco board views: intrinsics, stereo pair, eye-to-hand.

Pure functions of detected board corners and robot tool poses (no simulator): OpenCV's
``calibrateCamera`` per camera, ``stereoCalibrate`` for the pair (whence F, the paper's way
round), ``calibrateRobotWorldHandEye`` for each camera's pose in the robot's base frame
with the board held by the tool, then one joint least-squares refinement of both camera
poses and the board-on-tool pose over every corner's reprojection error.

Lens distortion (OpenCV's model, coefficients (k1, k2, p1, p2, k3)) is estimated by default:
k1, k2, p1, p2 free, k3 fixed to zero unless asked for (``k3=True``: a third radial term is
rarely needed below 90 deg of field and trades off with k1, k2 on few views).
``fix_distortion=True`` keeps all five at zero (``CALIB_ZERO_TANGENT_DIST | CALIB_FIX_K1..K3``),
the ideal pinhole of the simulated cameras. The stereo pair and the fundamental matrix are
those of the *undistorted* (pinhole) pixels the laws work on.

Frames: ``world`` is the robot's base frame; the board frame is OpenCV's (origin at the
board's top-left corner, x along the columns, y along the rows, z into the board).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from .._checks import as_array
from .._types import FloatArray
from ..exceptions import CalibrationError, InvalidInputError
from ..geometry.camera import Camera, pinhole_pixels
from ..geometry.stereo import StereoRig
from .fundamental import normalise_fundamental
from .tags import FAMILIES, as_grey_image, dictionary

#: Zero distortion, kept fixed (the simulated cameras are ideal pinholes).
NO_DISTORTION_FLAGS = (
    cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
)


def distortion_flags(fix_distortion: bool = False, k3: bool = False) -> int:
    """``calibrateCamera`` flags: all five coefficients fixed to zero, or k1, k2, p1, p2 free
    (and k3 with ``k3``)."""
    if fix_distortion:
        return NO_DISTORTION_FLAGS
    return 0 if k3 else cv2.CALIB_FIX_K3


def _free_coefficients(fix_distortion: bool, k3: bool) -> int:
    """How many leading coefficients of (k1, k2, p1, p2, k3) are estimated."""
    return 0 if fix_distortion else (5 if k3 else 4)


#: Fewest board corners for a view to count (OpenCV's planar initialisation needs >= 4;
#: more keeps single views from dominating with a poorly constrained pose).
MIN_CORNERS = 8


class BoardObservation(NamedTuple):
    """ChArUco corners detected in one image."""

    ids: NDArray[np.int32]
    """(n,) corner ids (rows of ``board.getChessboardCorners()``)."""
    image_points: FloatArray
    """(n, 2) corner pixels [px]."""
    object_points: FloatArray
    """(n, 3) the same corners in the board frame [m]."""


class CameraCalibration(NamedTuple):
    """Intrinsics of one camera and the board's pose in each view it used."""

    K: FloatArray
    """(3, 3) intrinsics [px]."""
    rms_px: float
    """Reprojection RMS over every corner [px]."""
    camera_T_board: list[FloatArray | None]
    """Per input view, the board pose in the camera (4, 4), None where the view was unused."""
    distortion: FloatArray = np.zeros(5)
    """(5,) lens coefficients (k1, k2, p1, p2, k3) [-], zeros when fixed."""


class StereoCalibration(NamedTuple):
    """The pair's relative pose and epipolar geometry."""

    right_T_left: FloatArray
    """(4, 4) maps left-camera coordinates to right-camera coordinates [m]."""
    F: FloatArray
    """(3, 3) fundamental matrix, paper convention, unit Frobenius norm."""
    rms_px: float
    """Stereo reprojection RMS [px]."""
    views: int
    """Number of views seen by both cameras."""


class RigCalibration(NamedTuple):
    """Everything a calibration run estimates."""

    left: CameraCalibration
    right: CameraCalibration
    stereo: StereoCalibration
    world_T_left: FloatArray
    """(4, 4) left camera pose in the robot base frame [m]."""
    world_T_right: FloatArray
    """(4, 4) right camera pose in the robot base frame [m]."""
    tool_T_board: FloatArray
    """(4, 4) board pose in the tool frame [m]."""
    hand_eye_rms_px: float
    """Reprojection RMS of every corner through the robot's tool poses [px]."""
    image_size: tuple[int, int]
    """(width, height) [px]."""

    def rig(self) -> StereoRig:
        """The calibrated rig as a :class:`StereoRig` in the robot base frame."""
        w, h = self.image_size
        return StereoRig(
            Camera(self.left.K, self.world_T_left, w, h, self.left.distortion),
            Camera(self.right.K, self.world_T_right, w, h, self.right.distortion),
        )


def make_board(
    squares: tuple[int, int] = (7, 5),
    square_m: float = 0.04,
    marker_m: float = 0.03,
    family: str = "4x4_50",
) -> Any:
    """An OpenCV ``aruco.CharucoBoard``.

    Args:
        squares: (columns, rows) of chessboard squares.
        square_m: Side of a square [m].
        marker_m: Side of a marker inside a white square [m].
        family: Marker family (a key of :data:`constrained_servo.vision.tags.FAMILIES`).
    """
    if not 0 < marker_m < square_m:
        raise InvalidInputError(f"need 0 < marker_m < square_m, got {marker_m}, {square_m}")
    if min(squares) < 2:
        raise InvalidInputError(f"a ChArUco board needs at least 2x2 squares, got {squares}")
    return cv2.aruco.CharucoBoard(
        tuple(int(s) for s in squares), square_m, marker_m, dictionary(family)
    )


def board_size_m(board: Any) -> tuple[float, float]:
    """(width, height) of the board's printed area [m]."""
    cols, rows = board.getChessboardSize()
    return cols * board.getSquareLength(), rows * board.getSquareLength()


def board_image(board: Any, pixels_per_square: int = 64) -> NDArray[np.uint8]:
    """The board drawn by ``board.generateImage``, no margin: its corners are the board's."""
    cols, rows = board.getChessboardSize()
    return board.generateImage(
        (cols * pixels_per_square, rows * pixels_per_square), marginSize=0, borderBits=1
    )


def board_corners_3d(board: Any) -> FloatArray:
    """(N, 3) ChArUco corners in the board frame [m], indexed by corner id."""
    return np.asarray(board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def detect_board(image: NDArray[np.uint8], board: Any) -> BoardObservation | None:
    """ChArUco corners in one image (``cv2.aruco.CharucoDetector``), None if too few.

    Returns:
        The observation, or None with fewer than :data:`MIN_CORNERS` corners.
    """
    grey = as_grey_image(image)
    corners, ids, _, _ = _charuco_detector(board).detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    ids = ids.ravel().astype(np.int32)
    return BoardObservation(
        ids, np.asarray(corners, np.float64).reshape(-1, 2), board_corners_3d(board)[ids]
    )


#: Board kinds of :func:`parse_board_spec`.
BOARD_KINDS = ("charuco", "chessboard")
BOARD_SPEC_SYNTAX = (
    "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares, e.g. "
    "charuco:7x5:0.04:0.03:DICT_4X4_50) or chessboard:COLSxROWS:SQUARE_M "
    "(inner corners, e.g. chessboard:9x6:0.025)"
)


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board, from a spec string (:func:`parse_board_spec`).

    Args:
        kind: ``"charuco"`` or ``"chessboard"``.
        size: ChArUco: (columns, rows) of squares; chessboard: (columns, rows) of inner
            corners (OpenCV's ``patternSize``).
        square_m: Side of a square [m].
        marker_m: Side of a ChArUco marker [m] (0 for a chessboard).
        family: ChArUco marker dictionary (a key of
            :data:`constrained_servo.vision.tags.FAMILIES`, e.g. ``"4x4_50"``).
    """

    kind: str
    size: tuple[int, int]
    square_m: float
    marker_m: float = 0.0
    family: str = ""

    def text(self) -> str:
        """The spec string this board parses from."""
        dims = f"{self.size[0]}x{self.size[1]}"
        if self.kind == "chessboard":
            return f"chessboard:{dims}:{self.square_m:g}"
        fam = f"DICT_{self.family.upper()}" if self.family[:1].isdigit() else self.family
        return f"charuco:{dims}:{self.square_m:g}:{self.marker_m:g}:{fam}"

    def board(self) -> Any:
        """The OpenCV ``CharucoBoard`` (ChArUco only)."""
        if self.kind != "charuco":
            raise InvalidInputError(f"a {self.kind} has no ChArUco board object")
        return _cached_board(self)

    def corners_3d(self) -> FloatArray:
        """(N, 3) board corners in the board frame [m], indexed by corner id."""
        if self.kind == "charuco":
            return board_corners_3d(self.board())
        cols, rows = self.size
        g = np.mgrid[0:rows, 0:cols].reshape(2, -1)  # row-major: x along the columns
        return np.column_stack([g[1], g[0], np.zeros(g.shape[1])]) * self.square_m

    def detect(self, image: NDArray[np.uint8]) -> BoardObservation | None:
        """The board's corners in one image, None when not found (or too few corners)."""
        if self.kind == "charuco":
            return detect_board(image, self.board())
        return detect_chessboard(image, self)


_BOARDS: dict[BoardSpec, Any] = {}


def _cached_board(spec: BoardSpec) -> Any:
    if spec not in _BOARDS:
        _BOARDS[spec] = make_board(spec.size, spec.square_m, spec.marker_m, spec.family)
    return _BOARDS[spec]


def _family(name: str, spec: str) -> str:
    key = name[5:] if name.upper().startswith("DICT_") else name
    for fam in FAMILIES:
        if fam.lower() == key.lower() or fam.lower() == "tag" + key.lower().replace(
            "apriltag_", ""
        ):
            return fam
    raise InvalidInputError(
        f"board spec {spec!r}: unknown marker dictionary {name!r}; valid: DICT_4X4_50, "
        f"DICT_5X5_100, ... or {', '.join(list(FAMILIES)[:6])}"
    )


def parse_board_spec(spec: str) -> BoardSpec:
    """Parse a board spec: ``charuco:7x5:0.04:0.03:DICT_4X4_50`` or ``chessboard:9x6:0.025``.

    ChArUco: (columns x rows) of *squares*, square and marker sides [m], marker dictionary
    (``DICT_4X4_50`` or ``4x4_50``, ``DICT_APRILTAG_36h11`` or ``tag36h11``). Chessboard:
    (columns x rows) of *inner corners* and the square side [m].

    Raises:
        InvalidInputError: a spec that does not parse, naming what was expected.
    """
    text = str(spec).strip()
    parts = text.split(":")
    kind = parts[0].lower()
    want = {"charuco": 5, "chessboard": 3}
    if kind not in want or len(parts) != want[kind]:
        raise InvalidInputError(f"board spec {text!r} does not parse; expected {BOARD_SPEC_SYNTAX}")
    dims = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", parts[1])
    if dims is None:
        raise InvalidInputError(
            f"board spec {text!r}: dimensions {parts[1]!r} must be COLSxROWS, e.g. 7x5"
        )
    size = (int(dims.group(1)), int(dims.group(2)))
    try:
        lengths = [float(x) for x in parts[2 : 4 if kind == "charuco" else 3]]
    except ValueError:
        raise InvalidInputError(
            f"board spec {text!r}: lengths must be numbers in metres, e.g. 0.04"
        ) from None
    if not all(np.isfinite(v) and v > 0 for v in lengths):
        raise InvalidInputError(f"board spec {text!r}: lengths must be positive [m]")
    if kind == "chessboard":
        if min(size) < 2:
            raise InvalidInputError(
                f"board spec {text!r}: a chessboard needs at least 2x2 inner corners"
            )
        return BoardSpec("chessboard", size, lengths[0])
    if min(size) < 2:
        raise InvalidInputError(f"board spec {text!r}: a ChArUco board needs at least 2x2 squares")
    if not lengths[1] < lengths[0]:
        raise InvalidInputError(
            f"board spec {text!r}: the marker ({lengths[1]} m) must be smaller "
            f"than the square ({lengths[0]} m)"
        )
    return BoardSpec("charuco", size, lengths[0], lengths[1], _family(parts[4], text))


def detect_chessboard(image: NDArray[np.uint8], spec: BoardSpec) -> BoardObservation | None:
    """A chessboard's inner corners (``cv2.findChessboardCornersSB``), None if not found.

    Corner ids are row-major over OpenCV's ``patternSize`` = ``spec.size``, starting next to
    the board's black corner square. A chessboard has no marker to fix its orientation: with
    odd x even inner corners (9x6) its two far corner squares differ in colour and the order
    is made to start at the black one, so the board frame is the same in every view; with
    even x even or odd x odd inner corners the board looks the same turned by 180 deg and the
    order is OpenCV's (keep such a board's orientation in the images, or use a ChArUco board
    for the eye-to-hand step).
    """
    grey = as_grey_image(image)
    found, corners = cv2.findChessboardCornersSB(grey, spec.size, flags=cv2.CALIB_CB_ACCURACY)
    if not found or corners is None:
        return None
    uv = np.asarray(corners, np.float64).reshape(-1, 2)
    cols, rows = spec.size
    if (cols + rows) % 2 == 1 and len(uv) == cols * rows:
        first = _square_brightness(grey, uv[[0, 1, cols + 1, cols]])
        last = _square_brightness(grey, uv[[-1, -2, -cols - 2, -cols - 1]])
        if first > last:  # OpenCV started at the white end: turn the order by 180 deg
            uv = uv[::-1].copy()
    ids = np.arange(len(uv), dtype=np.int32)
    return BoardObservation(ids, uv, spec.corners_3d()[ids])


def _square_brightness(grey: NDArray[np.uint8], quad: FloatArray) -> float:
    """Mean grey level near the centre of a square given by its four corners [px]."""
    c = quad.mean(axis=0)
    pts = c + 0.25 * (quad - c)  # well inside the square, away from its edges
    h, w = grey.shape
    vals = [
        grey[int(np.clip(round(v), 0, h - 1)), int(np.clip(round(u), 0, w - 1))]
        for u, v in np.vstack([pts, c[None]])
    ]
    return float(np.mean(vals))


_DETECTORS: dict[int, Any] = {}


def _charuco_detector(board: Any) -> Any:
    key = id(board)
    if key not in _DETECTORS:
        _DETECTORS[key] = (board, cv2.aruco.CharucoDetector(board))
    return _DETECTORS[key][1]


def _pose(rvec: ArrayLike, tvec: ArrayLike) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def _inv(T: FloatArray) -> FloatArray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _usable(views: Sequence[BoardObservation | None]) -> list[int]:
    return [i for i, v in enumerate(views) if v is not None and len(v.ids) >= MIN_CORNERS]


def calibrate_camera(
    views: Sequence[BoardObservation | None],
    image_size: tuple[int, int],
    min_views: int = 4,
    fix_distortion: bool = False,
    k3: bool = False,
) -> CameraCalibration:
    """Intrinsics and lens distortion from board views (``cv2.calibrateCamera``).

    Args:
        views: One observation per view (None where the board was not detected).
        image_size: (width, height) [px].
        min_views: Fewest usable views.
        fix_distortion: Keep all five coefficients at zero (an ideal pinhole).
        k3: Also estimate k3 (otherwise fixed to zero; k1, k2, p1, p2 are free).

    Raises:
        CalibrationError: too few usable views, or OpenCV fails.
    """
    used = _usable(views)
    if len(used) < min_views:
        raise CalibrationError(
            f"only {len(used)} views with at least {MIN_CORNERS} board corners; "
            f"at least {min_views} are needed"
        )
    obj = [views[i].object_points.astype(np.float32) for i in used]  # type: ignore[union-attr]
    img = [views[i].image_points.astype(np.float32) for i in used]  # type: ignore[union-attr]
    try:
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera(
            obj,
            img,
            tuple(int(s) for s in image_size),
            None,
            np.zeros(5),
            flags=distortion_flags(fix_distortion, k3),
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12),
        )
    except cv2.error as e:
        raise CalibrationError(f"OpenCV calibrateCamera failed: {e}") from e
    D = np.asarray(D, np.float64).ravel()[:5]
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.all(np.isfinite(D)):
        raise CalibrationError(f"calibrateCamera returned invalid intrinsics\n{K}\n{D}")
    poses: list[FloatArray | None] = [None] * len(views)
    for i, r, t in zip(used, rvecs, tvecs):
        poses[i] = _pose(r, t)
    return CameraCalibration(np.asarray(K, np.float64), float(rms), poses, D.copy())


def _common(a: BoardObservation, b: BoardObservation) -> tuple[FloatArray, FloatArray, FloatArray]:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    return a.object_points[ia], a.image_points[ia], b.image_points[ib]


def calibrate_stereo(
    left_views: Sequence[BoardObservation | None],
    right_views: Sequence[BoardObservation | None],
    image_size: tuple[int, int],
    K_left: ArrayLike,
    K_right: ArrayLike,
    min_views: int = 3,
    distortion_left: ArrayLike | None = None,
    distortion_right: ArrayLike | None = None,
) -> StereoCalibration:
    """The pair's relative pose and F with the intrinsics and lenses fixed
    (``cv2.stereoCalibrate``); F is that of the undistorted (pinhole) pixels.

    Raises:
        CalibrationError: too few views seen by both cameras, or OpenCV fails.
    """
    if len(left_views) != len(right_views):
        raise InvalidInputError(
            f"left and right view lists differ in length: {len(left_views)}, {len(right_views)}"
        )
    obj, il, ir = [], [], []
    for a, b in zip(left_views, right_views):
        if a is None or b is None:
            continue
        o, pa, pb = _common(a, b)
        if len(o) >= MIN_CORNERS:
            obj.append(o.astype(np.float32))
            il.append(pa.astype(np.float32))
            ir.append(pb.astype(np.float32))
    if len(obj) < min_views:
        raise CalibrationError(
            f"only {len(obj)} views show at least {MIN_CORNERS} common corners in both "
            f"cameras; at least {min_views} are needed"
        )
    Kl = as_array(K_left, "K_left", (3, 3))
    Kr = as_array(K_right, "K_right", (3, 3))
    Dl = (
        np.zeros(5)
        if distortion_left is None
        else as_array(distortion_left, "distortion_left", (5,))
    )
    Dr = (
        np.zeros(5)
        if distortion_right is None
        else as_array(distortion_right, "distortion_right", (5,))
    )
    lensless = not (np.any(Dl) or np.any(Dr))
    try:
        rms, _, _, _, _, R, T, _, F_cv = cv2.stereoCalibrate(
            obj,
            il,
            ir,
            Kl,
            Dl,
            Kr,
            Dr,
            tuple(int(s) for s in image_size),
            flags=cv2.CALIB_FIX_INTRINSIC | (NO_DISTORTION_FLAGS if lensless else 0),
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12),
        )
    except cv2.error as e:
        raise CalibrationError(f"OpenCV stereoCalibrate failed: {e}") from e
    right_T_left = np.eye(4)
    right_T_left[:3, :3] = R
    right_T_left[:3, 3] = np.asarray(T).ravel()
    # OpenCV: x_r^T F x_l = 0; the paper's F is the transpose.
    return StereoCalibration(
        right_T_left, normalise_fundamental(np.asarray(F_cv).T), float(rms), len(obj)
    )


def hand_eye(
    camera_T_board: Sequence[FloatArray | None], world_T_tool: Sequence[ArrayLike]
) -> tuple[FloatArray, FloatArray]:
    r"""Eye-to-hand: a fixed camera's pose and the board-on-tool pose, closed form.

    Solves :math:`{}^cT_b^{(i)} = {}^cT_w\,{}^wT_t^{(i)}\,{}^tT_b` with OpenCV's
    ``calibrateRobotWorldHandEye`` (Shah's method), whose robot-world/hand-eye equation
    :math:`{}^cT_w = {}^cT_g\,{}^gT_b\,{}^bT_w` is the same with its "world" read as our
    board, its "gripper" as our robot base and its "base" as our tool.

    Returns:
        (world_T_camera, tool_T_board), (4, 4) each [m].

    Raises:
        CalibrationError: fewer than 3 views, or OpenCV fails.
    """
    pairs = [
        (c, as_array(t, "world_T_tool", (4, 4)))
        for c, t in zip(camera_T_board, world_T_tool)
        if c is not None
    ]
    if len(pairs) < 3:
        raise CalibrationError(f"hand-eye calibration needs at least 3 views, got {len(pairs)}")
    try:
        R_a, t_a, R_b, t_b = cv2.calibrateRobotWorldHandEye(
            [c[:3, :3] for c, _ in pairs],
            [c[:3, 3:4] for c, _ in pairs],
            [w[:3, :3] for _, w in pairs],
            [w[:3, 3:4] for _, w in pairs],
        )
    except cv2.error as e:
        raise CalibrationError(f"OpenCV calibrateRobotWorldHandEye failed: {e}") from e
    board_T_tool = np.eye(4)
    board_T_tool[:3, :3], board_T_tool[:3, 3] = R_a, np.ravel(t_a)
    camera_T_world = np.eye(4)
    camera_T_world[:3, :3], camera_T_world[:3, 3] = R_b, np.ravel(t_b)
    return _inv(camera_T_world), _inv(board_T_tool)


def _rotvec(R: FloatArray) -> FloatArray:
    rotvec = cv2.Rodrigues(np.asarray(R, np.float64))[0]  # float64 in, float64 out
    return cast(FloatArray, rotvec.ravel())


def _params(T: FloatArray) -> FloatArray:
    return np.concatenate([_rotvec(T[:3, :3]), T[:3, 3]])


def _from_params(x: FloatArray) -> FloatArray:
    return _pose(x[:3], x[3:6])


def refine_rig(
    views: Sequence[Sequence[BoardObservation | None]],
    Ks: Sequence[FloatArray],
    world_T_tool: Sequence[ArrayLike],
    world_T_cameras: Sequence[FloatArray],
    tool_T_board: FloatArray,
    refine_intrinsics: bool = True,
    distortions: Sequence[ArrayLike] | None = None,
    refine_distortion: int = 0,
) -> tuple[list[FloatArray], list[FloatArray], FloatArray, float, list[FloatArray]]:
    r"""Jointly refine every camera's pose and the board-on-tool pose by reprojection.

    Minimises the pixel errors of every observed corner, predicted through the robot's
    tool poses: :math:`K\,\pi({}^cT_w\,{}^wT_t^{(i)}\,{}^tT_b\,p)`. The tool poses
    tie all views to one rigid rig, which constrains focal length and depth better than
    each camera's own ``calibrateCamera`` (where they trade off per view).

    Args:
        views: Per camera, one observation per view (None where not detected).
        Ks: Per camera, (3, 3) intrinsics [px].
        world_T_tool: Per view, the tool pose in the robot base frame (4, 4) [m].
        world_T_cameras: Per camera, the initial pose (4, 4) [m].
        tool_T_board: Initial board pose in the tool frame (4, 4) [m].
        refine_intrinsics: Also refine (f_x, f_y, c_x, c_y) of each camera (skew stays 0).
        distortions: Per camera, the initial lens coefficients (5,) [-] (default zeros).
        refine_distortion: Refine this many leading coefficients of (k1, k2, p1, p2, k3)
            of each camera (0: keep them; 4: k1, k2, p1, p2; 5: all), with the intrinsics.

    Returns:
        (world_T_cameras, Ks, tool_T_board, rms_px, distortions).
    """
    W = [as_array(t, "world_T_tool", (4, 4)) for t in world_T_tool]
    n_cam = len(world_T_cameras)
    obs = [(c, i, v) for c in range(n_cam) for i, v in enumerate(views[c]) if v is not None]
    if not obs:
        raise CalibrationError("no board observation to refine the rig with")

    n_k = 4 if refine_intrinsics else 0
    n_d = int(refine_distortion) if refine_intrinsics else 0
    if n_d not in (0, 4, 5):
        raise InvalidInputError(f"refine_distortion must be 0, 4 or 5, got {refine_distortion}")
    D0 = (
        [np.zeros(5) for _ in range(n_cam)]
        if distortions is None
        else [as_array(d, f"distortions[{c}]", (5,)) for c, d in enumerate(distortions)]
    )
    k_start = 6 * n_cam + 6

    def intrinsics(x: FloatArray) -> list[FloatArray]:
        if not refine_intrinsics:
            return [np.asarray(K, np.float64) for K in Ks]
        k = x[k_start : k_start + 4 * n_cam].reshape(n_cam, 4)
        return [np.array([[a[0], 0.0, a[2]], [0.0, a[1], a[3]], [0.0, 0.0, 1.0]]) for a in k]

    def lenses(x: FloatArray) -> list[FloatArray]:
        if not n_d:
            return D0
        d = x[k_start + 4 * n_cam :].reshape(n_cam, n_d)
        return [np.concatenate([d[c], D0[c][n_d:]]) for c in range(n_cam)]

    def residuals(x: FloatArray) -> FloatArray:
        tb = _from_params(x[6 * n_cam : 6 * n_cam + 6])
        cams = [_inv(_from_params(x[6 * c : 6 * c + 6])) for c in range(n_cam)]
        Kx = intrinsics(x)
        Dx = lenses(x)
        out = []
        for c, i, v in obs:
            T = cams[c] @ W[i] @ tb
            p = v.object_points @ T[:3, :3].T + T[:3, 3]
            uv = pinhole_pixels(p, Kx[c], Dx[c] if np.any(Dx[c]) else None)
            out.append((uv - v.image_points).ravel())
        return np.concatenate(out)

    k0 = [np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]) for K in Ks] if n_k else []
    d0 = [D0[c][:n_d] for c in range(n_cam)] if n_d else []
    x0 = np.concatenate([*(_params(T) for T in world_T_cameras), _params(tool_T_board), *k0, *d0])
    try:
        sol = least_squares(residuals, x0, method="lm", xtol=1e-12, ftol=1e-12)
    except (ValueError, np.linalg.LinAlgError) as e:
        raise CalibrationError(f"rig refinement failed: {e}") from e
    if not np.all(np.isfinite(sol.x)):
        raise CalibrationError("rig refinement diverged (non-finite parameters)")
    r = sol.fun.reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r**2, axis=1))))
    cams = [_from_params(sol.x[6 * c : 6 * c + 6]) for c in range(n_cam)]
    return (
        cams,
        intrinsics(sol.x),
        _from_params(sol.x[6 * n_cam : 6 * n_cam + 6]),
        rms,
        [d.copy() for d in lenses(sol.x)],
    )


def calibrate_rig(
    left_views: Sequence[BoardObservation | None],
    right_views: Sequence[BoardObservation | None],
    world_T_tool: Sequence[ArrayLike],
    image_size: tuple[int, int],
    refine_intrinsics: bool = True,
    fix_distortion: bool = False,
    k3: bool = False,
) -> RigCalibration:
    """Full calibration: intrinsics, lenses, stereo pair, both cameras in the robot base frame.

    Args:
        left_views: Per view, the left camera's board observation (None if not detected).
        right_views: The same for the right camera.
        world_T_tool: Per view, the robot's tool pose in its base frame (4, 4) [m]
            (forward kinematics of the joint encoders).
        image_size: (width, height) [px].
        refine_intrinsics: Refine the intrinsics (and the free lens coefficients) in the
            final joint adjustment (the returned ``left.K``/``right.K``, ``.distortion``);
            ``left.rms_px`` stays ``calibrateCamera``'s.
        fix_distortion: Keep every lens coefficient at zero (an ideal pinhole).
        k3: Also estimate k3 (k1, k2, p1, p2 are free unless ``fix_distortion``).

    Raises:
        CalibrationError: too few usable views, or an OpenCV routine fails.
    """
    if not len(left_views) == len(right_views) == len(world_T_tool):
        raise InvalidInputError(
            f"need one left view, right view and tool pose per view, got {len(left_views)}, "
            f"{len(right_views)}, {len(world_T_tool)}"
        )
    left = calibrate_camera(left_views, image_size, fix_distortion=fix_distortion, k3=k3)
    right = calibrate_camera(right_views, image_size, fix_distortion=fix_distortion, k3=k3)
    stereo = calibrate_stereo(
        left_views,
        right_views,
        image_size,
        left.K,
        right.K,
        distortion_left=left.distortion,
        distortion_right=right.distortion,
    )
    world_T_left, tool_T_board = hand_eye(left.camera_T_board, world_T_tool)
    world_T_right, _ = hand_eye(right.camera_T_board, world_T_tool)
    (world_T_left, world_T_right), (K_left, K_right), tool_T_board, rms, (D_l, D_r) = refine_rig(
        [left_views, right_views],
        [left.K, right.K],
        world_T_tool,
        [world_T_left, world_T_right],
        tool_T_board,
        refine_intrinsics=refine_intrinsics,
        distortions=[left.distortion, right.distortion],
        refine_distortion=_free_coefficients(fix_distortion, k3),
    )
    return RigCalibration(
        left._replace(K=K_left, distortion=D_l),
        right._replace(K=K_right, distortion=D_r),
        stereo,
        world_T_left,
        world_T_right,
        tool_T_board,
        rms,
        (int(image_size[0]), int(image_size[1])),
    )


def undistort_observation(
    view: BoardObservation | None, K: ArrayLike, distortion: ArrayLike
) -> BoardObservation | None:
    """The observation with its corners moved to the pinhole pixels of the same rays
    (``cv2.undistortImagePoints``, P = K); as given when ``distortion`` is all zeros."""
    if view is None or not np.any(np.asarray(distortion)):
        return view
    uv = cv2.undistortImagePoints(
        view.image_points.reshape(-1, 1, 2),
        as_array(K, "K", (3, 3)),
        as_array(distortion, "distortion", (5,)),
    )
    return view._replace(image_points=np.asarray(uv, np.float64).reshape(-1, 2))


def epipolar_rms_px(
    F: ArrayLike,
    left_views: Sequence[BoardObservation | None],
    right_views: Sequence[BoardObservation | None],
) -> float:
    r"""RMS distance [px] of board corners to their epipolar lines, over both images.

    For each corner seen in both images of a view, the distances of :math:`x_l` to the
    line :math:`F \tilde x_r` and of :math:`x_r` to :math:`F^\top \tilde x_l` (paper
    convention); use views not used for calibration to measure F's accuracy. F relates
    pinhole pixels: through a lens, pass :func:`undistort_observation`'s views.

    Raises:
        CalibrationError: no corner is seen in both images of any view.
    """
    F = as_array(F, "F", (3, 3))
    d = []
    for a, b in zip(left_views, right_views):
        if a is None or b is None:
            continue
        _, pl, pr = _common(a, b)
        if not len(pl):
            continue
        hl = np.column_stack([pl, np.ones(len(pl))])
        hr = np.column_stack([pr, np.ones(len(pr))])
        line_l, line_r = hr @ F.T, hl @ F  # F x_r in the left image, F^T x_l in the right
        e = np.einsum("ni,ni->n", hl, line_l)
        d.append(e / np.hypot(line_l[:, 0], line_l[:, 1]))
        d.append(e / np.hypot(line_r[:, 0], line_r[:, 1]))
    if not d:
        raise CalibrationError("no corner is seen in both images of any view")
    return float(np.sqrt(np.mean(np.concatenate(d) ** 2)))
