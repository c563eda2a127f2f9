r"""Image-in-the-loop simulation: a camera-rate, late, lossy measurement of a dynamic arm.

The world (:class:`~constrained_servo.world.MujocoWorld`) is the plant and the image source:
the loop reads its joint encoders and its rendered frames, nothing else. The tracker
(:func:`~constrained_servo.vision.detect_tags`) turns each stereo frame into features and a
validity mask. Timing, as on a real rig:

* frames are captured every :math:`1/f_c` [s] (``camera_rate_hz``) and become available
  ``latency_s`` later (default one camera period: exposure, transfer, detection);
* the controller runs every ``dt`` [s] on the encoders of now and the newest available
  features, held between frames;
* with ``predict``, the held features are advanced by the image motion the commands sent
  since the frame's capture should have caused, :math:`\hat s = s_{t_c} + \sum J(q_k)
  J_{tool}(q_k) \dot q_k\, dt` (the image Jacobian at the encoders, through the controller's
  own model of the rig), which removes most of the delay from the loop.

Watchdogs, as a real rig needs them (see ``docs/safety.md``), are those of the servo cycle
(:class:`~constrained_servo.servo.ServoCycle`, the very object the wall-clock runtime
drives), with the limits of :class:`CameraTiming` (the cycle's
:class:`~constrained_servo.servo.ServoPolicy`):

* every frame is checked (:func:`~constrained_servo.vision.frames.check_frame`: the believed
  rig's image size, uint8, 1 or 3 channels); a refused frame, a None frame, a driver that
  raises or a tracker that raises is a *dropped* frame; after
  :attr:`CameraTiming.max_dropped_frames` in a row the loop ends with status
  'stopped-camera-fault';
* a frame that repeats the last one byte for byte while a non-zero command was in force
  since that camera's last new frame, or whose capture time does not advance, is not new
  (:class:`~constrained_servo.vision.frames.FrameAge`): the features keep their old capture
  time, which the controller gets as ``features_stamp``; beyond
  :attr:`CameraTiming.feature_age_limit` it stops the arm ('stopped-stale');
* whatever ends the loop, its last act on the world is a zero velocity command.

The goal images are rendered at the goal configuration (teach by showing) and detected like
every other frame. Metrics that need the truth (``final_error_3d_m``) come from the world's
state at the end; the controller never sees it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..controller.controller import StereoServoController
from ..exceptions import (
    ConstrainedServoError,
    InvalidInputError,
    LoopAbortedError,
    VisibilityError,
    WorldError,
)
from ..geometry.stereo import StereoRig
from ..geometry.target_goal import goal_points as target_goal_points
from ..laws.output import ControlOutput, ControlStatus
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
from ..robot.target import pose_vector
from ..servo import (
    FrameStatus,
    Intake,
    Measure,
    Measurement,
    ServoCycle,
    ServoPolicy,
    TargetGoalSource,
    checked_frame,
    frame_target_tags,
)
from ..servo.policy import AGE_PERIODS, DEFAULT_CAMERA_RATE, DEFAULT_MAX_DROPPED_FRAMES
from .simulation import Trace, TraceRecorder

if TYPE_CHECKING:
    from ..runtime.interfaces import World

__all__ = [
    "DEFAULT_CAMERA_RATE",
    "DEFAULT_MAX_DROPPED_FRAMES",
    "DEFAULT_WORLD_DT",
    "STALE_PERIODS",
    "CameraTiming",
    "FrameLog",
    "Measure",
    "Measurement",
    "checked_frame",
    "simulate_images",
]

FloatArray = NDArray[np.float64]
FrameCallback = Callable[[int, Any, FloatArray, NDArray[np.bool_]], None]

#: Control period [s] of image-in-the-loop runs unless given.
DEFAULT_WORLD_DT = 0.002
#: Camera periods, on top of the latency, that features may age before the controller stops
#: the arm, unless given (:data:`constrained_servo.servo.policy.AGE_PERIODS`).
STALE_PERIODS = AGE_PERIODS

#: When frames are taken and when the controller gets them: the servo cycle's limits
#: (:class:`~constrained_servo.servo.ServoPolicy`: ``rate_hz``, ``latency_s``, ``predict``,
#: ``max_feature_age_s``, ``max_dropped_frames``, ...), under the image loop's name.
CameraTiming = ServoPolicy


def _capture_times(world: World, frame: Any, t: float) -> tuple[float, float]:
    """The frame's (left, right) capture times on the loop's clock [s]: its ``t_left`` and
    ``t_right`` (a pair stamped per camera) or its ``time_s``, on the world's clock, shifted
    by the world's clock offset, so a late, frozen or skewed stamp stays so; t without one."""
    now = getattr(world, "time", None)

    def shifted(stamp: Any) -> float:
        if stamp is None:
            return t
        return t + (float(stamp) - float(now)) if now is not None else float(stamp)

    if hasattr(frame, "t_left") or hasattr(frame, "t_right"):
        return shifted(getattr(frame, "t_left", None)), shifted(getattr(frame, "t_right", None))
    c = shifted(getattr(frame, "time_s", None))
    return c, c


def _goal_features(
    world: World, measure: Measure, q_goal: FloatArray, rig: StereoRig
) -> FloatArray:
    world.reset(q_goal)
    if hasattr(measure, "reset"):
        measure.reset()  # the goal and the start are different scenes for a tracker
    # a refused goal frame raises: there is nothing to servo to
    frame, _ = checked_frame(world.render(), rig)
    s_goal, valid = measure(frame)
    if not valid.all():
        raise VisibilityError(
            f"the goal images do not show every tag in both cameras (missing points "
            f"{np.flatnonzero(~valid).tolist()}): choose another goal configuration"
        )
    return s_goal


@dataclass
class FrameLog:
    """The image loop's record of its frames, one entry per captured frame (the trace's
    frame keys, see :meth:`extra`).

    Args:
        m: Number of control points.
    """

    m: int
    time_s: list[float] = field(default_factory=list)
    """Capture time of each frame [s] (``frame_time_s``)."""
    wall_s: list[float] = field(default_factory=list)
    """Render and intake (checks, tracker) of each frame, wall clock [s] (``frame_wall_s``)."""
    status: list[str] = field(default_factory=list)
    """'new', 'repeated', 'skewed' or 'dropped' (``frame_status``)."""
    detected: list[list[bool]] = field(default_factory=list)
    """The (m,) mask of each frame; a repeated frame's is its last features' (``detected``)."""
    ambiguous_ids: list[list[int]] = field(default_factory=list)
    """Ids left out as seen twice in an image, per frame (``ambiguous_ids``)."""
    faults: list[tuple[int, str]] = field(default_factory=list)
    """(frame index, why) of each dropped frame (``frame_faults``)."""

    def __len__(self) -> int:
        return len(self.time_s)

    def add(
        self,
        t: float,
        intake: Intake,
        wall: float,
        valid: NDArray[np.bool_] | None,
        ambiguous: list[int],
    ) -> None:
        """One frame captured at ``t`` [s]: what the cycle's intake did with it."""
        status = intake.status
        self.time_s.append(t)
        self.wall_s.append(wall)
        self.status.append(status.value)
        used = status in (FrameStatus.NEW, FrameStatus.REPEATED) and valid is not None
        self.detected.append(valid.tolist() if used and valid is not None else [False] * self.m)
        self.ambiguous_ids.append(ambiguous if used else [])
        if status is FrameStatus.DROPPED:
            self.faults.append((len(self.time_s) - 1, intake.why or ""))

    def extra(self) -> dict[str, Any]:
        """The frame keys of the trace (``Trace.extra``), JSON-ready."""
        det = np.asarray(self.detected, bool)
        return {
            "detected": self.detected,
            "ambiguous_ids": self.ambiguous_ids,
            "frame_time_s": self.time_s,
            "frame_wall_s": self.wall_s,
            "frame_status": self.status,
            "frame_faults": [list(f) for f in self.faults],
            "frames_dropped": len(self.faults),
            "frames_repeated": self.status.count(FrameStatus.REPEATED.value),
            "detected_fraction": float(det.mean()) if det.size else 0.0,
        }


def simulate_images(
    setup: RobotSetup,
    controller: StereoServoController,
    world: World,
    steps: int,
    q_start: ArrayLike | None = None,
    q_goal: ArrayLike | None = None,
    timing: CameraTiming | None = None,
    on_step: Callable[[int, FloatArray, ControlOutput], None] | None = None,
    on_frame: FrameCallback | None = None,
    progress: bool = False,
    measure: Measure | None = None,
    goal_source: TargetGoalSource | None = None,
) -> Trace:
    """Servo the world's arm from the images of its cameras.

    The loop drives a :class:`~constrained_servo.servo.ServoCycle` on the simulated clock:
    each frame is taken at its capture (checks, freshness, tracker), its features are held
    from ``timing.latency`` later, and each control cycle commands what the cycle decides.
    Each frame is checked against the controller's rig (:func:`checked_frame`); a refused
    frame, a None frame, a ``render()`` or a tracker that raises is dropped, and after
    ``timing.max_dropped_frames`` in a row the loop commands zero and ends (status
    'stopped-camera-fault'). The controller gets each frame's capture time as
    ``features_stamp`` and the simulated time as ``now``; its ``max_feature_age`` for the
    run is ``timing.max_feature_age_s`` when given, else its own, else
    ``timing.feature_age_limit`` (restored after), so a frozen camera (frames not new,
    :class:`~constrained_servo.vision.frames.FrameAge`) stops the arm ('stopped-stale').
    Whatever ends the loop, its last act on the world is ``world.command(zeros)``.

    Args:
        setup: The robot setup (tags, start, goal).
        controller: A controller for ``setup``'s model, built with the rig it believes.
        world: The plant and renderer (a :class:`~constrained_servo.world.MujocoWorld`, or
            anything of the :class:`~constrained_servo.runtime.interfaces.World` protocol).
        steps: Control cycles of ``controller.dt``.
        q_start: Start configuration [rad] (default the setup's).
        q_goal: Configuration at which the goal images are rendered [rad].
        timing: Camera rate, latency, prediction and the watchdogs' limits.
        on_step: Called after each cycle with (k, q_measured, output).
        on_frame: Called with (frame index, the frame, features, mask) when a frame is taken
            (not for a dropped frame; a repeated frame comes with the last features).
        progress: Show a progress bar (tqdm).
        measure: Frame -> (features (4m,) with NaN where lost, (m,) mask); default the tag
            tracker (:class:`Measurement`). A :class:`KinematicWorld` comes with its own.
        goal_source: Servo to a target the cameras see
            (:class:`~constrained_servo.servo.TargetGoalSource`; the world must hold that
            target and give its truth as ``target_pose(t)``): s* from every frame's
            detections of the target instead of goal images rendered at ``q_goal``
            (``q_goal`` then only fixes the points of ``final_error_3d_m``). The trace gets
            ``target_pose`` (its true placement at the start, ``[x, y, z, rx, ry, rz]``),
            per state ``target_error_3d_m`` (mean distance of the control points to their
            places relative to the true target [m]), ``target_track`` (its true pose
            ``[x, y, z, rx, ry, rz]``), per cycle ``target_goal_features`` (the s*
            commanded, None when stopped), and ``final_target_error_3d_m``,
            ``target_goal``, ``target_feedforward``, ``target_box`` (the part's box in its
            frame, ``size`` and ``center`` [m], for the replay).

    Returns:
        The trace: every key of :func:`~constrained_servo.simulate`'s, with the true
        features (the true rig's projection of the world's points) in ``features``, plus
        ``world``, ``camera_rate_hz``, ``latency_s``, the frame keys of :class:`FrameLog`
        (per frame ``detected`` (the mask), ``frame_time_s`` (capture time [s]),
        ``frame_wall_s`` (render + intake [s]) and ``frame_status`` ('new', 'repeated' or
        'dropped'), ``frame_faults`` ([index, why] of each dropped frame),
        ``frames_dropped``, ``frames_repeated``, ``ambiguous_ids`` (ids left out as seen
        twice in an image, a list per frame), ``detected_fraction``),
        ``max_feature_age_s`` and ``max_dropped_frames`` (the limits in force) and
        ``end_reason`` (None for a run of every step). A camera fault ends the trace early:
        its last status is 'stopped-camera-fault'.

    Raises:
        VisibilityError: with ``goal_source``, the target gives no pose at the start (too
            few of its tags in both images), before any motion.
        LoopAbortedError: Something other than the package raised inside the loop (a
            callback, the world); the package's own errors leave as they are. Either way
            the arm was commanded zero first. KeyboardInterrupt and SystemExit too are
            re-raised as they are, after the zero command.
    """
    if steps < 1:
        raise InvalidInputError(f"steps must be >= 1, got {steps}")
    timing = timing or CameraTiming()
    kin = KinematicState(setup.model, setup.tool_frame)
    qs = setup.q_start if q_start is None else kin.check_configuration(q_start, "start")
    qg = setup.q_goal if q_goal is None else kin.check_configuration(q_goal, "goal")
    if measure is None:
        measure = getattr(world, "measure", None) or Measurement(setup)
    failure: BaseException | None = None
    try:
        return _servo(
            setup,
            controller,
            world,
            steps,
            qs,
            qg,
            timing,
            on_step,
            on_frame,
            progress,
            measure,
            goal_source,
        )
    except ConstrainedServoError as e:
        failure = e
        e.add_note("the image loop commanded zero velocity before this error left it")
        raise
    except Exception as e:
        failure = e
        raise LoopAbortedError(
            f"the image loop was aborted by {type(e).__name__}: {e}; the arm was commanded "
            "to zero velocity"
        ) from e
    except BaseException as e:  # KeyboardInterrupt, SystemExit: kept, so Ctrl-C stays Ctrl-C
        failure = e
        raise
    finally:
        _stop(world, setup.model.nv, failure)


def _stop(world: World, nv: int, failure: BaseException | None) -> None:
    """The loop's last act: zero joint velocities commanded to the world."""
    try:
        world.command(np.zeros(nv))
    except Exception as e:  # reported, never hidden
        if failure is None:
            raise WorldError(
                f"the world refused the zero velocity command that ends the loop: "
                f"{type(e).__name__}: {e}"
            ) from e
        failure.add_note(f"the zero velocity command failed too: {type(e).__name__}: {e}")


def _servo(
    setup: RobotSetup,
    controller: StereoServoController,
    world: World,
    steps: int,
    qs: FloatArray,
    qg: FloatArray,
    timing: CameraTiming,
    on_step: Callable[[int, FloatArray, ControlOutput], None] | None,
    on_frame: FrameCallback | None,
    progress: bool,
    measure: Measure,
    goal_source: TargetGoalSource | None = None,
) -> Trace:
    """The loop of :func:`simulate_images` (its caller owns the stop and the errors)."""
    s_goal: FloatArray | None = None
    if goal_source is None:
        s_goal = _goal_features(world, measure, qg, controller.rig)
    else:
        _check_target_seen(world, measure, goal_source, qs, controller.rig)
        world.reset(qg)  # the robot file's goal: the points of final_error_3d_m
    cycle = ServoCycle(
        controller, s_goal, measure, timing, timer=time.perf_counter, goal_source=goal_source
    )
    try:
        return _drive(setup, cycle, world, steps, qs, timing, on_step, on_frame, progress)
    finally:
        cycle.release()


def _check_target_seen(
    world: World, measure: Measure, source: TargetGoalSource, qs: FloatArray, rig: StereoRig
) -> None:
    """Raise unless the target gives a pose in the start frame (before any motion)."""
    world.reset(qs)
    if hasattr(measure, "reset"):
        measure.reset()
    frame, _ = checked_frame(world.render(), rig)
    measure(frame)
    tags = frame_target_tags(frame, measure)
    pose = None if tags is None else source.estimator(tags[0], tags[1])
    if pose is None or not pose.seen:
        ids = set(source.spec.ids)
        seen = [sorted(ids & set(tags[c])) if tags is not None else [] for c in (0, 1)]
        where = source.spec.source or "the target"
        raise VisibilityError(
            f"{where}: the cameras do not see the target at the start (left camera sees its "
            f"tags {seen[0]}, right {seen[1]}; a pose needs at least three in both images): "
            "move it (--target-pose) or the start"
        )
    source.reset()


def _take_frame(cycle: ServoCycle, world: World, t: float, latency: float) -> tuple[Intake, float]:
    """Render the frame of time ``t`` [s] and hand it to the cycle (held from
    ``t + latency``); what the intake did, and the wall time of render and intake [s]."""
    w0 = time.perf_counter()
    try:
        raw = world.render()
    except Exception as e:  # noqa: BLE001 -- whatever a driver raises drops its frame
        intake = cycle.drop(f"the camera raised {type(e).__name__}: {e}")
    else:
        capture = _capture_times(world, raw, t)
        intake = cycle.take(raw, t, capture=capture, available_at=t + latency)
    return intake, time.perf_counter() - w0


def _drive(
    setup: RobotSetup,
    cycle: ServoCycle,
    world: World,
    steps: int,
    qs: FloatArray,
    timing: CameraTiming,
    on_step: Callable[[int, FloatArray, ControlOutput], None] | None,
    on_frame: FrameCallback | None,
    progress: bool,
) -> Trace:
    """The simulated clock around the cycle: frames due, encoders, commands, the world."""
    controller, measure = cycle.controller, cycle.measure
    true_rig: StereoRig = world.rig
    dt = controller.dt
    goal_points = world.points_world()
    goal_tool = world.tool_pose().translation.copy()
    world.reset(qs)
    if hasattr(measure, "reset"):
        measure.reset()

    m = len(setup.points_tool)
    rec = TraceRecorder(setup, steps, defaults={"dropped": []})
    source = cycle.goal_source
    truth = None if source is None else _TargetTruth(world, source, steps)
    log = FrameLog(m)
    last_valid: NDArray[np.bool_] | None = None  # the last tracked frame's mask
    last_s: FloatArray = np.full(4 * m, np.nan)
    end_reason: str | None = None
    n_cycles = steps
    next_frame = 0.0
    bar = _progress(steps, progress)
    for k in range(steps + 1):
        t = k * dt
        # Capture every frame due by now (the world's state is that of time t).
        while next_frame <= t + 1e-12:
            index = len(log)
            next_frame += timing.period
            intake, wall = _take_frame(cycle, world, t, timing.latency)
            if intake.features is not None:
                last_s, last_valid = intake.features.s, intake.features.valid
            used = intake.status in (FrameStatus.NEW, FrameStatus.REPEATED)
            ambiguous = list(getattr(measure, "ambiguous_ids", [])) if used else []
            log.add(t, intake, wall, last_valid, ambiguous)
            if used and on_frame is not None and last_valid is not None:
                on_frame(index, intake.frame, last_s, last_valid)
        q = world.q
        pts = world.points_world()
        rec.state(k, q, pts, world.tool_pose().translation, true_rig.features(pts, check=False))
        if truth is not None:
            truth.state(pts)
        if k == steps:
            break
        t0 = time.perf_counter()
        out = cycle.command(q, t)
        rec.output(k, out, time.perf_counter() - t0)
        if truth is not None:
            truth.goal(cycle.goal_used)
        world.command(out.qdot)
        world.advance(dt)
        if out.status is ControlStatus.STOPPED_CAMERA_FAULT:  # the loop ends on it
            end_reason = out.info.stop_reason if out.info is not None else None
            pts = world.points_world()
            rec.state(
                k + 1,
                world.q,
                pts,
                world.tool_pose().translation,
                true_rig.features(pts, check=False),
            )
            if truth is not None:
                truth.state(pts)
            if on_step is not None:
                on_step(k, q, out)
            n_cycles = k + 1
            break
        if on_step is not None:
            on_step(k, q, out)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    rec.extra.update(
        world=getattr(world, "name", "mujoco"),
        camera_rate_hz=timing.rate_hz,
        latency_s=timing.latency,
        predict=timing.predict,
        **log.extra(),
        max_feature_age_s=controller.max_feature_age,
        max_dropped_frames=timing.max_dropped_frames,
        end_reason=end_reason,
    )
    if truth is not None:
        rec.extra.update(truth.extra())
    return rec.trace(n_cycles, controller, cycle.s_goal, goal_tool, goal_points)


class _TargetTruth:
    """The true target during a run (metrics only: the cycle never sees it)."""

    def __init__(self, world: World, source: TargetGoalSource, steps: int) -> None:
        self.source = source
        self._pose = getattr(world, "target_pose")  # noqa: B009 -- not in the World protocol
        self.start: FloatArray = np.asarray(self._pose(), dtype=np.float64)
        self.errors: list[float] = []
        self.track: list[list[float]] = []
        self.goals: list[list[float] | None] = []
        corners = source.spec.corner_points()  # the part's box, in the object frame
        half = 0.5 * source.spec.size_m * 1.25  # the tags' quiet zones
        lo = corners.min(axis=0) - half
        hi = corners.max(axis=0) + half
        lo[2], hi[2] = corners[:, 2].min() - 0.02, corners[:, 2].max()
        self.box = {"size": (hi - lo).tolist(), "center": (0.5 * (lo + hi)).tolist()}

    def state(self, pts: FloatArray) -> None:
        T: FloatArray = np.asarray(self._pose(), dtype=np.float64)
        goal = self.source.goal
        P = target_goal_points(T, goal.tool_in_target, goal.points_tool)
        self.errors.append(float(np.linalg.norm(pts - P, axis=1).mean()))
        self.track.append(pose_vector(T).tolist())

    def goal(self, s_goal: FloatArray | None) -> None:
        self.goals.append(None if s_goal is None else s_goal.tolist())

    def extra(self) -> dict[str, Any]:
        return {
            "target_pose": pose_vector(self.start).tolist(),
            "target_error_3d_m": self.errors,
            "final_target_error_3d_m": self.errors[-1],
            "target_track": self.track,
            "target_box": self.box,
            "target_goal_features": self.goals,
            "target_goal": self.source.mode,
            "target_feedforward": self.source.feedforward,
            "target_source": self.source.spec.source,
        }


def _progress(steps: int, show: bool) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=steps, desc="image loop", unit="cycle", leave=False)
