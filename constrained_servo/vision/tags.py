r"""Fiducial tag detection: the AprilTag library (``pupil-apriltags``) and OpenCV's
``cv2.aruco``.

Pixel convention: pixel centres sit at integer coordinates, as in OpenCV, so that the
corner returned for a world point lands where
:meth:`constrained_servo.geometry.camera.Camera.project` puts it
(:math:`u = K (X/Z, Y/Z, 1)` in the same continuous pixel frame).
"""

from __future__ import annotations

import atexit
import math
import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache, lru_cache
from typing import Any, NamedTuple, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._types import FloatArray
from ..exceptions import (
    BackendNotInstalledError,
    InvalidInputError,
    ShapeError,
    TagDetectionWarning,
    UnknownNameError,
)
from .features import quad_centre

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


#: Detection backends: the AprilTag library itself (``pupil-apriltags``, AprilTag families only:
#: the default for them, measured about twice as accurate as OpenCV's on rendered frames and with
#: the better recall on real photographs, see docs/vision.md), and OpenCV's ``cv2.aruco`` (every
#: family: the default for ArUco families and the alternative for AprilTag ones).
BACKENDS: tuple[str, ...] = ("opencv", "apriltag")
#: Families the AprilTag library knows (project name = the library's name).
APRILTAG_LIBRARY_FAMILIES: tuple[str, ...] = ("tag36h11", "tag25h9", "tag16h5")


def _find_apriltag_library() -> Any:
    try:
        from pupil_apriltags import Detector
    except ImportError:
        return None
    return Detector


#: The AprilTag library's ``Detector`` class, or None where ``pupil-apriltags`` is not installed
#: (discovered at import; the default backend is then OpenCV's for every family).
_APRILTAG_DETECTOR_CLASS = _find_apriltag_library()


class AprilTagSettings(NamedTuple):
    """Parameters of the AprilTag library's detector (``pupil_apriltags.Detector``)."""

    quad_decimate: float = 1.0
    """Quads are found on the image decimated by this factor; decoding and the edge refinement
    work at full resolution."""
    refine_edges: bool = True
    """Fit each quad's edges to the full-resolution gradient."""
    nthreads: int = 1
    """Worker threads of the library."""
    refine_after_search: bool = False
    """With ``refine_edges``: search without the edge refinement, then refine each tag found in
    a crop around it (:func:`refine_found`). The library refines a quad's edges before decoding
    it, and on real photographs that loses tags the unrefined search decodes (2 of the 46 that
    it finds in the regression photographs, docs/vision.md); refining afterwards keeps them
    (with their unrefined corners where the refinement loses them) and refines the others as
    before."""


#: Settings of a whole-image search, chosen by measurement (``studies/bench_vision.py``,
#: docs/vision.md): on the regression photographs (799x533, tags of 20-45 px) decimation 2 found
#: 29 of 47 tags and decimation 1 found 46 without the edge refinement; the edge refinement halves
#: the corner error on rendered frames (median 0.056 against 0.126 px) but, done by the library
#: before decoding, lost 2 of those 46 (and put a third 2.35 px off), so it is done after the search
#: (``refine_after_search``: 46 of 47 found, about 4 % more time on a rendered 640x480 frame);
#: one thread was faster than two on the shared 2-core machine.
FULL_SEARCH = AprilTagSettings(
    quad_decimate=1.0, refine_edges=True, nthreads=1, refine_after_search=True
)
#: Settings of a tracked search (:class:`~constrained_servo.vision.TagTracker`'s window around
#: the last frame's tags): (smallest tag side [px], settings) from the coarsest decimation down;
#: smaller tags are tracked with :data:`FULL_SEARCH`'s. Measured (``studies/bench_vision.py``,
#: docs/vision.md) on synthetic tags with blur up to 1.5 px and noise up to 5 grey levels:
#: decimation 3 found 148 of 150 tags of 36 px a side and every one from 40 px (135 of 150 at
#: 32 px, with corners up to 2.5 px off), decimation 2 every tag from 30 px (56 of 60 at 25 px);
#: each step about halves the time. A window search that misses a tag it expects is repeated
#: once with the next finer settings (:func:`tracked_settings`).
TRACKED_SEARCH: tuple[tuple[float, AprilTagSettings], ...] = (
    (36.0, AprilTagSettings(quad_decimate=3.0, refine_edges=True, nthreads=1)),
    (30.0, AprilTagSettings(quad_decimate=2.0, refine_edges=True, nthreads=1)),
)


#: Every tracked setting, coarsest first, ending with the full search's.
TRACKED_SEARCH_CHAIN: tuple[AprilTagSettings, ...] = (
    *(settings for _, settings in TRACKED_SEARCH),
    FULL_SEARCH,
)


def tracked_settings(side_px: float) -> tuple[AprilTagSettings, ...]:
    """The AprilTag library's settings for a tracked search whose smallest tag side is
    ``side_px`` [px], then the finer ones to fall back on (:data:`TRACKED_SEARCH`, ending with
    :data:`FULL_SEARCH`)."""
    too_coarse = sum(side_px < min_side for min_side, _ in TRACKED_SEARCH)
    return TRACKED_SEARCH_CHAIN[too_coarse:]


#: Smallest decision margin of a detection :func:`detect_tags` keeps, per family (default
#: :data:`DEFAULT_MIN_MARGIN`). Measured with the AprilTag library at :data:`FULL_SEARCH`
#: (``studies/bench_vision.py``, docs/vision.md): true tag36h11 detections had margins of 24.5
#: or more on the regression photographs, 31.7 on photograph-like scenes, 117.8 on rendered
#: frames, and no false tag36h11 detection was seen (photographs, noise images, 1680 tags of
#: seven other families); tag25h9: none false, true from 46.0; tag16h5: true from 75.9 on
#: synthetic images, false detections up to 2.8 there and up to 49.6 on the photographs and
#: noise images (83 of them; 55.7 with the library's refinement in the search).
MIN_MARGIN: dict[str, float] = {"tag16h5": 60.0}
#: Smallest decision margin kept for families not in :data:`MIN_MARGIN`.
DEFAULT_MIN_MARGIN = 20.0


def default_backend(family: str) -> str:
    """The backend used when none is given: 'apriltag' for the AprilTag library's families
    (where ``pupil-apriltags`` is installed), 'opencv' otherwise."""
    if family in APRILTAG_LIBRARY_FAMILIES and _APRILTAG_DETECTOR_CLASS is not None:
        return "apriltag"
    return "opencv"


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
        raise ShapeError(f"image must have shape (H, W) grey or (H, W, 3) RGB, got {image.shape}")
    if grey.shape[0] < 8 or grey.shape[1] < 8:
        raise ShapeError(f"image of shape {image.shape} is too small to hold a tag")
    return cast(NDArray[np.uint8], grey)  # checked uint8 above, cvtColor keeps it


class TagDetection(NamedTuple):
    """One detected tag (see :func:`detect_all`)."""

    id: int
    """Tag id within its family."""
    corners: FloatArray
    """(4, 2) corners [px] in OpenCV's order (clockwise in the image, starting at the tag's
    top-left corner as drawn by ``generateImageMarker``), pixel centres at integers."""
    center: FloatArray
    """(2,) image of the tag's centre [px] (the intersection of the quad's diagonals)."""
    decision_margin: float | None
    """The AprilTag library's decoding quality (mean difference of the data bits' intensity from
    the decoding threshold [grey levels]); None from the OpenCV backend."""
    hamming: int | None
    """Bits corrected to decode the id; None from the OpenCV backend."""


def _resolve_backend(family: str, backend: str | None) -> str:
    if backend is None:
        return default_backend(family)
    if backend not in BACKENDS:
        raise UnknownNameError(
            f"unknown detection backend {backend!r}; valid choices: {', '.join(BACKENDS)}"
        )
    return backend


def detect_all(
    image: NDArray[np.uint8],
    family: str = "tag36h11",
    backend: str | None = None,
    *,
    refinement: str = DEFAULT_REFINEMENT,
    settings: AprilTagSettings | None = None,
) -> list[TagDetection]:
    """Every tag detection in an image, duplicated ids included.

    Args:
        image: (H, W) uint8 grey or (H, W, 3) uint8 RGB image.
        family: Tag family, a key of :data:`FAMILIES` (``"tag36h11"``, ``"4x4_50"``, ...).
        backend: ``"apriltag"`` (the AprilTag library, ``pupil-apriltags``: AprilTag families
            only), ``"opencv"`` (``cv2.aruco``), or None for :func:`default_backend`. Both give
            the same corners, in the same order and pixel convention.
        refinement: Corner refinement of the OpenCV backend, a key of :data:`REFINEMENTS`.
        settings: The AprilTag library's parameters (default :data:`FULL_SEARCH`).

    Returns:
        The detections in the backend's order.

    Raises:
        UnknownNameError: for an unknown backend, family or refinement, or a family the
            chosen backend does not know.
        BackendNotInstalledError: for backend 'apriltag' without ``pupil-apriltags``.
        InvalidInputError: for an image of the wrong dtype (``ShapeError`` for a wrong shape).
    """
    backend = _resolve_backend(family, backend)
    _choice(REFINEMENTS, refinement, "corner refinement")
    if backend == "apriltag":
        return _detect_apriltag(as_grey_image(image), family, settings or FULL_SEARCH)
    grey = as_grey_image(image)
    if refinement == "apriltag":
        return _detect_apriltag_roi(grey, family)
    corners, ids, _ = _detector(family, refinement).detectMarkers(grey)
    if ids is None:
        return []
    return [
        _opencv_detection(int(i), np.asarray(c, np.float64).reshape(4, 2))
        for c, i in zip(corners, ids.ravel())
    ]


class Selection(NamedTuple):
    """The detections :func:`detect_tags` keeps, and the ids it left out."""

    tags: dict[int, FloatArray]
    """Tag id -> (4, 2) corners [px] of the ids seen once, well enough."""
    ambiguous: frozenset[int]
    """Ids detected more than once (above the margin threshold)."""
    weak: frozenset[int]
    """Ids of detections left out for a decision margin below the threshold."""


def min_margin(family: str) -> float:
    """The decision margin threshold of a family (:data:`MIN_MARGIN`)."""
    return MIN_MARGIN.get(family, DEFAULT_MIN_MARGIN)


def select_unique(detections: list[TagDetection], threshold: float) -> Selection:
    """Keep the detections with a decision margin of at least ``threshold`` (or none given),
    then the ids among them seen exactly once."""
    weak = {
        d.id for d in detections if d.decision_margin is not None and d.decision_margin < threshold
    }
    kept = [d for d in detections if d.decision_margin is None or d.decision_margin >= threshold]
    counts = Counter(d.id for d in kept)
    ambiguous = frozenset(i for i, n in counts.items() if n > 1)
    tags = {d.id: d.corners for d in kept if d.id not in ambiguous}
    return Selection(tags, ambiguous, frozenset(weak - set(tags) - ambiguous))


@dataclass
class DetectionLog:
    """The ids :func:`detect_tags` left out, warned about once per id and run.

    Pass one log to every call of a run (a :class:`~constrained_servo.vision.TagTracker` keeps
    its own); :meth:`reset` starts a new run.
    """

    ambiguous: frozenset[int] = frozenset()
    """Ids left out of the last call as ambiguous (seen more than once)."""
    weak: frozenset[int] = frozenset()
    """Ids left out of the last call for a low decision margin."""
    warned: set[tuple[str, int]] = field(default_factory=set)
    """(reason, id) pairs already warned about in this run."""

    def reset(self) -> None:
        """A new run: warn again."""
        self.ambiguous, self.weak = frozenset(), frozenset()
        self.warned.clear()

    def record(self, selection: Selection, threshold: float) -> None:
        """Keep what ``selection`` left out; warn for ids not yet warned about."""
        self.ambiguous, self.weak = selection.ambiguous, selection.weak
        for reason, ids in (("ambiguous", selection.ambiguous), ("weak", selection.weak)):
            for i in sorted(ids):
                if (reason, i) in self.warned:
                    continue
                self.warned.add((reason, i))
                why = (
                    "is seen more than once in the image (ambiguous)"
                    if reason == "ambiguous"
                    else f"was detected with a decision margin below {threshold:g}"
                )
                warnings.warn(
                    f"tag id {i} {why}: left out (warned once per id and run)",
                    TagDetectionWarning,
                    stacklevel=3,
                )


def detect_tags(
    image: NDArray[np.uint8],
    family: str = "tag36h11",
    refinement: str = DEFAULT_REFINEMENT,
    backend: str | None = None,
    *,
    log: DetectionLog | None = None,
) -> dict[int, FloatArray]:
    """Detect fiducial tags and return the sub-pixel corners of those seen once, clearly.

    The servo's view of :func:`detect_all`: an id detected more than once in the image is left
    out (which copy is the control point cannot be told), and so is a detection whose decision
    margin is below :func:`min_margin` (AprilTag library backend; see :data:`MIN_MARGIN`). Each
    id left out is warned about (:class:`~constrained_servo.exceptions.TagDetectionWarning`) once
    per ``log`` (without one: once per call), and ``log`` keeps the ids of the last call.

    Args:
        image: (H, W) uint8 grey or (H, W, 3) uint8 RGB image.
        family: Tag family, a key of :data:`FAMILIES` (``"tag36h11"``, ``"4x4_50"``, ...).
        refinement: Corner refinement of the OpenCV backend, a key of :data:`REFINEMENTS`:
            ``"apriltag"`` (most accurate, ~2-3 ms per tag), ``"subpix"`` (fast: ~2 ms per
            frame, about 0.25 px median error on sharp images), ``"contour"``, ``"none"``.
        backend: ``"apriltag"``, ``"opencv"`` or None (:func:`default_backend`), see
            :func:`detect_all`.
        log: Where the left-out ids go, and which were warned about already.

    Returns:
        Tag id -> (4, 2) corners [px] in OpenCV's order (clockwise in the image, starting at
        the tag's top-left corner as drawn by ``generateImageMarker``).

    Raises:
        UnknownNameError: for an unknown family, refinement or backend.
        InvalidInputError: for an image of the wrong dtype (``ShapeError`` for a wrong shape).
    """
    threshold = min_margin(family)
    sel = select_unique(detect_all(image, family, backend, refinement=refinement), threshold)
    (log if log is not None else DetectionLog()).record(sel, threshold)
    return sel.tags


def _opencv_detection(tag: int, corners: FloatArray) -> TagDetection:
    try:
        centre = quad_centre(corners)
    except InvalidInputError:  # a degenerate quad: the mean of its corners
        centre = corners.mean(axis=0)
    return TagDetection(tag, corners, centre, None, None)


#: Margin of the crop around a tag for the AprilTag edge fit [fraction of its side, px].
_ROI_MARGIN = (0.25, 3)


def _detect_apriltag_roi(grey: NDArray[np.uint8], family: str) -> list[TagDetection]:
    # AprilTag's quad fit costs ~0.25 us per pixel of the whole image (~80 ms at 640x480
    # here); ArUco's contour detector finds the tags in ~2 ms. So: find them coarsely,
    # then fit AprilTag's edges in a small crop around each tag only.
    corners, ids, _ = _detector(family, "none").detectMarkers(grey)
    out: list[TagDetection] = []
    if ids is None:
        return out
    fine = _detector(family, "apriltag")
    height, width = grey.shape
    shift = _CORNER_SHIFT["apriltag"]
    for c, i in zip(corners, ids.ravel()):
        tag = int(i)
        c = np.asarray(c, dtype=np.float64).reshape(4, 2)
        side = float(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).max())
        m = int(np.ceil(_ROI_MARGIN[0] * side)) + _ROI_MARGIN[1]
        x0, y0 = max(int(c[:, 0].min()) - m, 0), max(int(c[:, 1].min()) - m, 0)
        x1 = min(int(np.ceil(c[:, 0].max())) + m + 1, width)
        y1 = min(int(np.ceil(c[:, 1].max())) + m + 1, height)
        c2, i2, _ = fine.detectMarkers(np.ascontiguousarray(grey[y0:y1, x0:x1]))
        refined = None
        if i2 is not None:
            # the crop may hold another copy of the id: take the quad nearest the coarse one
            near = [
                np.asarray(cc, np.float64).reshape(4, 2) + [x0 + shift, y0 + shift]
                for cc, k in zip(c2, i2.ravel())
                if int(k) == tag
            ]
            if near:
                refined = min(near, key=lambda q: float(np.abs(q - c).max()))
        # The edge fit can fail on a crop the coarse pass accepted: keep the coarse corners.
        out.append(_opencv_detection(tag, refined if refined is not None else c))
    return out


def _apriltag_detector(family: str, settings: AprilTagSettings) -> Any:
    """The library's detector at ``settings`` (one per family and library parameters)."""
    return _library_detector(
        family, float(settings.quad_decimate), bool(settings.refine_edges), int(settings.nthreads)
    )


@cache
def _library_detector(family: str, quad_decimate: float, refine_edges: bool, nthreads: int) -> Any:
    if family not in APRILTAG_LIBRARY_FAMILIES:
        raise UnknownNameError(
            f"tag family {family!r} is not available with backend 'apriltag'; valid choices: "
            f"{', '.join(APRILTAG_LIBRARY_FAMILIES)} (or backend 'opencv' for every family)"
        )
    if _APRILTAG_DETECTOR_CLASS is None:
        raise BackendNotInstalledError(
            "detection backend 'apriltag' needs the AprilTag library: "
            "pip install pupil-apriltags (a dependency of constrained-servo)"
        )
    detector = _APRILTAG_DETECTOR_CLASS(
        families=family,
        nthreads=nthreads,
        quad_decimate=quad_decimate,
        refine_edges=int(refine_edges),
    )
    _LIVE_APRILTAG_DETECTORS.append(detector)
    return detector


#: Every detector made (they are cached and never released before the interpreter exits).
_LIVE_APRILTAG_DETECTORS: list[Any] = []


@atexit.register
def _forget_apriltag_detectors() -> None:
    # pupil-apriltags 1.0.4's Detector.__del__ frees the tag families before the detector, whose
    # destructor then reads them: with several detectors alive, the interpreter's exit crashed
    # with SIGSEGV in about half the runs here. Leave their memory to the operating system.
    for detector in _LIVE_APRILTAG_DETECTORS:
        if hasattr(detector, "tag_detector_ptr"):
            detector.tag_detector_ptr = None


def _detect_apriltag_library(detector: Any, grey: NDArray[np.uint8]) -> list[TagDetection]:
    # The library puts pixel centres at half-integers and lists the corners the other way
    # round, starting two corners later, than cv2.aruco: map both to OpenCV's convention.
    return [
        TagDetection(
            int(d.tag_id),
            d.corners[_LIBRARY_TO_OPENCV] - 0.5,
            d.center - 0.5,
            float(d.decision_margin),
            int(d.hamming),
        )
        for d in detector.detect(grey)
    ]


#: OpenCV's corner k is the library's corner _LIBRARY_TO_OPENCV[k] (reversed, rolled by two).
_LIBRARY_TO_OPENCV = np.array([1, 0, 3, 2])


#: Largest move [px] of a corner by the edge refinement after the search (:func:`refine_found`)
#: that is kept. Measured (docs/vision.md): of 324 tags refined (160 of rendered frames, 120 of
#: photograph-like scenes, 44 of the regression photographs) the refinement moved no corner by
#: more than 0.82 px on 323, and one by 2.30 px: a tag of the photographs seen almost edge-on,
#: whose corners are so acute that a small shift of an edge slides them far along the other.
#: The library's refinement searches each edge within quad_decimate + 1 px of the quad's.
REFINE_MAX_MOVE_PX = 1.5
#: Margin of the crop around a tag found, for its edge refinement [fraction of its extent, px].
_REFINE_MARGIN = (0.25, 6)
#: Crop origins on multiples of the library's threshold tiles (4 px at quad_decimate 1) keep its
#: local thresholds the same as the whole image's.
_REFINE_GRID = 4


def _detect_apriltag(
    grey: NDArray[np.uint8], family: str, settings: AprilTagSettings
) -> list[TagDetection]:
    if not (settings.refine_edges and settings.refine_after_search):
        return _detect_apriltag_library(_apriltag_detector(family, settings), grey)
    found = _detect_apriltag_library(
        _apriltag_detector(family, settings._replace(refine_edges=False)), grey
    )
    return refine_found(grey, found, family, settings)


def refine_found(
    grey: NDArray[np.uint8],
    found: list[TagDetection],
    family: str = "tag36h11",
    settings: AprilTagSettings | None = None,
) -> list[TagDetection]:
    """Refine the edges of tags found without the edge refinement, each in a crop around it.

    The AprilTag library is run with ``settings`` (edge refinement on) on a crop around each
    detection (its corners' bounding box grown by a quarter of its extent, at least 6 px); the
    crop's detection of the same id nearest the one found replaces it. Where the crop yields
    none (the refined quad no longer decodes) or moves a corner by more than
    :data:`REFINE_MAX_MOVE_PX`, the detection found is kept as it is. Measured against a
    whole-image search with the refinement (rendered frames, photograph-like scenes): corners
    within 0.044 px of it (median 2e-5 px).

    Args:
        grey: (H, W) uint8 grey image the detections were found in.
        found: Detections of the AprilTag library in ``grey`` (corners in OpenCV's order and
            pixel convention, as :func:`detect_all` returns them).
        family: Their tag family (an AprilTag library family).
        settings: The library's settings of the refined search (default :data:`FULL_SEARCH`;
            ``refine_edges`` is taken as on, ``refine_after_search`` is not used).

    Returns:
        One detection per detection found, in the same order.
    """
    if not found:
        return []
    detector = _apriltag_detector(family, (settings or FULL_SEARCH)._replace(refine_edges=True))
    height, width = grey.shape
    out: list[TagDetection] = []
    for d in found:
        c = d.corners
        m = max(_REFINE_MARGIN[0] * float(np.ptp(c, axis=0).max()), _REFINE_MARGIN[1])
        x0, y0 = max(int(c[:, 0].min() - m), 0), max(int(c[:, 1].min() - m), 0)
        x0, y0 = x0 - x0 % _REFINE_GRID, y0 - y0 % _REFINE_GRID
        x1 = min(int(np.ceil(c[:, 0].max() + m)) + 1, width)
        y1 = min(int(np.ceil(c[:, 1].max() + m)) + 1, height)
        best, best_move = d, REFINE_MAX_MOVE_PX
        for r in _detect_apriltag_library(detector, np.ascontiguousarray(grey[y0:y1, x0:x1])):
            if r.id != d.id:
                continue
            corners = r.corners + [x0, y0]
            move = float(np.linalg.norm(corners - c, axis=1).max())
            if move <= best_move:
                best = TagDetection(
                    r.id, corners, r.center + [x0, y0], r.decision_margin, r.hamming
                )
                best_move = move
        out.append(best)
    return out


class RefinedQuads(NamedTuple):
    """The result of :func:`refine_quads`."""

    corners: FloatArray
    """(k, 4, 2) refined corners [px] (OpenCV's order and pixel convention); where ``ok`` is
    False, the predicted ones."""
    ok: NDArray[np.bool_]
    """(k,) the tag's four edges were found (contrast, straightness, within the search range)."""


#: Edge samples per side of a quad in :func:`refine_quads` (at (1 + j) / (n + 1) of its length).
#: Measured (``studies/bench_images.py``, the corner error against the truth of rendered frames):
#: 6 samples made the median error 7-13 % larger than 8 (0.043 against 0.040 px along the
#: benchmark's path), 4 samples 35 %; the time saved was about 15 % of the fit's.
EDGE_SAMPLES = 8
#: Step along the edge normal of :func:`refine_quads`'s profiles [px].
_PROFILE_STEP = 0.5
#: Smallest grey-level rise across an edge (over 2 px) for an edge sample to count [grey levels].
MIN_EDGE_CONTRAST = 20.0
#: Largest move of a corner from its prediction, beyond the tag's mean move [px].
MAX_SHAPE_CHANGE_PX = 0.75
#: Largest RMS distance of an edge's samples from its fitted line [px].
MAX_EDGE_RMS_PX = 0.5
#: Profile samples the rise is taken over (2 px at 0.5 px steps).
_RISE_SPAN = 4


class _EdgePlan(NamedTuple):
    """The constant matrices of :func:`_edge_fit` for one search range."""

    samples: FloatArray
    """(6, S * L * 2): a side's row ``[qx, qy, tx, ty, nx, ny]`` (its first corner, the side,
    its outward normal) times this is its profiles' sample positions, (S, L, 2) flattened."""
    band: FloatArray
    """(6, 8): the same for the four corners of the band its profiles cover."""
    moments: NDArray[np.float32]
    """(L - span, 2): a profile's squared rises times this is (sum of d w, sum of w)."""
    fit: FloatArray
    """(S, 2): a side's S offsets times this is (offset at its middle, change over its
    length), the least-squares line."""
    design: FloatArray
    """(2, S): that line's offsets at the samples."""
    length: int
    """L, the samples of a profile."""


@lru_cache(maxsize=8)
def _edge_plan(search_px: float) -> _EdgePlan:
    s = EDGE_SAMPLES
    f = (1.0 + np.arange(s)) / (s + 1.0)
    steps = int(round(search_px / _PROFILE_STEP)) + _RISE_SPAN // 2
    d = _PROFILE_STEP * np.arange(-steps, steps + 1)
    length = len(d)

    def rows(coef: FloatArray) -> FloatArray:  # (P, 3) coefficients of q, t, n -> (6, 2P)
        m = np.zeros((6, len(coef), 2))
        for c in range(3):
            m[2 * c, :, 0] = m[2 * c + 1, :, 1] = coef[:, c]
        return m.reshape(6, -1)

    grid = np.stack(np.broadcast_arrays(1.0, f[:, None], d[None, :]), axis=-1).reshape(-1, 3)
    ends = np.array([[1.0, a, b] for a in (f[0], f[-1]) for b in (d[0], d[-1])])
    rise_at = d[_RISE_SPAN // 2 : length - _RISE_SPAN // 2]
    fc = f - f.mean()
    return _EdgePlan(
        samples=rows(grid),
        band=rows(ends),
        moments=np.stack([rise_at, np.ones_like(rise_at)], axis=1).astype(np.float32),
        fit=np.stack([np.full(s, 1.0 / s), fc / (fc @ fc)], axis=1),
        design=np.stack([np.ones(s), fc]),
        length=length,
    )


def _edge_fit(
    images: Sequence[NDArray[np.uint8]], counts: Sequence[int], q: FloatArray, search_px: float
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """:func:`refine_quads_in`'s edge fit in numpy: the quads (k, 4, 2), ``counts[i]`` of them
    image i's, in; the corners (k, 4, 2) where the sides' fitted lines meet and which quads
    passed the checks out.

    One pass over every side of every quad: the sample positions of all profiles are one matrix
    product, each image is sampled by one ``cv2.remap``, the rises, offsets, lines and corners
    are array operations over all sides at once."""
    plan = _edge_plan(search_px)
    k = len(q)
    s, length = EDGE_SAMPLES, plan.length
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        qn = np.concatenate([q[:, 1:], q[:, :1]], axis=1)
        t = qn - q  # (k, 4, 2) the sides
        tx, ty = t[..., 0], t[..., 1]
        # outward unit normals: (ty, -tx) / |t| for OpenCV's (clockwise) order, else flipped
        area = (q[..., 0] * qn[..., 1] - q[..., 1] * qn[..., 0]).sum(axis=1)
        scale = np.copysign(1.0 / np.hypot(tx, ty), area[:, None])
        n = np.stack([ty * scale, -tx * scale], axis=2)
        sides = np.concatenate([q, t, n], axis=2).reshape(4 * k, 6)
        pos = (sides @ plan.samples).astype(np.float32).reshape(4 * k * s, length, 2)
        band = (sides @ plan.band).reshape(k, 16, 2)  # every profile lies inside it
        sizes = {image.shape[:2] for image, c in zip(images, counts) if c}
        if len(sizes) == 1:
            ((h, w),) = sizes
            limit: Any = (w - 1.0, h - 1.0)
        else:
            limit = np.concatenate(
                [
                    np.tile([im.shape[1] - 1.0, im.shape[0] - 1.0], (c, 1, 1))
                    for im, c in zip(images, counts)
                ]
            )
        ok = ((band >= 0.0) & (band <= limit)).reshape(k, 32).all(axis=1)
        values = []
        at = 0
        for image, c in zip(images, counts):
            if c:
                v = cv2.remap(image, pos[at : at + 4 * s * c], None, cv2.INTER_LINEAR)
                values.append(cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) if v.ndim == 3 else v)
                at += 4 * s * c
        v = (np.concatenate(values) if len(values) > 1 else values[0]).astype(np.float32)
        rise = v[:, _RISE_SPAN:] - v[:, :-_RISE_SPAN]  # (N, L - span) outward, over 2 px
        good = rise.max(axis=1) >= MIN_EDGE_CONTRAST
        np.maximum(rise, 0.0, out=rise)
        rise *= rise  # the squared-gradient weights
        mom = rise @ plan.moments
        off = mom[:, 0] / mom[:, 1]  # the edge's offset along the normal [px]
        good &= np.abs(off) < search_px
        off = off.reshape(4 * k, s)
        ab = off @ plan.fit  # per side: offset at the middle, change over the side [px]
        r = off - ab @ plan.design
        r *= r
        ok &= (r.sum(axis=1) <= s * MAX_EDGE_RMS_PX**2).reshape(k, 4).all(axis=1)
        ab = ab.reshape(k, 4, 2)
        mid = q + 0.5 * t + ab[..., :1] * n  # the fitted lines: a point, a direction
        direction = t + ab[..., 1:] * n
        mp = np.concatenate([mid[:, 3:], mid[:, :3]], axis=1)  # corner j: side j-1 meets side j
        dp = np.concatenate([direction[:, 3:], direction[:, :3]], axis=1)
        gap = mid - mp
        along = (direction[..., 0] * gap[..., 1] - direction[..., 1] * gap[..., 0]) / (
            direction[..., 0] * dp[..., 1] - direction[..., 1] * dp[..., 0]
        )
        corners = mp + along[..., None] * dp
        move = corners - q
        dev = move - 0.25 * move.sum(axis=1, keepdims=True)
        ok &= good.reshape(k, 4 * s).all(axis=1)
        ok &= ((move * move).sum(axis=2) <= (search_px + 1.0) ** 2).all(axis=1)
        ok &= ((dev * dev).sum(axis=2) <= MAX_SHAPE_CHANGE_PX**2).all(axis=1)
    return corners, ok


def refine_quads(
    image: NDArray[np.uint8],
    quads: ArrayLike,
    search_px: float = 2.0,
    *,
    compiled: bool | None = None,
) -> RefinedQuads:
    """Tags' outer corners found again near predicted ones, without a detector: an edge fit.

    For each side of each predicted quad, :data:`EDGE_SAMPLES` grey-level profiles across the
    side (within ``search_px`` of it, 0.5 px steps, bilinear) give the position of the
    dark-to-light rise outward (the tag's black border against its white margin: the
    squared-gradient weighted mean, as the AprilTag library's edge refinement takes it); a
    least-squares line through each side's offsets along its normal, and the corners where
    adjacent lines meet. A quad is refined (``ok``) when every sample of every side lies inside
    the image and rises by :data:`MIN_EDGE_CONTRAST` grey levels within the search (a side
    partly covered fails), the samples' RMS distance from their line is at most
    :data:`MAX_EDGE_RMS_PX`, no corner moves by more than ``search_px + 1`` px, and none by more
    than :data:`MAX_SHAPE_CHANGE_PX` beyond the tag's mean move (a tag moves nearly rigidly from
    one frame to the next; a corner cut off by something in front of it does not); otherwise
    the tag is to be detected again. One pass: a second one around the first one's lines was
    measured (rendered frames, predictions 1 px off) to bring the median corner error from
    0.044 to 0.041 px only (max 0.17 to 0.14 px).

    Use it to track tags whose identity is known from a detection a few frames before (the
    decoding is what costs); see :class:`~constrained_servo.vision.target.TargetTagTracker`.

    Args:
        image: (H, W) uint8 grey or (H, W, 3) uint8 RGB image.
        quads: (k, 4, 2) predicted corners [px], OpenCV's order (any consistent winding).
        search_px: How far from the predicted sides the edges may be [px].
        compiled: The fit as generated C (True), as numpy array operations (False), or the C
            where it can be had (None); see :func:`refine_quads_in`.

    Returns:
        :class:`RefinedQuads`.

    Raises:
        InvalidInputError: for corners that are not finite, an image that is not uint8, or a
            search range that is not finite and > 0.
        ShapeError: for an image that is neither (H, W) nor (H, W, 3).
        BackendNotInstalledError: ``compiled=True`` without a C compiler or a built library.
    """
    return refine_quads_in([image], [quads], search_px, compiled=compiled)[0]


def refine_quads_in(
    images: Sequence[NDArray[np.uint8]],
    quads: Sequence[ArrayLike],
    search_px: float = 2.0,
    *,
    compiled: bool | None = None,
) -> list[RefinedQuads]:
    """:func:`refine_quads` in several images at once (e.g. a stereo pair: one pass over the
    quads of both); ``quads[i]`` are image i's.

    ``compiled``: the fit as generated C (:mod:`~constrained_servo.vision.tags_compiled`, built
    on the first call and cached on disk; :func:`prepare_refine` builds it ahead) or as numpy
    array operations (False); None: the C where it can be had (a C compiler or a library built
    before), else numpy. The two sample the image differently (the C path interpolates the
    grey levels of the pixels, as the AprilTag library's refinement; the numpy one the colour
    channels, rounded, through ``cv2.remap``): measured, their corners differ by at most
    0.004 px on rendered frames, equally accurate against the truth.

    Raises:
        BackendNotInstalledError: ``compiled=True`` without a C compiler or a built library.
    """
    qs = [np.asarray(q, dtype=np.float64).reshape(-1, 4, 2) for q in quads]
    if len(qs) != len(images):
        raise InvalidInputError(
            f"refine_quads_in: {len(images)} images but {len(qs)} sets of quads"
        )
    if not (math.isfinite(search_px) and search_px > 0):
        raise InvalidInputError(
            f"refine_quads: search_px must be finite and > 0 [px], got {search_px}"
        )
    for image in images:
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise InvalidInputError(
                "refine_quads: images must be numpy uint8 arrays (grey or RGB), got "
                f"{getattr(image, 'dtype', type(image).__name__)}"
            )
        if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise ShapeError(
                f"refine_quads: an image must have shape (H, W) or (H, W, 3), got {image.shape}"
            )
    allq = np.concatenate(qs) if len(qs) > 1 else qs[0]
    if not len(allq):
        return [RefinedQuads(q, np.zeros(0, bool)) for q in qs]
    if not np.isfinite(allq).all():
        raise InvalidInputError("refine_quads: the predicted corners must be finite")
    search = float(search_px)
    counts = [len(q) for q in qs]
    if compiled is False:
        found, ok = _edge_fit(images, counts, allq, search)
    else:
        c_fit = _compiled_fit(search)
        if c_fit is not None:
            found, ok = c_fit(images, counts, allq, search)
        elif compiled:
            raise BackendNotInstalledError(
                "refine_quads: compiled=True needs a C compiler (or the library built before)"
            )
        else:
            found, ok = _edge_fit(images, counts, allq, search)
    refined = np.where(ok[:, None, None], found, allq)
    out, at = [], 0
    for n in counts:
        out.append(RefinedQuads(refined[at : at + n], ok[at : at + n]))
        at += n
    return out


def _compiled_fit(search_px: float) -> Any:
    """The compiled edge fit for ``search_px`` (:mod:`.tags_compiled`), or None."""
    get, cfg = _compiled_access()
    return get(cfg, _edge_plan(search_px).length)


@cache
def _compiled_access() -> tuple[Any, Any]:
    """:func:`~constrained_servo.vision.tags_compiled.compiled_edge_fit` and the fit's constants
    as its :class:`~constrained_servo.vision.tags_compiled.EdgeSettings` (imported once)."""
    from .tags_compiled import EdgeSettings, compiled_edge_fit

    cfg = EdgeSettings(
        EDGE_SAMPLES,
        _PROFILE_STEP,
        _RISE_SPAN,
        MIN_EDGE_CONTRAST,
        MAX_SHAPE_CHANGE_PX,
        MAX_EDGE_RMS_PX,
    )
    return compiled_edge_fit, cfg


def prepare_refine(search_px: float = 2.0) -> bool:
    """Build (or load) the compiled edge fit of :func:`refine_quads_in` for ``search_px`` now,
    not on the first call (the first build of a machine takes a few seconds: call this before
    a real-time loop starts). True when the C path is available."""
    return _compiled_fit(float(search_px)) is not None
