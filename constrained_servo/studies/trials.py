"""One trial = the robot servoed from S to S* under several laws, seen by one rig.

Trial functions run in worker processes (or Dask workers): they take a small
picklable task and return a small result; the robot is loaded once per process.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from .._types import FloatArray
from ..controller.controller import StereoServoController
from ..exceptions import ConstrainedServoError, InvalidInputError
from ..geometry.stereo import StereoRig
from ..laws.reference import AdaptiveGain
from ..loops.metrics import image_straightness
from ..loops.simulation import Trace
from . import stats
from .common import STUDY_DT, STUDY_GAIN, robot
from .loop import final_image_residual, servo
from .outcomes import SETTLING_OUTCOMES, Outcome, classify
from .verdicts import wilson


@dataclass(frozen=True)
class LawRun:
    """One law of a trial, and how the controller is built for it.

    Attributes:
        name: Key of the result ('stereo', 'constrained/desired', ...).
        law: Law name given to the controller.
        jacobian: 'current', 'desired' or 'estimated'.
        controller_rig: The rig the controller believes in (None: the true rig).
        correct_goal: Move s* onto the controller rig's epipolar manifold first.
        gain: Gain [1/s] or an AdaptiveGain (None: the study gain).
        qp: QP options for law 'qp'.
        posture_gain: Null-space pull toward the rest posture [1/s].
        q_goal: Goal configuration [rad] (None: the setup's).
    """

    name: str
    law: str
    jacobian: str = "current"
    controller_rig: StereoRig | None = None
    correct_goal: bool = False
    gain: float | AdaptiveGain | None = None
    qp: dict[str, Any] | None = None
    posture_gain: float = 0.0
    q_goal: FloatArray | None = None


class GoalErrorModel(Protocol):
    """A model of the error of s*
    (:class:`~constrained_servo.studies.error_model.ImageErrorModel`)."""

    def draw(
        self, rig: StereoRig, points_world: FloatArray, rng: np.random.Generator
    ) -> FloatArray:
        """(4m,) error [px] of the goal features of ``points_world`` (m, 3) [m]."""
        ...


@dataclass(frozen=True)
class TrialTask:
    """A trial: one rig, one goal-noise draw, several laws.

    Attributes:
        position: Rig position index.
        robot: Robot name or TOML path.
        rig: The true rig.
        seed: Seed of the noises (the same for every law: they see the same s*).
        runs: The laws to run.
        goal_noise_px: Deviation of the Gaussian error on s* [px].
        noise_px: Deviation of the measurement noise [px].
        steps: Maximum control cycles.
        dt: Control period [s].
        keep_traces: Return the full traces (for figures).
        stop_early: Stop once the joints are still (noiseless runs).
        record_measured: Keep the measured features in the traces (``extra["measured"]``).
        q_start: Start configuration [rad] (None: the setup's).
        tags: Free labels carried to the outcome (sweep parameters, variants).
        goal_error_scale: Factors (left, right) on the goal error of each camera's
            features: s* = s*_true + factor (s*_noisy - s*_true); (1, 2) doubles the error
            of the right camera's goal features (a camera with worse detection).
        goal_error_model: Draws the whole error of s* instead of ``goal_noise_px`` (which
            must then be 0): s* = s*_true + ``model.draw(rig, goal points, rng)``, one draw
            from the task's seed, the same for every law.
    """

    position: int
    robot: str
    rig: StereoRig
    seed: int
    runs: tuple[LawRun, ...]
    goal_noise_px: float = 0.0
    noise_px: float = 0.0
    steps: int = 60
    dt: float = STUDY_DT
    keep_traces: bool = False
    stop_early: bool = True
    record_measured: bool = False
    q_start: FloatArray | None = None
    tags: dict[str, Any] = field(default_factory=dict)
    goal_error_scale: tuple[float, float] = (1.0, 1.0)
    goal_error_model: GoalErrorModel | None = None

    def __post_init__(self) -> None:
        if self.goal_error_model is not None and self.goal_noise_px:
            raise InvalidInputError(
                "a trial takes goal_noise_px or a goal_error_model, not both; got "
                f"goal_noise_px={self.goal_noise_px}"
            )


#: How a run ended, decided in this order (:func:`outcome_of_run`).
OUTCOMES = SETTLING_OUTCOMES


def outcome_of_run(o: Any) -> Outcome:
    """reached / stalled / settled elsewhere / unsettled, decided in that order, of anything
    with ``reached``, ``stalled`` and ``converged`` (a :class:`LawOutcome`, a
    :class:`~constrained_servo.loops.simulation.Trace`)."""
    return classify(bool(o.reached), bool(o.stalled), bool(o.converged))


def proportion(k: int, n: int) -> stats.Interval:
    """Fraction k / n and its 95 % Wilson score interval (NaNs for n = 0)."""
    return stats.Interval(*wilson(k, n))


def outcome_fractions(kinds: list[str], errors_m: Any, seed: int) -> dict[str, Any]:
    """Fraction of each outcome in ``kinds`` (Wilson intervals) and the mean 3-D error [m] of
    all runs beside that of the reached runs (intervals, n): the statistics of runs that got
    there, apart from those that stopped elsewhere."""
    e = np.asarray(errors_m, dtype=float)
    n = len(kinds)
    d: dict[str, Any] = {"n": n}
    for k in OUTCOMES:
        stats.with_ci(d, k.replace(" ", "_"), proportion(kinds.count(k), n))
    reached = np.array([k == "reached" for k in kinds], dtype=bool)
    for j, (name, keep) in enumerate((("all", np.ones(n, dtype=bool)), ("reached", reached))):
        sub: dict[str, Any] = {"n": int(keep.sum())}
        stats.with_ci(sub, "mean_3d_error_m", stats.mean_ci(e[keep], seed + j))
        d[f"{name}_runs"] = sub
    return d


def outcome_cell(d: dict[str, Any]) -> str:
    """``reached / stalled / elsewhere / unsettled`` in %, then the reached runs' mean error."""
    pct = " / ".join(f"{100 * d[k.replace(' ', '_')]:.0f}" for k in OUTCOMES)
    r = d["reached_runs"]
    return f"{pct} %; reached {stats.cell(r, 'mean_3d_error_m', 3, 1e3)} mm (n = {r['n']})"


class LawOutcome(NamedTuple):
    """What one law reached."""

    error_3d_m: float
    """Mean distance of the control points to their true goal positions at the end [m]."""
    centroid_error_m: FloatArray
    """(3,) final minus goal centroid of the control points [m]."""
    residual_px: FloatArray
    """(k, 2) final s - s* per point and servoed image [px]."""
    rms_2d_px: float
    """RMS of ``residual_px`` [px]."""
    path_straightness: float
    """Chord / length of the control points' centroid path [-]."""
    image_straightness: FloatArray
    """(m, 2) chord / length of each point's image path, left and right [-]."""
    iterations: int
    """Cycles until within 1 % of the initial distance to the final pose."""
    converged: bool
    steps_run: int
    mean_step_time_s: float
    """Mean wall-clock time of one control cycle [s]."""
    min_limit_margin_rad: float
    """Smallest distance of any joint to its position limits over the run [rad]."""
    final_limit_margins_rad: FloatArray
    """(n,) distance of each joint to its nearer position limit at the end [rad]."""
    reached: bool = False
    """The run ended at its goal (:attr:`~constrained_servo.loops.simulation.Trace.reached`)."""
    stalled: bool = False
    """The run ended with its law stalled away from the goal (``Trace.stalled``)."""


class TrialOutcome(NamedTuple):
    """All laws of one trial."""

    position: int
    outcomes: dict[str, LawOutcome]
    failures: dict[str, str]
    traces: dict[str, Trace] | None
    tags: dict[str, Any]


def outcome_of(trace: Trace, law: str) -> LawOutcome:
    """The measures of a finished run."""
    res = final_image_residual(trace, law)  # in the law's own rows (all 4m for a label)
    margin = np.minimum(trace.q - trace.joint_lower, trace.joint_upper - trace.q).min()
    times = trace.extra.get("step_time_s", [])
    return LawOutcome(
        error_3d_m=trace.final_error_3d_m,
        centroid_error_m=trace.points_world[-1].mean(0) - trace.goal_points_world.mean(0),
        residual_px=res,
        rms_2d_px=float(np.sqrt(np.mean(np.sum(res * res, axis=1)))),
        path_straightness=trace.path_straightness,
        image_straightness=image_straightness(trace.features),
        iterations=trace.iterations_to_converge,
        converged=trace.converged,
        steps_run=len(trace.screw),
        mean_step_time_s=float(np.mean(times)) if len(times) else float("nan"),
        min_limit_margin_rad=float(margin),
        final_limit_margins_rad=np.minimum(
            trace.q[-1] - trace.joint_lower, trace.joint_upper - trace.q[-1]
        ),
        reached=trace.reached,
        stalled=trace.stalled,
    )


def build_controller(task: TrialTask, run: LawRun) -> StereoServoController:
    """The controller of one law of a trial."""
    setup = robot(task.robot)
    return StereoServoController(
        setup.model,
        setup.tool_frame,
        run.controller_rig or task.rig,
        setup.points_tool,
        law=run.law,
        gain=STUDY_GAIN if run.gain is None else run.gain,
        dt=task.dt,
        jacobian=run.jacobian,
        damping=setup.damping,
        q_rest=setup.q_rest,
        posture_gain=run.posture_gain,
        qp=run.qp,
    )


def _scaled_goal_error(task: TrialTask, run: LawRun) -> Callable[[FloatArray], FloatArray] | None:
    """The transform s* -> s*_true + scale (s* - s*_true) of ``task.goal_error_scale``, or
    s* -> s*_true + the model's draw of ``task.goal_error_model``."""
    if tuple(task.goal_error_scale) == (1.0, 1.0) and task.goal_error_model is None:
        return None
    from ..geometry.stereo import camera_rows
    from ..robot.kinematics import KinematicState

    setup = robot(task.robot)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal if run.q_goal is None else run.q_goal)
    points = kin.points_world(setup.points_tool)
    s_true = task.rig.features(points)
    if task.goal_error_model is not None:
        s_goal = s_true + task.goal_error_model.draw(
            task.rig, points, np.random.default_rng(task.seed)
        )
        return lambda s: s_goal
    m = len(setup.points_tool)
    scale = np.ones(4 * m)
    for cam, factor in zip(("left", "right"), task.goal_error_scale):
        scale[camera_rows(cam, m)] = factor
    return lambda s: s_true + scale * (s - s_true)


def run_trial(task: TrialTask) -> TrialOutcome:
    """Run every law of ``task``; a law that raises is reported, not fatal."""
    from ..geometry.epipolar import correct_goal

    setup = robot(task.robot)
    outcomes: dict[str, LawOutcome] = {}
    failures: dict[str, str] = {}
    traces: dict[str, Trace] = {}
    for run in task.runs:
        try:
            ctrl = build_controller(task, run)
            scaled = _scaled_goal_error(task, run)
            transform = scaled
            if run.correct_goal:

                def transform(
                    s: FloatArray,
                    F: FloatArray = ctrl.F,
                    g: Callable[[FloatArray], FloatArray] | None = scaled,
                ) -> FloatArray:
                    return correct_goal(F, s if g is None else g(s))

            tr = servo(
                setup,
                ctrl,
                task.steps,
                q_start=task.q_start,
                q_goal=run.q_goal,
                true_rig=task.rig,
                goal_noise_px=task.goal_noise_px,
                noise_px=task.noise_px,
                seed=task.seed,
                goal_transform=transform,
                record_measured=task.record_measured,
                stop_joint_step=1e-7 if task.stop_early and task.noise_px == 0 else None,
            )
        except ConstrainedServoError as e:
            failures[run.name] = f"{type(e).__name__}: {e}"
            continue
        outcomes[run.name] = outcome_of(tr, run.law)
        if task.keep_traces:
            traces[run.name] = tr
    return TrialOutcome(
        task.position, outcomes, failures, traces if task.keep_traces else None, task.tags
    )
