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

from ..laws.output import ControlOutput
from ..controller.controller import StereoServoController
from ..exceptions import InvalidInputError, VisibilityError
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
from .simulation import Trace, TraceRecorder
from ..geometry.stereo import StereoRig

FloatArray = NDArray[np.float64]
FrameCallback = Callable[[int, Any, FloatArray, NDArray[np.bool_]], None]

#: Control period [s] of image-in-the-loop runs unless given.
DEFAULT_WORLD_DT = 0.002
#: Camera rate [Hz] unless given.
DEFAULT_CAMERA_RATE = 30.0


@dataclass(frozen=True)
class CameraTiming:
    """When frames are taken and when the controller gets them.

    Args:
        rate_hz: Camera frame rate [Hz].
        latency_s: Delay from capture to availability [s]; None: one camera period.
        predict: Advance held features with the commanded motion since capture.
    """

    rate_hz: float = DEFAULT_CAMERA_RATE
    latency_s: float | None = None
    predict: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InvalidInputError(f"camera rate [Hz] must be finite and > 0, got {self.rate_hz}")
        if self.latency_s is not None and not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise InvalidInputError(f"latency [s] must be finite and >= 0, got {self.latency_s}")

    @property
    def period(self) -> float:
        """Camera period [s]."""
        return 1.0 / self.rate_hz

    @property
    def latency(self) -> float:
        """Latency [s] (one camera period by default)."""
        return self.period if self.latency_s is None else float(self.latency_s)


class Measurement:
    """Frames to features: the tracker of the loop (detection, tag ids to control points).

    Args:
        setup: The robot setup (its ``[tags]`` section: family and ids).
        detector: Detection backend, one of :data:`~constrained_servo.vision.BACKENDS`, or None
            for the family's default (:func:`~constrained_servo.vision.default_backend`).
    """

    def __init__(self, setup: RobotSetup, detector: str | None = None) -> None:
        from ..vision import BACKENDS, TagTracker, default_backend, stereo_features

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
        self.family = tags.family
        self.detector = default_backend(self.family) if detector is None else detector
        self.ids = list(tags.ids)
        self.trackers = (TagTracker(self.family, backend=self.detector, ids=self.ids),
                         TagTracker(self.family, backend=self.detector, ids=self.ids))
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
        res = self._assemble(left, right, self.ids)
        return res.s, res.valid


def _goal_features(world: Any, measure: Callable[[Any], tuple[FloatArray, NDArray[np.bool_]]],
                   q_goal: FloatArray) -> FloatArray:
    world.reset(q_goal)
    if hasattr(measure, "reset"):
        measure.reset()  # the goal and the start are different scenes for a tracker
    s_goal, valid = measure(world.render())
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
    measure: Callable[[Any], tuple[FloatArray, NDArray[np.bool_]]] | None = None,
) -> Trace:
    """Servo the world's arm from the images of its cameras.

    Args:
        setup: The robot setup (tags, start, goal).
        controller: A controller for ``setup``'s model, built with the rig it believes.
        world: The plant and renderer (a :class:`~constrained_servo.world.MujocoWorld`).
        steps: Control cycles of ``controller.dt``.
        q_start: Start configuration [rad] (default the setup's).
        q_goal: Configuration at which the goal images are rendered [rad].
        timing: Camera rate, latency and prediction.
        on_step: Called after each cycle with (k, q_measured, output).
        on_frame: Called with (frame index, the frame, features, mask) when a frame is taken.
        progress: Show a progress bar (tqdm).
        measure: Frame -> (features (4m,) with NaN where lost, (m,) mask); default the tag
            tracker (:class:`Measurement`). A :class:`KinematicWorld` comes with its own.

    Returns:
        The trace: every key of :func:`~constrained_servo.simulate`'s, with the true
        features (the true rig's projection of the world's points) in ``features``, plus
        ``world``, ``camera_rate_hz``, ``latency_s``, per frame ``detected`` (the mask) and
        ``frame_time_s`` (capture time [s]), ``frame_wall_s`` (render + detection [s]),
        ``ambiguous_ids`` (ids left out as seen twice in an image, a list per frame) and
        ``detected_fraction``.
    """
    if steps < 1:
        raise InvalidInputError(f"steps must be >= 1, got {steps}")
    timing = timing or CameraTiming()
    kin = KinematicState(setup.model, setup.tool_frame)
    qs = setup.q_start if q_start is None else kin.check_configuration(q_start, "start")
    qg = setup.q_goal if q_goal is None else kin.check_configuration(q_goal, "goal")
    if measure is None:
        measure = getattr(world, "measure", None) or Measurement(setup)
    true_rig: StereoRig = world.rig
    dt = controller.dt

    s_goal = _goal_features(world, measure, qg)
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
            w0 = time.perf_counter()
            frame = world.render()
            s_f, valid = measure(frame)
            frame_wall.append(time.perf_counter() - w0)
            frame_times.append(t)
            detected.append(valid.tolist())
            ambiguous.append(list(getattr(measure, "ambiguous_ids", [])))
            pending.append((t + timing.latency, t, s_f, valid))
            if on_frame is not None:
                on_frame(len(frame_times) - 1, frame, s_f, valid)
            next_frame += timing.period
        while pending and pending[0][0] <= t + 1e-12:
            _, held_capture, held, _ = pending.popleft()
        q = world.q
        pts = world.points_world()
        rec.state(k, q, pts, world.tool_pose().translation, true_rig.features(pts, check=False))
        if k == steps:
            break
        s_meas = held
        if timing.predict and np.isfinite(held).any():
            while increments and increments[0][0] < held_capture - 1e-12:
                increments.popleft()
            if increments:
                s_meas = held + np.sum([inc for _, inc in increments], axis=0)
        t0 = time.perf_counter()
        out = controller.compute(q, s_meas, s_goal)
        rec.output(k, out, time.perf_counter() - t0)
        if timing.predict:
            increments.append((t, _image_motion(controller, out.qdot) * dt))
        world.command(out.qdot)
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
        detected_fraction=float(det.mean()) if det.size else 0.0,
    )
    return rec.trace(steps, controller, s_goal, goal_tool, goal_points)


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
