"""ProxSuite's dense ProxQP directly: one solver object, updated each cycle.

Not warm-started from the previous result: with proxsuite 0.8 that stops early and
loses about 1e-5 relative accuracy on the screw, and it crashes before a first solve.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..problem import QPProblem
from .base import QPBackend, QPSolution, SolveBudget, register

# eps_rel is relative to the data norms; with the unit-mean-stiffness cost it stopped early
# enough to leave 1e-6 relative screw errors (UR5), so only the absolute tolerance counts.
DEFAULT_SETTINGS: dict[str, Any] = {"eps_abs": 1e-10, "eps_rel": 0.0, "verbose": False}
#: Infeasibility-certificate tolerance of the retry after an infeasible report.
STRICT_INFEASIBILITY_EPS = 1e-12
#: Inner (semi-smooth Newton) iterations per outer ProxQP iteration.
PROXQP_MAX_ITER_IN = 10


@register
class ProxsuiteBackend(QPBackend):
    """Backend ``proxsuite``: ``proxsuite.proxqp.dense.QP`` kept between cycles."""

    name = "proxsuite"
    package = "proxsuite"
    default_max_iter = 100

    def __init__(
        self,
        solver: str | None = None,
        settings: Mapping[str, Any] | None = None,
        budget: SolveBudget | None = None,
    ) -> None:
        super().__init__(solver, settings, budget)
        self._px = self.load()
        self._settings = {**DEFAULT_SETTINGS, **self.settings}
        self.reset()

    def budget_settings(self) -> dict[str, Any]:
        # ProxQP has no time limit: cap the outer and the inner iterations (the inner loop,
        # 1500 by default, is where absurdly scaled data spent minutes).
        return {"max_iter": self.max_iter, "max_iter_in": PROXQP_MAX_ITER_IN}

    def reset(self) -> None:
        self._qp: Any = None
        self._structure: tuple[int, int, int, bool] | None = None

    def _args(self, problem: QPProblem) -> tuple[Any, ...]:
        n, k, p, boxed = problem.structure
        G, h = (problem.G, problem.h) if k else (None, None)
        lo = None if not k else self._lo
        A, b = (problem.A, problem.b) if p else (None, None)
        return (problem.P, problem.q, A, b, G, lo, h, problem.lb, problem.ub)

    def solve(self, problem: QPProblem) -> QPSolution:
        px = self._px.proxqp
        n, k, p, boxed = problem.structure
        if self._structure != problem.structure:
            self._lo = np.full(k, -1e20)
            self._qp = px.dense.QP(n, p, k, boxed)
            for key, val in self._settings.items():
                setattr(self._qp.settings, key, val)
            self._qp.init(*self._args(problem))
            self._structure = problem.structure
        else:
            self._qp.update(*self._args(problem), update_preconditioner=False)
        self._qp.solve()
        res = self._qp.results
        status = res.info.status
        if status == px.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE:
            retried = self._strict_retry(problem)
            if retried is not None:
                return retried
        if status != px.QPSolverOutput.PROXQP_SOLVED:
            self.reset()
            raise self._fail(str(status), status == px.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE)
        return QPSolution(np.array(res.x), "solved", int(res.info.iter))

    def _strict_retry(self, problem: QPProblem) -> QPSolution | None:
        """Solve again, from scratch, with a strict infeasibility test; None if it fails too.

        ProxQP's default certificate tolerance (``eps_primal_inf`` 1e-4, relative to its
        early iterates) fires on feasible problems whose feasible set is thin, e.g. a single
        point (x = 0 pinned by two-sided rows G x <= 0, -G x <= 0 and a large linear cost):
        daqp and osqp solve those. A problem that really is infeasible fails this solve too
        and keeps its infeasible report.
        """
        px = self._px.proxqp
        n, k, p, boxed = problem.structure
        qp = px.dense.QP(n, p, k, boxed)
        for key, val in {
            **self._settings,
            "eps_primal_inf": STRICT_INFEASIBILITY_EPS,
            "eps_dual_inf": STRICT_INFEASIBILITY_EPS,
        }.items():
            setattr(qp.settings, key, val)
        qp.init(*self._args(problem))
        qp.solve()
        if qp.results.info.status != px.QPSolverOutput.PROXQP_SOLVED:
            return None
        self.reset()  # the next cycle starts again from the default settings
        return QPSolution(np.array(qp.results.x), "solved", int(qp.results.info.iter))
