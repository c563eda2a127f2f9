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

from .fast_laws import solve_spd

FloatArray = NDArray[np.float64]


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


def limit_joint_velocity(
    q: FloatArray,
    qdot: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    velocity_limit: FloatArray,
) -> LimitedVelocity:
    """Scale qdot into the velocity limits, then clip it so q + qdot dt stays in [lower, upper].

    Velocity limits must be positive (the robot loader checks it). Scaling keeps the screw's direction; position clipping acts per joint, since a
    joint at its bound must stop whatever the others do. A q already outside its
    bounds is only allowed to move back toward them.
    """
    worst = float(np.maximum.reduce(np.abs(qdot) / velocity_limit))
    scale = 1.0 / worst if worst > 1.0 else 1.0
    v = qdot * scale if worst > 1.0 else qdot
    vmin = np.minimum(lower - q, 0.0) / dt
    vmax = np.maximum(upper - q, 0.0) / dt
    clipped = np.minimum(np.maximum(v, vmin), vmax)
    changed = clipped != v
    at_limit = np.flatnonzero(changed) if np.logical_or.reduce(changed) else _NONE
    return LimitedVelocity(clipped, at_limit, scale)


_NONE = np.zeros(0, dtype=np.intp)
