"""A law step on the cycle's raw inputs, and a compiled step that falls back to its numpy twin.

The controller runs one kind of step: one that takes the cycle's raw inputs ``(q, s, s_goal,
visible, previous_qdot)``, checks them and runs its own kinematics. A compiled step already is
one; :class:`RawInputs` makes one of a numpy step (the input checks, the kinematics update and
the stop when no point is measured); :class:`WithFallback` holds a compiled step and that numpy
twin and, when the compiled step raises
:class:`~constrained_servo.exceptions.CompiledSolveFailed` (a check failed in C, or a QP solve
the numpy law falls back from), redoes the cycle in numpy, which raises the detailed exception
or decides the fallback. So a failed compiled cycle never reaches the controller.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._checks import fast_vector
from .._types import BoolArray, FloatArray
from ..constants import ABSURD_PX
from ..exceptions import CompiledSolveFailed, NonFiniteError, ShapeError, SolverError
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from .feedforward import with_true_error

_NONE = np.zeros(0, dtype=np.intp)


def measured(
    s: ArrayLike, visible: ArrayLike | None, s_goal: FloatArray, m: int
) -> tuple[FloatArray, BoolArray | None]:
    """Finite features and the mask of measured points (None: all of them).

    A lost point (a NaN entry, ``visible`` False, or a feature beyond :data:`ABSURD_PX`, which
    is tracker garbage) gets the goal's features, so the rows the law zeroes stay finite.

    Raises:
        ShapeError: ``s`` or ``visible`` of the wrong length or type.
        NonFiniteError: an infinite feature (a lost point is NaN, not infinite).
    """
    n = 4 * m
    if visible is None and (
        type(s) is np.ndarray
        and s.dtype == np.float64
        and s.shape == (n,)
        and math.isfinite(np.add.reduce(s))
        and np.maximum.reduce(np.abs(s)) < ABSURD_PX
    ):
        return s, None  # the fast path of a full measurement
    arr = np.asarray(s, dtype=float)
    if arr.shape != (n,):
        raise ShapeError(f"s must be a vector of length {n}, got shape {arr.shape}")
    if np.isinf(arr).any():
        raise NonFiniteError(
            f"s has infinite entries {np.flatnonzero(np.isinf(arr)).tolist()}: a lost point "
            "is marked by NaN (or visible=False), an infinite pixel is garbage"
        )
    with np.errstate(invalid="ignore"):
        absurd = np.abs(arr) >= ABSURD_PX  # garbage from a tracker: treated as lost
    arr = np.where(absurd, np.nan, arr)
    mask = ~np.isnan(arr).reshape(m, 4).any(axis=1)
    if visible is not None:
        vis = np.asarray(visible)
        if vis.shape != (m,) or vis.dtype != np.bool_:
            raise ShapeError(
                f"visible must be a boolean vector of length {m}, "
                f"got {vis.dtype} of shape {vis.shape}"
            )
        mask &= vis
    if mask.all():
        return arr, None
    return np.where(np.repeat(mask, 4), arr, s_goal), mask


class RawInputs:
    """A numpy law step (``checks_inputs = False``) as a step on the cycle's raw inputs.

    Args:
        numpy_step: The numpy step (:class:`~.law_steps.NumpyClosedForm` or
            :class:`~.law_steps.NumpyQP`); its ``kin`` is updated at q here every cycle.
    """

    implementation = "numpy"
    checks_inputs = True

    def __init__(self, numpy_step: Any) -> None:
        self.numpy = numpy_step
        self.kin = numpy_step.kin
        self.m: int = numpy_step.config.m
        self.law = numpy_step.config.law
        self.gain: float = numpy_step.config.gain
        """The fixed gain [1/s] a goal rate is fed forward with (a schedule's at infinity)."""

    def step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: ArrayLike | None,
        previous_qdot: FloatArray | None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput:
        """Check the inputs, update the kinematics at q and run the numpy step (a lost point:
        NaN in ``s`` or ``visible`` False; none left: the stop 'stopped-no-points').

        ``s_goal_rate`` [px/s]: the goal's rate, fed forward as the compiled step does: the
        law runs on the shifted goal s* + rate / g (g the fixed gain, see
        :mod:`~constrained_servo.controller.feedforward`), ``error`` is s - s*."""
        n = 4 * self.m
        goal = fast_vector(s_goal, n, "s_goal")
        shift = None
        if s_goal_rate is not None:
            shift = fast_vector(s_goal_rate, n, "s_goal_rate [px/s]") * (1.0 / self.gain)
            goal = goal + shift
        feats, mask = measured(s, visible, goal, self.m)
        kin = self.kin
        kin.update(q)
        if mask is not None and not mask.any():
            return ControlOutput(
                qdot=np.zeros(kin.nv),
                screw=np.zeros(6),
                error=np.zeros(4 * self.m),
                at_limit=_NONE,
                info=CycleInfo(dropped=list(range(self.m)), stop_reason="no point measured"),
                status=ControlStatus.STOPPED_NO_POINTS,
            )
        out: ControlOutput = self.numpy.step(kin.q, feats, goal, mask, previous_qdot)
        if not math.isfinite(np.add.reduce(out.qdot)):
            raise SolverError(f"law {self.law.value!r} produced a non-finite velocity: {out.qdot}")
        if shift is not None:
            return with_true_error(out, s, shift, visible)
        return out

    def needs_strict_pass(self) -> bool:
        """Always: the exact check is cheap next to a numpy cycle."""
        return True

    def reset(self) -> None:
        """A new episode of the numpy step."""
        self.numpy.reset()

    def __getattr__(self, name: str) -> Any:
        if name == "numpy":  # not set yet (a copy being built)
            raise AttributeError(name)
        return getattr(self.numpy, name)  # the numpy step's own parts (jacobian, qp, ...)


class WithFallback:
    """A compiled step that redoes a failed cycle in its numpy twin, inside the step.

    Args:
        compiled: The compiled step (raw inputs; raises ``CompiledSolveFailed`` on a failure).
        numpy_step: Its numpy twin (checked inputs; wrapped in :class:`RawInputs`).
    """

    implementation = "compiled"
    checks_inputs = True

    def __init__(self, compiled: Any, numpy_step: Any) -> None:
        self.compiled = compiled
        self.numpy = RawInputs(numpy_step)
        self._run = compiled.step
        self._fell_back = False
        self.fallbacks = 0
        """How many cycles the numpy twin ran instead (since construction)."""

    def step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: ArrayLike | None,
        previous_qdot: FloatArray | None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput:
        """The compiled cycle, or on ``CompiledSolveFailed`` the numpy twin's on the same inputs
        (``s_goal_rate`` [px/s]: the goal's rate, fed forward by both)."""
        try:
            if s_goal_rate is None:  # (a compiled step may not take a rate)
                out: ControlOutput = self._run(q, s, s_goal, visible, previous_qdot)
            else:
                out = self._run(q, s, s_goal, visible, previous_qdot, s_goal_rate)
        except CompiledSolveFailed:
            self.fallbacks += 1
            self._fell_back = True
            return self.numpy.step(q, s, s_goal, visible, previous_qdot, s_goal_rate)
        self._fell_back = False
        return out

    def gated_step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        previous_qdot: FloatArray,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput | None:
        """The compiled cycle with the gate's pre-test in C (every point measured): None when
        it flagged a point, else the cycle's output, the numpy twin's on
        ``CompiledSolveFailed`` as in :meth:`step`."""
        try:
            if s_goal_rate is None:
                out: ControlOutput | None = self.compiled.gated_step(q, s, s_goal, previous_qdot)
            else:
                out = self.compiled.gated_step(q, s, s_goal, previous_qdot, s_goal_rate)
        except CompiledSolveFailed:
            self.fallbacks += 1
            self._fell_back = True
            return self.numpy.step(q, s, s_goal, None, previous_qdot, s_goal_rate)
        self._fell_back = False
        return out

    def needs_strict_pass(self) -> bool:
        """Whether the last command needs the exact limit pass (always after a numpy cycle)."""
        return self._fell_back or bool(self.compiled.needs_strict_pass())

    @property
    def last_q(self) -> FloatArray:
        """The q of the last cycle (the compiled step's buffer, or where the numpy twin ran
        its kinematics)."""
        q: FloatArray = self.numpy.kin.q if self._fell_back else self.compiled.last_q
        return q

    def reset(self) -> None:
        """A new episode of both."""
        self._fell_back = False
        self.compiled.reset()
        self.numpy.reset()

    def __getattr__(self, name: str) -> Any:
        if name in ("compiled", "numpy"):  # not set yet (a copy being built)
            raise AttributeError(name)
        return getattr(self.compiled, name)  # the compiled step's own parts (fn, qp, ...)
