r"""Pinhole camera with an optical frame: z forward, x right, y down.

A world point :math:`p` maps to camera coordinates
:math:`(X, Y, Z) = R^\top (p - c)` with :math:`(R, c)` = ``world_T_camera``,
and to the pixel :math:`K (X/Z, Y/Z, 1)`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array, as_points
from ..constants import MIN_DEPTH
from ..exceptions import CameraError, VisibilityError

FloatArray = NDArray[np.float64]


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
    """A calibrated pinhole camera fixed in the world.

    Args:
        K: (3, 3) upper-triangular intrinsics [px].
        world_T_camera: Camera pose in the world, 4x4 array or ``pin.SE3``.
        width: Image width [px].
        height: Image height [px].
    """

    K: FloatArray
    world_T_camera: FloatArray
    width: int
    height: int
    K_inv: FloatArray = field(init=False, repr=False)
    rotation: FloatArray = field(init=False, repr=False)
    center: FloatArray = field(init=False, repr=False)

    def __init__(
        self, K: ArrayLike, world_T_camera: ArrayLike | pin.SE3, width: int, height: int
    ) -> None:
        K_arr = as_array(K, "K", (3, 3))
        if abs(np.linalg.det(K_arr)) < 1e-12 or K_arr[0, 0] <= 0 or K_arr[1, 1] <= 0:
            raise CameraError(f"K must be invertible with positive focal lengths, got\n{K_arr}")
        if not np.allclose(K_arr[2], [0.0, 0.0, 1.0]) or K_arr[1, 0] != 0 or K_arr[2, 0] != 0:
            raise CameraError(f"K must be upper triangular with last row [0, 0, 1], got\n{K_arr}")
        if int(width) <= 0 or int(height) <= 0:
            raise CameraError(f"image size must be positive, got {width}x{height}")
        T = _as_pose(world_T_camera)
        object.__setattr__(self, "K", K_arr)
        object.__setattr__(self, "world_T_camera", T)
        object.__setattr__(self, "width", int(width))
        object.__setattr__(self, "height", int(height))
        object.__setattr__(self, "K_inv", np.linalg.inv(K_arr))
        object.__setattr__(self, "rotation", T[:3, :3].copy())
        object.__setattr__(self, "center", T[:3, 3].copy())

    @classmethod
    def from_fov(
        cls, fov_deg: float, width: int, height: int, world_T_camera: ArrayLike | pin.SE3
    ) -> Camera:
        """Build a camera with square pixels and horizontal field of view ``fov_deg`` [deg]."""
        if not 0.0 < fov_deg < 180.0:
            raise CameraError(f"fov_deg must be in (0, 180), got {fov_deg}")
        f = 0.5 * width / np.tan(0.5 * np.radians(fov_deg))
        K = np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])
        return cls(K, world_T_camera, width, height)

    def to_camera(self, points_world: ArrayLike) -> FloatArray:
        """Points in camera coordinates, (m, 3) [m]."""
        p = as_points(points_world, "points_world")
        return (p - self.center) @ self.rotation

    def project(self, points_world: ArrayLike, check: bool = True) -> Projection:
        """Project world points to pixels.

        Args:
            points_world: (m, 3) or (3,) points in the world [m].
            check: Raise :class:`VisibilityError` for points not strictly in front.
        """
        pc = self.to_camera(points_world)
        Z = pc[:, 2]
        if check and np.any(Z <= MIN_DEPTH):
            bad = np.flatnonzero(Z <= MIN_DEPTH).tolist()
            raise VisibilityError(f"points {bad} are behind the camera (depths {Z[bad]})")
        xy = pc[:, :2] / Z[:, None]
        pixels = xy @ self.K[:2, :2].T + self.K[:2, 2]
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

    def point_jacobian(
        self, points_world: ArrayLike, tool_origin: ArrayLike
    ) -> FloatArray:
        r"""Pixel velocity of tool-fixed points w.r.t. the tool screw, (m, 2, 6).

        .. math::
            \dot s = \mathrm{diag}(f_x, f_y) \frac{1}{Z}
            \begin{bmatrix}1 & 0 & -x\\ 0 & 1 & -y\end{bmatrix} R^\top
            \left[ I_3 \mid -[p - o]_\times \right] T

        with :math:`T = (v, \omega)` in world-aligned axes at the tool origin ``o``.
        A general K (skew, principal point) is handled exactly: the 2x2 block of K
        multiplies the normalised-coordinate velocity.
        """
        p = as_points(points_world, "points_world")
        o = as_array(tool_origin, "tool_origin", (3,))
        pc = (p - self.center) @ self.rotation
        Z = pc[:, 2]
        if np.any(Z <= MIN_DEPTH):
            raise VisibilityError(f"points {np.flatnonzero(Z <= MIN_DEPTH).tolist()} are behind the camera")
        return _point_jacobian(self.K[:2, :2], self.rotation, pc, p - o)

    def look_at_pose(self) -> pin.SE3:
        """The pose as ``pin.SE3``."""
        return pin.SE3(self.world_T_camera)


def _point_jacobian(K2: FloatArray, R: FloatArray, pc: FloatArray, r: FloatArray) -> FloatArray:
    """Unchecked core of :meth:`Camera.point_jacobian`; r = p - o in world axes."""
    Z = pc[:, 2]
    inv_z = 1.0 / Z
    m = pc.shape[0]
    # d(x, y)/d(p_cam) = (1/Z) [[1, 0, -x], [0, 1, -y]]
    L = np.zeros((m, 2, 3))
    L[:, 0, 0] = inv_z
    L[:, 1, 1] = inv_z
    L[:, :, 2] = -pc[:, :2] * (inv_z * inv_z)[:, None]
    A = np.einsum("ij,mjk,lk->mil", K2, L, R)  # (m, 2, 3): pixel / world displacement
    out = np.empty((m, 2, 6))
    out[:, :, :3] = A
    # Row i of A (-[r]x) is r x a_i, since a . (e_k x r) = e_k . (r x a).
    out[:, :, 3:] = np.cross(r[:, None, :], A)
    return out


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
