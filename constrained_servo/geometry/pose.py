"""Tool pose from images: stereo triangulation + rigid fit, or monocular PnP (OpenCV)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from .._checks import as_array
from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..exceptions import PoseEstimationError, ShapeError
from .camera import Camera
from .stereo import StereoRig


def fit_rigid_transform(points_world: ArrayLike, points_tool: ArrayLike) -> pin.SE3:
    """world_T_tool minimising ``sum |world_T_tool * p_tool - p_world|^2`` (Kabsch, via scipy)."""
    a = as_array(points_world, "points_world", (None, 3))
    b = as_array(points_tool, "points_tool", (a.shape[0], 3))
    if a.shape[0] < 3:
        raise ShapeError(f"a rigid fit needs at least 3 points, got {a.shape[0]}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    rot, _ = Rotation.align_vectors(a - ca, b - cb)
    R = rot.as_matrix()
    return pin.SE3(R, ca - R @ cb)


#: Smallest stereo disparity f b / Z [px] at which triangulation is trusted: below it one
#: pixel of noise moves a point by more than its own depth.
MIN_DISPARITY_PX = 2.0


def check_triangulation(rig: StereoRig, points_world: FloatArray) -> None:
    """Raise :class:`PoseEstimationError` naming the cause if triangulated points are unusable.

    Causes, in order: a baseline too short for the points' depth (the rays are nearly
    parallel, so noise puts the intersection anywhere, even behind the rig), then
    points whose rays meet behind a camera (a wrong stereo pair).
    """
    depths = np.stack(
        [(points_world - cam.center) @ cam.rotation[:, 2] for cam in (rig.left, rig.right)]
    )
    focal = 0.5 * (rig.left.K[0, 0] + rig.left.K[1, 1])
    z = float(np.median(np.abs(depths[0])))
    disparity = focal * rig.baseline / max(z, 1e-12)
    if not disparity >= MIN_DISPARITY_PX:
        raise PoseEstimationError(
            f"stereo triangulation is ill-conditioned: the baseline of {rig.baseline:.3g} m gives "
            f"a disparity of {disparity:.3g} px at the points' depth (~{z:.3g} m), below "
            f"{MIN_DISPARITY_PX:g} px; use a wider rig or jacobian='current'"
        )
    behind = np.flatnonzero(np.any(~(depths > MIN_DEPTH), axis=0))
    if behind.size:
        raise PoseEstimationError(
            f"the left and right rays of points {behind.tolist()} meet behind a camera: "
            "their features are not a stereo pair of one point (an outlier or swapped pair)"
        )


def estimate_tool_pose(rig: StereoRig, s: ArrayLike, points_tool: ArrayLike) -> pin.SE3:
    """world_T_tool from stereo features: triangulate each point, then fit the tool model.

    Raises:
        PoseEstimationError: the triangulation is ill-conditioned (baseline too short for
            the depth) or puts points behind a camera (see :func:`check_triangulation`).
    """
    pts = rig.triangulate(s)
    check_triangulation(rig, pts)
    return fit_rigid_transform(pts, points_tool)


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
    depth = pts @ camera_T_tool.rotation[2] + camera_T_tool.translation[2]
    if not np.all(depth > MIN_DEPTH):
        raise PoseEstimationError(
            f"solvePnP returned a pose with points {np.flatnonzero(~(depth > MIN_DEPTH)).tolist()} "
            "behind the camera: the pixels do not fit the tool model (an outlier?)"
        )
    return pin.SE3(camera.world_T_camera) * camera_T_tool
