"""Pure geometry of the scene (numpy only): frusta, image-plane back-projection, epipolar lines.

Everything here is expressed in a camera's optical frame (z forward, x right, y down) unless
the name says ``world``; the scene places it in the world with the camera's ``world_T_camera``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import positive
from .._types import FloatArray
from ..exceptions import InvalidInputError
from ..geometry.camera import Camera, pinhole_pixels


def check_depth(depth: float) -> float:
    """``depth`` [m] as a float, or :class:`InvalidInputError` unless finite and > 0."""
    return positive(float(depth), "image-plane depth [m]")


def back_project(camera: Camera, pixels: ArrayLike, depth: float) -> FloatArray:
    """Camera-frame points (n, 3) [m] of pixels (n, 2) [px] on the plane Z = ``depth`` [m].

    The point of pixel (u, v) is ``depth * K^-1 [u, v, 1]``: it projects back onto (u, v).
    """
    d = check_depth(depth)
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    homog = np.column_stack([uv, np.ones(len(uv))])
    return d * homog @ camera.K_inv.T


def to_world(camera: Camera, points_camera: ArrayLike) -> FloatArray:
    """Camera-frame points (n, 3) [m] expressed in the world [m]."""
    p = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
    return p @ camera.rotation.T + camera.center


def image_corners(camera: Camera) -> FloatArray:
    """The four image corners (4, 2) [px]: (0, 0), (w, 0), (w, h), (0, h)."""
    w, h = float(camera.width), float(camera.height)
    return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])


def frustum_segments(camera: Camera, depth: float) -> FloatArray:
    """Line segments (16, 3) [m] of the viewing pyramid cut at ``depth`` [m], camera frame.

    Consecutive rows are segment end points: four edges from the optical centre to the
    image-plane corners, then the four sides of the image rectangle.
    """
    corners = back_project(camera, image_corners(camera), depth)
    apex = np.zeros(3)
    segs = [p for c in corners for p in (apex, c)]
    segs += [p for i in range(4) for p in (corners[i], corners[(i + 1) % 4])]
    return np.array(segs)


def image_plane_triangles(camera: Camera, depth: float) -> tuple[FloatArray, NDArray[np.int64]]:
    """Vertices (4, 3) [m] and faces (2, 3) of the image rectangle at ``depth`` [m], camera
    frame."""
    corners = back_project(camera, image_corners(camera), depth)
    return corners, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


def polyline_segments(points: ArrayLike) -> FloatArray:
    """A polyline (n, 3) as line segments (2(n-1), 3): p0 p1, p1 p2, ..."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return np.empty((0, 3))
    return np.stack([p[:-1], p[1:]], axis=1).reshape(-1, 3)


def tracks_segments(tracks: ArrayLike) -> FloatArray:
    """m polylines sampled together, (n, m, 3), as segments (2 m (n-1), 3) in time order:
    step 0 of every point, then step 1, ...; the first 2 m k rows draw the first k steps."""
    t = np.asarray(tracks, dtype=np.float64)
    if t.ndim != 3 or t.shape[2] != 3:
        raise InvalidInputError(f"tracks must have shape (n, m, 3), got {t.shape}")
    if len(t) < 2:
        return np.empty((0, 3))
    return np.stack([t[:-1], t[1:]], axis=2).reshape(-1, 3)


def grid_segments(lo: ArrayLike, hi: ArrayLike, spacing: float, z: float = 0.0) -> FloatArray:
    """Segments (2k, 3) [m] of a square grid on the plane z covering [lo, hi] (x, y) [m],
    lines on multiples of ``spacing`` [m]."""
    lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    xs = np.arange(np.floor(lo_a[0] / spacing), np.ceil(hi_a[0] / spacing) + 1) * spacing
    ys = np.arange(np.floor(lo_a[1] / spacing), np.ceil(hi_a[1] / spacing) + 1) * spacing
    segs = [p for x in xs for p in ((x, ys[0], z), (x, ys[-1], z))]
    segs += [p for y in ys for p in ((xs[0], y, z), (xs[-1], y, z))]
    return np.array(segs, dtype=np.float64)


def cross_segments(camera: Camera, pixels: ArrayLike, depth: float, half_px: float) -> FloatArray:
    """Segments (4n, 3) [m] of '+' marks of half-size ``half_px`` [px] at pixels (n, 2), camera
    frame."""
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    offsets = np.array([[-half_px, 0.0], [half_px, 0.0], [0.0, -half_px], [0.0, half_px]])
    ends = (uv[:, None, :] + offsets[None]).reshape(-1, 2)
    return back_project(camera, ends, depth)


def clip_line_to_image(line: ArrayLike, width: float, height: float) -> FloatArray | None:
    """End points (2, 2) [px] of the image line a u + b v + c = 0 inside [0, w] x [0, h], or
    None."""
    a, b, c = (float(x) for x in np.asarray(line, dtype=np.float64).reshape(3))
    pts: list[tuple[float, float]] = []
    if abs(b) > 1e-12:
        for u in (0.0, width):
            v = -(a * u + c) / b
            if 0.0 <= v <= height:
                pts.append((u, v))
    if abs(a) > 1e-12:
        for v in (0.0, height):
            u = -(b * v + c) / a
            if 0.0 <= u <= width:
                pts.append((u, v))
    if len(pts) < 2:
        return None
    arr = np.array(pts)
    # The two points furthest apart (corners can appear twice).
    d = np.linalg.norm(arr[:, None] - arr[None], axis=2)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    if d[i, j] < 1e-9:
        return None
    return arr[[i, j]]


def epipolar_lines(
    F: ArrayLike, left_px: ArrayLike, right_px: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    r"""Epipolar lines (a, b, c) of one stereo match, paper convention
    :math:`\tilde s_l^\top F \tilde s_r = 0`.

    Returns:
        (line in the left image, line in the right image): the left line is
        :math:`F \tilde s_r` (where the left match must lie), the right one
        :math:`F^\top \tilde s_l`.
    """
    Fm = np.asarray(F, dtype=np.float64).reshape(3, 3)
    sl = np.append(np.asarray(left_px, dtype=np.float64).reshape(2), 1.0)
    sr = np.append(np.asarray(right_px, dtype=np.float64).reshape(2), 1.0)
    return Fm @ sr, Fm.T @ sl


def view_pixels(
    eye: ArrayLike,
    target: ArrayLike,
    points_world: ArrayLike,
    width: int,
    height: int,
    fov_deg: float,
    up: ArrayLike = (0.0, 0.0, 1.0),
) -> FloatArray:
    """Pixels (n, 2) [px] of world points in a look-at perspective view (three.js convention).

    The view looks from ``eye`` [m] at ``target`` [m] with ``up`` up and a vertical field of
    view ``fov_deg`` [deg]; (0, 0) is the top-left corner. Points behind the eye get NaN.
    """
    e = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - e
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, dtype=np.float64))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3) - e
    pc = p @ np.column_stack([r, -u, f])  # optical frame: x right, y down, z forward
    focal = 0.5 * height / np.tan(0.5 * np.radians(fov_deg))
    K = np.array([[focal, 0.0, 0.5 * width], [0.0, focal, 0.5 * height], [0.0, 0.0, 1.0]])
    with np.errstate(divide="ignore", invalid="ignore"):
        px = pinhole_pixels(pc, K)
    px[pc[:, 2] <= 1e-9] = np.nan
    return px
