r"""Camera frames annotated for people: detected corners, goal points, epipolar lines.

With the paper's convention :math:`\tilde s_l^\top F \tilde s_r = 0`, the epipolar line of a
right-image point in the left image is :math:`l_l = F \tilde s_r`, and that of a left-image
point in the right image is :math:`l_r = F^\top \tilde s_l`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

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


def annotate_frame(
    image: NDArray[np.uint8],
    camera: str,
    F: FloatArray,
    goal: FloatArray,
    corners: Mapping[int, FloatArray] | None = None,
    features: FloatArray | None = None,
    legend: bool = True,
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
        legend: Draw a legend box (top left): the camera, and what each mark means.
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
        draw_legend(out, camera, corners is not None, features is not None)
    return out


def draw_legend(
    image: NDArray[np.uint8], camera: str, corners: bool = True, features: bool = True
) -> NDArray[np.uint8]:
    """Draw, in place, a legend box at the top left of an annotated frame: which camera,
    and the marks :func:`annotate_frame` draws (only those present). Returns ``image``."""
    import cv2

    rows: list[tuple[str, str]] = [("cross", "goal s* (red cross)")]
    rows.append(("line", "epipolar line of the other image's goal"))
    if corners:
        rows.append(("quad", "detected tag corners"))
    if features:
        rows.append(("dot", "measured feature"))
    h, w = image.shape[:2]
    scale = max(0.35, min(0.5, w / 1600))
    lh = int(round(34 * scale)) + 4
    bw = min(w - 4, int(round(560 * scale)) + 40)
    bh = lh * (len(rows) + 1) + 6
    box = image[2 : 2 + bh, 2 : 2 + bw]
    box[:] = (0.35 * box + 0.65 * 255).astype(np.uint8)  # a light box, the frame behind it
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(image, f"{camera} camera", (8, lh), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (kind, text) in enumerate(rows, start=2):
        y = lh * i
        c = (14, y - lh // 3)
        if kind == "cross":
            cv2.drawMarker(image, c, GOAL, cv2.MARKER_CROSS, 10, 2)
        elif kind == "line":
            cv2.line(image, (6, c[1]), (24, c[1]), EPIPOLAR, 2, cv2.LINE_AA)
        elif kind == "quad":
            cv2.rectangle(image, (8, c[1] - 5), (20, c[1] + 5), DETECTED, 1, cv2.LINE_AA)
        else:
            cv2.circle(image, c, 3, DETECTED, -1, cv2.LINE_AA)
        cv2.putText(image, text, (32, y), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return image
