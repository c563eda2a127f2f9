"""OSQP directly, with a persistent solver: set up once, then updated and warm-started.

The sparsity patterns are dense and fixed at setup, so each cycle only copies values
into the CSC data arrays through precomputed index arrays (no dense-to-sparse
conversion). Polishing is off: OSQP 1.1 prints an unguarded message whenever polishing
finds no active set (osqp/osqp#785); tight tolerances and warm starts give the accuracy.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ...constants import INFINITY
from ..problem import QPProblem
from .base import QPBackend, QPSolution, SolveBudget, looks_infeasible, register

DEFAULT_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-10,
    "max_iter": 20000,
    "polishing": False,
    "verbose": False,
    "warm_starting": True,
}


@register
class OsqpBackend(QPBackend):
    """Backend ``osqp``: OSQP's own Python API, persistent solver."""

    name = "osqp"
    package = "osqp"

    default_max_iter = 20000  # first-order: many cheap iterations; the time limit binds first

    def __init__(
        self,
        solver: str | None = None,
        settings: Mapping[str, Any] | None = None,
        budget: SolveBudget | None = None,
    ) -> None:
        super().__init__(solver, settings, budget)
        self._osqp = self.load()
        self._kwargs = {**DEFAULT_SETTINGS, **self.settings}
        self.reset()

    def budget_settings(self) -> dict[str, Any]:
        t = self.budget.time_limit
        return {"max_iter": self.max_iter, **({"time_limit": float(t)} if t else {})}

    def reset(self) -> None:
        self._solver: Any = None
        self._structure: tuple[int, int, int, bool] | None = None

    def _fill(self, problem: QPProblem) -> None:
        """Copy the problem's values into the persistent arrays (no allocation)."""
        n, k, p, boxed = problem.structure
        nb = n if boxed else 0
        C, lo, u = self._C, self._l, self._u
        if k:
            C[nb : nb + k] = problem.G
            u[nb : nb + k] = problem.h
        if p:
            C[nb + k :] = problem.A
            lo[nb + k :] = problem.b
            u[nb + k :] = problem.b
        if boxed:
            lo[:n] = problem.lb
            u[:n] = problem.ub

    def _setup(self, problem: QPProblem) -> None:
        import scipy.sparse as sp

        n, k, p, boxed = problem.structure
        nb = n if boxed else 0
        rows = nb + k + p
        pattern = sp.csc_matrix(np.triu(np.ones((n, n))))
        self._Pi = pattern.indices.copy()
        self._Pj = np.repeat(np.arange(n), np.diff(pattern.indptr))
        # [I; G; A] stored column-major: its memory is the CSC data of a dense pattern.
        self._C = np.zeros((rows, n), order="F")
        self._C[:nb] = np.eye(n)[:nb]
        self._Cdata = self._C.reshape(-1, order="F")  # a view
        self._l = np.full(rows, -INFINITY)
        self._u = np.full(rows, INFINITY)
        self._fill(problem)
        A = sp.csc_matrix(np.ones((rows, n)))  # explicit entries everywhere
        A.data[:] = self._Cdata
        Pm = sp.csc_matrix((problem.P[self._Pi, self._Pj], pattern.indices, pattern.indptr), (n, n))
        self._solver = self._osqp.OSQP()
        self._solver.setup(Pm, problem.q, A, self._l, self._u, **self._kwargs)
        self._structure = problem.structure
        self._general = k + p > 0

    def solve(self, problem: QPProblem) -> QPSolution:
        if self._structure != problem.structure:
            self._setup(problem)
        else:
            self._fill(problem)
            P = problem.P[self._Pi, self._Pj]
            if self._general:
                self._solver.update(q=problem.q, l=self._l, u=self._u, Px=P, Ax=self._Cdata)
            else:
                self._solver.update(q=problem.q, l=self._l, u=self._u, Px=P)
        res = self._solver.solve(raise_error=False)
        status = res.info.status
        if res.info.status_val != self._osqp.SolverStatus.OSQP_SOLVED:
            self.reset()  # do not warm-start from a failed iterate
            raise self._fail(status, looks_infeasible(status))
        return QPSolution(np.array(res.x), status, int(res.info.iter))
