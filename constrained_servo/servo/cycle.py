r"""The servo cycle, once: everything between a stereo frame and a command.

:class:`ServoCycle` is driven by the simulated image loop
(:func:`~constrained_servo.loops.image_loop.simulate_images`, one thread, simulated clock) and
by the wall-clock runtime (:class:`~constrained_servo.runtime.ServoRunner`, a detection
thread and a control loop); the drivers keep none of its policy. Two ways in:

* :meth:`ServoCycle.take` (the intake, a detection thread's work): a frame whose sequence
  number did not advance is not new; a pair whose capture times are further apart than the
  skew limit is not used (``desync_after`` in a row: 'stopped-desync'); each image is checked
  against the believed rig (:func:`checked_frame`), refused ones and the failures the driver
  reports with :meth:`ServoCycle.drop` are *dropped* (``max_dropped_frames`` in a row:
  'stopped-camera-fault'); an image repeating its camera's last one byte for byte while a
  non-zero command was in force since that camera's last new frame, or whose capture time
  does not advance, is not new (:class:`~constrained_servo.vision.frames.FrameAge`); a new
  frame goes to the tracker (the injected ``measure``) and its features are published,
  stamped with their capture time (from ``available_at`` on, when the driver simulates a
  latency);
* :meth:`ServoCycle.command` (the control loop's work): the stop of a camera fault or a
  desync, or the held features advanced by the image motion the commands since their
  capture should have caused (``predict``), passed to the controller with their capture time
  as ``features_stamp`` and the cycle's ``now``, so that features older than the age limit
  give the controller's defined stop ('stopped-stale'). The controller never reads the
  clock.

:meth:`ServoCycle.step` is both, for a one-thread driver. Every stop the cycle itself
commands is built by one method, through the controller's one entry point (features of
infinite age: zero velocity, or under an acceleration limit the fastest stop it allows),
with its named status.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from enum import Enum
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._types import FloatArray
from ..controller.controller import StereoServoController
from ..exceptions import InvalidInputError, ShapeError
from ..geometry.stereo import StereoRig
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..vision.frames import FrameAge, check_frame
from .monitor import FrameMonitor
from .policy import ServoPolicy
from .prediction import MotionIntegral, MotionLog, image_motion
from .readings import ReadingMonitor, ResponseMonitor, Stop
from .target import GoalState, TargetGoalSource

#: Frame -> (features (4m,) [px] with NaN where lost, (m,) mask of points seen in both images).
Measure = Callable[[Any], tuple[FloatArray, NDArray[np.bool_]]]
#: Slack of the "available by now" comparisons of a simulated clock [s].
TIME_EPS = 1e-12
#: Statuses of a command that stopped the arm (its goal is not reported as used).
_STOPS = frozenset(
    {
        ControlStatus.STOPPED_UNDERCONSTRAINED,
        ControlStatus.STOPPED_NO_POINTS,
        ControlStatus.STOPPED_STALE,
        ControlStatus.STOPPED_CAMERA_FAULT,
        ControlStatus.STOPPED_DESYNC,
        ControlStatus.STOPPED_TARGET_LOST,
    }
)


class Features(NamedTuple):
    """Features published by the intake."""

    s: FloatArray
    """(4m,) features [px], NaN where a point is lost."""
    valid: NDArray[np.bool_]
    """(m,) points seen in both images."""
    stamp: float
    """Capture time of the pair [s] (the older of its two images)."""
    seq: int
    """The pair's sequence number."""
    detected_at: float
    """When detection finished [s]."""
    received_at: float = math.nan
    """When the intake took the pair (its arrival) [s]."""
    goal: GoalState | None = None
    """The goal of this frame, with a target goal source (else None)."""


class FrameStatus(str, Enum):
    """What the intake did with a frame (a ``str``: JSON-ready, equal to its value)."""

    NEW = "new"
    """Checked, new, tracked: its features are published."""
    REPEATED = "repeated"
    """Not new (a repeated image while moving, or a capture time that did not advance): the
    held features keep their capture time and age."""
    SKEWED = "skewed"
    """Its two capture times are further apart than the skew limit: not used."""
    DROPPED = "dropped"
    """Refused by the frame check, None, or the camera or the tracker raised."""
    NOT_NEW = "not-new"
    """The same sequence number as the last pair taken (a driver polled again): ignored."""

    def __str__(self) -> str:
        return self.value


class Intake(NamedTuple):
    """What :meth:`ServoCycle.take` did with one frame."""

    status: FrameStatus
    """New, repeated, skewed, dropped or not new."""
    features: Features | None = None
    """The features published (a new frame), else None."""
    why: str | None = None
    """Why a frame was dropped."""
    frame: Any = None
    """The frame as checked (a (H, W, 1) image as its (H, W) view); None when refused."""
    detection_s: float = 0.0
    """Time the tracker took on it, on the cycle's ``timer`` [s] (0 without one)."""


def checked_frame(frame: Any, rig: StereoRig) -> tuple[Any, dict[str, NDArray[Any]]]:
    """The frame with its images checked against the rig, and what a frozen camera repeats.

    A stereo frame (``left``, ``right``) has each image checked by
    :func:`~constrained_servo.vision.frames.check_frame` against its camera of ``rig`` (the
    rig the controller believes: the one the images must match); a frame of features (a
    ``features`` attribute instead of pixels) has its features watched instead; any other
    frame passes unchecked.

    Returns:
        The frame (a (H, W, 1) image replaced by its (H, W) view) and, per watched camera
        name, the array whose exact repetition marks a frame that is not new.

    Raises:
        InvalidInputError, ShapeError: A None frame, or an image :func:`check_frame` refuses.
    """
    if frame is None:
        raise InvalidInputError("expected a stereo frame, got None (the camera delivered nothing)")
    if hasattr(frame, "left") or hasattr(frame, "right"):
        left = check_frame(getattr(frame, "left", None), rig.left.width, rig.left.height, "left")
        right = check_frame(
            getattr(frame, "right", None), rig.right.width, rig.right.height, "right"
        )
        if (left is not frame.left or right is not frame.right) and hasattr(frame, "_replace"):
            frame = frame._replace(left=left, right=right)
        return frame, {"left": left, "right": right}
    features = getattr(frame, "features", None)
    if features is not None:
        return frame, {"features": np.asarray(features)}
    return frame, {}


class ServoCycle:
    """Frames in, commands out: the frame checks, the tracker, the watchdogs, the prediction
    and the controller of one servo loop (see the module's docstring).

    Args:
        controller: The controller; its rig is the one the frames must match, its period
            ``dt`` [s] the control period. Its ``max_feature_age`` becomes the cycle's age
            limit: the policy's ``max_feature_age_s`` when given, else the controller's own,
            else :attr:`ServoPolicy.feature_age_limit` (:meth:`release` restores it).
        s_goal: (4m,) goal features [px]; None with a ``goal_source``.
        measure: The tracker: frame -> (features (4m,) with NaN where lost, (m,) mask).
        policy: The limits (frame rate, latency, age, faults, desync, prediction).
        timer: Clock [s] that times the tracker (``Features.detected_at``); None: the
            intake's ``now``.
        goal_source: Goals from a target the cameras see
            (:class:`~constrained_servo.servo.target.TargetGoalSource`): each new frame's
            detections of the target update s* (and its rate, fed forward), published with
            the frame's features; the prediction to the command time predicts s* too. A
            target not seen for longer than the feature-age limit, or never yet, stops the
            arm ('stopped-target-lost') until it is seen again.
        arm_ignores_commands: The arm never moves, whatever it is commanded (a dry run's, held
            still): an unchanged image is then a still scene, never a frozen camera
            (:attr:`arm_ignores_commands`, settable later).

    Raises:
        ShapeError: ``s_goal`` is not a finite vector of length 4m.
        InvalidInputError: neither ``s_goal`` nor ``goal_source``.
    """

    def __init__(
        self,
        controller: StereoServoController,
        s_goal: ArrayLike | None,
        measure: Measure,
        policy: ServoPolicy | None = None,
        *,
        timer: Callable[[], float] | None = None,
        goal_source: TargetGoalSource | None = None,
        arm_ignores_commands: bool = False,
    ) -> None:
        self.controller = controller
        self.arm_ignores_commands = bool(arm_ignores_commands)
        """True: the arm never moves (its commands are not obeyed), so the motion log that
        tells a still scene from a frozen camera records every command as zero."""
        self.policy = policy = policy or ServoPolicy()
        m = controller.m
        if s_goal is None and goal_source is None:
            raise InvalidInputError("the servo cycle needs s_goal or a goal_source")
        goal = np.zeros(4 * m) if s_goal is None else np.asarray(s_goal, dtype=float)
        if goal.shape != (4 * m,) or not np.all(np.isfinite(goal)):
            raise ShapeError(f"s_goal must be a finite vector of length {4 * m}, got {goal.shape}")
        self.s_goal = goal
        """The goal [px]: fixed, or with a goal source the last one commanded (zeros before)."""
        self.goal_source = goal_source
        self.goal_used: FloatArray | None = None
        """With a goal source, the s* of the last command [px] (None: the arm was stopped)."""
        self.measure = measure
        self.timer = timer
        self._previous_age = controller.max_feature_age
        if policy.max_feature_age_s is not None or controller.max_feature_age is None:
            controller.max_feature_age = policy.feature_age_limit
        self.max_feature_age = float(controller.max_feature_age)  # type: ignore[arg-type]
        """Oldest features obeyed [s] (the controller's limit, set for the cycle)."""
        self.monitor = FrameMonitor(
            policy.skew_limit, policy.desync_after, policy.max_dropped_frames
        )
        """The stream's counters and the camera-fault and desync decisions."""
        self.freshness = FrameAge(("left", "right", "features"))
        """Which frames are new (:class:`~constrained_servo.vision.frames.FrameAge`)."""
        self.last_fault: str | None = None
        """Why the last dropped frame was dropped."""
        self.used: Features | None = None
        """The features the last command used (None: none yet)."""
        self._features: Features | None = None  # replaced whole: read by another thread
        self._pending: deque[tuple[float, Features]] = deque()
        self._published = -math.inf
        self._count = 0
        self._nan = np.full(4 * m, np.nan)
        self._moves = MotionLog(self.max_feature_age + 1.0)
        self._motion = MotionIntegral(self.max_feature_age + 2.0 * controller.dt)
        self.readings = ReadingMonitor(
            getattr(controller.kin, "velocity_limit", None),
            policy.max_reading_age_s,
            policy.jump_margin_rad,
        )
        """The encoder watch ('stopped-robot-stale', 'stopped-robot-jump')."""
        self.response: ResponseMonitor | None = None
        """The image response check ('stopped-no-response'); None when disabled."""
        if policy.response_window_s is not None:
            self.response = ResponseMonitor(
                policy.response_window_s,
                policy.response_min_px,
                policy.response_ratio,
                policy.response_window_s + self.max_feature_age + 1.0,
            )

    # -- intake ---------------------------------------------------------------------------
    @property
    def features(self) -> Features | None:
        """The features last published (what the next command holds)."""
        return self._features

    def drop(self, why: str) -> Intake:
        """The camera failed to deliver a frame (it raised, timed out): a dropped frame."""
        self.monitor.error()
        self.last_fault = why
        return Intake(FrameStatus.DROPPED, why=why)

    def take(
        self,
        frame: Any,
        now: float,
        capture: tuple[float, float] | None = None,
        available_at: float | None = None,
    ) -> Intake:
        """Check, date and track one frame; publish its features if it is new.

        Args:
            frame: A stereo frame (``left``, ``right`` images; a ``seq`` number and
                ``t_left``/``t_right`` capture times if it has them, as a
                :class:`~constrained_servo.runtime.StampedStereoFrame`), a frame of features,
                or None (the camera delivered nothing: a dropped frame).
            now: When the frame was taken [s] (its arrival; the cycle's clock).
            capture: (left, right) capture times [s] on the cycle's clock; None: the frame's
                ``t_left``/``t_right``, or ``now`` without them.
            available_at: From when the features may be used [s] (a simulated latency);
                None: at once.

        Returns:
            What was done, and the features published.
        """
        seq = getattr(frame, "seq", None)
        if seq is None:
            self._count += 1
            seq = self._count
        if not self.monitor.is_new(int(seq)):
            return Intake(FrameStatus.NOT_NEW)
        if capture is None:
            t = float(now)
            capture = (float(getattr(frame, "t_left", t)), float(getattr(frame, "t_right", t)))
        t_left, t_right = capture
        if not self.monitor.usable(t_left, t_right):
            return Intake(FrameStatus.SKEWED)
        try:
            frame, watched = checked_frame(frame, self.controller.rig)
        except InvalidInputError as e:  # ShapeError included
            return self._refused(f"refused: {e}")
        stamp = min(t_left, t_right)
        times = {"left": t_left, "right": t_right, "features": stamp}
        fresh = [
            self.freshness.observe(
                name,
                img,
                times[name],
                at_rest=not self._moves.moved(self.freshness.stamp(name), times[name]),
            )
            for name, img in watched.items()
        ]
        if not all(fresh) or not stamp > self._published:
            self.monitor.repeat()
            return Intake(FrameStatus.REPEATED, frame=frame)
        started = float(now) if self.timer is None else self.timer()
        goal: GoalState | None = None
        try:
            s, valid = self.measure(frame)
            if self.goal_source is not None:
                goal = self.goal_source.observe_frame(frame, self.measure, stamp)
        except Exception as e:  # noqa: BLE001 -- a tracker failure: the frame is dropped
            return self._refused(f"the tracker raised {type(e).__name__}: {e}")
        done = float(now) if self.timer is None else self.timer()
        feats = Features(
            np.asarray(s, dtype=float),
            np.asarray(valid, dtype=bool),
            stamp,
            int(seq),
            done,
            float(now),
            goal,
        )
        self._published = stamp
        self.monitor.good()
        if available_at is None:
            self._features = feats
        else:
            self._pending.append((float(available_at), feats))
        return Intake(FrameStatus.NEW, feats, frame=frame, detection_s=done - started)

    def _refused(self, why: str) -> Intake:
        self.monitor.refuse()
        self.last_fault = why
        return Intake(FrameStatus.DROPPED, why=why)

    # -- command --------------------------------------------------------------------------
    def command(self, q: ArrayLike, now: float, q_time: float | None = None) -> ControlOutput:
        """The command of the cycle at ``now`` [s] from encoders ``q`` [rad] read at
        ``q_time`` [s] (None: now) and the held features (the newest available), under the
        camera-fault, desync, reading and response watchdogs."""
        pending = self._pending
        while pending and pending[0][0] <= now + TIME_EPS:
            self._features = pending.popleft()[1]
        feats = self._features
        self.used = feats
        stop = self.readings.check(q, now if q_time is None else q_time, now)
        if stop is None and self.response is not None:
            stop = self.response.stopped
        return self.output(q, feats, now, self.monitor.camera_fault, self.monitor.desync, stop)

    def step(self, frame: Any | None, q: ArrayLike, now: float) -> ControlOutput:
        """One cycle of a one-thread driver at ``now`` [s]: :meth:`take` the frame (None: no
        frame this cycle; a capture that delivered nothing is ``take(None, ...)`` or
        :meth:`drop`), then :meth:`command` from encoders ``q`` [rad]."""
        if frame is not None:
            self.take(frame, now)
        return self.command(q, now)

    def output(
        self,
        q: ArrayLike,
        feats: Features | None,
        now: float,
        camera_fault: bool = False,
        desync: bool = False,
        stop: Stop | None = None,
    ) -> ControlOutput:
        """The command at ``now`` [s] from encoders ``q`` and the given held features and
        stop conditions (what :meth:`command` commands; a log's replay calls it with the
        recorded inputs; ``stop``: a reading or response stop). Keeps the commanded motion
        for the prediction, the freeze test and the response check."""
        if camera_fault:
            out = self.stop(q, now, ControlStatus.STOPPED_CAMERA_FAULT, self._fault_reason())
        elif desync:
            mon = self.monitor
            out = self.stop(
                q,
                now,
                ControlStatus.STOPPED_DESYNC,
                f"{mon.desync_after} stereo pairs in a row with capture times more than "
                f"{mon.max_skew_s:g} s apart",
            )
        elif stop is not None:
            out = self.stop(q, now, stop.status, stop.reason)
        elif feats is None:  # nothing yet: no points (no stamp, no age)
            out = self.controller.compute(q, self._nan, self.s_goal, now=now)
        elif self.goal_source is not None and (lost := self._target_lost(feats, now)):
            out = self.stop(q, now, ControlStatus.STOPPED_TARGET_LOST, lost)
        else:
            s = feats.s
            at = self.prediction_time(feats, now)
            predicted = at == now
            if predicted:
                motion = self._motion.since(feats.stamp, now)  # else not obeyed: no need
                if motion is not None:
                    s = s + motion
            mask = None if feats.valid.all() else feats.valid
            goal, rate = self.s_goal, None
            if feats.goal is not None:  # s* of the same frame, predicted as s is
                goal, rate = feats.goal.at(at)
                if not feats.goal.feedforward:
                    rate = None
            if not math.isfinite(np.add.reduce(goal)) or (
                rate is not None and not math.isfinite(np.add.reduce(rate))
            ):  # a goal projected behind a camera: never passed on
                out = self.stop(
                    q,
                    now,
                    ControlStatus.STOPPED_TARGET_LOST,
                    "the goal from the target is not finite (the target left the rig's view)",
                )
            else:
                self.s_goal = goal
                out = self.controller.compute(
                    q, s, goal, mask, features_stamp=feats.stamp, now=now, s_goal_rate=rate
                )
        if self.goal_source is not None:
            running = out.status not in _STOPS
            self.goal_used = self.s_goal if running else None
        moving = bool(out.qdot.any())
        self._moves.record(now, moving and not self.arm_ignores_commands)
        if self.policy.predict:
            rate = image_motion(self.controller, out.qdot) if moving else np.zeros_like(self._nan)
            self._motion.add(now, rate)
        if self.response is not None:
            self.response.commanded(now, out.qdot)
            if feats is not None and stop is None:
                self.response.observe(feats, self.controller)  # a stop: from the next cycle
        return out

    def stop(self, q: ArrayLike, now: float, status: ControlStatus, reason: str) -> ControlOutput:
        """The stop the cycle commands, with its status and reason: the controller's defined
        stop for features of infinite age (zero velocity, or under an acceleration limit the
        fastest stop it allows)."""
        if self.controller.max_feature_age is None:
            raise InvalidInputError(
                "the controller's max_feature_age was unset after the servo cycle set it; "
                "the cycle's stops need it"
            )
        out = self.controller.compute(q, self._nan, self.s_goal, features_stamp=-math.inf, now=now)
        return out._replace(status=status, info=CycleInfo(stop_reason=reason))

    def prediction_time(self, feats: Features, now: float) -> float:
        """The time [s] a command at ``now`` predicts the features (and a target's goal) to:
        ``now`` when prediction is on and the features are within the age limit, else their
        capture time (they are used as they are)."""
        fresh = self.policy.predict and now - feats.stamp <= self.max_feature_age
        return now if fresh else feats.stamp

    def _target_lost(self, feats: Features, now: float) -> str | None:
        """Why the target's goal cannot be used at ``now`` [s], or None. Features too old to
        obey are the controller's stop ('stopped-stale'), whatever the target did."""
        if not now - feats.stamp <= self.max_feature_age:
            return None
        goal = feats.goal
        if goal is None or not goal.valid:
            return "the target has not been seen yet (too few of its tags for a pose)"
        age = now - goal.last_seen
        if not age <= self.max_feature_age:
            return (
                f"the target was last seen {age:.3f} s ago, longer than the feature-age limit "
                f"{self.max_feature_age:g} s (too few of its tags for a pose)"
            )
        return None

    def _fault_reason(self) -> str:
        mon = self.monitor
        run = max(mon.failed_run, mon.fault_after)
        last = "" if self.last_fault is None else f"; the last: {self.last_fault}"
        return f"{run} frames dropped in a row (max_dropped_frames {mon.fault_after}){last}"

    def release(self) -> None:
        """Give the controller back the ``max_feature_age`` it had before the cycle."""
        self.controller.max_feature_age = self._previous_age
