r"""Stereo features from detected tags, in the binding layout :math:`s_i = (u^l_i, v^l_i, u^r_i, v^r_i)`.

A tag's point is its centre: the intersection of the diagonals of its detected
quadrilateral. Under perspective projection the image of the square's centre is exactly
that intersection (projective maps preserve incidence), whereas the mean of the four
corners is biased by foreshortening.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array
from ..exceptions import InvalidInputError, ShapeError, UnknownNameError

FloatArray = NDArray[np.float64]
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
    h = np.hstack([c, np.ones((4, 1))])
    x = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))
    scale = np.abs(h[:, :2]).max() + 1.0
    if abs(x[2]) < 1e-12 * scale * scale:
        raise InvalidInputError(f"degenerate quadrilateral (parallel diagonals): {c.tolist()}")
    return x[:2] / x[2]


def _tag_points(corners: ArrayLike, point: PointKind) -> FloatArray:
    if point == "centre":
        return quad_centre(corners)[None, :]
    return as_array(corners, "corners", (4, 2))


def stereo_features(
    tags_left: Mapping[int, ArrayLike],
    tags_right: Mapping[int, ArrayLike],
    ids: Sequence[int],
    point: PointKind = "centre",
) -> TagFeatures:
    """Assemble the stereo feature vector of the tags ``ids`` from both images' detections.

    Args:
        tags_left: Tag id -> (4, 2) corners [px] in the left image (from :func:`detect_tags`).
        tags_right: The same for the right image.
        ids: Tag ids in feature order: point i is tag ``ids[i]`` (``point="centre"``), or
            points 4i..4i+3 are its corners in OpenCV's order (``point="corners"``).
        point: ``"centre"`` (one point per tag) or ``"corners"`` (four per tag).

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
    per_tag = 1 if point == "centre" else 4
    m = per_tag * len(ids)
    s = np.full((m, 4), np.nan)
    valid = np.zeros(m, dtype=bool)
    for k, tag in enumerate(ids):
        if tag not in tags_left or tag not in tags_right:
            continue
        rows = slice(k * per_tag, (k + 1) * per_tag)
        cl = as_array(tags_left[tag], f"tags_left[{tag}]", (4, 2))
        cr = as_array(tags_right[tag], f"tags_right[{tag}]", (4, 2))
        try:
            s[rows, 0:2] = _tag_points(cl, point)
            s[rows, 2:4] = _tag_points(cr, point)
        except InvalidInputError:
            # A degenerate quadrilateral is a failed detection of that tag, not an error.
            s[rows] = np.nan
            continue
        valid[rows] = True
    return TagFeatures(s.reshape(-1), valid)
