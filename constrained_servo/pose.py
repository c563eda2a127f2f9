"""Tool pose from images: stereo triangulation + rigid fit, or monocular PnP (OpenCV)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from ._checks import as_array
from .camera import Camera
from .exceptions import PoseEstimationError, ShapeError
from .stereo import StereoRig


def fit_rigid_transform(points_world: ArrayLike, points_tool: ArrayLike) -> pin.SE3:
    """world_T_tool minimising sum |world_T_tool * p_tool - p_world|^2 (Kabsch, via scipy)."""
    a = as_array(points_world, "points_world", (None, 3))
    b = as_array(points_tool, "points_tool", (a.shape[0], 3))
    if a.shape[0] < 3:
        raise ShapeError(f"a rigid fit needs at least 3 points, got {a.shape[0]}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    rot, _ = Rotation.align_vectors(a - ca, b - cb)
    R = rot.as_matrix()
    return pin.SE3(R, ca - R @ cb)


def estimate_tool_pose(rig: StereoRig, s: ArrayLike, points_tool: ArrayLike) -> pin.SE3:
    """world_T_tool from stereo features: triangulate each point, then fit the tool model."""
    return fit_rigid_transform(rig.triangulate(s), points_tool)


def _coplanar(points: np.ndarray, tol: float = 1e-6) -> bool:
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    return bool(sv[-1] <= tol * max(sv[0], 1e-12))


def estimate_tool_pose_monocular(
    camera: Camera, pixels: ArrayLike, points_tool: ArrayLike
) -> pin.SE3:
    """world_T_tool from one camera's pixels (m, 2) [px] of the known tool points (PnP).

    Coplanar points use OpenCV's IPPE, whose planar solution can flip about a
    plane parallel to the image (the paper's monocular peaks); others use SQPnP.
    """
    import cv2  # optional at import time of the package: only pose estimation needs it

    uv = as_array(pixels, "pixels", (None, 2))
    pts = as_array(points_tool, "points_tool", (uv.shape[0], 3))
    if uv.shape[0] < 4:
        raise ShapeError(f"monocular pose estimation needs at least 4 points, got {uv.shape[0]}")
    flag = cv2.SOLVEPNP_IPPE if _coplanar(pts) else cv2.SOLVEPNP_SQPNP
    try:
        ok, rvec, tvec = cv2.solvePnP(pts, uv, camera.K, None, flags=flag)
    except cv2.error as e:
        raise PoseEstimationError(f"solvePnP failed: {e}") from e
    if not ok:
        raise PoseEstimationError("solvePnP found no pose for the given pixels")
    camera_T_tool = pin.SE3(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    return pin.SE3(camera.world_T_camera) * camera_T_tool
