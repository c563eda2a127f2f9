r"""Camera frames annotated for people: detected corners, goal points, epipolar lines.

With the paper's convention :math:`\tilde s_l^\top F \tilde s_r = 0`, the epipolar line of a
right-image point in the left image is :math:`l_l = F \tilde s_r`, and that of a left-image
point in the right image is :math:`l_r = F^\top \tilde s_l`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray

#: Colours (RGB) of the overlays.
DETECTED = (0, 200, 0)
GOAL = (230, 40, 40)
EPIPOLAR = (40, 120, 255)


def _line_ends(
    line: FloatArray, width: int, height: int
) -> tuple[tuple[int, int], tuple[int, int]] | None:
    a, b, c = line
    pts = []
    if abs(b) > 1e-12:
        pts += [(0.0, -c / b), (width - 1.0, -(c + a * (width - 1.0)) / b)]
    if abs(a) > 1e-12:
        pts += [(-c / a, 0.0), (-(c + b * (height - 1.0)) / a, height - 1.0)]
    inside = [(x, y) for x, y in pts if -1 <= x <= width and -1 <= y <= height]
    if len(inside) < 2:
        return None
    (x0, y0), (x1, y1) = inside[0], inside[-1]
    return (round(x0), round(y0)), (round(x1), round(y1))


#: The legend's rows: (marker, colour, text).
LEGEND = (
    ("cross", GOAL, "goal point"),
    ("line", EPIPOLAR, "epipolar line of the other image's goal point"),
    ("box", DETECTED, "detected tag"),
    ("dot", DETECTED, "measured point"),
)


def draw_legend(
    out: NDArray[np.uint8], rows: tuple[tuple[str, tuple[int, int, int], str], ...] = LEGEND
) -> None:
    """Draw the markers' legend in the top-left corner of ``out`` (in place), on a light box."""
    import cv2

    font, scale, thick, pad, row_h = cv2.FONT_HERSHEY_SIMPLEX, 0.38, 1, 5, 15
    width = max(cv2.getTextSize(t, font, scale, thick)[0][0] for _, _, t in rows) + 30 + 2 * pad
    height = row_h * len(rows) + 2 * pad
    h, w = out.shape[:2]
    width, height = min(width, w), min(height, h)
    box = out[:height, :width].astype(np.float64)
    out[:height, :width] = (0.25 * box + 0.75 * 255).astype(np.uint8)
    for k, (marker, colour, text) in enumerate(rows):
        y = pad + row_h * k + row_h // 2
        x = pad + 10
        if marker == "cross":
            cv2.drawMarker(out, (x, y), colour, cv2.MARKER_CROSS, 10, 2)
        elif marker == "line":
            cv2.line(out, (x - 8, y), (x + 8, y), colour, 1, cv2.LINE_AA)
        elif marker == "box":
            cv2.rectangle(out, (x - 5, y - 5), (x + 5, y + 5), colour, 1, cv2.LINE_AA)
        else:
            cv2.circle(out, (x, y), 3, colour, -1, cv2.LINE_AA)
        cv2.putText(out, text, (x + 15, y + 4), font, scale, (20, 20, 20), thick, cv2.LINE_AA)


def annotate_frame(
    image: NDArray[np.uint8],
    camera: str,
    F: FloatArray,
    goal: FloatArray,
    corners: Mapping[int, FloatArray] | None = None,
    features: FloatArray | None = None,
    legend: bool = False,
    goal_label: str = "goal point",
) -> NDArray[np.uint8]:
    """A copy of one camera's RGB frame with the overlays drawn.

    Args:
        image: (H, W, 3) uint8 RGB frame.
        camera: 'left' or 'right': which image of the pair this is.
        F: (3, 3) fundamental matrix (paper convention).
        goal: (4m,) goal features [px]; drawn as red crosses, and the epipolar lines of
            the other image's goal points in blue.
        corners: Detected tag corners (id -> (4, 2) [px]), drawn as green quadrilaterals.
        features: (4m,) measured features [px] (NaN where lost), drawn as green dots.
        legend: Also draw the markers' legend (:data:`LEGEND`) in the top-left corner.
        goal_label: The legend's words for the red crosses (e.g. ``expected point``).
    """
    import cv2

    out = np.ascontiguousarray(image.copy())
    h, w = out.shape[:2]
    g = np.asarray(goal, float).reshape(-1, 2, 2)
    own, other = (0, 1) if camera == "left" else (1, 0)
    for p_own, p_other in zip(g[:, own], g[:, other]):
        ph = np.append(p_other, 1.0)
        line = F @ ph if camera == "left" else F.T @ ph
        ends = _line_ends(line, w, h)
        if ends is not None:
            cv2.line(out, ends[0], ends[1], EPIPOLAR, 1, cv2.LINE_AA)
        cv2.drawMarker(out, (round(p_own[0]), round(p_own[1])), GOAL, cv2.MARKER_CROSS, 12, 2)
    for quad in (corners or {}).values():
        cv2.polylines(
            out, [np.round(quad).astype(np.int32).reshape(-1, 1, 2)], True, DETECTED, 1, cv2.LINE_AA
        )
    if features is not None:
        f = np.asarray(features, float).reshape(-1, 2, 2)[:, own]
        for u, v in f[np.isfinite(f).all(axis=1)]:
            cv2.circle(out, (round(u), round(v)), 3, DETECTED, -1, cv2.LINE_AA)
    if legend:
        rows = tuple(
            (m, c, goal_label if m == "cross" else t)
            for m, c, t in LEGEND
            if (m != "dot" or features is not None) and (m != "box" or corners)
        )
        draw_legend(out, rows)
    return out
