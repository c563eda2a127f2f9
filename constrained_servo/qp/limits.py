r"""Hard limits of the QP, each as its rows: joint position and velocity bounds, visibility.

Joint positions over one period :math:`\Delta t`:
:math:`q_{min} + \mu \le q + \dot q \Delta t \le q_{max} - \mu`, with margin :math:`\mu`.
Velocities: :math:`|\dot q| \le \kappa\, \dot q_{max}` with the URDF limits and a scale
:math:`\kappa \in (0, 1]`. Visibility (linearised): every feature stays within its
image with a pixel margin after one period, :math:`m \le s + J_q \dot q \Delta t \le W - m`.

A bound that the current state already violates (a start outside the limits, a point
outside its margin) cannot be met in one period without a jump. It is relaxed toward
the feasible set: the QP asks to recover only the fraction ``recovery`` of the excess
per period, never to go further out, and never faster than the velocity limit.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import in_range, non_negative, positive
from .._types import FloatArray
from ..exceptions import InvalidInputError
from ..geometry.stereo import StereoRig

IntArray = NDArray[np.intp]


class JointBounds(NamedTuple):
    """Box bounds on qdot [rad/s] from the position and velocity limits."""

    lower: FloatArray
    """(n,) lower bound on qdot [rad/s]."""
    upper: FloatArray
    """(n,) upper bound on qdot [rad/s]."""
    relaxed: IntArray
    """Joints whose position bound was relaxed (the state is outside its limits)."""

    def at_position_bound(self, qdot: FloatArray, vmax: FloatArray, tol: float) -> IntArray:
        """Joints whose qdot sits at a bound that comes from the position limit (not velocity)."""
        return np.flatnonzero(
            ((qdot >= self.upper - tol) & (self.upper < vmax))
            | ((qdot <= self.lower + tol) & (self.lower > -vmax))
        )


class InequalityRows(NamedTuple):
    """Rows G x <= h of one limit."""

    G: FloatArray
    h: FloatArray
    relaxed: IntArray
    """Rows whose bound was relaxed (the state already violates them)."""


def _check_recovery(recovery: float) -> float:
    return in_range(recovery, "recovery [-]", 0.0, 1.0, low_open=True)


class JointLimits:
    """Joint position limits over one period and scaled URDF velocity limits.

    Args:
        lower: (n,) lower position limits [rad].
        upper: (n,) upper position limits [rad].
        velocity_limit: (n,) URDF velocity limits [rad/s], positive.
        dt: Control period [s].
        margin: Distance kept from the position limits [rad].
        velocity_scale: Fraction of the URDF velocity limits allowed [-], in (0, 1].
        recovery: Fraction of an existing violation recovered per period [-], in (0, 1].
        acceleration_limit: Acceleration limit [rad/s^2], scalar or (n,); None: off. The
            bounds then also keep ``|qdot - qdot_prev| <= a_max dt`` where the position and
            velocity bounds allow it (they take precedence).
    """

    def __init__(
        self,
        lower: FloatArray,
        upper: FloatArray,
        velocity_limit: FloatArray,
        dt: float,
        margin: float = 1e-3,
        velocity_scale: float = 1.0,
        recovery: float = 0.2,
        acceleration_limit: ArrayLike | None = None,
    ) -> None:
        non_negative(margin, "limit margin [rad]")
        if np.any(upper - lower <= 2.0 * margin):
            raise InvalidInputError(
                f"limit margin [rad] must be below half of every joint range, got {margin}"
            )
        in_range(velocity_scale, "velocity_scale [-]", 0.0, 1.0, low_open=True)
        if np.any(~(velocity_limit > 0)):
            raise InvalidInputError(f"velocity limits must be positive, got {velocity_limit}")
        positive(dt, "dt [s]")
        self.lower = np.asarray(lower, float).copy()
        self.upper = np.asarray(upper, float).copy()
        self.dt = float(dt)
        self.recovery = _check_recovery(recovery)
        self.vmax = velocity_scale * np.asarray(velocity_limit, float)
        self._q_box = np.stack([self.lower + margin, self.upper - margin])  # (2, n)
        self._v_lo = np.stack([-self.vmax, -self.vmax])
        self._v_hi = np.stack([self.vmax, self.vmax])
        self._box = np.empty_like(self._q_box)
        self.acceleration_limit = (
            None
            if acceleration_limit is None
            else np.broadcast_to(np.asarray(acceleration_limit, float), self.vmax.shape).copy()
        )

    @property
    def position_box(self) -> FloatArray:
        """(2, n) position limits less the margin: lower row, then upper row [rad]."""
        return self._q_box

    def bounds(self, q: FloatArray, qdot_prev: FloatArray | None = None) -> JointBounds:
        """Box bounds on qdot at configuration q [rad] (arrays reused by the next call).

        Args:
            q: (n,) configuration [rad].
            qdot_prev: (n,) previous command [rad/s], for the acceleration limit.
        """
        box = self._box
        np.subtract(self._q_box, q, out=box)
        box *= 1.0 / self.dt
        lo, hi = box[0], box[1]
        relaxed = _NONE
        if lo.max() > 0.0 or hi.min() < 0.0:
            out_lo, out_hi = lo > 0.0, hi < 0.0
            lo[out_lo] *= self.recovery
            hi[out_hi] *= self.recovery
            relaxed = np.flatnonzero(out_lo | out_hi)
        np.minimum(box, self._v_hi, out=box)
        np.maximum(box, self._v_lo, out=box)
        if self.acceleration_limit is not None and qdot_prev is not None:
            step = self.acceleration_limit * self.dt
            # narrow toward [prev - a dt, prev + a dt] without leaving the position box
            a_lo = np.clip(qdot_prev - step, lo, hi)
            a_hi = np.clip(qdot_prev + step, lo, hi)
            lo[:], hi[:] = a_lo, a_hi
        return JointBounds(lo, hi, relaxed)


class VisibilityLimit:
    """Keep every control point inside both images with a pixel margin, linearised over dt.

    Args:
        rig: The stereo rig (its image sizes).
        m: Number of control points.
        margin: Distance kept from the image borders [px].
        dt: Control period [s].
        recovery: Fraction of an existing violation recovered per period [-], in (0, 1].
    """

    def __init__(
        self, rig: StereoRig, m: int, margin: float, dt: float, recovery: float = 0.2
    ) -> None:
        sizes = np.array(
            [rig.left.width, rig.left.height, rig.right.width, rig.right.height], float
        )
        non_negative(margin, "visibility margin [px]")
        if 2.0 * margin >= sizes.min():
            raise InvalidInputError(
                f"visibility margin [px] must be below half the image size, got {margin}"
            )
        self.margin = float(margin)
        self.dt = float(dt)
        self.recovery = _check_recovery(recovery)
        self.low = np.full(4 * m, self.margin)
        self.high = np.tile(sizes, m) - self.margin
        self._h = np.empty(8 * m)
        self._G: FloatArray | None = None

    def rows(self, Jq: FloatArray, s: FloatArray) -> InequalityRows:
        """Rows on qdot for joint-space image Jacobian Jq (4m, n) [px/rad] at features s [px]."""
        k = s.size
        if self._G is None or self._G.shape[1] != Jq.shape[1]:
            self._G = np.empty((2 * k, Jq.shape[1]))
        G, h = self._G, self._h
        np.multiply(Jq, self.dt, out=G[:k])
        np.negative(G[:k], out=G[k:])
        np.subtract(self.high, s, out=h[:k])
        np.subtract(s, self.low, out=h[k:])
        outside = h < 0.0
        relaxed = _NONE
        if outside.any():
            h[outside] *= self.recovery
            relaxed = np.flatnonzero(outside)
        return InequalityRows(G, h, relaxed)


_NONE = np.zeros(0, dtype=np.intp)
