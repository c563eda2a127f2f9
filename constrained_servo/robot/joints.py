"""Joint coordinates of a Pinocchio model with continuous joints (nq != nv).

Pinocchio gives a continuous (unbounded revolute) joint two configuration entries, the
cosine and sine of its angle, and one velocity: ``nq = 2``, ``nv = 1``. Configurations move
only through ``pin.integrate`` and are compared through ``pin.difference``. Everything that
limits a command works per velocity index: a revolute or prismatic joint has its position
limits there, a continuous joint none (±inf) and only its velocity limit.

For a model without continuous joints (nq == nv) every function here is the identity on q
(the same numbers, no copy where none is needed).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "angles_of",
    "configuration_of",
    "continuous_joints",
    "continuous_velocity_indices",
    "has_continuous",
    "middle_angles",
    "velocity_position_limits",
]

FloatArray = NDArray[np.float64]


def has_continuous(model: pin.Model) -> bool:
    """Whether a joint of ``model`` has more configuration entries than velocities."""
    return bool(model.nq != model.nv)


def continuous_joints(model: pin.Model) -> list[str]:
    """Names of the joints with nq != nv (continuous, free, spherical ...)."""
    return [
        str(model.names[j])
        for j in range(1, model.njoints)
        if model.joints[j].nq != model.joints[j].nv
    ]


def continuous_velocity_indices(model: pin.Model) -> NDArray[np.intp]:
    """Velocity indices of the joints with nq != nv (no position limits there)."""
    out: list[int] = []
    for j in range(1, model.njoints):
        jm = model.joints[j]
        if jm.nq != jm.nv:
            out.extend(range(jm.idx_v, jm.idx_v + jm.nv))
    return np.asarray(out, dtype=np.intp)


def velocity_position_limits(model: pin.Model) -> tuple[FloatArray, FloatArray]:
    """Position limits (nv,) per velocity index [rad or m]: a one-dof joint's own, ±inf for a
    joint with nq != nv (a continuous joint turns without end)."""
    lo_q = np.asarray(model.lowerPositionLimit, float)
    hi_q = np.asarray(model.upperPositionLimit, float)
    if not has_continuous(model):
        return lo_q.copy(), hi_q.copy()
    lo, hi = np.full(model.nv, -np.inf), np.full(model.nv, np.inf)
    for j in range(1, model.njoints):
        jm = model.joints[j]
        if jm.nq == jm.nv:
            lo[jm.idx_v : jm.idx_v + jm.nv] = lo_q[jm.idx_q : jm.idx_q + jm.nq]
            hi[jm.idx_v : jm.idx_v + jm.nv] = hi_q[jm.idx_q : jm.idx_q + jm.nq]
    return lo, hi


def angles_of(model: pin.Model, q: ArrayLike) -> FloatArray:
    """Joint coordinates (nv,) of the configuration q (nq,) [rad or m]: q itself when nq == nv;
    otherwise a continuous joint's angle in (-pi, pi] (``pin.difference`` from the neutral
    configuration) and the other joints' q."""
    q = np.asarray(q, float)
    if not has_continuous(model):
        return q
    return np.asarray(pin.difference(model, pin.neutral(model), q))


def configuration_of(model: pin.Model, angles: ArrayLike) -> FloatArray:
    """The configuration (nq,) of joint coordinates (nv,) [rad or m] (the inverse of
    :func:`angles_of`, up to whole turns): a continuous joint's angle becomes (cos, sin)."""
    a = np.asarray(angles, float)
    if not has_continuous(model):
        return a
    return np.asarray(pin.integrate(model, pin.neutral(model), a))


def middle_angles(model: pin.Model) -> FloatArray:
    """The middle of the position limits per velocity index [rad or m] (0 where unlimited)."""
    lo, hi = velocity_position_limits(model)
    mid = 0.5 * (lo + hi) if not has_continuous(model) else np.zeros(model.nv)
    if has_continuous(model):
        finite = np.isfinite(lo) & np.isfinite(hi)
        mid[finite] = 0.5 * (lo[finite] + hi[finite])
    return mid
