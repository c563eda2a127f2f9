r"""The wall-clock servo loop: a detection thread and a fixed-rate control loop.

:class:`ServoRunner` drives a :class:`~constrained_servo.runtime.interfaces.Robot` from the
images of a :class:`~constrained_servo.runtime.interfaces.StereoCamera` through one
:class:`~constrained_servo.servo.ServoCycle` (the object the simulated image loop drives
too), which holds every check, watchdog and prediction; the runner owns the threads, the
clock and the devices:

* a **detection thread** takes the newest stereo pair and hands it to the cycle's intake
  (:meth:`~constrained_servo.servo.ServoCycle.take`: skew, frame checks, a frozen driver's
  repeated bytes, the tag tracker, in the thread or handed to a worker process:
  :class:`~constrained_servo.runtime.detection_process.ProcessMeasure`), which publishes
  the features stamped with their capture time. The control loop never waits for it: it
  reads the last published features;
* the **control loop** runs on ``time.monotonic`` at the controller's period (sleep, then a
  short spin to the deadline; deadlines a cycle overran are counted as misses, not caught up
  in a burst). Each cycle reads the encoders and commands what the cycle decides
  (:meth:`~constrained_servo.servo.ServoCycle.command`: the held features advanced by the
  image motion the commands since their capture should have caused, their capture time as
  ``features_stamp`` so that the controller's ``max_feature_age`` turns a frozen camera
  into its defined stop);
* persistent skew gives status 'stopped-desync', persistent camera failures
  'stopped-camera-fault' (zero velocity both);
* a recorder that fails (a log writer whose disk is full: it raises, or reports its error
  on ``failure``) stops the arm with status 'stopped-log-failed' at the next cycle and ends
  the run normally, the error in :attr:`RunSummary.log_error` (not a traceback);
* whatever happens (end of the run, Ctrl-C, an exception), the robot gets a zero command and
  ``robot.stop()`` before :meth:`ServoRunner.run` returns or raises.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._types import FloatArray
from ..controller.controller import StereoServoController
from ..exceptions import DeviceError, InvalidInputError, LoopAbortedError
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..robot.setup import RobotSetup
from ..servo import (
    Features,
    FrameStatus,
    GoalState,
    Measure,
    MotionIntegral,
    ServoCycle,
    ServoPolicy,
    TargetGoalSource,
)
from ..servo.policy import AGE_PERIODS, SKEW_PERIODS
from ..servo.readings import Stop
from .hygiene import LoopHygiene, set_fifo
from .interfaces import Robot, StampedStereoFrame, StereoCamera, as_reading
from .watchdog import Clock, FixedRate, Sleep

__all__ = [
    "AGE_PERIODS",
    "HISTORY",
    "MISS_ADVICE_PERCENT",
    "RECORDER_FIFO_PRIORITY",
    "SKEW_PERIODS",
    "SWITCH_INTERVAL_S",
    "CycleRecord",
    "Features",
    "Measure",
    "MotionIntegral",
    "RunRecorder",
    "RunSummary",
    "ServoRunner",
]


#: Cycles (and pairs) whose timing a runner keeps for statistics: the last ~hour at 250 Hz.
HISTORY = 1_000_000
#: GIL switch interval [s] during a run: a thread woken at its deadline waits at most this
#: long for a thread running Python code (Python's default, 5 ms, is longer than a cycle).
SWITCH_INTERVAL_S = 2e-4
#: Deadlines missed [%] above which the summary suggests ``--rt-priority``.
MISS_ADVICE_PERCENT = 1.0
#: SCHED_FIFO priority of a recorder's thread in the control process (the bag writer or the
#: live view made with ``in_process=True``; by default they write in a process of their own,
#: :mod:`~constrained_servo.runtime.log_process`) while the control thread runs on SCHED_FIFO:
#: the lowest, below every other thread of the run, yet above the normal processes, so that
#: none of them preempts it while it holds the interpreter lock the real-time threads wait for
#: (measured: a niced writer on the normal scheduler took the control thread from 8 to 2900
#: missed deadlines per 10^4).
RECORDER_FIFO_PRIORITY = 1


class CycleRecord(NamedTuple):
    """What one control cycle saw and did (for a log)."""

    now: float
    """The cycle's time [s]."""
    q: FloatArray
    """Measured joint positions [rad]."""
    q_time: float
    """Time of the encoder reading [s]."""
    qdot: FloatArray
    """Commanded joint velocities [rad/s]."""
    s: FloatArray
    """The held features the cycle used, before prediction [px] (NaN: none)."""
    valid: NDArray[np.bool_]
    """Their mask."""
    seq: int
    """Sequence number of the pair they come from (-1: none yet)."""
    stamp: float
    """Their capture time [s] (NaN: none)."""
    status: str
    """The controller's status."""
    goal: GoalState | None = None
    """With a goal source (a target), the goal the held features came with (None: none)."""
    goal_time: float = math.nan
    """When the cycle took that goal [s]: its time, or the features' capture time when they
    were too old to predict (the goal used is ``goal.at(goal_time)``)."""

    def goal_taken(self) -> tuple[FloatArray, FloatArray] | None:
        """The goal s* [px] and its rate [px/s] the cycle took (``goal.at(goal_time)``; the
        frame's own without a goal time); None without a goal source."""
        g, t = self.goal, self.goal_time
        if g is None:
            return None
        return g.at(t) if math.isfinite(t) else (g.s_goal, g.s_goal_rate)


class RunRecorder(Protocol):
    """Receives the frames the detection used and every cycle (e.g. a ROS 2 bag writer).

    Called from the detection thread and from the control loop: it must not block (queue
    the work). A recorder that writes in a thread of its own reports the error that ended
    its writing on an attribute ``failure`` (None while it works; optional): the runner
    checks it every cycle and stops the arm ('stopped-log-failed'), as it does when
    :meth:`frame` or :meth:`cycle` raise."""

    def frame(self, frame: StampedStereoFrame, features: Features | None) -> None:
        """A new pair: its features, or None when it was not used (skewed or refused)."""

    def cycle(self, record: CycleRecord) -> None:
        """One control cycle."""

    # optional: ``realtime(priority: int | None) -> str`` puts the recorder's own thread on
    # SCHED_FIFO ``priority`` (None: back to the normal scheduler) and says what it runs on;
    # the runner calls it while its control thread is on SCHED_FIFO


@dataclass
class RunSummary:
    """What a run did. Counts are over the whole run."""

    cycles: int
    """Control cycles run."""
    misses: int
    """Deadlines missed (a cycle ended after the next deadline)."""
    frames: int
    """New stereo pairs the detection thread saw."""
    drops: int
    """Pairs lost: sequence gaps, skewed, repeated, refused or failed, plus camera exceptions."""
    stops: dict[str, int]
    """Cycles per stopped status ('stopped-stale', 'stopped-desync', ...)."""
    statuses: dict[str, int]
    """Cycles per status, every status."""
    duration_s: float
    """Wall-clock duration of the control loop [s]."""
    rate_hz: float
    """Control rate [Hz]."""
    max_feature_age_s: float
    """Oldest features obeyed [s]."""
    final_error_px: float | None = None
    """RMS image error of the last features to the goal [px], where points were seen."""
    final_error_3d_m: float | None = None
    """Mean 3D distance of the control points to their goal [m], where the truth is known
    (a simulated world)."""
    interrupted: bool = False
    """The run was stopped by Ctrl-C (SIGINT)."""
    gaps: int = 0
    skewed: int = 0
    repeated: int = 0
    refused: int = 0
    camera_errors: int = 0
    robot_errors: int = 0
    log_error: str | None = None
    """Why the recorder (the log) failed, which stopped the run ('stopped-log-failed');
    None when it did not."""
    extra: dict[str, Any] = field(default_factory=dict)
    """More measurements (e.g. the world's)."""

    @property
    def miss_percent(self) -> float:
        """Deadlines missed, in percent of the deadlines (those run and those skipped) [%]."""
        deadlines = self.cycles + self.misses
        return 100.0 * self.misses / deadlines if deadlines else 0.0

    @property
    def missed_captures(self) -> int | None:
        """Frames the world or camera reports it failed to capture on time (``extra``'s
        ``missed_captures``); None when it reports none."""
        v = self.extra.get("missed_captures")
        return None if v is None else int(v)

    def advice(self) -> str | None:
        """One line suggesting ``--rt-priority`` when more than
        :data:`MISS_ADVICE_PERCENT` % of the deadlines were missed under the normal
        scheduler; None otherwise."""
        if self.miss_percent <= MISS_ADVICE_PERCENT:
            return None
        if str(self.extra.get("scheduling", "normal")).startswith("SCHED_FIFO"):
            return None
        return (
            f"note: {self.miss_percent:.1f} % of the deadlines were missed; "
            "--rt-priority 80 runs the control thread under SCHED_FIFO (needs root, "
            "CAP_SYS_NICE (setcap cap_sys_nice+ep on the interpreter) or an rtprio limit "
            "in /etc/security/limits.conf, e.g. '@realtime - rtprio 99')"
        )

    def to_dict(self) -> dict[str, Any]:
        """The summary as JSON-ready values: the fields, and the table's derived ones
        (``miss_percent``, ``missed_captures``)."""
        data = asdict(self)
        data.update(miss_percent=self.miss_percent, missed_captures=self.missed_captures)
        return data

    def rows(self) -> list[tuple[str, str]]:
        """(name, value) rows of the summary table."""

        def mm(v: float | None) -> str:
            return "n/a" if v is None else f"{1e3 * v:.3f}"

        stops = ", ".join(f"{k} {v}" for k, v in sorted(self.stops.items())) or "none"
        return [
            ("cycles", f"{self.cycles} in {self.duration_s:.2f} s at {self.rate_hz:g} Hz"),
            ("deadline misses", f"{self.misses} ({self.miss_percent:.2f} %)"),
            ("frames", str(self.frames)),
            (
                "missed captures",
                "n/a" if self.missed_captures is None else str(self.missed_captures),
            ),
            (
                "dropped frames",
                (
                    f"{self.drops} (gaps {self.gaps}, skewed {self.skewed}, repeated "
                    f"{self.repeated}, refused {self.refused}, camera errors "
                    f"{self.camera_errors})"
                ),
            ),
            ("refused frames", str(self.refused)),
            ("stops by status", stops),
            ("robot errors", str(self.robot_errors)),
            *([] if self.log_error is None else [("log failed", self.log_error)]),
            (
                "final pixel error [px]",
                "n/a" if self.final_error_px is None else f"{self.final_error_px:.3f}",
            ),
            ("final 3D error [mm]", mm(self.final_error_3d_m)),
        ]

    def table(self) -> str:
        """The summary as a Markdown table."""
        rows = self.rows()
        w = max(len(k) for k, _ in rows)
        lines = [f"| {'':<{w}} | value |", f"|{'-' * (w + 2)}|-------|"]
        lines += [f"| {k:<{w}} | {v} |" for k, v in rows]
        return "\n".join(lines)


class ServoRunner:
    """Servo a robot from a stereo camera in wall-clock time.

    Args:
        controller: The controller; its period ``dt`` [s] is the control period.
        camera: The stereo camera (started and stopped by :meth:`run`).
        robot: The robot (``stop()`` at the end of :meth:`run`, whatever happens).
        s_goal: (4m,) goal features [px]; None with a ``goal_source``.
        setup: The robot setup, for the default tag tracker (its ``[tags]``).
        measure: Frame -> (features (4m,) with NaN where lost, (m,) mask); default the tag
            tracker of :class:`~constrained_servo.servo.Measurement`.
        camera_rate_hz: The camera's frame rate [Hz] (for the default limits).
        latency_s: Expected delay from capture to published features [s]; None: one camera
            period.
        max_feature_age: Oldest features obeyed [s], set on the controller; None: the
            controller's if it has one, else ``AGE_PERIODS`` camera periods plus the latency.
        max_skew_s: Largest ``|t_left - t_right|`` of a usable pair [s]; None: half a period.
        desync_after: Skewed pairs in a row that stop the arm ('stopped-desync').
        fault_after: Failed pairs (or camera exceptions) in a row that stop the arm
            ('stopped-camera-fault'); also robot exceptions in a row that end the run.
        predict: Advance the features by the commanded motion since their capture.
        recorder: Receives frames and cycles (e.g.
            :class:`~constrained_servo.runtime.log.BagRecorder`).
        truth: Returns the true 3D error [m] at the end (a simulated world), or None.
        clock: Monotonic clock [s] (the cameras' and the robot's stamps are on it).
        sleep: Sleep function [s].
        spin_s: Spin this long before each deadline [s].
        poll_s: The detection thread's sleep when no new pair has come [s].
        warmup_s: Wait up to this long [s] for the first features before the control loop
            starts (cameras and renderers take a while to deliver their first pair); the
            run's duration counts from the loop's start. The robot is not commanded meanwhile.
        realtime_priority: SCHED_FIFO priority of the control thread during the loop (needs
            root or CAP_SYS_NICE; refused, the normal scheduler, said in
            :attr:`scheduling`); None: the normal scheduler
            (:class:`~constrained_servo.runtime.hygiene.LoopHygiene`).
        manage_gc: Freeze the garbage collector's objects and collect only in the control
            loop's slack during the run.
        goal_source: Goals from a target the cameras see, from the same frames
            (:class:`~constrained_servo.servo.TargetGoalSource`; see
            :class:`~constrained_servo.servo.ServoCycle`).
    """

    def __init__(
        self,
        controller: StereoServoController,
        camera: StereoCamera,
        robot: Robot,
        s_goal: ArrayLike | None,
        *,
        setup: RobotSetup | None = None,
        measure: Measure | None = None,
        camera_rate_hz: float = 30.0,
        latency_s: float | None = None,
        max_feature_age: float | None = None,
        max_skew_s: float | None = None,
        desync_after: int = 3,
        fault_after: int = 5,
        predict: bool = True,
        recorder: RunRecorder | None = None,
        truth: Callable[[], float] | None = None,
        clock: Clock = time.monotonic,
        sleep: Sleep = time.sleep,
        spin_s: float = 0.0002,
        poll_s: float = 0.002,
        warmup_s: float = 5.0,
        realtime_priority: int | None = None,
        manage_gc: bool = True,
        goal_source: TargetGoalSource | None = None,
    ) -> None:
        self.controller = controller
        self.camera, self.robot = camera, robot
        if measure is None:
            if setup is None:
                raise InvalidInputError(
                    "ServoRunner needs a measure function or the robot setup (for its tag tracker)"
                )
            from ..servo import Measurement

            measure = Measurement(setup)
        self.measure = measure
        for name, v in (("camera_rate_hz [Hz]", camera_rate_hz), ("poll_s [s]", poll_s)):
            if not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be finite and > 0, got {v}")
        if not (math.isfinite(warmup_s) and warmup_s >= 0):
            raise InvalidInputError(f"warmup_s [s] must be finite and >= 0, got {warmup_s}")
        self.warmup_s = float(warmup_s)
        if realtime_priority is not None and not 1 <= int(realtime_priority) <= 99:
            raise InvalidInputError(
                f"realtime_priority must be 1-99 (SCHED_FIFO), got {realtime_priority}"
            )
        self.realtime_priority = realtime_priority
        self.manage_gc = bool(manage_gc)
        self.scheduling = "normal"
        """The control thread's scheduler in the last run (or why SCHED_FIFO was refused)."""
        self.detection_scheduling = "normal"
        """The detection thread's (SCHED_FIFO one below the control thread's, if any)."""
        self.recorder_scheduling = "normal"
        """The recorder's thread's (SCHED_FIFO :data:`RECORDER_FIFO_PRIORITY` while the
        control thread is on SCHED_FIFO, for recorders with a ``realtime`` method)."""
        self.policy = ServoPolicy(
            rate_hz=float(camera_rate_hz),
            latency_s=latency_s,
            predict=bool(predict),
            max_feature_age_s=max_feature_age,
            max_dropped_frames=fault_after,
            max_skew_s=max_skew_s,
            desync_after=desync_after,
        )
        """The cycle's limits (built from the keyword arguments)."""
        self.cycle = ServoCycle(
            controller, s_goal, measure, self.policy, timer=clock, goal_source=goal_source
        )
        """The servo cycle both threads drive: every check, watchdog and prediction."""
        self.s_goal = self.cycle.s_goal
        self.camera_rate_hz = self.policy.rate_hz
        self.latency_s = self.policy.latency
        self.max_feature_age = self.cycle.max_feature_age
        self.monitor = self.cycle.monitor
        self.freshness = self.cycle.freshness
        """Which pairs are new (:class:`~constrained_servo.vision.frames.FrameAge`)."""
        self.fault_after = int(fault_after)
        self.predict = self.policy.predict
        self.recorder = recorder
        self.truth = truth
        self.clock, self.sleep = clock, sleep
        self.spin_s, self.poll_s = float(spin_s), float(poll_s)
        self.period = controller.dt
        self.sizes = (
            (controller.rig.left.width, controller.rig.left.height),
            (controller.rig.right.width, controller.rig.right.height),
        )
        self._stop = threading.Event()
        self._detection_error: Exception | None = None
        self._recorder_error: Exception | None = None
        self.log_error: str | None = None
        """Why the recorder failed in the last run (None: it did not)."""
        m = controller.m
        self._nan = np.full(4 * m, np.nan)
        self._no_mask = np.zeros(m, dtype=bool)
        self.statuses: Counter[str] = Counter()
        self.last_q: FloatArray | None = None
        """The last joint reading [rad] (None: none yet)."""
        self.last_q_time = math.nan
        self.robot_errors = 0
        self._robot_error_run = 0
        self._last_used_seq = -1
        self.last_output: ControlOutput | None = None
        self.last_features: Features | None = None
        self.lateness: deque[float] = deque(maxlen=HISTORY)
        """Wake-up lateness of the last cycles [s] (the control period's jitter)."""
        self.frame_to_command: deque[float] = deque(maxlen=HISTORY)
        """Capture-to-command delay [s] of the last pairs, the first time a command used each."""
        self.arrival_to_command: deque[float] = deque(maxlen=HISTORY)
        """Arrival-to-command delay [s] of the same pairs: from when the detection thread took
        the pair (the camera's own capture-to-delivery time left out) to that command."""
        self.detection_s: deque[float] = deque(maxlen=HISTORY)
        """Wall-clock time [s] the tracker took on each pair it published."""
        self.thread_cpu_s: dict[str, float] = {}
        """CPU time per thread [s] over the run ('control', 'detection')."""

    # -- detection ---------------------------------------------------------------------
    @property
    def features(self) -> Features | None:
        """The features last published by the detection thread."""
        return self.cycle.features

    def detect_once(self) -> bool:
        """Take the newest pair and hand it to the cycle; whether the pair was new."""
        received = self.clock()
        try:
            frame = self.camera.latest()
        except Exception as e:  # noqa: BLE001 -- a driver may raise anything: a dropped frame
            self.cycle.drop(f"the camera raised {type(e).__name__}: {e}")
            return False
        if frame is None:  # nothing captured yet
            return False
        intake = self.cycle.take(frame, received)
        if intake.status is FrameStatus.NOT_NEW:
            return False
        feats = intake.features
        if feats is not None:
            self.detection_s.append(intake.detection_s)
        if self.recorder is not None and self._recorder_error is None:
            try:
                self.recorder.frame(frame, feats)
            except Exception as e:  # noqa: BLE001 -- a log's failure stops the arm, not the thread
                self._recorder_error = e
        return True

    def _detection_loop(self) -> None:
        t0 = time.thread_time()
        if self.realtime_priority is not None:
            # just below the control thread: preempted by another process while it holds
            # the interpreter lock, it would hold up the real-time control thread
            self.detection_scheduling = set_fifo(max(int(self.realtime_priority) - 1, 1))[0]
        try:
            while not self._stop.is_set():
                if not self.detect_once():
                    self.sleep(self.poll_s)
        except Exception as e:  # noqa: BLE001 -- e.g. a recorder's: the control loop re-raises
            self._detection_error = e
        finally:
            self.thread_cpu_s["detection"] = time.thread_time() - t0

    # -- control -----------------------------------------------------------------------
    def cycle_output(
        self,
        q: FloatArray,
        feats: Features | None,
        now: float,
        camera_fault: bool = False,
        desync: bool = False,
        stop: Stop | None = None,
    ) -> ControlOutput:
        """The command of a cycle at ``now`` [s] from encoders ``q`` and the held features
        (what :meth:`control_once` commands; a log's replay calls it with the recorded
        inputs): :meth:`~constrained_servo.servo.ServoCycle.output`."""
        return self.cycle.output(q, feats, now, camera_fault, desync, stop)

    def control_once(self, now: float) -> ControlOutput | None:
        """One control cycle at time ``now`` [s]; None when the robot could not be read."""
        try:
            reading = as_reading(self.robot.read())
            q = reading.q
        except Exception as e:  # noqa: BLE001 -- a driver may raise anything
            self._robot_failed(e)
            return None
        self.last_q, self.last_q_time = q, float(reading.time)
        out = self.cycle.command(q, now, reading.time)
        feats = self.cycle.used
        try:
            self.robot.command(out.qdot)
        except Exception as e:  # noqa: BLE001
            self._robot_failed(e)
        else:
            self._robot_error_run = 0
        if feats is not None and feats.seq != self._last_used_seq:
            self._last_used_seq = feats.seq
            sent = self.clock()
            self.frame_to_command.append(sent - feats.stamp)
            self.arrival_to_command.append(sent - feats.received_at)
        self.statuses[out.status.value] += 1
        self.last_output, self.last_features = out, feats
        self._record(now, q, float(reading.time), out, feats)
        return out

    def _record(
        self, now: float, q: FloatArray, q_time: float, out: ControlOutput, feats: Features | None
    ) -> None:
        """Hand the cycle to the recorder; a recorder that raises is a failed log."""
        if self.recorder is None or self._recorder_error is not None:
            return
        goal = None if feats is None else feats.goal
        goal_time = math.nan
        if goal is not None and feats is not None:  # the time the cycle took s* at
            goal_time = self.cycle.prediction_time(feats, now)
        try:
            self.recorder.cycle(
                CycleRecord(
                    now,
                    q,
                    q_time,
                    out.qdot,
                    self._nan if feats is None else feats.s,
                    self._no_mask if feats is None else feats.valid,
                    -1 if feats is None else feats.seq,
                    math.nan if feats is None else feats.stamp,
                    out.status.value,
                    goal,
                    goal_time,
                )
            )
        except Exception as e:  # noqa: BLE001 -- a log's failure stops the arm: next cycle
            self._recorder_error = e

    def recorder_failure(self) -> Exception | None:
        """The recorder's failure: an exception its :meth:`RunRecorder.frame` or
        :meth:`RunRecorder.cycle` raised, or its ``failure`` attribute (its writer thread's or
        writer process's error); None while it works."""
        if self._recorder_error is not None:
            return self._recorder_error
        failure = getattr(self.recorder, "failure", None)
        return failure if isinstance(failure, BaseException) else None  # type: ignore[return-value]

    def _stop_for_log(self, now: float, error: BaseException) -> None:
        """The last cycle of a run whose log failed: zero, status 'stopped-log-failed'."""
        reason = f"the log could not be written: {type(error).__name__}: {error}"
        self.log_error = " ".join(reason.split())
        feats = self.cycle.used
        q = self.last_q
        if q is None:  # no reading yet: hold still without the controller
            nv = self.controller.kin.nv
            self.last_output = ControlOutput(
                np.zeros(nv),
                np.zeros(6),
                np.zeros_like(self._nan),
                np.zeros(0, np.intp),
                CycleInfo(stop_reason=self.log_error),
                ControlStatus.STOPPED_LOG_FAILED,
            )
            try:
                self.robot.command(np.zeros(nv))
            except Exception:  # noqa: BLE001 -- run() commands zero again and stops
                pass
            self.statuses[ControlStatus.STOPPED_LOG_FAILED.value] += 1
            return
        out = self.cycle_output(
            q, feats, now, stop=Stop(ControlStatus.STOPPED_LOG_FAILED, self.log_error)
        )
        try:
            self.robot.command(out.qdot)
        except Exception:  # noqa: BLE001 -- run() commands zero again and stops
            pass
        self.statuses[out.status.value] += 1
        self.last_output = out
        self._record(now, q, self.last_q_time, out, feats)  # e.g. to the live view

    def _robot_failed(self, error: Exception) -> None:
        self.robot_errors += 1
        self._robot_error_run += 1
        try:  # a failed read or command: try to hold the arm still
            self.robot.command(np.zeros(self.controller.kin.nv))
        except Exception:  # noqa: BLE001 -- already failing; counted above
            pass
        if self._robot_error_run >= self.fault_after:
            raise DeviceError(
                f"the robot failed {self._robot_error_run} times in a row "
                f"(last: {type(error).__name__}: {error})"
            ) from error

    # -- the run -----------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ask a running :meth:`run` to end after its current cycle (thread-safe)."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> RunSummary:
        """Run until ``duration_s`` [s] have passed (None: until :meth:`request_stop` or
        Ctrl-C). Ctrl-C (KeyboardInterrupt) ends the run normally, ``interrupted`` set.

        A recorder that fails ends the run after a last cycle commanding zero with status
        'stopped-log-failed' (:attr:`RunSummary.log_error` says why).

        Raises:
            DeviceError: When the robot fails ``fault_after`` times in a row (after the stop).
            LoopAbortedError: When the detection thread failed (after the stop).
        """
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
            raise InvalidInputError(f"duration [s] must be finite and > 0, got {duration_s}")
        self._stop.clear()
        self._recorder_error, self.log_error = None, None
        rate = FixedRate(self.period, self.clock, self.sleep, self.spin_s)
        hygiene = LoopHygiene(self.realtime_priority, self.manage_gc)
        interrupted = False
        switch = sys.getswitchinterval()
        detector = threading.Thread(
            target=self._detection_loop, name="servo-detection", daemon=True
        )
        cpu0 = time.thread_time()
        t0 = t_end = self.clock()
        try:
            self.camera.start()
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            detector.start()
            self._warm_up()
            with hygiene:
                self.scheduling = hygiene.scheduling
                if self.scheduling.startswith("SCHED_FIFO"):
                    self.recorder_scheduling = self._recorder_realtime(RECORDER_FIFO_PRIORITY)
                t0 = self.clock()
                rate.start(t0)
                while not self._stop.is_set():
                    tick = rate.wait()
                    if duration_s is not None and tick.now - t0 >= duration_s:
                        break
                    if self._detection_error is not None:
                        raise LoopAbortedError(
                            f"the detection thread failed: "
                            f"{type(self._detection_error).__name__}: "
                            f"{self._detection_error}"
                        ) from self._detection_error
                    failure = self.recorder_failure()
                    if failure is not None:  # a log that cannot be written: stop the arm
                        self._stop_for_log(tick.now, failure)
                        break
                    self.control_once(tick.now)
                    self.lateness.append(tick.lateness)
                    rate.finish()
                    hygiene.collect(rate.cycles, rate.deadline - self.clock())  # type: ignore[operator]
        except KeyboardInterrupt:
            interrupted = True
        finally:
            t_end = self.clock()
            self._stop.set()
            sys.setswitchinterval(switch)
            if self.recorder_scheduling.startswith("SCHED_FIFO"):
                self._recorder_realtime(None)  # what is left is written on the normal scheduler
            try:
                self.robot.command(np.zeros(self.controller.kin.nv))
            except Exception:  # noqa: BLE001 -- stop() below is the one that must happen
                pass
            try:
                self.robot.stop()
            finally:
                if detector.is_alive():
                    detector.join(timeout=5.0)
                self.thread_cpu_s["control"] = time.thread_time() - cpu0
                self.camera.stop()
        return self._summary(rate, t_end - t0, interrupted)

    def _recorder_realtime(self, priority: int | None) -> str:
        """The recorder's thread on SCHED_FIFO ``priority`` (None: the normal scheduler);
        what it runs on ('normal' for a recorder without a ``realtime`` method)."""
        realtime = getattr(self.recorder, "realtime", None)
        if realtime is None:
            return "normal"
        try:
            return str(realtime(priority))
        except Exception as e:  # noqa: BLE001 -- a recorder's: the run goes on as it is
            return f"normal ({type(e).__name__}: {e})"

    def _warm_up(self) -> None:
        """Wait for the first published features (at most ``warmup_s``)."""
        until = self.clock() + self.warmup_s
        while (
            self.cycle.features is None
            and self._detection_error is None
            and not self._stop.is_set()
            and self.clock() < until
        ):
            self.sleep(self.poll_s)

    def _summary(self, rate: FixedRate, duration: float, interrupted: bool) -> RunSummary:
        mon = self.monitor
        err_px = None
        feats = self.last_features
        if feats is not None and feats.valid.any():
            d = (feats.s - self.cycle.s_goal).reshape(-1, 4)[feats.valid]  # a target's: the last
            err_px = float(np.sqrt(np.mean(d**2)))
        statuses = dict(self.statuses)
        return RunSummary(
            cycles=rate.cycles,
            misses=rate.misses,
            frames=mon.frames,
            drops=mon.drops,
            stops={k: v for k, v in statuses.items() if ControlStatus(k).is_stop},
            statuses=statuses,
            duration_s=duration,
            rate_hz=1.0 / self.period,
            max_feature_age_s=self.max_feature_age,
            final_error_px=err_px,
            final_error_3d_m=None if self.truth is None else float(self.truth()),
            interrupted=interrupted,
            gaps=mon.gaps,
            skewed=mon.skewed,
            repeated=mon.repeated,
            refused=mon.refused,
            camera_errors=mon.errors,
            robot_errors=self.robot_errors,
            log_error=self.log_error,
            extra={
                "scheduling": self.scheduling,
                "detection_scheduling": self.detection_scheduling,
                "recorder_scheduling": self.recorder_scheduling,
            },
        )
