r"""Fiducial tag detection with OpenCV's ``cv2.aruco`` (AprilTag and ArUco families).

Pixel convention: pixel centres sit at integer coordinates, as in OpenCV, so that the
corner returned for a world point lands where :meth:`constrained_servo.camera.Camera.project`
puts it (:math:`u = K (X/Z, Y/Z, 1)` in the same continuous pixel frame).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError, ShapeError, UnknownNameError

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
#: edge fit is several times more accurate than SUBPIX or CONTOUR; see the README.
DEFAULT_REFINEMENT = "apriltag"

#: Shift [px] added to the corners of each refinement to reach the pixel-centre
#: convention. OpenCV's AprilTag quad fit (ported from the AprilTag library) puts pixel
#: centres at half-integers; measured: corners +0.5 px too far right and down without it.
_CORNER_SHIFT: dict[str, float] = {"apriltag": -0.5}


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
    image: NDArray[np.uint8], family: str = "tag36h11", refinement: str = DEFAULT_REFINEMENT
) -> dict[int, FloatArray]:
    """Detect fiducial tags and return their sub-pixel corners.

    Args:
        image: (H, W) uint8 grey or (H, W, 3) uint8 RGB image.
        family: Tag family, a key of :data:`FAMILIES` (``"tag36h11"``, ``"4x4_50"``, ...).
        refinement: Corner refinement, a key of :data:`REFINEMENTS`.

    Returns:
        Tag id -> (4, 2) corners [px] in OpenCV's order (clockwise in the image, starting at
        the tag's top-left corner as drawn by ``generateImageMarker``). A tag id seen twice
        keeps its first detection.

    Raises:
        UnknownNameError: for an unknown family or refinement.
        InvalidInputError: for an image of the wrong dtype (``ShapeError`` for a wrong shape).
    """
    detector = _detector(family, refinement)
    grey = as_grey_image(image)
    corners, ids, _ = detector.detectMarkers(grey)
    out: dict[int, FloatArray] = {}
    if ids is None:
        return out
    shift = _CORNER_SHIFT.get(refinement, 0.0)
    for c, i in zip(corners, ids.ravel()):
        out.setdefault(int(i), np.asarray(c, dtype=np.float64).reshape(4, 2) + shift)
    return out
