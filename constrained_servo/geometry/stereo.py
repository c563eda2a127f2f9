r"""A fixed, calibrated stereo rig: features, image Jacobian, epipolar geometry.

Feature layout (binding): :math:`s_i = (u^l_i, v^l_i, u^r_i, v^r_i)`, stacked
over the m points into a vector of length 4m.
"""

from __future__ import annotations

from functools import cached_property
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array, as_feature_vector, as_points
from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..exceptions import InvalidInputError, UnknownNameError, VisibilityError
from .camera import Camera, pinhole_pixels, pixel_rates, screw_jacobian
from .epipolar import fundamental_matrix

CameraName = Literal["left", "right"]
CAMERA_NAMES: tuple[CameraName, ...] = ("left", "right")


class FeaturesAndJacobian(NamedTuple):
    """Features s (4m,) [px], image Jacobian J (4m, 6) and depths (2, m) [m]."""

    features: FloatArray
    jacobian: FloatArray
    depths: FloatArray


class PointImages(NamedTuple):
    """Points seen by both cameras (see :meth:`StereoRig.project_with_rates`)."""

    pixels: FloatArray
    """(m, 2, 2) pixel (u, v) of each point in the left and right camera [px]."""
    depths: FloatArray
    """(m, 2) depth of each point in the left and right camera [m]."""
    rates: FloatArray
    """(m, 2, 2, 3) pixel velocity per world displacement of the point [px/m]."""


def camera_rows(camera: CameraName | str, m: int) -> NDArray[np.intp]:
    """Indices of one camera's 2m features inside the 4m stereo vector."""
    if camera not in CAMERA_NAMES:
        raise UnknownNameError(
            f"unknown camera {camera!r}; valid choices: {', '.join(CAMERA_NAMES)}"
        )
    offset = 0 if camera == "left" else 2
    base = 4 * np.arange(m)[:, None] + offset + np.arange(2)[None, :]
    return base.reshape(-1)


class StereoRig:
    """Two fixed calibrated cameras.

    Args:
        left: The left camera (its pixels come first in every point's block).
        right: The right camera.
    """

    def __init__(self, left: Camera, right: Camera) -> None:
        if not isinstance(left, Camera) or not isinstance(right, Camera):
            raise InvalidInputError(
                f"StereoRig expects two Camera instances, got {type(left).__name__} "
                f"and {type(right).__name__}"
            )
        self.left = left
        self.right = right
        # Stacked per-camera data so one vectorised pass serves both cameras.
        self._R = np.stack([left.rotation, right.rotation])  # (2, 3, 3)
        self._C = np.stack([left.center, right.center])  # (2, 3)
        self._K = np.stack([left.K, right.K])  # (2, 3, 3)
        self.principal_points = np.stack([left.K[:2, 2], right.K[:2, 2]])
        """(2, 2) principal point (c_x, c_y) of the left and right camera [px]."""
        # Projection of both cameras in one product: H = p @ lin + off, (m, 6).
        proj = [
            cam.K @ np.hstack([cam.rotation.T, (-cam.rotation.T @ cam.center)[:, None]])
            for cam in (left, right)
        ]
        self.projection_rows = np.hstack([P[:, :3].T for P in proj])
        """(3, 6) linear part of both projections: homogeneous pixels H = p @ rows + offsets."""
        self.projection_offsets = np.concatenate([P[:, 3] for P in proj])
        """(6,) constant part of both projections [px]."""
        self.pixel_rows = np.stack([cam.K[:2, :2] @ cam.rotation.T[:2] for cam in (left, right)])
        """(2, 2, 3) K_2x2 R^T[0:2] per camera: pixel rows of a world displacement [px]."""
        self.optical_axes = np.stack([left.rotation[:, 2], right.rotation[:, 2]])
        """(2, 3) optical axis of each camera in the world [-]."""
        self._sizes = np.array([[left.width, left.height], [right.width, right.height]], float)
        self.F  # noqa: B018 -- fail early on a degenerate rig

    @cached_property
    def F(self) -> FloatArray:
        """Fundamental matrix, paper convention, unit Frobenius norm."""
        return fundamental_matrix(self.left, self.right)

    def with_fundamental(self, F: ArrayLike) -> StereoRig:
        """The same cameras with another fundamental matrix (e.g. estimated from images).

        The controller takes G and P from ``rig.F``; the image Jacobian still comes from the
        cameras. F is normalised to unit Frobenius norm (paper convention, left on the left).
        """
        F = as_array(F, "F", (3, 3))
        norm = float(np.linalg.norm(F))
        if not norm > 0.0:
            raise InvalidInputError("F must not be zero")
        rig = StereoRig(self.left, self.right)
        rig.__dict__["F"] = F / norm  # overrides the cached property
        return rig

    @property
    def baseline(self) -> float:
        """Distance between the optical centres [m]."""
        return float(np.linalg.norm(self.right.center - self.left.center))

    def camera(self, name: CameraName | str) -> Camera:
        """The camera called ``name`` ('left' or 'right')."""
        if name not in CAMERA_NAMES:
            raise UnknownNameError(
                f"unknown camera {name!r}; valid choices: {', '.join(CAMERA_NAMES)}"
            )
        return self.left if name == "left" else self.right

    # -- features --------------------------------------------------------------
    def _camera_coords(self, p: FloatArray) -> FloatArray:
        return np.matmul(p[None, :, :] - self._C[:, None, :], self._R)  # (2, m, 3)

    def features(self, points_world: ArrayLike, check: bool = True) -> FloatArray:
        """Stereo features (4m,) [px] of world points.

        Raises:
            VisibilityError: with ``check``, if a point is behind a camera.
        """
        p = as_points(points_world, "points_world")
        pc = self._camera_coords(p)
        if check:
            check_depths(pc[:, :, 2])
        return self._pixels(pc).transpose(1, 0, 2).reshape(-1)

    def _pixels(self, pc: FloatArray) -> FloatArray:
        return pinhole_pixels(pc, self._K)  # (2, m, 2)

    def image_jacobian(self, points_world: ArrayLike, tool_origin: ArrayLike) -> FloatArray:
        """Image Jacobian (4m, 6) w.r.t. the tool screw (v, w), world-aligned at ``tool_origin``."""
        p = as_points(points_world, "points_world")
        o = as_array(tool_origin, "tool_origin", (3,))
        return self.features_and_jacobian(p, o).jacobian

    def project_with_rates(self, points_world: FloatArray, check: bool = True) -> PointImages:
        r"""Pixels, depths and pixel rates of world points in both cameras (inputs unchecked:
        hot path). The one numpy implementation of the projection and its derivative.

        Per camera, with projection rows :math:`K R^\top`, the pixel velocity of a
        world displacement is :math:`(M - d\, r_3^\top)/Z` where
        :math:`M = K_{2\times2} R^\top_{[0:2]}`, d the pixel minus the principal
        point and :math:`r_3` the optical axis: the classic interaction matrix,
        without forming it in the camera frame.

        Raises:
            VisibilityError: with ``check``, if a point is behind a camera.
        """
        H = (points_world @ self.projection_rows + self.projection_offsets).reshape(-1, 2, 3)
        Z = H[:, :, 2]
        if check and not _min(Z, axis=None) > MIN_DEPTH:
            check_depths(Z.T)
        inv_z = 1.0 / Z
        pix = H[:, :, :2] * inv_z[:, :, None]  # (m, 2, 2)
        # (m, 2 cameras, 2 rows, 3): pixel velocity per world displacement of the point
        A = pixel_rates(pix, inv_z, self.pixel_rows, self.principal_points, self.optical_axes)
        return PointImages(pix, Z, A)

    def features_and_jacobian(
        self, points_world: FloatArray, tool_origin: FloatArray, check: bool = True
    ) -> FeaturesAndJacobian:
        """Features and image Jacobian in one vectorised pass (inputs unchecked: hot path);
        the pixel rates of :meth:`project_with_rates` times the point's twist map."""
        m = points_world.shape[0]
        pix, Z, A = self.project_with_rates(points_world, check)
        # A point moves by [I | -[r]x] T with r = p - o.
        J = screw_jacobian(A.reshape(m, 4, 3), points_world - tool_origin)
        return FeaturesAndJacobian(pix.reshape(-1), J.reshape(-1, 6), Z.T)

    def in_images(self, s: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """(m, 2) mask: is point i inside camera c's image with ``margin`` [px]."""
        uv = as_feature_vector(s, "s").reshape(-1, 2, 2)
        return np.all((uv >= margin) & (uv <= self._sizes[None] - margin), axis=2)

    def in_view(self, points_world: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """(m, 2) mask: is point i in front of camera c and inside its image with ``margin``
        [px] (the border convention of :meth:`in_images`): what a camera can see at all."""
        p = as_points(points_world, "points_world")
        pc = self._camera_coords(p)  # (2, m, 3)
        front = pc[:, :, 2] > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = self._pixels(pc)  # (2, m, 2)
            inside = np.all((uv >= margin) & (uv <= self._sizes[:, None, :] - margin), axis=2)
        return (front & inside).T

    def check_visible(self, points_world: ArrayLike, margin: float = 0.0) -> None:
        """Raise :class:`VisibilityError` unless every point is visible in both images."""
        s = self.features(points_world, check=True)
        mask = self.in_images(s, margin)
        if not np.all(mask):
            bad = [(int(i), CAMERA_NAMES[c]) for i, c in zip(*np.nonzero(~mask))]
            raise VisibilityError(f"(point, camera) pairs outside the image: {bad}")

    def triangulate(self, s: ArrayLike) -> FloatArray:
        """Linear (DLT) triangulation of stereo features into world points (m, 3) [m]."""
        uv = as_feature_vector(s, "s").reshape(-1, 2, 2)
        lin, off = self.projection_rows, self.projection_offsets
        Pm = np.stack(
            [
                np.hstack([lin[:, 3 * c : 3 * c + 3].T, off[3 * c : 3 * c + 3, None]])
                for c in range(2)
            ]
        )  # (2, 3, 4): K [R^T | -R^T c] per camera
        rows = uv[:, :, :, None] * Pm[None, :, 2:3, :] - Pm[None, :, :2, :]  # (m, 2, 2, 4)
        A = rows.reshape(-1, 4, 4)
        _, _, vt = np.linalg.svd(A)
        X = vt[:, -1, :]
        return X[:, :3] / X[:, 3:4]


_min = np.minimum.reduce


def check_depths(Z: FloatArray) -> None:
    """Raise :class:`VisibilityError` naming the (point, camera) pairs of depths Z (2, m) [m]
    at or below :data:`~constrained_servo.constants.MIN_DEPTH`."""
    if np.any(Z <= MIN_DEPTH):
        cams, pts = np.nonzero(Z <= MIN_DEPTH)
        pairs = [(int(i), CAMERA_NAMES[c]) for c, i in zip(cams, pts)]
        raise VisibilityError(f"(point, camera) pairs behind the camera: {pairs}")
