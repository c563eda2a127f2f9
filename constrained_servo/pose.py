"""Tool pose from stereo images: triangulation, then a rigid fit to the known points."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from ._checks import as_array
from .exceptions import ShapeError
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
