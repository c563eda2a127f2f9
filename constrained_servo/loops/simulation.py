"""Closed-loop simulation: a kinematic arm, a perfect stereo rig, optional noise.

The arm integrates the commanded joint velocities exactly (q <- q + qdot dt);
the rig projects the true control points, plus Gaussian pixel noise. A point behind a camera
or outside its image is lost (NaN features, as in a rendered frame): the controller runs on
the others (status 'reduced') or stops; a goal the cameras do not fully see is an error.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..controller.controller import ControlOutput, StereoServoController
from ..exceptions import InvalidInputError, VisibilityError
from ..geometry.stereo import StereoRig
from ..laws.output import ControlStatus
from ..laws.reference import AdaptiveGain, Law
from ..robot.joints import velocity_position_limits
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
from .metrics import path_straightness, rms_pixel_error, settling_step

StepCallback = Callable[[int, FloatArray, ControlOutput], None]

#: Net speed of the control points [m/s] over the last tenth of a run below which it has settled.
CONVERGED_SPEED = 1e-3
#: A run has *reached* its goal when its final mean 3-D point error is at most this [m] ...
REACHED_3D_M = 5e-3
#: ... and its final RMS image error to the (possibly noisy) goal at most this [px].
REACHED_PX = 2.0


@dataclass
class Trace:
    """A recorded closed-loop run (the JSON trace of ``constrained-servo run``)."""

    robot: str
    law: str
    dt: float
    gain: float
    q: FloatArray
    qdot: FloatArray
    screw: FloatArray
    features: FloatArray
    goal_features: FloatArray
    tool_position: FloatArray
    goal_tool_position: FloatArray
    points_world: FloatArray
    goal_points_world: FloatArray
    joint_lower: FloatArray
    joint_upper: FloatArray
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def final_error_3d_m(self) -> float:
        """Mean distance of the control points to their goal positions at the end [m]."""
        d = self.points_world[-1] - self.goal_points_world
        return float(np.linalg.norm(d, axis=1).mean())

    @property
    def final_error_px(self) -> float:
        """RMS image error to the (possibly noisy) goal at the end [px]."""
        return rms_pixel_error(self.features[-1] - self.goal_features)

    @property
    def settled(self) -> bool:
        """Whether the run has settled: the points' net speed over the last tenth of the
        run is below :data:`CONVERGED_SPEED` (net, so measurement jitter does not count).

        Settled is not "at the goal": an arm stopped by a joint limit, or a monocular law
        resting 2 cm from the goal, has settled too; :attr:`reached` says whether it is there."""
        n = len(self.points_world) - 1
        if n < 1:
            return False
        w = max(1, n // 10)
        moved = np.linalg.norm(self.points_world[-1] - self.points_world[-1 - w], axis=1).max()
        return bool(moved / (w * self.dt) < CONVERGED_SPEED)

    @property
    def converged(self) -> bool:
        """Same as :attr:`settled` (the older name, kept for existing readers of the trace)."""
        return self.settled

    @property
    def reached(self) -> bool:
        """Whether the run ended at its goal: :attr:`final_error_3d_m` <= :data:`REACHED_3D_M`
        (5 mm) and :attr:`final_error_px` <= :data:`REACHED_PX` (2 px)."""
        return bool(self.final_error_3d_m <= REACHED_3D_M and self.final_error_px <= REACHED_PX)

    @property
    def stalled(self) -> bool:
        """Whether the run ended with its law stalled at a stationary point away from the goal
        (the last cycle's status 'stalled', see :mod:`constrained_servo.controller.stall`)."""
        status = self.extra.get("status", [])
        return bool(status) and status[-1] == ControlStatus.STALLED

    @property
    def stall_time_s(self) -> float:
        """Time [s] from the start at which the final stalled stretch began to be reported
        (the cycle index times dt); NaN when the run did not end stalled."""
        status = self.extra.get("status", [])
        if not self.stalled:
            return float("nan")
        k = len(status) - 1
        while k > 0 and status[k - 1] == ControlStatus.STALLED:
            k -= 1
        return k * self.dt

    @property
    def iterations_to_converge(self) -> int:
        """Iterations: the control cycle after which every control point stays within 1 % of
        its start-to-final distance of its *final* position (where the run settles, at the
        goal or not); 0 if it never moved."""
        return settling_step(self.points_world.reshape(len(self.points_world), -1))

    @property
    def path_straightness(self) -> float:
        """Straightness (chord / length) of the control points' centroid path."""
        return path_straightness(self.points_world.mean(axis=1))

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready trace."""
        d: dict[str, Any] = {
            "robot": self.robot,
            "law": self.law,
            "dt": self.dt,
            "gain": self.gain,
            "q": self.q.tolist(),
            "qdot": self.qdot.tolist(),
            "screw": self.screw.tolist(),
            "features": self.features.tolist(),
            "goal_features": self.goal_features.tolist(),
            "tool_position": self.tool_position.tolist(),
            "goal_tool_position": self.goal_tool_position.tolist(),
            "final_error_3d_m": self.final_error_3d_m,
            "final_error_px": self.final_error_px,
            "converged": self.converged,
            "settled": self.settled,
            "reached": self.reached,
            "reached_tolerance": {"error_3d_m": REACHED_3D_M, "error_px": REACHED_PX},
            "stalled": self.stalled,
            "stall_time_s": self.stall_time_s if self.stalled else None,
            "iterations_to_converge": self.iterations_to_converge,
            "path_straightness": self.path_straightness,
            "joint_limits": {
                "lower": self.joint_lower.tolist(),
                "upper": self.joint_upper.tolist(),
            },
        }
        d.update({k: _json_ready(vals) for k, vals in self.extra.items()})
        return d

    def write_json(self, path: str | Path) -> None:
        """Write :meth:`to_dict` as JSON."""
        Path(path).write_text(json.dumps(self.to_dict()))


def _json_ready(value: Any) -> Any:
    """Per-step lists (of arrays) and run-level scalars of ``Trace.extra`` for JSON."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [v.tolist() if isinstance(v, np.ndarray) else v for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass(frozen=True)
class Scenario:
    """What to simulate: robot, start, goal, noise, and the rig that really projects."""

    setup: RobotSetup
    q_start: FloatArray
    q_goal: FloatArray
    goal_noise_px: float = 0.0
    noise_px: float = 0.0
    seed: int = 0
    true_rig: StereoRig | None = None
    """The rig that projects the points (default ``setup.rig``); a controller built with
    another rig is a miscalibrated one."""

    @property
    def rig(self) -> StereoRig:
        """The rig that really projects the points."""
        return self.true_rig if self.true_rig is not None else self.setup.rig

    @classmethod
    def from_setup(
        cls,
        setup: RobotSetup,
        q_start: ArrayLike | None = None,
        q_goal: ArrayLike | None = None,
        goal_noise_px: float = 0.0,
        noise_px: float = 0.0,
        seed: int = 0,
        true_rig: StereoRig | None = None,
    ) -> Scenario:
        """A scenario with the setup's start and goal unless overridden."""
        kin = KinematicState(setup.model, setup.tool_frame)
        qs = setup.q_start if q_start is None else kin.check_configuration(q_start, "start")
        qg = setup.q_goal if q_goal is None else kin.check_configuration(q_goal, "goal")
        for name, v in (("goal_noise_px", goal_noise_px), ("noise_px", noise_px)):
            if not np.isfinite(v) or v < 0:
                raise InvalidInputError(f"{name} [px] must be finite and >= 0, got {v}")
        return cls(setup, qs, qg, float(goal_noise_px), float(noise_px), int(seed), true_rig)


class LimitViolation(NamedTuple):
    """A joint outside its position limits."""

    index: int  # type: ignore[assignment]  # the field shadows tuple.index, by design
    """Joint index in q."""
    name: str
    """Joint name."""
    value: float
    """Its angle [rad]."""
    lower: float
    """Lower limit [rad]."""
    upper: float
    """Upper limit [rad]."""


def limit_violations(setup: RobotSetup, q: ArrayLike) -> list[LimitViolation]:
    """The joints of the configuration ``q`` (nq,) [rad] outside the model's position limits
    (per velocity index: a continuous joint has none)."""
    qa = setup.angles(np.asarray(q, dtype=np.float64))
    lo, hi = velocity_position_limits(setup.model)
    names = setup.joint_names
    return [
        LimitViolation(
            int(i), names[i] if i < len(names) else str(i), float(qa[i]), float(lo[i]), float(hi[i])
        )
        for i in np.flatnonzero((qa < lo) | (qa > hi))
    ]


#: The per-cycle columns :class:`TraceRecorder` fills itself, whatever a law's ``info`` says.
_OWN_COLUMNS = frozenset({"at_limit", "step_time_s", "status"})


class TraceRecorder:
    """The preallocated histories of one closed-loop run, and the :class:`Trace` they make.

    Shared by every loop (kinematic, image-in-the-loop): per state ``state(k, ...)``, per
    command ``output(k, out, step_time)``; ``extra`` collects the per-cycle values, and a
    law's ``info`` key seen in some cycles only gets ``defaults[key]`` (else None) in the
    others, so that every list has one entry per cycle.

    Args:
        setup: The robot setup (sizes, limits, name).
        steps: Maximum number of control cycles.
        defaults: Value of an ``info`` key in the cycles that lack it (the key is recorded
            from the first cycle on).
    """

    def __init__(
        self, setup: RobotSetup, steps: int, defaults: dict[str, Any] | None = None
    ) -> None:
        m, nv = len(setup.points_tool), setup.model.nv
        self.setup = setup
        self.q = np.empty((steps + 1, setup.model.nq))
        self.qdot = np.empty((steps, nv))
        self.screw = np.empty((steps, 6))
        self.features = np.empty((steps + 1, 4 * m))
        self.tool = np.empty((steps + 1, 3))
        self.points = np.empty((steps + 1, m, 3))
        self.defaults = dict(defaults or {})
        self.extra: dict[str, Any] = {"at_limit": [], "step_time_s": [], "status": []}
        self.extra.update({key: [] for key in self.defaults})

    def state(
        self,
        k: int,
        q: FloatArray,
        points: FloatArray,
        tool_position: FloatArray,
        features: FloatArray,
    ) -> None:
        """The state at cycle k: q [rad], control points and tool origin [m], true features [px]."""
        self.q[k], self.points[k], self.tool[k], self.features[k] = (
            q,
            points,
            tool_position,
            features,
        )

    def output(self, k: int, out: ControlOutput, step_time: float) -> None:
        """The command of cycle k and the wall time [s] of ``compute``."""
        extra = self.extra
        self.qdot[k], self.screw[k] = out.qdot, out.screw
        extra["step_time_s"].append(step_time)
        extra["at_limit"].append(out.at_limit.tolist())
        extra["status"].append(str(out.status))
        for key, val in (out.info or {}).items():
            if key in _OWN_COLUMNS:
                continue  # the recorder's own column (a QP law's info repeats its status)
            extra.setdefault(key, [None] * k).append(val)
        for key, rows in extra.items():
            if len(rows) == k:
                rows.append(self.defaults.get(key))

    def trace(
        self,
        k: int,
        controller: StereoServoController,
        s_goal: FloatArray,
        goal_tool: FloatArray,
        goal_points: FloatArray,
    ) -> Trace:
        """The trace of the first k cycles (k + 1 states)."""
        setup = self.setup
        return Trace(
            robot=setup.name,
            law=controller.law.value,
            dt=controller.dt,
            gain=controller.gain,
            q=self.q[: k + 1],
            qdot=self.qdot[:k],
            screw=self.screw[:k],
            features=self.features[: k + 1],
            goal_features=s_goal,
            tool_position=self.tool[: k + 1],
            goal_tool_position=goal_tool,
            points_world=self.points[: k + 1],
            goal_points_world=goal_points,
            joint_lower=setup.model.lowerPositionLimit.copy(),
            joint_upper=setup.model.upperPositionLimit.copy(),
            extra=self.extra,
        )


GoalTransform = Callable[[FloatArray], FloatArray]


def out_of_view(
    rig: StereoRig, points_world: FloatArray, margin: float = 0.0
) -> dict[str, list[int]]:
    """The points each camera cannot see (behind it, or outside its image with ``margin``
    [px]): ``{"left": [...], "right": [...]}``, cameras that see every point left out."""
    seen = rig.in_view(points_world, margin)
    return {
        cam: np.flatnonzero(~seen[:, c]).tolist()
        for c, cam in enumerate(("left", "right"))
        if not seen[:, c].all()
    }


def check_in_view(
    setup: RobotSetup, rig: StereoRig, points_world: FloatArray, configuration: str
) -> None:
    """Raise unless both cameras see every control point at ``configuration``.

    Raises:
        VisibilityError: naming the camera, the points (and their tag ids) and the configuration.
    """
    missing = out_of_view(rig, points_world)
    if not missing:
        return
    ids = setup.tags.ids if setup.tags is not None else None
    parts = []
    for cam, pts in missing.items():
        tags = f" (tags {', '.join(str(ids[i]) for i in pts)})" if ids is not None else ""
        parts.append(f"the {cam} camera misses points {pts}{tags}")
    raise VisibilityError(
        f"at the {configuration} configuration {' and '.join(parts)} (behind it or outside its "
        f"image): choose another {configuration} configuration or move the cameras "
        "('constrained-servo check-setup' shows the views)"
    )


def simulate(
    scenario: Scenario,
    controller: StereoServoController,
    steps: int,
    on_step: StepCallback | None = None,
    *,
    goal_transform: GoalTransform | None = None,
    stop_joint_step: float | None = None,
    record_measured: bool = False,
    goal_in_view: bool = False,
) -> Trace:
    """Run the closed loop for at most ``steps`` cycles of ``controller.dt``.

    The true rig measures like a camera: a point behind a camera or outside its image is
    lost (NaN features for it, the controller runs on the others or stops, see the trace's
    ``status``); the goal features are the geometric projection of the goal configuration.

    The random draws are: the goal noise first, then one measurement-noise vector per
    cycle, so a seed fixes the whole run.

    Args:
        scenario: Robot, start, goal, noise levels and true rig.
        controller: A controller built for ``scenario.setup``'s model (and its own rig).
        steps: Maximum number of control cycles.
        on_step: Called after each cycle with (k, q_next, output), e.g. a live viewer.
        goal_transform: Applied once to the (noisy) goal features before the loop, e.g.
            :func:`~constrained_servo.correct_goal`; the trace keeps the transformed goal.
        stop_joint_step: Stop once ``max |q_{k+1} - q_k|`` stays below this [rad] for three
            cycles; None runs every step.
        record_measured: Keep the measured (noisy) features in ``extra["measured"]``.
        goal_in_view: Require both cameras to see every point at the goal, as goal images
            must (``constrained-servo run`` does); False accepts a goal outside the images
            (a virtual goal, e.g. to exercise a visibility constraint).

    Raises:
        VisibilityError: a goal point behind a camera, or with ``goal_in_view`` outside an
            image, naming the camera, the points and their tags.

    Returns:
        The trace; ``extra`` holds per step ``at_limit``, ``step_time_s`` [s] (wall clock
        of ``controller.compute``) and the law's own values (QP: ``active_limits``, ...).
    """
    setup, rig = scenario.setup, scenario.rig
    if steps < 1:
        raise InvalidInputError(f"steps must be >= 1, got {steps}")
    rng = np.random.default_rng(scenario.seed)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(scenario.q_goal)
    goal_points = kin.points_world(setup.points_tool)
    goal_tool = kin.tool_position.copy()
    if goal_in_view:
        check_in_view(setup, rig, goal_points, "goal")
    s_goal = rig.features(goal_points)
    if scenario.goal_noise_px > 0:
        s_goal = s_goal + rng.normal(0.0, scenario.goal_noise_px, s_goal.shape)
    if goal_transform is not None:
        s_goal = goal_transform(s_goal)

    n4 = s_goal.size
    rec = TraceRecorder(setup, steps)
    extra = rec.extra

    q = scenario.q_start.copy()
    quiet, k = 0, 0
    while True:
        kin.update(q)
        pts = kin.points_world(setup.points_tool)
        s_true = rig.features(pts, check=False)
        rec.state(k, q, pts, kin.tool_position, s_true)
        if k == steps or quiet >= 3:
            break
        s_meas = (
            s_true + rng.normal(0.0, scenario.noise_px, n4) if scenario.noise_px > 0 else s_true
        )
        seen = rig.in_view(pts).all(axis=1)
        if not seen.all():  # lost where a camera cannot see it, as in a rendered frame
            s_meas = np.where(np.repeat(seen, 4), s_meas, np.nan)
        if record_measured:
            extra.setdefault("measured", []).append(s_meas)
        t0 = time.perf_counter()
        out = controller.compute(q, s_meas, s_goal, now=k * controller.dt)  # the loop's clock
        rec.output(k, out, time.perf_counter() - t0)
        q_next = kin.integrate(q, out.qdot, controller.dt)
        if stop_joint_step is not None:
            quiet = quiet + 1 if np.max(np.abs(q_next - q)) < stop_joint_step else 0
        q = q_next
        if on_step is not None:
            on_step(k, q, out)
        k += 1
    return rec.trace(k, controller, s_goal, goal_tool, goal_points)


def make_controller(
    setup: RobotSetup,
    law: str | Law,
    gain: float | AdaptiveGain | None = None,
    dt: float | None = None,
    jacobian: str = "current",
    posture_gain: float = 0.0,
    qp: Any = None,
    accelerate: str = "auto",
    gate: Any = None,
    acceleration_limit: Any = None,
    max_feature_age: float | None = None,
) -> StereoServoController:
    """A controller for ``setup`` with the setup's gain, period and damping unless overridden
    (``gate``, ``acceleration_limit``, ``max_feature_age``: see
    :class:`StereoServoController`)."""
    return StereoServoController(
        setup.model,
        setup.tool_frame,
        setup.rig,
        setup.points_tool,
        law=law,
        gain=setup.gain if gain is None else gain,
        dt=setup.dt if dt is None else dt,
        jacobian=jacobian,
        damping=setup.damping,
        q_rest=setup.q_rest,
        posture_gain=posture_gain,
        qp=qp,
        accelerate=accelerate,  # type: ignore[arg-type]
        gate=gate,
        acceleration_limit=acceleration_limit,
        max_feature_age=max_feature_age,
    )
