r"""What the commands since a capture did: the image motion they caused, and whether they moved.

* :class:`MotionIntegral`: the image motion the commands should have caused, the integral
  over time of :math:`J(q_k) J_{tool}(q_k) \dot q_k` [px/s], each command in force from its
  cycle to the next (the prediction of held features from their capture time);
* :class:`MotionLog`: the intervals during which a non-zero command was in force, to tell a
  still scene's repeated image from a frozen camera's
  (:class:`~constrained_servo.vision.frames.FrameAge`'s ``at_rest``);
* :func:`image_motion`: ds/dt [px/s] of a command, by the controller's own model.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from .._types import FloatArray

if TYPE_CHECKING:
    from ..controller.controller import StereoServoController


def image_motion(controller: StereoServoController, qdot: FloatArray) -> FloatArray:
    """ds/dt [px/s] that ``qdot`` [rad/s] causes, by the controller's model at its last
    kinematics (the rig it believes, its control points)."""
    return controller.kin.image_motion(controller.rig, controller.points_tool, qdot)


class MotionIntegral:
    """The image motion the commands should have caused: the integral over time of
    J(q_k) J_tool(q_k) qdot_k [px/s], each command in force from its cycle to the next.

    Kept as the running integral at each command time, so that the motion between a capture
    and now is two interpolations and a difference, whatever the number of cycles between.
    Commands older than ``horizon`` [s] are forgotten (features that old are not obeyed).
    """

    def __init__(self, horizon: float) -> None:
        self.horizon = float(horizon)
        self._t: deque[float] = deque()
        self._integral: deque[FloatArray] = deque()
        self._rate: deque[FloatArray] = deque()

    def __len__(self) -> int:
        return len(self._t)

    def add(self, t: float, rate: FloatArray) -> None:
        """The command of time ``t`` [s] moves the features at ``rate`` [px/s] from now on."""
        if self._t:
            integral = self._integral[-1] + self._rate[-1] * (t - self._t[-1])
        else:
            integral = np.zeros_like(rate)
        self._t.append(float(t))
        self._integral.append(integral)
        self._rate.append(rate)
        while len(self._t) > 1 and self._t[1] <= t - self.horizon:
            self._t.popleft()
            self._integral.popleft()
            self._rate.popleft()

    def _at(self, t: float) -> FloatArray:
        k = max(bisect.bisect_right(self._t, t) - 1, 0)  # before the first command: none
        return self._integral[k] + self._rate[k] * max(t - self._t[k], 0.0)

    def since(self, stamp: float, now: float) -> FloatArray | None:
        """Image motion [px] between ``stamp`` and ``now`` [s]; None before any command."""
        if not self._t:
            return None
        return self._at(now) - self._at(stamp)


class MotionLog:
    """When a non-zero command was in force: merged intervals [start, end) [s].

    A command sent at ``t`` is in force until the next one. Intervals that ended more than
    ``horizon`` [s] before the newest command are forgotten; a question about a time before
    them is answered "moved" (the safe answer: a repeated image is then not new).
    Thread-safe: the control loop records, a detection thread asks.
    """

    def __init__(self, horizon: float) -> None:
        self.horizon = float(horizon)
        self._intervals: deque[list[float]] = deque()
        self._forgotten_until = -math.inf
        self._lock = threading.Lock()

    def record(self, t: float, moving: bool) -> None:
        """The command sent at ``t`` [s] is non-zero (``moving``) or zero."""
        with self._lock:
            iv = self._intervals
            is_open = bool(iv) and iv[-1][1] == math.inf
            if moving and not is_open:
                iv.append([float(t), math.inf])
            elif not moving and is_open:
                iv[-1][1] = float(t)
            while iv and iv[0][1] < t - self.horizon:
                self._forgotten_until = iv.popleft()[1]

    def moved(self, start: float, end: float) -> bool:
        """Whether a non-zero command was in force at some time in [start, end) [s]."""
        with self._lock:
            if start < self._forgotten_until:
                return True
            return any(s < end and e > start for s, e in self._intervals)
