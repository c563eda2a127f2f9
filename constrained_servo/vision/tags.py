r"""Fiducial tag detection with OpenCV's ``cv2.aruco`` (AprilTag and ArUco families).

Pixel convention: pixel centres sit at integer coordinates, as in OpenCV, so that the
corner returned for a world point lands where :meth:`constrained_servo.geometry.camera.Camera.project`
puts it (:math:`u = K (X/Z, Y/Z, 1)` in the same continuous pixel frame).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..exceptions import BackendNotInstalledError, InvalidInputError, ShapeError, UnknownNameError

FloatArray = NDArray[np.float64]

#: Project name -> OpenCV predefined dictionary constant.
FAMILIES: dict[str, int] = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
    "aruco_original": cv2.aruco.DICT_ARUCO_ORIGINAL,
    "aruco_mip_36h12": cv2.aruco.DICT_ARUCO_MIP_36h12,
    **{
        f"{b}x{b}_{n}": getattr(cv2.aruco, f"DICT_{b}X{b}_{n}")
        for b in (4, 5, 6, 7)
        for n in (50, 100, 250, 1000)
    },
}

#: Project name -> OpenCV corner refinement constant.
REFINEMENTS: dict[str, int] = {
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "none": cv2.aruco.CORNER_REFINE_NONE,
}

#: Refinement used by :func:`detect_tags` unless told otherwise. Chosen by measurement
#: (``studies/bench_vision.py``, synthetic warped tags with blur and noise): AprilTag's
#: edge fit is 2-6 times more accurate than SUBPIX or CONTOUR (median 0.08-0.12 px against
#: 0.2-0.6 px); it runs in a crop around each tag found by the fast contour detector.
DEFAULT_REFINEMENT = "apriltag"

#: Shift [px] added to the corners of each refinement to reach the pixel-centre
#: convention. OpenCV's AprilTag quad fit (ported from the AprilTag library) puts pixel
#: centres at half-integers; measured: corners +0.5 px too far right and down without it.
_CORNER_SHIFT: dict[str, float] = {"apriltag": -0.5}


#: Detection backends: OpenCV's ``cv2.aruco`` (every family, the default), or the AprilTag
#: library itself (``pupil-apriltags``: AprilTag families only; measured on rendered frames
#: about twice as accurate, 0.04-0.07 px median corner error, and 2-3 times faster).
BACKENDS: tuple[str, ...] = ("opencv", "apriltag")
#: Families the AprilTag library knows (project name = the library's name).
APRILTAG_LIBRARY_FAMILIES: tuple[str, ...] = ("tag36h11", "tag25h9", "tag16h5")
#: The AprilTag library's quad detection runs on an image decimated by this factor; its edge
#: refinement then works at full resolution (measured: no accuracy lost for tags >= 30 px).
APRILTAG_DECIMATE = 2.0


def _choice(table: dict[str, int], name: str, what: str) -> int:
    try:
        return table[name]
    except (KeyError, TypeError):
        raise UnknownNameError(
            f"unknown {what} {name!r}; valid choices: {', '.join(table)}"
        ) from None


def dictionary(family: str) -> Any:
    """The OpenCV ``aruco.Dictionary`` of a family name (see :data:`FAMILIES`).

    Raises:
        UnknownNameError: for a family OpenCV does not ship.
    """
    return cv2.aruco.getPredefinedDictionary(_choice(FAMILIES, family, "tag family"))


@lru_cache(maxsize=32)
def _detector(family: str, refinement: str) -> Any:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = _choice(REFINEMENTS, refinement, "corner refinement")
    if refinement == "subpix":
        # Small window: the refinement must stay on the tag's outer corner, not slide
        # onto the first data bit; tolerance well below the accuracy we claim.
        params.cornerRefinementWinSize = 3
        params.relativeCornerRefinmentWinSize = 0.3
        params.cornerRefinementMaxIterations = 50
        params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(dictionary(family), params)


def as_grey_image(image: Any) -> NDArray[np.uint8]:
    """A (H, W) uint8 grey image from (H, W) grey or (H, W, 3) RGB uint8.

    Raises:
        InvalidInputError: for a dtype other than uint8.
        ShapeError: for any other shape, or an empty image.
    """
    if not isinstance(image, np.ndarray):
        raise InvalidInputError(
            f"image must be a numpy uint8 array of shape (H, W) or (H, W, 3), got "
            f"{type(image).__name__}"
        )
    if image.dtype != np.uint8:
        raise InvalidInputError(
            f"image must have dtype uint8 (grey or RGB, 0..255), got {image.dtype}; "
            "convert float images with (255 * image).round().astype(np.uint8)"
        )
    if image.ndim == 3 and image.shape[2] == 3:
        grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    elif image.ndim == 2:
        grey = np.ascontiguousarray(image)
    else:
        raise ShapeError(
            f"image must have shape (H, W) grey or (H, W, 3) RGB, got {image.shape}"
        )
    if grey.shape[0] < 8 or grey.shape[1] < 8:
        raise ShapeError(f"image of shape {image.shape} is too small to hold a tag")
    return grey


def detect_tags(
    image: NDArray[np.uint8], family: str = "tag36h11", refinement: str = DEFAULT_REFINEMENT,
    backend: str = "opencv",
) -> dict[int, FloatArray]:
    """Detect fiducial tags and return their sub-pixel corners.

    Args:
        image: (H, W) uint8 grey or (H, W, 3) uint8 RGB image.
        family: Tag family, a key of :data:`FAMILIES` (``"tag36h11"``, ``"4x4_50"``, ...).
        refinement: Corner refinement, a key of :data:`REFINEMENTS`: ``"apriltag"``
            (most accurate, ~2-3 ms per tag), ``"subpix"`` (fast: ~2 ms per frame, about
            0.25 px median error on sharp images), ``"contour"``, ``"none"`` (OpenCV backend).
        backend: ``"opencv"`` (``cv2.aruco``) or ``"apriltag"`` (the AprilTag library through
            ``pupil-apriltags``, AprilTag families only: faster and more accurate, see
            :data:`BACKENDS`); both return the same corners, in the same order and convention.

    Returns:
        Tag id -> (4, 2) corners [px] in OpenCV's order (clockwise in the image, starting at
        the tag's top-left corner as drawn by ``generateImageMarker``). A tag id seen twice
        keeps its first detection.

    Raises:
        UnknownNameError: for an unknown family or refinement.
        InvalidInputError: for an image of the wrong dtype (``ShapeError`` for a wrong shape).
    """
    if backend not in BACKENDS:
        raise UnknownNameError(f"unknown detection backend {backend!r}; valid choices: "
                               f"{', '.join(BACKENDS)}")
    _choice(REFINEMENTS, refinement, "corner refinement")
    grey = as_grey_image(image)
    if backend == "apriltag":
        return _detect_apriltag_library(grey, family)
    if refinement == "apriltag":
        return _detect_apriltag_roi(grey, family)
    corners, ids, _ = _detector(family, refinement).detectMarkers(grey)
    out: dict[int, FloatArray] = {}
    if ids is None:
        return out
    for c, i in zip(corners, ids.ravel()):
        out.setdefault(int(i), np.asarray(c, dtype=np.float64).reshape(4, 2))
    return out


#: Margin of the crop around a tag for the AprilTag edge fit [fraction of its side, px].
_ROI_MARGIN = (0.25, 3)


def _detect_apriltag_roi(grey: NDArray[np.uint8], family: str) -> dict[int, FloatArray]:
    # AprilTag's quad fit costs ~0.25 us per pixel of the whole image (~80 ms at 640x480
    # here); ArUco's contour detector finds the tags in ~2 ms. So: find them coarsely,
    # then fit AprilTag's edges in a small crop around each tag only.
    corners, ids, _ = _detector(family, "none").detectMarkers(grey)
    out: dict[int, FloatArray] = {}
    if ids is None:
        return out
    fine = _detector(family, "apriltag")
    height, width = grey.shape
    shift = _CORNER_SHIFT["apriltag"]
    for c, i in zip(corners, ids.ravel()):
        tag = int(i)
        if tag in out:
            continue
        c = np.asarray(c, dtype=np.float64).reshape(4, 2)
        side = float(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).max())
        m = int(np.ceil(_ROI_MARGIN[0] * side)) + _ROI_MARGIN[1]
        x0, y0 = max(int(c[:, 0].min()) - m, 0), max(int(c[:, 1].min()) - m, 0)
        x1 = min(int(np.ceil(c[:, 0].max())) + m + 1, width)
        y1 = min(int(np.ceil(c[:, 1].max())) + m + 1, height)
        c2, i2, _ = fine.detectMarkers(np.ascontiguousarray(grey[y0:y1, x0:x1]))
        refined = None
        if i2 is not None:
            for cc, k in zip(c2, i2.ravel()):
                if int(k) == tag:
                    refined = np.asarray(cc, np.float64).reshape(4, 2) + [x0 + shift, y0 + shift]
                    break
        # The edge fit can fail on a crop the coarse pass accepted: keep the coarse corners.
        out[tag] = refined if refined is not None else c
    return out


@lru_cache(maxsize=None)
def _apriltag_detector(family: str) -> Any:
    if family not in APRILTAG_LIBRARY_FAMILIES:
        raise UnknownNameError(
            f"tag family {family!r} is not available with backend 'apriltag'; valid choices: "
            f"{', '.join(APRILTAG_LIBRARY_FAMILIES)} (or backend 'opencv' for every family)"
        )
    try:
        from pupil_apriltags import Detector
    except ImportError as e:
        raise BackendNotInstalledError(
            "detection backend 'apriltag' needs the AprilTag library: "
            "pip install \"constrained-servo[apriltag]\" (pupil-apriltags)"
        ) from e
    return Detector(families=family, nthreads=1, quad_decimate=APRILTAG_DECIMATE, refine_edges=1)


def _detect_apriltag_library(grey: NDArray[np.uint8], family: str) -> dict[int, FloatArray]:
    # The library puts pixel centres at half-integers and lists the corners the other way
    # round, starting two corners later, than cv2.aruco: map both to OpenCV's convention.
    out: dict[int, FloatArray] = {}
    for det in _apriltag_detector(family).detect(grey):
        c = np.roll(np.asarray(det.corners, np.float64)[::-1], 2, axis=0) - 0.5
        out.setdefault(int(det.tag_id), c)
    return out
