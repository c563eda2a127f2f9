r"""Feed-forward of the goal's image velocity: the shift of the goal, and where it is made.

A moving goal :math:`s^*(t)` with rate :math:`\dot s^*` [px/s] needs the reference
:math:`\dot s = -g\,e + \dot s^*` (:math:`e = s - s^*`) instead of :math:`-g\,e`: then
:math:`\dot e = -g\,e` and the tool does not lag by :math:`\dot s^*/g`. Every closed-form law
:math:`T = -g\,P\,\hat L^+ e` (and the QP's reference :math:`-g\,e`) is linear in the error, so
the feed-forward enters exactly by handing the law the *shifted* error

.. math:: e_{ff} = e - \dot s^*/g \quad\Longleftrightarrow\quad s^*_{ff} = s^* + \dot s^*/g,

since :math:`-g\,\hat L^+ (e - \dot s^*/g) = -g\,\hat L^+ e + \hat L^+ \dot s^*`: the rate is added
to :math:`g(s^* - s)` before the projector P, and the QP's reference rate is
:math:`-g\,e + \dot s^*`.

**Where the shift is made.** With a fixed gain the law's step makes it: the compiled steps
inside their generated C call (the rate is an input of the buffer, zero when none; per point
:math:`s^*_i + \dot s^*_i / g`, see
:func:`~constrained_servo.compiled.closed_form.point_function`), so a cycle with a rate is
one C call as one without; the numpy step in
:meth:`~constrained_servo.controller.fallback.RawInputs.step` (the same shift, then
:func:`with_true_error`). A non-finite rate makes the shifted goal non-finite: the cycle is
refused with a :class:`~constrained_servo.exceptions.NonFiniteError` naming ``s_goal_rate``.
With an :class:`~constrained_servo.laws.reference.AdaptiveGain` the controller makes it here,
in Python (:func:`feedforward_goal`): the shift uses the gain at the *true* error's norm
while the law evaluates its gain at the shifted error's norm, so the feed-forward is scaled
by :math:`g(\|e_{ff}\|)/g(\|e\|)` (exact for a fixed gain, within the schedule's variation
otherwise).

Either way the reported ``error`` is :math:`s - s^*` (zero for lost points, as the laws
report them). The stall monitor tests the shifted error, consistently with the commanded
screw (a law tracking a moving goal has :math:`\|J T\| \approx g\,\|e_{ff}\|`; see
:meth:`~constrained_servo.controller.stall.StallMonitor.check`), so the feed-forward cannot
make it report a stall.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import fast_vector
from .._types import FloatArray
from ..laws.output import ControlOutput, ControlStatus

if TYPE_CHECKING:
    from .controller import StereoServoController


def _lost(s: FloatArray, visible: ArrayLike | None, m: int) -> NDArray[np.bool_]:
    """(m,) points lost (a NaN coordinate, or False in ``visible``)."""
    lost = np.isnan(s).reshape(m, 4).any(axis=1)
    if visible is not None:
        vis = np.asarray(visible)
        if vis.shape == (m,):
            lost = lost | ~vis.astype(bool)
    return np.asarray(lost, dtype=bool)


def feedforward_goal(
    controller: StereoServoController,
    s: ArrayLike,
    s_goal: ArrayLike,
    visible: ArrayLike | None,
    s_goal_rate: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    r"""The shifted goal :math:`s^* + \dot s^*/g` [px] and the shift :math:`\dot s^*/g` [px].

    Args:
        controller: The controller (its gain, or its gain schedule at the true error's norm).
        s: (4m,) measured features [px] (NaN where lost).
        s_goal: (4m,) goal features [px].
        visible: Optional (m,) mask of the points measured.
        s_goal_rate: (4m,) the goal's image velocity [px/s].

    Raises:
        ShapeError, NonFiniteError: a wrong length, or a non-finite rate.
    """
    n = 4 * controller.m
    schedule = controller.gain_schedule
    goal = fast_vector(s_goal, n, "s_goal")
    rate = fast_vector(s_goal_rate, n, "s_goal_rate [px/s]")
    g = controller.gain
    sv = np.asarray(s, dtype=float)
    if schedule is not None and sv.shape == goal.shape:
        e = sv - goal
        e[np.repeat(_lost(sv, visible, controller.m), 4)] = 0.0
        g = schedule(float(np.linalg.norm(e)))
    shift = rate / g
    return goal + shift, shift


def check_rate(controller: StereoServoController, s_goal_rate: ArrayLike) -> None:
    """Raise if ``s_goal_rate`` is not a finite (4m,) vector [px/s] (called when the law refused
    the shifted goal, to name the rate rather than the goal).

    Raises:
        ShapeError, NonFiniteError: a wrong length, or a non-finite rate.
    """
    fast_vector(s_goal_rate, 4 * controller.m, "s_goal_rate [px/s]")


_ERROR = ControlOutput._fields.index("error")


def _with_error(out: ControlOutput, error: FloatArray) -> ControlOutput:
    """``out`` with another ``error`` (``NamedTuple._replace`` costs a microsecond a cycle)."""
    return tuple.__new__(ControlOutput, (*out[:_ERROR], error, *out[_ERROR + 1 :]))


def with_true_error(
    out: ControlOutput, s: ArrayLike, shift: FloatArray, visible: ArrayLike | None = None
) -> ControlOutput:
    """``out`` with ``error`` = s - s* (the law reported s - s* - shift), zero for lost points
    and for a cycle that reports no error (a stop)."""
    if out.status == ControlStatus.OK:  # every point used, an error reported
        return _with_error(out, out.error + shift)
    if not out.error.any():
        return out
    error = out.error + shift
    dropped = out.info.dropped if out.info is not None else None
    sv = s if type(s) is np.ndarray else np.asarray(s, dtype=float)
    if visible is None and not dropped and math.isfinite(np.add.reduce(sv)):
        return out._replace(error=error)  # every point measured: nothing to zero
    m = error.size // 4
    lost = _lost(sv, visible, m) if sv.shape == error.shape else np.zeros(m, bool)
    if dropped:  # lost or cut by the gate: they weigh zero
        lost[dropped] = True
    error.reshape(m, 4)[lost] = 0.0
    return out._replace(error=error)
