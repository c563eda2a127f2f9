"""A taught goal file: the tool's placement relative to a target, as the rig saw it.

Written by ``constrained-servo teach`` and named by a target's ``taught = "goal.toml"``::

    [taught]
    robot = "panda"                  # the robot file's name
    rig = "3f2a9c0d1e4b"             # the rig's digest (:func:`rig_digest`)
    target_ids = [10, 11, 12, 13, 14, 15]
    tool_in_target = [[...], ...]    # target_T_tool, a rigid 4x4 [m]
    source = "kinematic world, the robot file's goal configuration"

A file from another robot, another rig or another target is refused in one line naming the
file (:class:`~constrained_servo.exceptions.RobotConfigError`).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import toml_io
from ..exceptions import RobotConfigError
from ..geometry.stereo import StereoRig
from .target import RIGID_TOL

FloatArray = NDArray[np.float64]


def rig_digest(rig: StereoRig) -> str:
    """12 hex digits identifying a rig: its intrinsics, poses, sizes and distortion (rounded
    to 1e-9 so that a rig read back from TOML has the same digest)."""
    h = hashlib.sha256()
    for c in (rig.left, rig.right):
        for a in (c.K, c.world_T_camera, c.distortion if c.distortion is not None else []):
            h.update(np.round(np.asarray(a, float), 9).tobytes())
        h.update(f"{c.width}x{c.height}".encode())
    return h.hexdigest()[:12]


def write_taught_goal(
    path: str | Path,
    robot: str,
    rig: StereoRig,
    target_ids: ArrayLike,
    tool_in_target: ArrayLike,
    source: str,
) -> Path:
    """Write a taught goal file (see the module); returns its path."""
    T = np.asarray(tool_in_target, float)
    values: dict[str, Any] = {
        "robot": robot,
        "rig": rig_digest(rig),
        "target_ids": [int(i) for i in np.asarray(target_ids).ravel()],
        "tool_in_target": T.tolist(),
        "source": source,
    }
    header = "Taught goal: the tool's placement relative to the target, as the rig saw it."
    return toml_io.write(path, [toml_io.Section("taught", values)], header)


def load_taught_goal(
    path: str | Path, robot: str, rig: StereoRig, target_ids: ArrayLike
) -> FloatArray:
    """target_T_tool (4, 4) [m] from a taught goal file, checked against the robot, the rig
    and the target it is used with.

    Raises:
        RobotConfigError: (one line naming the file) a file that does not load, from another
            robot, rig or target, or whose ``tool_in_target`` is not a rigid transform.
    """
    p = Path(path)
    try:
        raw = toml_io.loads(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise RobotConfigError(f"taught goal {p}: cannot read it ({e})") from None
    t = raw.get("taught")
    if not isinstance(t, dict):
        raise RobotConfigError(f"taught goal {p}: no [taught] table (write it with teach)")
    if t.get("robot") != robot:
        raise RobotConfigError(
            f"taught goal {p}: taught with robot {t.get('robot')!r}, used with {robot!r}"
        )
    if t.get("rig") != rig_digest(rig):
        raise RobotConfigError(
            f"taught goal {p}: taught with rig {t.get('rig')!r}, this rig is "
            f"{rig_digest(rig)!r} (teach again with this rig)"
        )
    ids = [int(i) for i in np.asarray(target_ids).ravel()]
    if list(t.get("target_ids", [])) != ids:
        raise RobotConfigError(
            f"taught goal {p}: taught with target ids {t.get('target_ids')}, used with {ids}"
        )
    try:
        T = np.asarray(t.get("tool_in_target"), float)
    except (TypeError, ValueError):
        T = np.zeros(0)
    R = T[:3, :3] if T.shape == (4, 4) else np.zeros((3, 3))
    rigid = (
        T.shape == (4, 4)
        and bool(np.all(np.isfinite(T)))
        and np.allclose(R.T @ R, np.eye(3), atol=RIGID_TOL)
        and abs(np.linalg.det(R) - 1.0) < RIGID_TOL
        and np.allclose(T[3], [0, 0, 0, 1])
    )
    if not rigid:
        raise RobotConfigError(f"taught goal {p}: tool_in_target is not a rigid 4x4 transform")
    return T
