"""One rule for unreachable goals, shared by every command (``run``, ``serve``, ``demo``,
``new-robot``, ``check-setup``).

A goal configuration is unreachable when a joint is outside its position limits, or when a
camera cannot see one of its control points (behind the camera or outside its image). Every
command calls :func:`check_goal_reachable` before any work and before any output: it raises
one :class:`~constrained_servo.exceptions.UnreachableGoalError` naming each joint and by how
much it is out (one line), or, with ``allow=True`` (``--allow-unreachable``, for studies of
the limits), returns the same sentences as warnings.

Wrapping: a *continuous* joint (a URDF ``continuous`` joint; in Pinocchio an angle stored as
a cos/sin pair, ``nq = 2``, ``nv = 1``) has no limits, so any angle of it is a configuration
and it is never out. A *revolute* joint keeps the limits its URDF gives, even when they span
two turns or more (the UR arms' ±2π): the URDF means that the joint cannot pass them, so
7 rad on a joint limited to 2π is 0.717 rad beyond its limit and refused; the message names
the same pose a whole number of turns inside the limits (``7 - 2π = 0.717 rad``) when there
is one, since that is usually what was meant.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from ..exceptions import InvalidInputError, UnreachableGoalError
from ..geometry.stereo import StereoRig
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup

FloatArray = NDArray[np.float64]

#: The flag that keeps an unreachable goal (named in the error).
ALLOW_FLAG = "--allow-unreachable"


def _limit_problems(model: pin.Model, q: FloatArray) -> list[str]:
    """One phrase per single-coordinate joint of ``q`` outside its limits."""
    out = []
    for j in range(1, model.njoints):
        joint = model.joints[j]
        if joint.nq != 1:  # continuous (cos/sin pair), free, spherical: no position limits
            continue
        i = joint.idx_q
        lo, hi, v = (
            float(model.lowerPositionLimit[i]),
            float(model.upperPositionLimit[i]),
            float(q[i]),
        )
        if lo <= v <= hi:
            continue
        side, by = ("above the upper", v - hi) if v > hi else ("below the lower", lo - v)
        text = (
            f"joint {model.names[j]} = {v:.4g} rad is outside its limits [{lo:.4g}, {hi:.4g}] "
            f"rad, {by:.4g} rad {side}"
        )
        if joint.shortname().startswith("JointModelR"):  # revolute (RX, RY, RZ, unaligned)
            turns = (
                math.ceil((lo - v) / (2 * math.pi))
                if v < lo
                else -math.ceil((v - hi) / (2 * math.pi))
            )
            w = v + 2 * math.pi * turns
            if lo <= w <= hi:
                n = abs(turns)
                text += (
                    f" (the same pose {n} turn{'s' if n > 1 else ''} "
                    f"{'up' if turns > 0 else 'down'}, {w:.4g} rad, is inside them)"
                )
        out.append(text)
    return out


def _view_problems(setup: RobotSetup, rig: StereoRig, q: FloatArray) -> list[str]:
    """One phrase per camera that cannot see a control point at ``q``."""
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    seen = rig.in_view(kin.points_world(setup.points_tool))  # (m, 2)
    ids = setup.tags.ids if setup.tags is not None else None
    out = []
    for c, cam in enumerate(("left", "right")):
        pts = [int(i) for i in np.flatnonzero(~seen[:, c])]
        if pts:
            tags = f" (tags {', '.join(str(ids[i]) for i in pts)})" if ids is not None else ""
            out.append(
                f"the {cam} camera cannot see control points {pts}{tags} (behind it or "
                "outside its image)"
            )
    return out


def goal_problems(
    setup: RobotSetup | pin.Model, q_goal: ArrayLike, rig: StereoRig | None = None
) -> list[str]:
    """What makes ``q_goal`` unreachable: joints outside their limits, then cameras that
    cannot see a control point (with a robot setup only; ``rig`` defaults to its own).

    Raises:
        InvalidInputError: ``q_goal`` of the wrong length or not finite.
    """
    model = setup if isinstance(setup, pin.Model) else setup.model
    q = np.asarray(q_goal, dtype=np.float64).reshape(-1)
    if q.shape != (model.nq,) or not np.all(np.isfinite(q)):
        raise InvalidInputError(
            f"goal: expected {model.nq} finite joint values [rad], got {q.tolist()}"
        )
    problems = _limit_problems(model, q)
    if isinstance(setup, RobotSetup):
        problems += _view_problems(setup, setup.rig if rig is None else rig, q)
    return problems


def check_goal_reachable(
    setup: RobotSetup | pin.Model,
    q_goal: ArrayLike,
    rig: StereoRig | None = None,
    allow: bool = False,
    where: str = "--goal",
) -> list[str]:
    """The one rule for unreachable goals (see the module's docstring).

    Args:
        setup: The robot setup (limits and views), or a bare Pinocchio model (limits only,
            e.g. before ``new-robot`` has placed the cameras).
        q_goal: The goal configuration [rad] (``nq`` values).
        rig: The rig whose cameras must see the goal's control points (default the setup's).
        allow: Keep an unreachable goal (``--allow-unreachable``): return the warnings.
        where: Where the goal came from, for the message (``--goal``, ``goal of ur10``).

    Returns:
        Warning lines, one per problem (empty unless ``allow`` and the goal is unreachable).

    Raises:
        UnreachableGoalError: one line naming each joint outside its limits and by how much,
            and each camera that cannot see a control point; unless ``allow``.
        InvalidInputError: ``q_goal`` of the wrong length or not finite.
    """
    problems = goal_problems(setup, q_goal, rig)
    if not problems:
        return []
    if allow:
        return [f"{where}: {p}; unreachable, kept as asked ({ALLOW_FLAG})" for p in problems]
    raise UnreachableGoalError(
        f"{where}: {'; '.join(problems)}: the goal is unreachable; choose another, or give "
        f"{ALLOW_FLAG} to run it anyway (a study of the limits)"
    )


def allow_unreachable(args: Any) -> bool:
    """Whether a command's parsed arguments ask to keep an unreachable goal."""
    return bool(getattr(args, "allow_unreachable", False))
