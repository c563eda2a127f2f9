"""The QP law: build the cycle's QP, solve it, make the result safe, report."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..constants import ACTIVE_TOL, DATA_SCALE_LIMIT, FEASIBILITY_TOL, TIME_BUDGET_FRACTION
from ..exceptions import (
    CompiledSolveFailed,
    ConstrainedServoError,
    SolverError,
    UnsafeQPDataError,
)
from ..geometry.stereo import StereoRig
from ..laws.output import ControlStatus, CycleInfo
from ..robot.joint_mapping import exactly_within, strict_velocity_box
from ..robot.kinematics import KinematicState
from .backends import QPBackend, SolveBudget, make_backend
from .builder import CycleQP, QPBuilder
from .limits import JointLimits, VisibilityLimit
from .options import QPOptions
from .priority import line_stage, null_space_basis, secondary_stage, stage_is_pinned
from .problem import QPProblem
from .tasks import SecondaryTask, make_task

#: What a cycle reports in ``info["status"]``.
STATUSES: tuple[ControlStatus, ...] = (
    ControlStatus.OK,
    ControlStatus.STAGE1_ONLY,
    ControlStatus.CLOSED_FORM_FALLBACK,
    ControlStatus.ZERO_FALLBACK,
)

Fallback = Callable[[], FloatArray]


def unsafe_data(prob: QPProblem, limit: float = DATA_SCALE_LIMIT) -> str | None:
    """Why ``prob`` must not reach a solver (not finite, absurdly scaled), or None if it may."""
    for name in ("P", "q", "G", "h", "A", "b", "lb", "ub"):
        a = getattr(prob, name)
        if a is None or not a.size:
            continue
        big = float(np.max(np.abs(a)))
        if not np.isfinite(big):
            return f"{name} contains NaN or inf"
        if big > limit:
            return (
                f"{name} reaches {big:.3g}, beyond {limit:.0e} (absurdly scaled: a feature "
                "far outside any image, or a degenerate Jacobian)"
            )
    return None


class QPStep(NamedTuple):
    """What the QP law commands in one cycle."""

    qdot: FloatArray
    """(n,) joint velocities [rad/s], within the (relaxed) bounds, never NaN."""
    at_limit: NDArray[np.intp]
    """Joints at a position bound."""
    info: CycleInfo
    """JSON-ready per-step values: active_limits, solve_time_s, qp_fallback (true when the
    cycle fell back), status (one of :data:`STATUSES`), fallback_cause, over_budget."""


class QPLaw:
    """Epipolar-constrained visual servoing as a QP over joint velocities.

    Args:
        F: (3, 3) fundamental matrix.
        rig: The stereo rig (image sizes for visibility).
        m: Number of control points.
        lower: (n,) joint lower limits [rad].
        upper: (n,) joint upper limits [rad].
        velocity_limit: (n,) URDF velocity limits [rad/s].
        dt: Control period [s].
        gain: Task gain g [1/s], or a function of the weighted error norm [px] -> g.
        tasks: Secondary tasks (objects; names are resolved by :meth:`for_controller`).
        options: The QP options.
    """

    def __init__(
        self,
        F: FloatArray,
        rig: StereoRig,
        m: int,
        lower: FloatArray,
        upper: FloatArray,
        velocity_limit: FloatArray,
        dt: float,
        gain: float | Callable[[float], float],
        tasks: Sequence[SecondaryTask] = (),
        options: QPOptions | None = None,
    ) -> None:
        self.options = opts = options or QPOptions()
        n = len(lower)
        self.gain = gain
        self.dt = float(dt)
        self.limits = JointLimits(
            lower,
            upper,
            velocity_limit,
            dt,
            opts.limit_margin,
            opts.velocity_scale,
            opts.recovery,
            opts.acceleration_limit,
        )
        vis = None
        if opts.visibility_margin is not None:
            vis = VisibilityLimit(rig, m, opts.visibility_margin, dt, opts.recovery)
        tasks = tuple(tasks)
        for t in tasks:
            if t.name in opts.weights:
                t.weight = float(opts.weights[t.name])
        self.tasks = tasks
        self.strict = opts.priority == "strict" and bool(tasks)
        self.builder = QPBuilder(
            F,
            m,
            n,
            opts.objective,
            self.limits,
            vis,
            tasks,
            weighted=not self.strict,
            damping=opts.damping,
        )
        self.time_budget = float(opts.time_budget or TIME_BUDGET_FRACTION * self.dt)
        """Wall-clock budget of one cycle's solve [s]."""
        self.stage_budget = self.time_budget / (2.0 if self.strict else 1.0)
        """Budget of each stage [s] (strict priority halves the cycle's)."""
        budget = SolveBudget(self.stage_budget, opts.max_iter)
        self.backend: QPBackend = make_backend(opts.backend, opts.settings, budget)
        self._stage2: QPBackend | None = (
            make_backend(opts.backend, opts.settings, budget) if self.strict else None
        )
        self.previous_qdot: FloatArray | None = None
        """The last command (acceleration limit); :meth:`reset` forgets it."""
        self._warned: set[str] = set()
        self._relaxed_joints: tuple[int, ...] = ()
        self._relaxed_rows = False
        self._zero = np.zeros(n)

    @classmethod
    def for_controller(
        cls, controller: Any, options: QPOptions | Mapping[str, Any] | None = None
    ) -> QPLaw:
        """The QP law for a :class:`StereoServoController` (its gain, dt, rig, limits, q_rest)."""
        return cls.for_config(controller, controller, options)

    @classmethod
    def for_config(
        cls, config: Any, setup: Any, options: QPOptions | Mapping[str, Any] | None = None
    ) -> QPLaw:
        """The QP law for a law configuration.

        Args:
            config: A :class:`~constrained_servo.controller.config.LawConfig` (or anything
                with its ``F``, ``rig``, ``m``, ``dt``, ``gain``, ``gain_schedule`` and
                ``acceleration_limit``).
            setup: What the secondary tasks are built from: ``kin``, ``rig``, ``m``,
                ``q_rest`` (see :func:`~constrained_servo.qp.make_task`).
            options: The QP options.
        """
        opts = QPOptions.parse(options)
        accel = getattr(config, "acceleration_limit", None)
        if opts.acceleration_limit is None and accel is not None:
            opts = opts.with_(acceleration_limit=accel)
        kin: KinematicState = setup.kin
        tasks = [make_task(t, setup) for t in opts.secondary]
        schedule = getattr(config, "gain_schedule", None)
        return cls(
            config.F,
            config.rig,
            config.m,
            kin.lower.copy(),
            kin.upper.copy(),
            kin.velocity_limit.copy(),
            config.dt,
            schedule if schedule is not None else config.gain,
            tasks,
            opts,
        )

    def build(self, kin: KinematicState, J: FloatArray, e: FloatArray, s: FloatArray) -> CycleQP:
        """The QP of this cycle (no solver involved): inspect it, or hand it to a backend."""
        return self.builder.build(kin, J, e, s, self.gain, self._previous())

    def _previous(self) -> FloatArray | None:
        """The previous command for the acceleration limit (an episode starts at rest)."""
        if self.limits.acceleration_limit is None:
            return None
        return self._zero if self.previous_qdot is None else self.previous_qdot

    def solve(self, cyc: CycleQP) -> FloatArray:
        """Solve a built cycle (both stages in strict priority), raising on any failure.

        Raises:
            SolverError: the solver failed, returned an unusable point, or the data is
                not finite or absurdly scaled (:class:`UnsafeQPDataError`).
            InfeasibleProblemError: the constraints cannot all hold.
        """
        x = self._stage1(cyc)
        return self._stage2_from(cyc, x)

    def _stage1(self, cyc: CycleQP) -> FloatArray:
        prob = cyc.problem
        reason = unsafe_data(prob)
        if reason is not None:
            raise UnsafeQPDataError(f"QP data rejected before the solver: {reason}")
        return self._solve_with(self.backend, prob)

    def _stage2_from(self, cyc: CycleQP, x: FloatArray) -> FloatArray:
        H1 = cyc.primary_hessian
        if self._stage2 is None or H1 is None:  # H1 is kept whenever there is a second stage
            return x
        prob = cyc.problem
        lb, ub = prob.box()
        Z = null_space_basis(H1)
        if not Z.shape[1]:
            return x
        tasks = cyc.task_gram if cyc.task_gram is not None else cyc.task_rows
        if Z.shape[1] == 1:  # the usual case (one redundant DOF): exact, no solver
            step = line_stage(Z[:, 0], x, tasks, prob, self.options.damping)
            return np.minimum(np.maximum(x + Z[:, 0] * step, lb), ub)
        st = secondary_stage(Z, x, tasks, prob, self.options.damping)
        if not st.acts:
            return x  # the tasks cannot move anything the primary task leaves free
        if Z.shape[1] == 1 and stage_is_pinned(st.problem):
            return x  # the only feasible z is 0: nothing to solve (solvers may call it infeasible)
        reason = unsafe_data(st.problem)
        if reason is not None:
            raise UnsafeQPDataError(f"stage-2 QP data rejected before the solver: {reason}")
        try:
            z = self._solve_with(self._stage2, st.problem)
        except SolverError:
            if stage_is_pinned(st.problem):
                return x
            raise
        return np.minimum(np.maximum(x + Z @ z, lb), ub)

    def _solve_with(self, backend: QPBackend, prob: QPProblem) -> FloatArray:
        """One backend solve, checked; a failed persistent solver is reset for the next cycle."""
        try:
            return self._checked(backend.solve(prob).x, prob, backend)
        except SolverError:
            backend.reset()
            raise
        except Exception as e:  # a solver's own exception type: the tree's SolverError
            backend.reset()
            raise SolverError(f"QP backend {backend.spec!r} raised: {e}") from e

    def _checked(
        self, x: FloatArray, prob: QPProblem, backend: QPBackend | None = None
    ) -> FloatArray:
        """x clipped into its bounds, after checking it is finite and feasible to tolerance."""
        spec = (backend or self.backend).spec
        if x.shape != (prob.n,) or not np.isfinite(x.sum()):
            raise non_finite_solution_error(spec)
        viol = 0.0
        if prob.lb is not None and prob.ub is not None:
            xc = np.minimum(np.maximum(x, prob.lb), prob.ub)
            viol = float(np.abs(xc - x).max())
            x = xc
        rows = prob.rows()
        if rows is not None:
            viol = max(viol, float((rows[0] @ x - rows[1]).max()))
        if viol > FEASIBILITY_TOL:
            raise constraint_violation_error(spec, viol)
        return x

    def compute(
        self,
        kin: KinematicState,
        J: FloatArray,
        e: FloatArray,
        s: FloatArray,
        fallback: Fallback | None = None,
    ) -> QPStep:
        """One cycle: joint velocities [rad/s] for kinematics kin, image Jacobian J, error e,
        features s (``fallback``: see :meth:`solve_cycle`)."""
        return self.solve_cycle(self.build(kin, J, e, s), fallback)

    @property
    def primary_only(self) -> bool:
        """Whether the cost is the primary task alone (no secondary task, no visibility rows)."""
        return not self.tasks and self.builder.visibility is None and not callable(self.gain)

    def reset(self) -> None:
        """Start a new episode: forget the previous command, the solvers' state and the
        warnings already given."""
        self.previous_qdot = None
        self._warned.clear()
        self.backend.reset()
        if self._stage2 is not None:
            self._stage2.reset()

    def solve_cycle(
        self,
        cyc: CycleQP,
        fallback: Fallback | None = None,
        stage1: Callable[[CycleQP], FloatArray] | None = None,
    ) -> QPStep:
        """Solve a built cycle safely within the time budget, falling back when it fails.

        The fallback chain: if only stage 2 fails (or the budget is spent by stage 1), the
        stage-1 solution (``status`` 'stage1-only'); if stage 1 fails, ``fallback()`` (the
        controller's closed-form command) clipped to this cycle's bounds
        ('closed-form-fallback'); if there is none or it fails too, or the data is not
        finite or absurdly scaled, the bounded velocity nearest zero ('zero-fallback').
        A warning is given once per episode (:meth:`reset`) and cause.

        Args:
            cyc: The built cycle.
            fallback: Called without arguments on a stage-1 failure; returns (n,) joint
                velocities [rad/s]. It may raise any :class:`ConstrainedServoError`.
            stage1: Solves stage 1 of ``cyc`` in place of this law's backend (the compiled
                step's own daqp workspace), returning the checked, clipped solution or
                raising :class:`SolverError`; None: the backend.

        Raises:
            SolverError: with ``on_failure='raise'``, on any failure.
        """
        if (
            cyc.bounds.relaxed.size
            or cyc.visibility_relaxed.size
            or self._relaxed_joints
            or self._relaxed_rows
        ):
            self._warn_relaxed(cyc)
        t0 = time.perf_counter()
        status, cause = ControlStatus.OK, ""
        try:
            x = (stage1 or self._stage1)(cyc)
        except SolverError as err:
            if self.options.on_failure == "raise":
                raise
            cause = str(err)
            x, status = self._fall_back(cyc, fallback, err)
        else:
            if self._stage2 is not None:
                if time.perf_counter() - t0 > self.stage_budget:
                    status = ControlStatus.STAGE1_ONLY
                    cause = "stage 1 spent the stage's time budget"
                else:
                    try:
                        x = self._stage2_from(cyc, x)
                    except SolverError as err:
                        if self.options.on_failure == "raise":
                            raise
                        status, cause = ControlStatus.STAGE1_ONLY, f"stage 2: {err}"
                        self.warn_once(
                            f"stage2:{type(err).__name__}",
                            f"QP law: stage 2 failed ({err}); commanding the stage-1 "
                            "solution (the secondary tasks are skipped)",
                        )
        x = self._strict(cyc, x)
        solve_time = time.perf_counter() - t0
        self.previous_qdot = x.copy()
        active = cyc.bounds.at_position_bound(x, self.limits.vmax, ACTIVE_TOL)
        info = CycleInfo(
            active_limits=active.tolist(),
            solve_time_s=solve_time,
            qp_fallback=status is not ControlStatus.OK,
            status=status,
            fallback_cause=cause,
            over_budget=solve_time > self.time_budget,
        )
        return QPStep(x, active, info)

    def _fall_back(
        self, cyc: CycleQP, fallback: Fallback | None, err: SolverError
    ) -> tuple[FloatArray, ControlStatus]:
        prob = cyc.problem
        lb, ub = prob.lb, prob.ub
        kind = "data" if isinstance(err, UnsafeQPDataError) else type(err).__name__
        if fallback is not None and kind != "data":
            try:
                v = np.asarray(fallback(), dtype=float)
                if v.shape == (prob.n,) and np.isfinite(v.sum()):
                    self.warn_once(
                        f"closed-form:{kind}",
                        f"QP law: {err}; commanding the closed-form law clipped to the limits",
                    )
                    if lb is not None and ub is not None:
                        v = np.minimum(np.maximum(v, lb), ub)
                    return v, ControlStatus.CLOSED_FORM_FALLBACK
            except CompiledSolveFailed:
                raise  # a compiled cycle: the numpy law redoes it with its own fallback
            except ConstrainedServoError:
                pass
        self.warn_once(f"zero:{kind}", f"QP law: {err}; commanding zero joint velocity")
        zero = self._zero.copy()
        if lb is not None and ub is not None and np.isfinite(lb.sum() + ub.sum()):
            zero = np.minimum(np.maximum(zero, lb), ub)  # a state outside its limits moves back
        return zero, ControlStatus.ZERO_FALLBACK

    def _strict(self, cyc: CycleQP, x: FloatArray) -> FloatArray:
        """x inside the URDF limits exactly in floating point (the QP's margin aside)."""
        if cyc.q is None:
            return x
        lim = self.limits
        if exactly_within(cyc.q, x, lim.dt, lim.lower, lim.upper, lim.vmax):
            return x  # already inside, exactly: the usual case with a positive margin
        box = strict_velocity_box(cyc.q, lim.dt, lim.lower, lim.upper, lim.vmax)
        return np.minimum(np.maximum(x, box.lower), box.upper)

    def warn_once(self, key: str, message: str) -> None:
        """Warn ``message`` (RuntimeWarning) once per ``key``."""
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(message, RuntimeWarning, stacklevel=4)

    def _warn_relaxed(self, cyc: CycleQP) -> None:
        self.warn_relaxed(tuple(cyc.bounds.relaxed.tolist()), bool(cyc.visibility_relaxed.size))

    @property
    def warned_relaxed(self) -> bool:
        """Whether the last cycle had relaxed bounds or rows (the next one may end them)."""
        return bool(self._relaxed_joints) or self._relaxed_rows

    def warn_relaxed(self, joints: tuple[int, ...], rows: bool) -> None:
        """Warn once per change that joints (outside their limits) or visibility rows (points
        outside their margin) have relaxed bounds; remembers the sets for the next cycle."""
        self._relaxed_joints = warn_relaxed_joints(
            joints, self._relaxed_joints, self.options.recovery
        )
        if rows and not self._relaxed_rows:
            warnings.warn(
                "QP law: control points are outside the visibility margin; the visibility "
                "bounds are relaxed toward the images",
                RuntimeWarning,
                stacklevel=4,
            )
        self._relaxed_rows = rows


def non_finite_solution_error(spec: str) -> SolverError:
    """The error of a backend ``spec`` whose solution is not finite (or of the wrong shape)."""
    return SolverError(f"QP backend {spec!r} returned a non-finite solution")


def constraint_violation_error(spec: str, violation: float) -> SolverError:
    """The error of a backend ``spec`` whose solution violates its constraints by
    ``violation`` [rad/s] (more than the feasibility tolerance)."""
    return SolverError(
        f"QP backend {spec!r} returned a point violating its constraints by {violation:.3g}"
    )


def warn_relaxed_joints(
    joints: tuple[int, ...], before: tuple[int, ...], recovery: float
) -> tuple[int, ...]:
    """Warn (once per change of the set) that joints outside their limits have relaxed bounds;
    returns the set to remember."""
    if joints and joints != before:
        warnings.warn(
            f"QP law: joints {list(joints)} are outside their position limits (less the "
            f"margin); their bounds are relaxed to recover {recovery:g} of the "
            "excess per period",
            RuntimeWarning,
            stacklevel=5,
        )
    return joints
