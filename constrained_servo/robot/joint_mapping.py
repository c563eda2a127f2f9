r"""From a tool screw to joint velocities, and joint-limit safety.

Damped least squares with an optional null-space term z:

.. math::
    \dot q = z + J^\top (J J^\top + \lambda^2 I)^{-1} (T - J z)

For :math:`\lambda \to 0` and a redundant arm this is
:math:`J^+ T + (I - J^+ J) z`: z moves only the self-motion.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..linalg import solve_spd


def screw_to_joint_velocity(
    J_tool: FloatArray, screw: FloatArray, damping: float, z: FloatArray | None = None
) -> FloatArray:
    """Joint velocities (n,) [rad/s] realising ``screw`` with damping lambda (null-space term z)."""
    A = J_tool @ J_tool.T
    A.flat[:: A.shape[0] + 1] += damping * damping
    if z is None:
        return J_tool.T @ solve_spd(A, screw, "joint mapping")
    return z + J_tool.T @ solve_spd(A, screw - J_tool @ z, "joint mapping")


class LimitedVelocity(NamedTuple):
    """Joint velocities made safe, and which joints a limit stopped."""

    qdot: FloatArray
    """(n,) joint velocities [rad/s] that respect both limits over one period."""
    at_limit: NDArray[np.intp]
    """Indices of the joints whose position bound clipped qdot."""
    velocity_scale: float
    """Uniform factor (<= 1) applied to respect the velocity limits."""


class VelocityBox(NamedTuple):
    """Per-joint bounds on qdot [rad/s] that hold exactly in floating point."""

    lower: FloatArray
    """(n,) lower bound on qdot [rad/s]."""
    upper: FloatArray
    """(n,) upper bound on qdot [rad/s]."""
    position_lower: NDArray[np.bool_]
    """Joints whose lower bound comes from the position (or acceleration) limit, not the
    velocity limit."""
    position_upper: NDArray[np.bool_]
    """Joints whose upper bound comes from the position (or acceleration) limit."""


#: Steps of the exactness repair before a bound is set to zero (never reached in practice).
_REPAIR_STEPS = 8


def _repair_upper(
    base: FloatArray, hi: FloatArray, dt: float, limit: FloatArray, floor: FloatArray | float
) -> FloatArray:
    """Lower hi (not below floor) until fl(base + fl(hi dt)) <= limit, the rounding the caller does.

    Rounding is monotone, so every v <= hi then satisfies fl(base + fl(v dt)) <= limit too.
    """
    floor = np.broadcast_to(floor, hi.shape)
    for _ in range(_REPAIR_STEPS):
        over = (base + hi * dt > limit) & (hi > floor)
        if not over.any():
            return hi
        # one spacing of the sum's magnitude, expressed as a velocity
        step = np.spacing(np.maximum(np.abs(limit[over]), np.abs(base[over]))) / dt
        hi[over] = np.maximum(hi[over] - np.maximum(step, np.spacing(hi[over])), floor[over])
    over = (base + hi * dt > limit) & (hi > floor)
    hi[over] = floor[over]
    return hi


def exactly_within(
    q: FloatArray,
    qdot: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    velocity_limit: FloatArray,
    qdot_prev: FloatArray | None = None,
    acceleration_limit: FloatArray | float | None = None,
) -> bool:
    """Whether qdot keeps |qdot| <= velocity_limit and lower <= q + qdot dt <= upper in
    floating point, with the sum ``pin.integrate`` forms (and, with an acceleration limit
    and a previous command, |qdot - qdot_prev| <= a_max dt): the test the box of
    :func:`strict_velocity_box` passes by construction, without building it."""
    all_ = np.logical_and.reduce
    nxt = q + qdot * dt
    if not (all_(np.abs(qdot) <= velocity_limit) and all_(nxt <= upper) and all_(nxt >= lower)):
        return False
    if acceleration_limit is None or qdot_prev is None:
        return True
    return bool(all_(np.abs(qdot - qdot_prev) <= np.multiply(acceleration_limit, dt)))


def strictly_limited(
    q: FloatArray,
    qdot: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    velocity_limit: FloatArray,
    qdot_prev: FloatArray | None = None,
    acceleration_limit: FloatArray | float | None = None,
) -> FloatArray:
    """The exact-limit pass of a command: ``qdot`` itself (the same object) when it keeps every
    limit exactly in floating point (:func:`exactly_within`), else the command
    :func:`limit_joint_velocity` makes of it, which does (the ulps of a compiled step, a stop
    under an acceleration limit). A q stepped by the result never leaves a limit by an ulp.

    Args:
        q: (n,) configuration [rad].
        qdot: (n,) command [rad/s].
        dt: Period [s].
        lower, upper: (n,) position limits [rad].
        velocity_limit: (n,) velocity limits [rad/s].
        qdot_prev: (n,) previous command [rad/s] (acceleration limit).
        acceleration_limit: [rad/s^2], scalar or (n,); None: off.
    """
    limits = (dt, lower, upper, velocity_limit, qdot_prev, acceleration_limit)
    if exactly_within(q, qdot, *limits):
        return qdot
    limited = limit_joint_velocity(q, qdot, *limits).qdot
    return qdot if np.array_equal(limited, qdot) else limited


def strict_velocity_box(
    q: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    velocity_limit: FloatArray,
    qdot_prev: FloatArray | None = None,
    acceleration_limit: FloatArray | float | None = None,
) -> VelocityBox:
    r"""Bounds on qdot such that any qdot inside keeps every limit, exactly in floating point.

    For every v in the box: :math:`|v| \le \dot q_{max}`, ``lower <= q + v * dt <= upper``
    as computed in IEEE doubles (the sum ``pin.integrate`` forms for a revolute or
    prismatic joint), and with an acceleration limit :math:`|v - \dot q_{k-1}| \le
    a_{max} \Delta t`. A joint already outside its position bounds may only move back.
    Position and velocity bounds take precedence over the acceleration limit where they
    conflict (a joint moving fast toward a bound must stop, however hard).

    Args:
        q: (n,) configuration [rad].
        dt: Period [s].
        lower: (n,) lower position limits [rad].
        upper: (n,) upper position limits [rad].
        velocity_limit: (n,) velocity limits [rad/s], positive.
        qdot_prev: (n,) previous command [rad/s] (for the acceleration limit).
        acceleration_limit: Acceleration limit [rad/s^2], scalar or (n,); None: off.
    """
    vl = np.asarray(velocity_limit, float)
    hi = _repair_upper(q, np.maximum(upper - q, 0.0) / dt, dt, upper, 0.0)
    lo = -_repair_upper(-q, np.maximum(q - lower, 0.0) / dt, dt, -lower, 0.0)
    pos_hi, pos_lo = hi < vl, lo > -vl
    hi = np.minimum(hi, vl)
    lo = np.maximum(lo, -vl)
    if acceleration_limit is not None and qdot_prev is not None:
        p = np.asarray(qdot_prev, float)
        step = np.broadcast_to(np.asarray(acceleration_limit, float) * dt, p.shape)
        a_hi = _repair_upper(-p, p + step, 1.0, step, p)  # fl(v - p) <= a dt
        a_lo = -_repair_upper(p, step - p, 1.0, step, -p)  # fl(p - v) <= a dt
        # the acceleration box only narrows the position/velocity box, never leaves it
        new_hi = np.clip(a_hi, lo, hi)
        new_lo = np.clip(a_lo, lo, hi)
        pos_hi |= new_hi < hi
        pos_lo |= new_lo > lo
        hi, lo = new_hi, new_lo
    return VelocityBox(lo, hi, pos_lo, pos_hi)


def limit_joint_velocity(
    q: FloatArray,
    qdot: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    velocity_limit: FloatArray,
    qdot_prev: FloatArray | None = None,
    acceleration_limit: FloatArray | float | None = None,
) -> LimitedVelocity:
    """Scale qdot into the velocity limits, then clip it so q + qdot dt stays in [lower, upper].

    Velocity limits must be positive (the robot loader checks it). Scaling keeps the
    screw's direction; position clipping acts per joint, since a joint at its bound must
    stop whatever the others do. A q already outside its bounds is only allowed to move
    back toward them. With an acceleration limit [rad/s^2] the change from ``qdot_prev``
    is scaled uniformly too (its direction kept), so one bad cycle cannot step the
    velocity. The result keeps every bound exactly in floating point
    (:func:`strict_velocity_box`), including ``q + qdot * dt`` as ``pin.integrate`` forms it.
    """
    box = strict_velocity_box(q, dt, lower, upper, velocity_limit, qdot_prev, acceleration_limit)
    v, scale = _scaled_into(qdot, velocity_limit, qdot_prev, acceleration_limit, dt)
    return _clipped(v, box, scale)


def limit_with_secondary(
    q: FloatArray,
    qdot_task: FloatArray,
    qdot_null: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    velocity_limit: FloatArray,
    qdot_prev: FloatArray | None = None,
    acceleration_limit: FloatArray | float | None = None,
) -> LimitedVelocity:
    """Limit a command made of a task part and a null-space (secondary) part, without leaking.

    The task part is limited as by :func:`limit_joint_velocity`; the secondary part is then
    scaled by the largest factor in [0, 1] that keeps the sum inside every bound. It is
    never clipped per joint: a per-joint cut would turn the null-space motion into a tool
    motion that the task has to fight (the image error grows and the arm stalls).

    Args:
        q: (n,) configuration [rad].
        qdot_task: (n,) joint velocities realising the task [rad/s].
        qdot_null: (n,) null-space joint velocities (posture) [rad/s].
        dt: Period [s].
        lower, upper: (n,) position limits [rad].
        velocity_limit: (n,) velocity limits [rad/s].
        qdot_prev: (n,) previous command [rad/s] (acceleration limit).
        acceleration_limit: [rad/s^2], scalar or (n,); None: off.
    """
    box = strict_velocity_box(q, dt, lower, upper, velocity_limit, qdot_prev, acceleration_limit)
    v, scale = _scaled_into(qdot_task, velocity_limit, qdot_prev, acceleration_limit, dt)
    task = _clipped(v, box, scale)
    t = task.qdot
    n = np.asarray(qdot_null, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(
            n > 0.0, (box.upper - t) / n, np.where(n < 0.0, (box.lower - t) / n, np.inf)
        )
    alpha = float(np.clip(np.minimum.reduce(room), 0.0, 1.0)) if room.size else 0.0
    qdot = np.minimum(np.maximum(t + alpha * n, box.lower), box.upper)  # rounding only
    return LimitedVelocity(qdot, task.at_limit, scale)


def _scaled_into(
    qdot: FloatArray,
    velocity_limit: FloatArray,
    qdot_prev: FloatArray | None,
    acceleration_limit: FloatArray | float | None,
    dt: float,
) -> tuple[FloatArray, float]:
    """qdot scaled uniformly into the velocity limits, then its change scaled into the
    acceleration limit; and the velocity scale."""
    worst = float(np.maximum.reduce(np.abs(qdot) / velocity_limit))
    scale = 1.0 / worst if worst > 1.0 else 1.0
    v = qdot * scale if worst > 1.0 else np.asarray(qdot, float)
    if acceleration_limit is not None and qdot_prev is not None:
        p = np.minimum(np.maximum(qdot_prev, -velocity_limit), velocity_limit)
        d = v - p
        with np.errstate(divide="ignore"):
            need = float(np.maximum.reduce(np.abs(d) / (np.asarray(acceleration_limit) * dt)))
        if need > 1.0:
            v = p + d / need
    return v, scale


def _clipped(v: FloatArray, box: VelocityBox, scale: float) -> LimitedVelocity:
    hit = ((v > box.upper) & box.position_upper) | ((v < box.lower) & box.position_lower)
    at_limit = np.flatnonzero(hit) if np.logical_or.reduce(hit) else _NONE
    return LimitedVelocity(np.minimum(np.maximum(v, box.lower), box.upper), at_limit, scale)


def screw_to_joint_velocity_parts(
    J_tool: FloatArray, screw: FloatArray, damping: float, z: FloatArray
) -> tuple[FloatArray, FloatArray]:
    r"""The task and null-space parts of :func:`screw_to_joint_velocity` (their sum is its result).

    Returns:
        (task, null): :math:`J^\top (J J^\top + \lambda^2 I)^{-1} T` and
        :math:`z - J^\top (J J^\top + \lambda^2 I)^{-1} J z` [rad/s].
    """
    A = J_tool @ J_tool.T
    A.flat[:: A.shape[0] + 1] += damping * damping
    task = J_tool.T @ solve_spd(A, screw, "joint mapping")
    null = z - J_tool.T @ solve_spd(A, J_tool @ z, "joint mapping")
    return task, null


_NONE = np.zeros(0, dtype=np.intp)
