r"""Pinhole camera with an optical frame: z forward, x right, y down, and OpenCV's lens model.

A world point :math:`p` maps to camera coordinates
:math:`(X, Y, Z) = R^\top (p - c)` with :math:`(R, c)` = ``world_T_camera``,
to the normalised coordinates :math:`(x, y) = (X/Z, Y/Z)`, through the lens distortion
(OpenCV's model, coefficients :math:`(k_1, k_2, p_1, p_2, k_3)`, :math:`r^2 = x^2 + y^2`)

.. math::
    x_d = x (1 + k_1 r^2 + k_2 r^4 + k_3 r^6) + 2 p_1 x y + p_2 (r^2 + 2 x^2) \\
    y_d = y (1 + k_1 r^2 + k_2 r^4 + k_3 r^6) + p_1 (r^2 + 2 y^2) + 2 p_2 x y

and to the pixel :math:`K (x_d, y_d, 1)`. Zero coefficients (the default) are a pinhole.

Only :meth:`Camera.project` (and what is built on it: :meth:`Camera.visible`,
:meth:`Camera.check_visible`) sees the lens. The image Jacobian
(:meth:`Camera.point_jacobian`), the stereo features and the epipolar geometry of
:class:`~constrained_servo.geometry.stereo.StereoRig` are pinhole: the laws work on undistorted
pixels, and the vision layer undistorts detected corners before they reach them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array, as_points, in_range, positive_int
from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..exceptions import CameraError, VisibilityError

#: Number of lens coefficients: OpenCV's (k1, k2, p1, p2, k3).
DISTORTION_SIZE = 5


def as_distortion(value: ArrayLike | None, name: str = "distortion") -> FloatArray:
    """``value`` as OpenCV's 5 lens coefficients (k1, k2, p1, p2, k3) [-]; None: zeros.

    Raises:
        CameraError: not a finite sequence of exactly 5 numbers.
    """
    if value is None:
        return np.zeros(DISTORTION_SIZE)
    try:
        d = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CameraError(
            f"{name} must be {DISTORTION_SIZE} numbers (k1, k2, p1, p2, k3), got {value!r}"
        ) from e
    if d.shape != (DISTORTION_SIZE,):
        raise CameraError(
            f"{name} must be {DISTORTION_SIZE} numbers (k1, k2, p1, p2, k3), "
            f"got {d.size} (shape {d.shape})"
        )
    if not np.all(np.isfinite(d)):
        raise CameraError(f"{name} must be finite, got {d.tolist()}")
    return d.copy()


def distort_normalized(xy: FloatArray, distortion: FloatArray) -> FloatArray:
    """OpenCV's lens model on normalised coordinates (m, 2) -> distorted (m, 2) [-]."""
    k1, k2, p1, p2, k3 = distortion
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy2 = 2.0 * x * y
    out = np.empty_like(xy)
    out[:, 0] = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
    out[:, 1] = y * radial + p1 * (r2 + 2.0 * y * y) + p2 * xy2
    return out


class Projection(NamedTuple):
    """Pixels and depths of a set of points in one camera."""

    pixels: FloatArray
    """(m, 2) pixel coordinates (u, v) [px]."""
    depths: FloatArray
    """(m,) depth Z along the optical axis [m]."""


def _as_pose(world_T_camera: ArrayLike | pin.SE3) -> FloatArray:
    if isinstance(world_T_camera, pin.SE3):
        return np.array(world_T_camera.homogeneous, dtype=np.float64)
    T = as_array(world_T_camera, "world_T_camera", (4, 4))
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise CameraError("world_T_camera rotation block is not a rotation matrix")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise CameraError(f"world_T_camera last row must be [0, 0, 0, 1], got {T[3]}")
    return T.copy()


@dataclass(frozen=True)
class Camera:
    """A calibrated camera fixed in the world: pinhole intrinsics and an optional lens.

    Args:
        K: (3, 3) upper-triangular intrinsics [px].
        world_T_camera: Camera pose in the world, 4x4 array or ``pin.SE3``.
        width: Image width [px].
        height: Image height [px].
        distortion: OpenCV's lens coefficients (k1, k2, p1, p2, k3) [-]; None or zeros: an
            ideal pinhole (then :meth:`project` does no distortion work at all).
    """

    K: FloatArray
    world_T_camera: FloatArray
    width: int
    height: int
    distortion: FloatArray = field(default_factory=lambda: np.zeros(DISTORTION_SIZE))
    has_distortion: bool = field(init=False, repr=False, default=False)
    K_inv: FloatArray = field(init=False, repr=False)
    rotation: FloatArray = field(init=False, repr=False)
    center: FloatArray = field(init=False, repr=False)

    def __init__(
        self,
        K: ArrayLike,
        world_T_camera: ArrayLike | pin.SE3,
        width: int,
        height: int,
        distortion: ArrayLike | None = None,
    ) -> None:
        K_arr = as_array(K, "K", (3, 3))
        if abs(np.linalg.det(K_arr)) < 1e-12 or K_arr[0, 0] <= 0 or K_arr[1, 1] <= 0:
            raise CameraError(f"K must be invertible with positive focal lengths, got\n{K_arr}")
        if not np.allclose(K_arr[2], [0.0, 0.0, 1.0]) or K_arr[1, 0] != 0 or K_arr[2, 0] != 0:
            raise CameraError(f"K must be upper triangular with last row [0, 0, 1], got\n{K_arr}")
        positive_int(width, "image size: width [px]", error=CameraError)
        positive_int(height, "image size: height [px]", error=CameraError)
        T = _as_pose(world_T_camera)
        dist = as_distortion(distortion)
        object.__setattr__(self, "K", K_arr)
        object.__setattr__(self, "distortion", dist)
        object.__setattr__(self, "has_distortion", bool(np.any(dist != 0.0)))
        object.__setattr__(self, "world_T_camera", T)
        object.__setattr__(self, "width", int(width))
        object.__setattr__(self, "height", int(height))
        object.__setattr__(self, "K_inv", np.linalg.inv(K_arr))
        object.__setattr__(self, "rotation", T[:3, :3].copy())
        object.__setattr__(self, "center", T[:3, 3].copy())

    @classmethod
    def from_fov(
        cls,
        fov_deg: float,
        width: int,
        height: int,
        world_T_camera: ArrayLike | pin.SE3,
        distortion: ArrayLike | None = None,
    ) -> Camera:
        """Build a camera with square pixels and horizontal field of view ``fov_deg`` [deg]
        (of the pinhole model, before distortion)."""
        in_range(
            fov_deg, "fov_deg [deg]", 0.0, 180.0, low_open=True, high_open=True, error=CameraError
        )
        f = 0.5 * width / np.tan(0.5 * np.radians(fov_deg))
        K = np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])
        return cls(K, world_T_camera, width, height, distortion)

    def pinhole(self) -> Camera:
        """The same camera without its lens (zero distortion): what the laws model."""
        if not self.has_distortion:
            return self
        return Camera(self.K, self.world_T_camera, self.width, self.height)

    def with_distortion(self, distortion: ArrayLike | None) -> Camera:
        """The same camera with other lens coefficients (k1, k2, p1, p2, k3) [-]."""
        return Camera(self.K, self.world_T_camera, self.width, self.height, distortion)

    def to_camera(self, points_world: ArrayLike) -> FloatArray:
        """Points in camera coordinates, (m, 3) [m]."""
        p = as_points(points_world, "points_world")
        return (p - self.center) @ self.rotation

    def project(self, points_world: ArrayLike, check: bool = True) -> Projection:
        """Project world points to pixels, through the lens (as ``cv2.projectPoints``).

        Args:
            points_world: (m, 3) or (3,) points in the world [m].
            check: Raise :class:`VisibilityError` for points not strictly in front.
        """
        pc = self.to_camera(points_world)
        Z = pc[:, 2]
        if check and np.any(Z <= MIN_DEPTH):
            bad = np.flatnonzero(Z <= MIN_DEPTH).tolist()
            raise VisibilityError(f"points {bad} are behind the camera (depths {Z[bad]})")
        pixels = pinhole_pixels(pc, self.K, self.distortion if self.has_distortion else None)
        return Projection(pixels, Z)

    def in_image(self, pixels: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """Which pixels lie inside the image with ``margin`` [px] to the border."""
        uv = np.atleast_2d(np.asarray(pixels, dtype=np.float64))
        return (
            (uv[:, 0] >= margin)
            & (uv[:, 0] <= self.width - margin)
            & (uv[:, 1] >= margin)
            & (uv[:, 1] <= self.height - margin)
        )

    def visible(self, points_world: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """Which points are in front of the camera and inside the image."""
        proj = self.project(points_world, check=False)
        return (proj.depths > MIN_DEPTH) & self.in_image(proj.pixels, margin)

    def check_visible(self, points_world: ArrayLike, margin: float = 0.0) -> None:
        """Raise :class:`VisibilityError` unless every point is visible."""
        proj = self.project(points_world, check=True)
        inside = self.in_image(proj.pixels, margin)
        if not np.all(inside):
            bad = np.flatnonzero(~inside).tolist()
            raise VisibilityError(
                f"points {bad} project outside the {self.width}x{self.height} image: "
                f"{proj.pixels[bad].round(1).tolist()}"
            )

    def point_jacobian(self, points_world: ArrayLike, tool_origin: ArrayLike) -> FloatArray:
        r"""Pixel velocity of tool-fixed points w.r.t. the tool screw, (m, 2, 6), pinhole.

        .. math::
            \dot s = \mathrm{diag}(f_x, f_y) \frac{1}{Z}
            \begin{bmatrix}1 & 0 & -x\\ 0 & 1 & -y\end{bmatrix} R^\top
            \left[ I_3 \mid -[p - o]_\times \right] T

        with :math:`T = (v, \omega)` in world-aligned axes at the tool origin ``o``.
        A general K (skew, principal point) is handled exactly: the 2x2 block of K
        multiplies the normalised-coordinate velocity. The lens is ignored: this is the
        Jacobian of the undistorted pixels the laws work on.
        """
        p = as_points(points_world, "points_world")
        o = as_array(tool_origin, "tool_origin", (3,))
        pc = (p - self.center) @ self.rotation
        Z = pc[:, 2]
        if np.any(Z <= MIN_DEPTH):
            raise VisibilityError(
                f"points {np.flatnonzero(Z <= MIN_DEPTH).tolist()} are behind the camera"
            )
        return _point_jacobian(self.K, self.rotation, pc, p - o)

    def look_at_pose(self) -> pin.SE3:
        """The pose as ``pin.SE3``."""
        return pin.SE3(self.world_T_camera)


def pinhole_pixels(
    points_camera: FloatArray, K: FloatArray, distortion: FloatArray | None = None
) -> FloatArray:
    """Pixels (..., m, 2) [px] of camera-frame points (..., m, 3) [m]: the one numpy pinhole.

    ``K (x_d, y_d, 1)`` with ``(x, y) = (X/Z, Y/Z)`` through the lens when ``distortion``
    (OpenCV's 5 coefficients, for (m, 3) points) is given. ``K`` is (3, 3), or stacked
    (c, 3, 3) for points (c, m, 3) of c cameras. Inputs unchecked (hot path): depths at or
    below zero give meaningless (or inf/NaN) pixels.
    """
    xy = points_camera[..., :2] / points_camera[..., 2:3]
    if distortion is not None:
        xy = distort_normalized(xy, distortion)
    return np.matmul(xy, np.swapaxes(K[..., :2, :2], -1, -2)) + K[..., None, :2, 2]


def pixel_rates(
    pixels: FloatArray,
    inv_depths: FloatArray,
    pixel_rows: FloatArray,
    principal_points: FloatArray,
    optical_axes: FloatArray,
) -> FloatArray:
    r"""Pixel velocity per world displacement of the point, (..., 2, 3) [px/m], pinhole.

    :math:`(M - d\, r_3^\top)/Z` with :math:`M = K_{2\times2} R^\top_{[0:2]}`
    (``pixel_rows``, (..., 2, 3)), d the pixel (``pixels``, (..., 2)) minus the principal
    point (``principal_points``, (..., 2)), :math:`r_3` the optical axis in the world
    (``optical_axes``, (..., 3)) and Z the depth (``inv_depths`` = 1/Z, (...) [1/m], as the
    pixels were computed with it): the classic interaction matrix, without forming it in the
    camera frame. Leading axes broadcast (points, cameras).
    """
    d = pixels - principal_points
    out: FloatArray = (pixel_rows - d[..., :, None] * optical_axes[..., None, :]) * inv_depths[
        ..., None, None
    ]
    return out


def point_twist_map(offsets: FloatArray) -> FloatArray:
    r"""The map :math:`[I_3 \mid -[r]_\times]`, (m, 3, 6): velocity of a point at offset
    r (``offsets``, (m, 3) [m]) from the tool origin per tool screw (v, w).

    The 3x6 map is affine in r: built as one product, ``r @ _TWIST_MAP + _TWIST_OFFSET``.
    """
    m = offsets.shape[0]
    out: FloatArray = (offsets @ _TWIST_MAP + _TWIST_OFFSET).reshape(m, 3, 6)
    return out


def screw_jacobian(rates: FloatArray, offsets: FloatArray) -> FloatArray:
    """Image Jacobian per point w.r.t. the tool screw (v, w), (m, k, 6): pixel ``rates``
    (m, k, 3) [px/m] (k = 2 rows per camera) times :func:`point_twist_map` of the points'
    ``offsets`` (m, 3) [m] from the tool origin."""
    out: FloatArray = np.matmul(rates, point_twist_map(offsets))
    return out


def _point_jacobian(K: FloatArray, R: FloatArray, pc: FloatArray, r: FloatArray) -> FloatArray:
    """Unchecked core of :meth:`Camera.point_jacobian`; r = p - o in world axes."""
    pixels = pinhole_pixels(pc, K)
    rates = pixel_rates(pixels, 1.0 / pc[:, 2], K[:2, :2] @ R.T[:2], K[:2, 2], R[:, 2])
    return screw_jacobian(rates, r)


# vec([I | -[r]x]) = r @ _TWIST_MAP + _TWIST_OFFSET (row-major 3x6), with
# -[r]x = [[0, r3, -r2], [-r3, 0, r1], [r2, -r1, 0]].
_TWIST_MAP = np.zeros((3, 18))
for _row, _col, _src, _sign in (
    (0, 1, 2, 1.0),
    (0, 2, 1, -1.0),
    (1, 0, 2, -1.0),
    (1, 2, 0, 1.0),
    (2, 0, 1, 1.0),
    (2, 1, 0, -1.0),
):
    _TWIST_MAP[_src, 6 * _row + 3 + _col] = _sign
_TWIST_OFFSET = np.hstack([np.eye(3), np.zeros((3, 3))]).reshape(-1)


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> pin.SE3:
    """Pose of a camera at ``eye`` [m] looking at ``target`` [m] (optical frame: z forward, y down).

    ``up`` is the world direction that should appear upward in the image.
    """
    e = as_array(eye, "eye", (3,))
    t = as_array(target, "target", (3,))
    u = as_array(up, "up", (3,))
    z = t - e
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise CameraError("look_at: eye and target coincide")
    z = z / n
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9:
        raise CameraError("look_at: viewing direction is parallel to 'up'; choose another up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pin.SE3(np.column_stack([x, y, z]), e)
