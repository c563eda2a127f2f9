"""The tagged target in the MuJoCo world: a part with its tags printed, moved by a mocap body.

Each tag is a thin plate (:class:`~constrained_servo.world.plate.Plate`) carrying the tag
image inside its white quiet zone, at the tag's pose in the object frame; a grey slab under
them is the part. The body is a mocap body (no dynamics, no contact: the world disables
contacts), so the world sets its pose at every step from the target's motion.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..robot.target import TargetSpec
from ._gl import mujoco
from .plate import QUIET_CELLS, TAG_CELLS, THICKNESS, Plate, tag_image

#: Name of the target's mocap body.
TARGET_BODY = "cs_target"
#: Thickness of the part under the tags [m].
PART_THICKNESS = 0.02
#: The part's border beyond the tags' quiet zones [m].
PART_MARGIN = 0.01


def tag_plates(target: TargetSpec, cell_px: int = 16) -> list[Plate]:
    """One plate per tag: the tag inside its quiet zone, placed at the tag's pose (the plate's
    ``tool_T_plate`` is here target_T_tag)."""
    side = (TAG_CELLS + 2 * QUIET_CELLS) * cell_px
    q = QUIET_CELLS * cell_px
    size = target.size_m * (TAG_CELLS + 2 * QUIET_CELLS) / TAG_CELLS
    plates = []
    for tag_id, T in zip(target.ids, target.tag_poses, strict=True):
        image = np.full((side, side), 255, np.uint8)
        image[q : side - q, q : side - q] = tag_image(target.family, int(tag_id), cell_px)
        plates.append(Plate(image, (size, size), pin.SE3(T[:3, :3].copy(), T[:3, 3].copy())))
    return plates


def mocap_pose(world_T_target: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """MuJoCo's (pos, quat w x y z) of a 4x4 pose."""
    T = np.asarray(world_T_target, float)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).reshape(-1))
    return T[:3, 3].copy(), quat


def add_target(spec: Any, target: TargetSpec, cell_px: int = 16) -> None:
    """Add the target's mocap body (tags and part, no contact, no mass) to an ``MjSpec``."""
    pos, quat = mocap_pose(target.world_T_target)
    body = spec.worldbody.add_body(name=TARGET_BODY, pos=pos, quat=quat, mocap=True)
    plates = tag_plates(target, cell_px)
    for k, plate in enumerate(plates):
        T = plate.tool_T_plate
        p, q = mocap_pose(T.homogeneous)
        child = body.add_body(name=f"{TARGET_BODY}_tag{k}", pos=p, quat=q)
        plate.add_to(spec, child)
    # The part: a slab under the tags, spanning their plates (in the object frame's xy).
    corners = np.concatenate([pl.to_tool(pl.corners_plate()) for pl in plates])
    lo, hi = corners.min(axis=0) - PART_MARGIN, corners.max(axis=0) + PART_MARGIN
    top = float(corners[:, 2].min()) - THICKNESS - 1e-3
    centre = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, top - PART_THICKNESS / 2]
    body.add_geom(
        name=f"{TARGET_BODY}_part",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, PART_THICKNESS / 2],
        pos=centre,
        rgba=[0.35, 0.38, 0.42, 1.0],
        contype=0,
        conaffinity=0,
        mass=0.0,
    )
