r"""The robot's readings, watched as the frames are: stale or jumping encoders, a still image.

A servo cycle trusts its encoders as much as its cameras, so both are checked:

* :class:`ReadingMonitor`: a reading older than a limit, or whose time goes back, stops the
  arm ('stopped-robot-stale', until a fresh reading comes: a time that stops advancing ages
  the reading until the limit stops the arm); a joint that moved more than its velocity
  limit allows since the last reading, plus a margin, stops it for good
  ('stopped-robot-jump': encoders that jump are not believed again in the run);
* :class:`ResponseMonitor`: when the commands over a window should have moved the features
  by several pixels (the controller's own image motion of the commanded joint motion,
  :func:`~constrained_servo.servo.prediction.image_motion` of the
  :class:`~constrained_servo.servo.prediction.MotionIntegral` of the commands between two
  captures) but the measured features moved by a small fraction of that, the images do not
  respond to the arm (a camera watching the wrong thing, a target that came off): the arm
  stops for good ('stopped-no-response'). Near the goal the commands are small, the
  predicted motion stays under the pixel floor and the check cannot fire.

The limits are :class:`~constrained_servo.servo.ServoPolicy`'s (one set of defaults for the
simulated loop and the wall-clock runtime). Neither monitor keeps a clock or a thread: the
control loop hands them its readings and commands.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..laws.output import ControlStatus
from .prediction import MotionIntegral, image_motion

if TYPE_CHECKING:
    from ..controller.controller import StereoServoController
    from .cycle import Features

FloatArray = NDArray[np.float64]


class Stop(NamedTuple):
    """A stop a monitor decided: its status and why."""

    status: ControlStatus
    reason: str


class ReadingMonitor:
    """Stale and jumping encoder readings (see the module's docstring).

    Args:
        velocity_limit: (nq,) joint velocity limits [rad/s] (None, or another size than the
            readings: no jump check).
        max_age_s: Oldest reading obeyed [s] (its time against the cycle's ``now``).
        jump_margin_rad: Motion allowed on top of ``velocity_limit * dt`` between two
            readings [rad] (encoder noise, a late stamp).
    """

    def __init__(
        self,
        velocity_limit: ArrayLike | None,
        max_age_s: float,
        jump_margin_rad: float,
    ) -> None:
        self.velocity_limit = (
            None if velocity_limit is None else np.asarray(velocity_limit, dtype=float)
        )
        self.max_age_s = float(max_age_s)
        self.jump_margin_rad = float(jump_margin_rad)
        self.stale = 0
        """Cycles whose reading was stale (too old, or its time went back)."""
        self.jump: Stop | None = None
        """The jump that stopped the arm (latched), or None."""
        self._q: FloatArray | None = None
        self._t = -math.inf

    def check(self, q: ArrayLike, q_time: float, now: float) -> Stop | None:
        """The stop reading ``q`` [rad] of time ``q_time`` [s] calls for at ``now`` [s], or
        None when it is obeyed."""
        if self.jump is not None:
            return self.jump
        t = float(q_time)
        age = now - t
        if not math.isfinite(t) or age > self.max_age_s:
            self.stale += 1
            return Stop(
                ControlStatus.STOPPED_ROBOT_STALE,
                f"the joint reading is {age:.3f} s old (limit {self.max_age_s:g} s): the "
                "robot's time does not advance",
            )
        if t < self._t:
            self.stale += 1
            return Stop(
                ControlStatus.STOPPED_ROBOT_STALE,
                f"the joint reading's time went back by {self._t - t:.6f} s",
            )
        qa = np.asarray(q, dtype=float)
        prev, self._q = self._q, qa.copy()
        dt, self._t = t - self._t, t
        vmax = self.velocity_limit
        if prev is None or vmax is None or vmax.shape != qa.shape or prev.shape != qa.shape:
            return None
        step = np.abs(qa - prev)
        allowed = vmax * dt + self.jump_margin_rad
        over = step > allowed  # NaN compares False: a NaN reading is the controller's
        if over.any():
            j = int(np.argmax(np.where(over, step - allowed, -np.inf)))
            self.jump = Stop(
                ControlStatus.STOPPED_ROBOT_JUMP,
                f"joint {j + 1} moved {step[j]:.4f} rad in {dt:.4f} s between two readings "
                f"(its velocity limit {vmax[j]:g} rad/s allows {allowed[j]:.4f} rad with "
                f"the margin {self.jump_margin_rad:g} rad)",
            )
            return self.jump
        return None


class ResponseMonitor:
    """Whether the images respond to the commanded motion (see the module's docstring).

    Args:
        window_s: Time between the two captures compared [s] (at least this long).
        min_px: Predicted RMS image motion [px] over the window below which nothing is
            decided (the check cannot fire near the goal, where the commands are small).
        ratio: The images respond when the measured RMS motion is at least this fraction of
            the predicted one.
        horizon_s: How long the commands are kept [s] (at least the window plus the oldest
            features obeyed).
    """

    def __init__(self, window_s: float, min_px: float, ratio: float, horizon_s: float) -> None:
        self.window_s = float(window_s)
        self.min_px = float(min_px)
        self.ratio = float(ratio)
        self._commands = MotionIntegral(max(float(horizon_s), 2.0 * self.window_s))
        self._samples: deque[tuple[float, FloatArray, NDArray[np.bool_]]] = deque()
        self._last_seq: int | None = None
        self.stopped: Stop | None = None
        """The stop that was decided (latched), or None."""
        self.checks = 0
        """Windows compared (a predicted motion of at least ``min_px``)."""
        self.last: tuple[float, float] | None = None
        """(predicted, measured) RMS image motion [px] of the last window compared."""

    def commanded(self, t: float, qdot: FloatArray) -> None:
        """The command sent at ``t`` [s] (joint velocities [rad/s], in force until the next)."""
        self._commands.add(t, np.asarray(qdot, dtype=float))

    def observe(self, feats: Features, controller: StereoServoController) -> Stop | None:
        """Compare new features with those of a capture at least a window older; the stop
        when the images did not follow the commands (None otherwise, or not new)."""
        if self.stopped is not None or feats.seq == self._last_seq:
            return self.stopped
        self._last_seq = feats.seq
        samples = self._samples
        samples.append((feats.stamp, feats.s, feats.valid))
        while len(samples) > 1 and samples[1][0] <= feats.stamp - self.window_s:
            samples.popleft()  # the newest capture a window old is kept
        if samples[0][0] > feats.stamp - self.window_s:
            return None
        t0, s0, v0 = samples[0]
        both = np.repeat(v0 & feats.valid, 4)
        if not both.any():
            return None
        dq = self._commands.since(t0, feats.stamp)
        if dq is None:
            return None
        predicted = image_motion(controller, dq)[both]
        measured = (feats.s - s0)[both]
        if not (np.all(np.isfinite(predicted)) and np.all(np.isfinite(measured))):
            return None
        pred = float(np.sqrt(np.mean(predicted**2)))
        meas = float(np.sqrt(np.mean(measured**2)))
        if pred < self.min_px:
            return None
        self.checks += 1
        self.last = (pred, meas)
        if meas < self.ratio * pred:
            self.stopped = Stop(
                ControlStatus.STOPPED_NO_RESPONSE,
                f"the commands over {feats.stamp - t0:.2f} s should have moved the features "
                f"by {pred:.1f} px (RMS) but the images moved {meas:.1f} px (less than "
                f"{self.ratio:g} of it): the cameras do not see the arm's motion",
            )
        return self.stopped
