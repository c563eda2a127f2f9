"""The QP law: build the cycle's QP, solve it, make the result safe, report."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError, SolverError
from ..kinematics import KinematicState
from ..stereo import StereoRig
from .backends import QPBackend, make_backend
from .builder import CycleQP, QPBuilder
from .limits import JointLimits, VisibilityLimit
from .options import QPOptions
from .priority import null_space_basis, secondary_stage
from .problem import QPProblem
from .tasks import SecondaryTask, make_task

FloatArray = NDArray[np.float64]

#: A solution may violate a constraint by this much [rad/s, px] before it counts as a failure.
FEASIBILITY_TOL = 1e-5
#: A joint within this of its position bound [rad/s] is reported at the bound.
ACTIVE_TOL = 1e-6


class QPStep(NamedTuple):
    """What the QP law commands in one cycle."""

    qdot: FloatArray
    """(n,) joint velocities [rad/s], within the (relaxed) bounds, never NaN."""
    at_limit: NDArray[np.intp]
    """Joints at a position bound."""
    info: dict[str, Any]
    """JSON-ready per-step values: active_limits, solve_time_s, qp_fallback."""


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
        self.limits = JointLimits(lower, upper, velocity_limit, dt, opts.limit_margin,
                                  opts.velocity_scale, opts.recovery)
        vis = None
        if opts.visibility_margin is not None:
            vis = VisibilityLimit(rig, m, opts.visibility_margin, dt, opts.recovery)
        tasks = tuple(tasks)
        for t in tasks:
            if t.name in opts.weights:
                t.weight = float(opts.weights[t.name])
        self.tasks = tasks
        self.strict = opts.priority == "strict" and bool(tasks)
        self.builder = QPBuilder(F, m, n, opts.objective, self.limits, vis, tasks,
                                 weighted=not self.strict, damping=opts.damping)
        self.backend: QPBackend = make_backend(opts.backend, opts.settings)
        self._stage2: QPBackend | None = make_backend(opts.backend, opts.settings) if self.strict else None
        self._relaxed_joints: tuple[int, ...] = ()
        self._relaxed_rows = False
        self._zero = np.zeros(n)

    @classmethod
    def for_controller(cls, controller: Any, options: QPOptions | Mapping[str, Any] | None = None) -> QPLaw:
        """The QP law for a :class:`StereoServoController` (its gain, dt, rig, limits, q_rest)."""
        opts = QPOptions.parse(options)
        kin: KinematicState = controller.kin
        if kin.nq != kin.nv:
            raise InvalidInputError(f"the QP law needs nq == nv, got nq={kin.nq}, nv={kin.nv}")
        tasks = [make_task(t, controller) for t in opts.secondary]
        schedule = getattr(controller, "gain_schedule", None)
        return cls(controller.F, controller.rig, controller.m, kin.lower.copy(), kin.upper.copy(),
                   kin.velocity_limit.copy(), controller.dt,
                   schedule if schedule is not None else controller.gain, tasks, opts)

    def build(self, kin: KinematicState, J: FloatArray, e: FloatArray, s: FloatArray) -> CycleQP:
        """The QP of this cycle (no solver involved): inspect it, or hand it to a backend."""
        return self.builder.build(kin, J, e, s, self.gain)

    def solve(self, cyc: CycleQP) -> FloatArray:
        """Solve a built cycle (both stages in strict priority).

        Raises:
            SolverError: the solver failed or returned an unusable point.
            InfeasibleProblemError: the constraints cannot all hold.
        """
        prob = cyc.problem
        x = self._checked(self.backend.solve(prob).x, prob)
        if self._stage2 is not None:
            Z = null_space_basis(cyc.primary_hessian)
            if Z.shape[1]:
                st = secondary_stage(Z, x, cyc.task_rows, prob, self.options.damping)
                z = self._checked(self._stage2.solve(st.problem).x, st.problem)
                x = np.minimum(np.maximum(x + Z @ z, prob.lb), prob.ub)
        return x

    def _checked(self, x: FloatArray, prob: QPProblem) -> FloatArray:
        """x clipped into its bounds, after checking it is finite and feasible to tolerance."""
        if x.shape != (prob.n,) or not np.isfinite(x.sum()):
            raise SolverError(f"QP backend {self.backend.spec!r} returned a non-finite solution")
        viol = 0.0
        if prob.lb is not None:
            xc = np.minimum(np.maximum(x, prob.lb), prob.ub)
            viol = float(np.abs(xc - x).max())
            x = xc
        if prob.G is not None and prob.G.shape[0]:
            viol = max(viol, float((prob.G @ x - prob.h).max()))
        if viol > FEASIBILITY_TOL:
            raise SolverError(
                f"QP backend {self.backend.spec!r} returned a point violating its constraints by {viol:.3g}"
            )
        return x

    def compute(self, kin: KinematicState, J: FloatArray, e: FloatArray, s: FloatArray) -> QPStep:
        """One cycle: joint velocities [rad/s] for kinematics kin, image Jacobian J, error e, features s."""
        return self.solve_cycle(self.build(kin, J, e, s))

    @property
    def primary_only(self) -> bool:
        """Whether the cost is the primary task alone (no secondary task, no visibility rows)."""
        return not self.tasks and self.builder.visibility is None and not callable(self.gain)

    def solve_cycle(self, cyc: CycleQP) -> QPStep:
        """Solve a built cycle safely: warnings for relaxed bounds, fallback, report."""
        if cyc.bounds.relaxed.size or cyc.visibility_relaxed.size or self._relaxed_joints or self._relaxed_rows:
            self._warn_relaxed(cyc)
        t0 = time.perf_counter()
        fallback = False
        try:
            x = self.solve(cyc)
        except SolverError as err:
            if self.options.on_failure == "raise":
                raise
            warnings.warn(f"QP law: {err}; commanding zero joint velocity", RuntimeWarning, stacklevel=3)
            x, fallback = self._zero.copy(), True
        solve_time = time.perf_counter() - t0
        active = cyc.bounds.at_position_bound(x, self.limits.vmax, ACTIVE_TOL)
        info = {"active_limits": active.tolist(), "solve_time_s": solve_time, "qp_fallback": fallback}
        return QPStep(x, active, info)

    def _warn_relaxed(self, cyc: CycleQP) -> None:
        joints = tuple(cyc.bounds.relaxed.tolist())
        if joints and joints != self._relaxed_joints:
            warnings.warn(
                f"QP law: joints {list(joints)} are outside their position limits (less the "
                f"margin); their bounds are relaxed to recover {self.options.recovery:g} of the "
                "excess per period", RuntimeWarning, stacklevel=4,
            )
        self._relaxed_joints = joints
        rows = bool(cyc.visibility_relaxed.size)
        if rows and not self._relaxed_rows:
            warnings.warn(
                "QP law: control points are outside the visibility margin; the visibility "
                "bounds are relaxed toward the images", RuntimeWarning, stacklevel=4,
            )
        self._relaxed_rows = rows
