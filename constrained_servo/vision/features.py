r"""Stereo features from detected tags, in the binding layout
:math:`s_i = (u^l_i, v^l_i, u^r_i, v^r_i)`.

A tag's point is its centre: the intersection of the diagonals of its detected
quadrilateral. Under perspective projection the image of the square's centre is exactly
that intersection (projective maps preserve incidence), whereas the mean of the four
corners is biased by foreshortening.

Through a real lens the detected corners are distorted pixels. Given the cameras
(:class:`~constrained_servo.geometry.camera.Camera` with their ``distortion``),
:func:`stereo_features` first maps the corners to the pinhole pixels the laws work on
(``cv2.undistortImagePoints``, i.e. ``undistortPoints`` with P = K): the centre is then the
diagonals' intersection of the *undistorted* quadrilateral, which is exact for a pinhole.
Cameras without distortion cost nothing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal, NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array
from .._types import FloatArray
from ..exceptions import InvalidInputError, ShapeError, UnknownNameError
from ..geometry.camera import Camera

PointKind = Literal["centre", "corners"]
POINT_KINDS: tuple[PointKind, ...] = ("centre", "corners")


class TagFeatures(NamedTuple):
    """Stereo features of a list of tags, with a validity mask."""

    s: FloatArray
    """(4m,) features [px], NaN for invalid points."""
    valid: NDArray[np.bool_]
    """(m,) True where the point is seen in both images."""


def quad_centre(corners: ArrayLike) -> FloatArray:
    r"""Intersection of the diagonals (0-2 and 1-3) of a quadrilateral (4, 2) [px].

    Raises:
        InvalidInputError: if the diagonals are parallel (a degenerate quadrilateral).
    """
    c = as_array(corners, "corners", (4, 2))
    centre, ok = _quad_centres(c[None])
    if not ok[0]:
        raise InvalidInputError(f"degenerate quadrilateral (parallel diagonals): {c.tolist()}")
    return centre[0]


def undistort_pixels(pixels: ArrayLike, camera: Camera) -> FloatArray:
    """Distorted image pixels (n, 2) -> the pinhole pixels of the same rays (n, 2) [px].

    ``cv2.undistortImagePoints`` with the camera's K and lens (its default 5 fixed-point
    iterations: below 1e-3 px inside a 640x480 image for ``|k1| <= 0.2``; see
    ``studies/bench_undistort.py``). A camera without distortion returns the pixels as given.
    """
    uv = as_array(pixels, "pixels", (None, 2))
    if not camera.has_distortion or not len(uv):
        return uv
    out = cv2.undistortImagePoints(uv.reshape(-1, 1, 2), camera.K, camera.distortion)
    return np.asarray(out, np.float64).reshape(-1, 2)


def undistort_tags(
    tags: Mapping[int, ArrayLike], camera: Camera, ids: Sequence[int] | None = None
) -> dict[int, FloatArray]:
    """Tag id -> (4, 2) corners undistorted to pinhole pixels [px], one OpenCV call in all.

    Args:
        tags: Tag id -> (4, 2) detected (distorted) corners [px].
        camera: The camera that saw them (K and distortion).
        ids: Only these tags (default every tag in ``tags``).
    """
    keys = [k for k in (tags if ids is None else ids) if k in tags]
    if not camera.has_distortion or not keys:
        return {k: np.asarray(tags[k], np.float64) for k in keys}
    try:
        stacked = np.array([tags[k] for k in keys], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ShapeError(f"tag corners must be (4, 2) arrays of pixels: {e}") from e
    if stacked.shape != (len(keys), 4, 2):
        raise ShapeError(f"tag corners must be (4, 2) arrays of pixels, got {stacked.shape[1:]}")
    out = cv2.undistortImagePoints(stacked.reshape(-1, 1, 2), camera.K, camera.distortion)
    out = out.reshape(-1, 4, 2)
    return {k: out[j] for j, k in enumerate(keys)}


def stereo_features(
    tags_left: Mapping[int, ArrayLike],
    tags_right: Mapping[int, ArrayLike],
    ids: Sequence[int],
    point: PointKind = "centre",
    cameras: tuple[Camera, Camera] | None = None,
) -> TagFeatures:
    """Assemble the stereo feature vector of the tags ``ids`` from both images' detections.

    Args:
        tags_left: Tag id -> (4, 2) corners [px] in the left image (from :func:`detect_tags`).
        tags_right: The same for the right image.
        ids: Tag ids in feature order: point i is tag ``ids[i]`` (``point="centre"``), or
            points 4i..4i+3 are its corners in OpenCV's order (``point="corners"``).
        point: ``"centre"`` (one point per tag) or ``"corners"`` (four per tag).
        cameras: (left, right) cameras whose lens to undo: the corners are undistorted to
            pinhole pixels first (:func:`undistort_tags`). None: the corners are used as
            given (pinhole cameras, or images already undistorted).

    Returns:
        :class:`TagFeatures`: ``s`` of length 4m (m = len(ids), or 4 len(ids) for corners),
        NaN where a point is not seen in both images, and ``valid`` (m,).
    """
    if point not in POINT_KINDS:
        raise UnknownNameError(f"unknown point {point!r}; valid choices: {', '.join(POINT_KINDS)}")
    ids = [int(i) for i in ids]
    if not ids:
        raise ShapeError("ids must name at least one tag")
    if len(set(ids)) != len(ids):
        raise InvalidInputError(f"ids must be distinct, got {ids}")
    if cameras is not None and (
        len(cameras) != 2 or not all(isinstance(c, Camera) for c in cameras)
    ):
        raise InvalidInputError("cameras must be a (left, right) pair of Camera instances")
    per_tag = 1 if point == "centre" else 4
    m = per_tag * len(ids)
    s = np.full((len(ids), per_tag, 4), np.nan)
    valid = np.zeros((len(ids), per_tag), dtype=bool)
    seen = [k for k, tag in enumerate(ids) if tag in tags_left and tag in tags_right]
    if seen:
        both = [ids[k] for k in seen]
        cl = _corner_stack(tags_left, both, "tags_left")
        cr = _corner_stack(tags_right, both, "tags_right")
        if cameras is not None:
            cl = undistort_corners(cl, cameras[0])
            cr = undistort_corners(cr, cameras[1])
        if point == "centre":
            pl, ok_l = _quad_centres(cl)
            pr, ok_r = _quad_centres(cr)
            # A degenerate quadrilateral is a failed detection of that tag, not an error.
            ok = ok_l & ok_r
            s[seen, 0, 0:2] = np.where(ok[:, None], pl, np.nan)
            s[seen, 0, 2:4] = np.where(ok[:, None], pr, np.nan)
            valid[seen, 0] = ok
        else:
            s[seen, :, 0:2] = cl
            s[seen, :, 2:4] = cr
            valid[seen, :] = True
    return TagFeatures(s.reshape(-1), valid.reshape(m))


def _corner_stack(tags: Mapping[int, ArrayLike], ids: Sequence[int], name: str) -> FloatArray:
    """(n, 4, 2) corners of the tags ``ids``, checked (errors name ``name[id]``)."""
    try:
        c = np.array([tags[t] for t in ids], dtype=np.float64)
        good = c.shape == (len(ids), 4, 2) and bool(np.isfinite(c).all())
    except (TypeError, ValueError):
        good = False
    if not good:  # find the culprit for the message
        for t in ids:
            as_array(tags[t], f"{name}[{t}]", (4, 2))
    return c


def undistort_corners(corners: FloatArray, camera: Camera) -> FloatArray:
    """(n, 4, 2) distorted corners -> pinhole corners [px], one ``cv2.undistortImagePoints``
    call (the hot path of :func:`stereo_features`; input unchecked); a no-op without
    distortion."""
    if not camera.has_distortion:
        return corners
    out = cv2.undistortImagePoints(corners.reshape(-1, 1, 2), camera.K, camera.distortion)
    return np.asarray(out, np.float64).reshape(corners.shape)


def _quad_centres(c: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Diagonal intersections of (n, 4, 2) quadrilaterals: (n, 2) [px] and (n,) non-degenerate."""
    x0, y0 = c[:, 0, 0], c[:, 0, 1]
    x1, y1 = c[:, 1, 0], c[:, 1, 1]
    x2, y2 = c[:, 2, 0], c[:, 2, 1]
    x3, y3 = c[:, 3, 0], c[:, 3, 1]
    # Lines (homogeneous) through corners 0-2 and 1-3, then their intersection (cross products).
    a1, b1, c1 = y0 - y2, x2 - x0, x0 * y2 - x2 * y0
    a2, b2, c2 = y1 - y3, x3 - x1, x1 * y3 - x3 * y1
    w = a1 * b2 - b1 * a2
    scale = np.abs(c).reshape(len(c), -1).max(axis=1) + 1.0
    ok = np.abs(w) >= 1e-12 * scale * scale
    w_safe = np.where(ok, w, 1.0)
    centres = np.column_stack([(b1 * c2 - c1 * b2) / w_safe, (c1 * a2 - a1 * c2) / w_safe])
    return centres, ok
