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

Watchdogs, as a real rig needs them (see ``docs/safety.md``):

* every frame is checked (:func:`~constrained_servo.vision.frames.check_frame`: the believed
  rig's image size, uint8, 1 or 3 channels); a refused frame, a None frame or a driver that
  raises is a *dropped* frame; after :attr:`CameraTiming.max_dropped_frames` in a row the
  loop ends with status 'stopped-camera-fault';
* a frame that repeats the last one byte for byte while the arm was commanded to move, or
  whose capture time does not advance, is not new
  (:class:`~constrained_servo.vision.frames.FrameAge`): the features keep their old capture
  time, which the controller gets as ``features_stamp``; beyond
  :attr:`CameraTiming.feature_age_limit` it stops the arm ('stopped-stale');
* whatever ends the loop, its last act on the world is a zero velocity command.

The goal images are rendered at the goal configuration (teach by showing) and detected like
every other frame. Metrics that need the truth (``final_error_3d_m``) come from the world's
state at the end; the controller never sees it.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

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
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
from ..vision.frames import FrameAge, check_frame
from .simulation import Trace, TraceRecorder

FloatArray = NDArray[np.float64]
FrameCallback = Callable[[int, Any, FloatArray, NDArray[np.bool_]], None]

#: Control period [s] of image-in-the-loop runs unless given.
DEFAULT_WORLD_DT = 0.002
#: Camera rate [Hz] unless given.
DEFAULT_CAMERA_RATE = 30.0
#: Camera periods, on top of the latency, that features may age before the controller stops
#: the arm, unless given: a healthy loop's features are at most latency + one period old
#: (latency + two after the one repeated frame of a still start), so three periods leave one
#: lost frame of margin.
STALE_PERIODS = 3
#: Dropped frames in a row (refused, None, or the driver raised) after which the loop ends
#: with status 'stopped-camera-fault', unless given.
DEFAULT_MAX_DROPPED_FRAMES = 5


@dataclass(frozen=True)
class CameraTiming:
    """When frames are taken and when the controller gets them.

    Args:
        rate_hz: Camera frame rate [Hz].
        latency_s: Delay from capture to availability [s]; None: one camera period.
        predict: Advance held features with the commanded motion since capture.
        max_feature_age_s: Oldest features the controller obeys [s], set on a controller
            that has no ``max_feature_age`` of its own for the run; None:
            :data:`STALE_PERIODS` camera periods plus the latency (see
            :attr:`feature_age_limit`).
        max_dropped_frames: Dropped frames in a row after which the loop ends with status
            'stopped-camera-fault' (:data:`DEFAULT_MAX_DROPPED_FRAMES`).
    """

    rate_hz: float = DEFAULT_CAMERA_RATE
    latency_s: float | None = None
    predict: bool = False
    max_feature_age_s: float | None = None
    max_dropped_frames: int = DEFAULT_MAX_DROPPED_FRAMES

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InvalidInputError(f"camera rate [Hz] must be finite and > 0, got {self.rate_hz}")
        if self.latency_s is not None and not (
            math.isfinite(self.latency_s) and self.latency_s >= 0
        ):
            raise InvalidInputError(f"latency [s] must be finite and >= 0, got {self.latency_s}")
        age = self.max_feature_age_s
        if age is not None and not (math.isfinite(age) and age > 0):
            raise InvalidInputError(
                f"max_feature_age_s [s] must be finite and > 0 (or None), got {age}"
            )
        if not (isinstance(self.max_dropped_frames, int) and self.max_dropped_frames >= 1):
            raise InvalidInputError(
                f"max_dropped_frames must be an integer >= 1, got {self.max_dropped_frames!r}"
            )

    @property
    def period(self) -> float:
        """Camera period [s]."""
        return 1.0 / self.rate_hz

    @property
    def latency(self) -> float:
        """Latency [s] (one camera period by default)."""
        return self.period if self.latency_s is None else float(self.latency_s)

    @property
    def feature_age_limit(self) -> float:
        """Oldest features obeyed [s]: ``max_feature_age_s``, or :data:`STALE_PERIODS`
        periods plus the latency (133 ms at 30 Hz with the default latency)."""
        if self.max_feature_age_s is not None:
            return float(self.max_feature_age_s)
        return STALE_PERIODS * self.period + self.latency


class Measurement:
    """Frames to features: the tracker of the loop (detection, tag ids to control points).

    Corners are undistorted with the lenses of ``rig`` (default ``setup.rig``) before the
    features are formed, so the laws get pinhole pixels; ``undistort=False`` uses them as
    detected. Pinhole cameras cost nothing.

    Args:
        setup: The robot setup (its ``[tags]`` section: family and ids).
        detector: Detection backend, one of :data:`~constrained_servo.vision.BACKENDS`, or None
            for the family's default (:func:`~constrained_servo.vision.default_backend`).
        rig: The rig whose lenses undistort the corners (default ``setup.rig``).
        undistort: Undistort the corners before forming the features.
        full_budget_s: Time budget of a tracker's whole-image search [s per frame] (None: the
            tracker's default; ``math.inf``: no bound, so the detections depend on the images
            only and not on the machine's load, as a study's reproducibility needs).
    """

    def __init__(
        self,
        setup: RobotSetup,
        detector: str | None = None,
        rig: StereoRig | None = None,
        undistort: bool = True,
        full_budget_s: float | None = None,
    ) -> None:
        from ..vision import BACKENDS, TagTracker, default_backend, stereo_features
        from ..vision.tracker import DEFAULT_FULL_BUDGET_S

        if detector is not None and detector not in BACKENDS:
            raise InvalidInputError(
                f"unknown detector {detector!r}; valid choices: {', '.join(BACKENDS)}"
            )
        self._assemble = stereo_features
        tags = setup.tags
        if tags is None:
            raise InvalidInputError(
                f"robot {setup.name!r} has no [tags] section: the image loop needs to know "
                "which tag id is which control point"
            )
        lens_rig = setup.rig if rig is None else rig
        self.cameras = (
            (lens_rig.left, lens_rig.right)
            if undistort and (lens_rig.left.has_distortion or lens_rig.right.has_distortion)
            else None
        )
        """(left, right) cameras whose lenses are undone, or None."""
        self.family = tags.family
        self.detector = default_backend(self.family) if detector is None else detector
        self.ids = list(tags.ids)
        budget = DEFAULT_FULL_BUDGET_S if full_budget_s is None else full_budget_s
        self.trackers = tuple(
            TagTracker(self.family, backend=self.detector, ids=self.ids, full_budget_s=budget)
            for _ in range(2)
        )
        """One :class:`~constrained_servo.vision.TagTracker` per camera (left, right)."""
        self.ambiguous_ids: list[int] = []
        """Ids left out of the last stereo frame because one image showed them twice."""

    def reset(self) -> None:
        """Forget the last frames' tags (a new run, or a jump of the scene)."""
        for t in self.trackers:
            t.reset()

    def __call__(self, frame: Any) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Features (4m,) [px] (NaN where lost) and the (m,) mask of points seen in both images."""
        left, right = self.trackers[0](frame.left), self.trackers[1](frame.right)
        self.ambiguous_ids = sorted(self.trackers[0].ambiguous_ids | self.trackers[1].ambiguous_ids)
        res = self._assemble(left, right, self.ids, cameras=self.cameras)
        return res.s, res.valid


Measure = Callable[[Any], tuple[FloatArray, NDArray[np.bool_]]]


def checked_frame(frame: Any, rig: StereoRig) -> tuple[Any, dict[str, NDArray[Any]]]:
    """The frame with its images checked against the rig, and what a frozen camera repeats.

    A stereo frame (``left``, ``right``) has each image checked by
    :func:`~constrained_servo.vision.frames.check_frame` against its camera of ``rig`` (the
    rig the controller believes: the one the images must match); a
    :class:`~constrained_servo.world.kinematic.FeatureFrame` (features instead of pixels) has
    its features watched instead; any other frame passes unchecked.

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


def _capture_time(world: Any, frame: Any, t: float) -> float:
    """The frame's capture time on the loop's clock [s]: its ``time_s`` (on the world's clock)
    shifted by the world's clock offset, so a late or frozen stamp stays late; t without one."""
    stamp = getattr(frame, "time_s", None)
    if stamp is None:
        return t
    now = getattr(world, "time", None)
    return t + (float(stamp) - float(now)) if now is not None else float(stamp)


def _goal_features(world: Any, measure: Measure, q_goal: FloatArray, rig: StereoRig) -> FloatArray:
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


def simulate_images(
    setup: RobotSetup,
    controller: StereoServoController,
    world: Any,
    steps: int,
    q_start: ArrayLike | None = None,
    q_goal: ArrayLike | None = None,
    timing: CameraTiming | None = None,
    on_step: Callable[[int, FloatArray, ControlOutput], None] | None = None,
    on_frame: FrameCallback | None = None,
    progress: bool = False,
    measure: Measure | None = None,
) -> Trace:
    """Servo the world's arm from the images of its cameras.

    Each frame is checked against the controller's rig (:func:`checked_frame`); a refused
    frame, a None frame or a ``render()`` that raises is dropped, and after
    ``timing.max_dropped_frames`` in a row the loop commands zero and ends (status
    'stopped-camera-fault'). The controller gets each frame's capture time as
    ``features_stamp`` and the simulated time as ``now``; a controller without a
    ``max_feature_age`` gets ``timing.feature_age_limit`` for the run (restored after), so a
    frozen camera (frames not new, :class:`~constrained_servo.vision.frames.FrameAge`) stops
    the arm ('stopped-stale'). Whatever ends the loop, its last act on the world is
    ``world.command(zeros)``.

    Args:
        setup: The robot setup (tags, start, goal).
        controller: A controller for ``setup``'s model, built with the rig it believes.
        world: The plant and renderer (a :class:`~constrained_servo.world.MujocoWorld`).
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

    Returns:
        The trace: every key of :func:`~constrained_servo.simulate`'s, with the true
        features (the true rig's projection of the world's points) in ``features``, plus
        ``world``, ``camera_rate_hz``, ``latency_s``, per frame ``detected`` (the mask),
        ``frame_time_s`` (capture time [s]), ``frame_wall_s`` (render + detection [s]) and
        ``frame_status`` ('new', 'repeated' or 'dropped'), ``frame_faults`` ([index, why]
        of each dropped frame), ``frames_dropped``, ``frames_repeated``,
        ``ambiguous_ids`` (ids left out as seen twice in an image, a list per frame),
        ``detected_fraction``, ``max_feature_age_s`` and ``max_dropped_frames`` (the limits
        in force) and ``end_reason`` (None for a run of every step). A camera fault ends the
        trace early: its last status is 'stopped-camera-fault'.

    Raises:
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
    own_age = controller.max_feature_age is None
    failure: BaseException | None = None
    try:
        if own_age:
            controller.max_feature_age = timing.feature_age_limit
        return _servo(
            setup, controller, world, steps, qs, qg, timing, on_step, on_frame, progress, measure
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
        if own_age:
            controller.max_feature_age = None
        _stop(world, setup.model.nv, failure)


def _stop(world: Any, nv: int, failure: BaseException | None) -> None:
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
    world: Any,
    steps: int,
    qs: FloatArray,
    qg: FloatArray,
    timing: CameraTiming,
    on_step: Callable[[int, FloatArray, ControlOutput], None] | None,
    on_frame: FrameCallback | None,
    progress: bool,
    measure: Measure,
) -> Trace:
    """The loop of :func:`simulate_images` (its caller owns the stop and the errors)."""
    true_rig: StereoRig = world.rig
    rig = controller.rig  # the frames must be of the cameras the controller was calibrated for
    dt = controller.dt
    nv = setup.model.nv

    s_goal = _goal_features(world, measure, qg, rig)
    goal_points = world.points_world()
    goal_tool = world.tool_pose().translation.copy()
    world.reset(qs)
    if hasattr(measure, "reset"):
        measure.reset()

    m = len(setup.points_tool)
    rec = TraceRecorder(setup, steps, defaults={"dropped": []})
    extra = rec.extra
    detected: list[list[bool]] = []
    ambiguous: list[list[int]] = []
    frame_times: list[float] = []
    frame_wall: list[float] = []
    frame_status: list[str] = []
    faults: list[tuple[int, str]] = []
    freshness = FrameAge(("left", "right", "features"))
    last: tuple[FloatArray, NDArray[np.bool_]] | None = None  # the last frame's measurement
    queued_stamp = -math.inf  # capture time of the newest frame sent toward the controller
    dropped_run = 0
    # A non-zero command since the last new frame: a repeated image is then a freeze. Not
    # "since the last frame": after a stale stop a re-stamped frozen image would count as
    # new again and drive the arm on old features, stop, and drive again.
    moved = False
    end_reason: str | None = None
    n_cycles = steps

    pending: deque[tuple[float, float, FloatArray, NDArray[np.bool_]]] = deque()
    increments: deque[tuple[float, FloatArray]] = deque()  # (time, J_q qdot dt) for prediction
    held: FloatArray = np.full(4 * m, np.nan)
    held_capture = -math.inf
    next_frame = 0.0
    bar = _progress(steps, progress)
    for k in range(steps + 1):
        t = k * dt
        # Capture every frame due by now (the world's state is that of time t).
        while next_frame <= t + 1e-12:
            index = len(frame_times)
            frame_times.append(t)
            next_frame += timing.period
            w0 = time.perf_counter()
            fault: str | None = None
            try:
                raw = world.render()
            except Exception as e:  # noqa: BLE001 -- whatever a driver raises drops its frame
                fault = f"the camera raised {type(e).__name__}: {e}"
            else:
                try:
                    frame, watched = checked_frame(raw, rig)
                except InvalidInputError as e:
                    fault = f"refused: {e}"
            if fault is not None:
                dropped_run += 1
                faults.append((index, fault))
                frame_status.append("dropped")
                detected.append([False] * m)
                ambiguous.append([])
                frame_wall.append(time.perf_counter() - w0)
                continue
            dropped_run = 0
            capture = _capture_time(world, frame, t)
            fresh = [
                freshness.observe(name, img, capture, at_rest=not moved)
                for name, img in watched.items()
            ]
            stamp = min((freshness.stamp(name) for name in watched), default=capture)
            if last is None or any(fresh) or not watched:
                last = measure(frame)
            s_f, valid = last
            frame_wall.append(time.perf_counter() - w0)
            detected.append(valid.tolist())
            ambiguous.append(list(getattr(measure, "ambiguous_ids", [])))
            if stamp > queued_stamp:
                pending.append((t + timing.latency, stamp, s_f, valid))
                queued_stamp = stamp
                moved = False
                frame_status.append("new")
            else:
                frame_status.append("repeated")
            if on_frame is not None:
                on_frame(index, frame, s_f, valid)
        while pending and pending[0][0] <= t + 1e-12:
            _, held_capture, held, _ = pending.popleft()
        q = world.q
        pts = world.points_world()
        rec.state(k, q, pts, world.tool_pose().translation, true_rig.features(pts, check=False))
        if k == steps:
            break
        if dropped_run >= timing.max_dropped_frames:
            end_reason = (
                f"{dropped_run} frames dropped in a row (max_dropped_frames "
                f"{timing.max_dropped_frames}); the last: {faults[-1][1]}"
            )
            out = ControlOutput(
                qdot=np.zeros(nv),
                screw=np.zeros(6),
                error=np.zeros(4 * m),
                at_limit=np.zeros(0, dtype=np.intp),
                info=CycleInfo(stop_reason=end_reason),
                status=ControlStatus.STOPPED_CAMERA_FAULT,
            )
            rec.output(k, out, 0.0)
            world.command(out.qdot)
            world.advance(dt)
            pts = world.points_world()
            rec.state(
                k + 1,
                world.q,
                pts,
                world.tool_pose().translation,
                true_rig.features(pts, check=False),
            )
            if on_step is not None:
                on_step(k, q, out)
            n_cycles = k + 1
            break
        s_meas = held
        if timing.predict and np.isfinite(held).any():
            while increments and increments[0][0] < held_capture - 1e-12:
                increments.popleft()
            if increments:
                s_meas = held + np.sum([inc for _, inc in increments], axis=0)
        t0 = time.perf_counter()
        # nothing has arrived yet: no stamp (the controller stops for want of points)
        stamp_k = None if held_capture == -math.inf else held_capture
        out = controller.compute(q, s_meas, s_goal, features_stamp=stamp_k, now=t)
        rec.output(k, out, time.perf_counter() - t0)
        if timing.predict:
            increments.append((t, _image_motion(controller, out.qdot) * dt))
        world.command(out.qdot)
        moved = moved or bool(np.any(out.qdot != 0.0))
        world.advance(dt)
        if on_step is not None:
            on_step(k, q, out)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    det = np.asarray(detected, bool)
    extra.update(
        world=getattr(world, "name", "mujoco"),
        camera_rate_hz=timing.rate_hz,
        latency_s=timing.latency,
        predict=timing.predict,
        detected=detected,
        ambiguous_ids=ambiguous,
        frame_time_s=frame_times,
        frame_wall_s=frame_wall,
        frame_status=frame_status,
        frame_faults=[list(f) for f in faults],
        frames_dropped=len(faults),
        frames_repeated=frame_status.count("repeated"),
        detected_fraction=float(det.mean()) if det.size else 0.0,
        max_feature_age_s=controller.max_feature_age,
        max_dropped_frames=timing.max_dropped_frames,
        end_reason=end_reason,
    )
    return rec.trace(n_cycles, controller, s_goal, goal_tool, goal_points)


def _image_motion(controller: StereoServoController, qdot: FloatArray) -> FloatArray:
    """ds/dt [px/s] that qdot causes, by the controller's model at its last kinematics."""
    kin = controller.kin
    fj = controller.rig.features_and_jacobian(
        kin.points_world(controller.points_tool), kin.tool_position, check=False
    )
    return fj.jacobian @ (kin.tool_jacobian @ qdot)


def _progress(steps: int, show: bool) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=steps, desc="image loop", unit="cycle", leave=False)
