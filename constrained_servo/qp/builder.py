r"""Build the QP of one cycle from the kinematics and the image measurements.

Primary cost, with :math:`J_q = J J_{tool}` the joint-space image Jacobian:

.. math::
    \tfrac12 \|W (J_q \dot q + g e)\|^2 = \tfrac12 \dot q^\top H_1 \dot q + f_1^\top \dot q + c,
    \quad H_1 = J_{tool}^\top (J^\top W J) J_{tool}, \quad f_1 = g J_{tool}^\top J^\top W e

with W = P (epipolar projector, 'constrained') or I ('stacked'). :math:`J^\top W J` and
:math:`J^\top W e` come from the fused 7x7 product of :mod:`constrained_servo.laws.fused`,
so P (4m x 4m) is never formed. The cost is divided by :math:`\sigma = \mathrm{tr}(H_1)/n`
(unit mean stiffness): the minimiser is unchanged, solvers see well-scaled data, and the
secondary weights and the damping are relative to it. Two small dampings keep the QP
strictly convex: one on the self-motion :math:`N \dot q`, with
:math:`N = I - J_{tool}^\top (J_{tool} J_{tool}^\top + \epsilon^2 I)^{-1} J_{tool}` (on a
redundant arm it picks the least joint motion, as damped least squares does, and leaves
the screw exact; near a singularity it damps the lost directions), and
a tiny one on :math:`\dot q` for under-constrained tasks. With no bound active and no
secondary task the minimiser's screw is eq. 9's (eq. 4's for 'stacked').
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..constants import SELF_MOTION_EPS2
from ..geometry.epipolar import gradient_operator
from ..laws.fused import constrained_normal_matrix, stacked_normal_matrix
from ..linalg import solve_spd
from ..robot.kinematics import KinematicState
from .limits import JointBounds, JointLimits, VisibilityLimit
from .problem import QPProblem
from .tasks import SecondaryTask, TaskContext, TaskGram, TaskRows, task_gram


class CycleQP(NamedTuple):
    """The built QP of one cycle and what the law needs besides it."""

    problem: QPProblem
    """The QP over qdot (weighted tasks folded in; primary and damping only if strict)."""
    bounds: JointBounds
    """Joint bounds on qdot (also problem.lb / problem.ub)."""
    primary_hessian: FloatArray | None
    """(n, n) normalised primary Hessian H_1 / sigma, undamped (strict priority only)."""
    scale: float
    """sigma = tr(H_1) / n, the normalisation of the primary cost."""
    task_rows: tuple[tuple[float, TaskRows], ...]
    """(weight, rows) of each secondary task at this cycle."""
    visibility_relaxed: NDArray[np.intp]
    """Visibility rows relaxed because a point is already outside its margin."""
    q: FloatArray | None = None
    """(nv,) the joint coordinates [rad] the bounds were built at (strict final clipping;
    :meth:`~constrained_servo.robot.kinematics.KinematicState.coordinates`)."""
    task_gram: TaskGram | None = None
    """The secondary tasks' Gram form (strict priority: the second stage's cost)."""


class QPBuilder:
    """Preallocated builder of the cycle's QP (the problem's arrays are reused each cycle).

    Args:
        F: (3, 3) fundamental matrix (paper convention).
        m: Number of control points.
        n: Number of joints.
        objective: 'constrained' or 'stacked'.
        limits: Joint position and velocity limits.
        visibility: Visibility limit, or None.
        tasks: Secondary tasks.
        weighted: Fold the tasks into the cost (weighted mode) rather than keep them apart.
        damping: Relative damping of qdot [-].
        self_motion_damping: Relative damping of the self-motion, N qdot [-].
    """

    def __init__(
        self,
        F: FloatArray,
        m: int,
        n: int,
        objective: str,
        limits: JointLimits,
        visibility: VisibilityLimit | None,
        tasks: Sequence[SecondaryTask],
        weighted: bool,
        damping: float,
        self_motion_damping: float = 1e-3,
    ) -> None:
        self.m, self.n = m, n
        self.constrained = objective == "constrained"
        self.limits = limits
        self.visibility = visibility
        self.tasks = tuple(tasks)
        self.weighted = weighted
        self.damping = float(damping)
        self.self_motion_damping = float(self_motion_damping)
        self.keep_primary_hessian = bool(self.tasks) and not weighted
        self.needs_image_jacobian = visibility is not None or any(
            t.needs_image_jacobian for t in self.tasks
        )
        self._B, self._b0 = gradient_operator(F)
        self._Je = np.empty((4 * m, 7))
        self._P = np.empty((n, n))
        self._Pdiag = self._P.reshape(-1)[:: n + 1]
        self._q = np.empty(n)
        self.problem = QPProblem(self._P, self._q)

    def normal_matrix(self, J: FloatArray, e: FloatArray, s: FloatArray) -> FloatArray:
        """[J | e]^T W [J | e] (7, 7), W = P at s or I."""
        Je = self._Je
        Je[:, :6] = J
        Je[:, 6] = e
        if self.constrained:
            return constrained_normal_matrix(Je, s, self._B, self._b0)
        return stacked_normal_matrix(Je)

    def build(
        self,
        kin: KinematicState,
        J: FloatArray,
        e: FloatArray,
        s: FloatArray,
        gain: float | Callable[[float], float],
        qdot_prev: FloatArray | None = None,
    ) -> CycleQP:
        """The QP of this cycle.

        Args:
            kin: Kinematics updated at the current q.
            J: (4m, 6) image Jacobian w.r.t. the tool screw [px/m, px/rad].
            e: (4m,) feature error s - s* [px].
            s: (4m,) measured features [px].
            gain: Task gain g [1/s], or a function of the weighted error norm [px].
            qdot_prev: (n,) previous command [rad/s] (acceleration limit), or None.
        """
        M = self.normal_matrix(J, e, s)
        g = gain(float(np.sqrt(max(M[6, 6], 0.0)))) if callable(gain) else gain
        Jt = kin.tool_jacobian
        n = self.n
        JJ = Jt @ Jt.T
        # sigma = tr(Jt^T A Jt) / n = <A, Jt Jt^T> / n, without forming H_1.
        sigma = float(np.vdot(M[:6, :6], JJ)) / n
        if not sigma > 0.0:
            sigma = 1.0  # no feature moves with the joints: nothing to normalise
        inv = 1.0 / sigma
        A = M[:6, :6] * inv
        H1 = Jt.T @ A @ Jt if self.keep_primary_hessian else None
        if self.self_motion_damping > 0.0:
            # delta_N (I - Jt^T (Jt Jt^T + eps^2 I)^-1 Jt), folded into the 6x6 middle factor.
            JJ.flat[::7] += SELF_MOTION_EPS2
            A -= self.self_motion_damping * solve_spd(JJ, _I6, "self-motion damping")
        P, q = self._P, self._q
        np.matmul(Jt.T @ A, Jt, out=P)
        self._Pdiag += self.damping + self.self_motion_damping
        np.matmul(Jt.T, M[:6, 6], out=q)
        q *= g * inv

        Jq = J @ Jt if self.needs_image_jacobian else None
        rows: tuple[tuple[float, TaskRows], ...] = ()
        gram = None
        if self.tasks:
            ctx = TaskContext(kin, s, Jq, inv)
            rows = tuple((t.weight, t.rows(ctx)) for t in self.tasks)
            gram = task_gram(rows, n)
            if self.weighted:
                P += gram.H
                q -= gram.g
        q_lim = kin.coordinates(kin.q)  # per velocity index (a continuous joint's angle)
        bounds = self.limits.bounds(q_lim, qdot_prev)
        prob = self.problem
        prob.lb, prob.ub = bounds.lower, bounds.upper
        vis_relaxed = _NONE
        if self.visibility is not None and Jq is not None:  # Jq is formed with visibility
            vis = self.visibility.rows(Jq, s)
            prob.G, prob.h, vis_relaxed = vis.G, vis.h, vis.relaxed
        return CycleQP(prob, bounds, H1, sigma, rows, vis_relaxed, q_lim, gram)


_NONE = np.zeros(0, dtype=np.intp)
_I6 = np.eye(6)
