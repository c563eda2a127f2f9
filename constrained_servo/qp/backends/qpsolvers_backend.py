"""qpsolvers: any installed solver through one call (converts the problem every call)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from ...exceptions import BackendNotInstalledError, SolverError, UnknownNameError
from ..problem import QPProblem
from .base import QPBackend, QPSolution, SolveBudget, looks_infeasible, register

#: Accurate defaults per solver (the control law needs about 1e-9 on the screw).
DEFAULT_SETTINGS: dict[str, dict[str, Any]] = {
    "osqp": {
        "eps_abs": 1e-13,
        "eps_rel": 1e-10,
        "max_iter": 20000,
        "polishing": False,
        "verbose": False,
    },
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
}


def _known_solvers(qpsolvers: Any) -> list[str]:
    suffix = "_solve_problem"
    return sorted(n[: -len(suffix)] for n in dir(qpsolvers.solvers) if n.endswith(suffix))


def _empty_to_none(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None or a.shape[0] == 0 else a


@register
class QpsolversBackend(QPBackend):
    """Backend ``qpsolvers[:SOLVER]`` (default solver osqp)."""

    name = "qpsolvers"
    package = "qpsolvers"
    default_solver = "osqp"

    def __init__(
        self,
        solver: str | None = None,
        settings: Mapping[str, Any] | None = None,
        budget: SolveBudget | None = None,
    ) -> None:
        self._qps = self.load()
        super().__init__(solver, settings, budget)
        known = _known_solvers(self._qps)
        if self.solver not in known:
            raise UnknownNameError(
                f"unknown qpsolvers solver {self.solver!r}; valid choices: {', '.join(known)} "
                f"(installed: {', '.join(self._qps.available_solvers)})"
            )
        if self.solver not in self._qps.available_solvers:
            raise BackendNotInstalledError(
                f"qpsolvers solver {self.solver!r} is not installed: pip install "
                f"'qpsolvers[{self.solver}]' (installed: {', '.join(self._qps.available_solvers)})"
            )
        self._kwargs = {**DEFAULT_SETTINGS.get(self.solver, {}), **self.settings}

    def budget_settings(self) -> dict[str, Any]:
        t, it = float(self.budget.time_limit or 0.0), self.max_iter
        per_solver: dict[str, dict[str, Any]] = {
            "osqp": {
                "max_iter": 20000 if self.budget.max_iter is None else it,
                **({"time_limit": t} if t else {}),
            },
            "proxqp": {"max_iter": it},  # its one-call API takes no inner cap
            "daqp": {"iter_limit": it, **({"time_limit": t} if t else {})},
            "clarabel": {"max_iter": it, **({"time_limit": t} if t else {})},
            "piqp": {"max_iter": it},
        }
        return per_solver.get(str(self.solver), {})

    @classmethod
    def _variants(cls, qps: Any) -> list[str]:
        return [f"{cls.name}:{s}" for s in qps.available_solvers]

    def solve(self, problem: QPProblem) -> QPSolution:
        qps = self._qps
        prob = qps.Problem(
            problem.P,
            problem.q,
            _empty_to_none(problem.G),
            _empty_to_none(problem.h),
            _empty_to_none(problem.A),
            _empty_to_none(problem.b),
            problem.lb,
            problem.ub,
        )
        try:
            with warnings.catch_warnings():  # its per-call dense-to-sparse conversion notes
                warnings.filterwarnings("ignore", message="Converted matrix")
                warnings.filterwarnings("ignore", message="The default value of raise_error")
                warnings.filterwarnings("ignore", message="OSQP exited with status")
                sol = qps.solve_problem(prob, solver=self.solver, **self._kwargs)
        except Exception as e:  # the solvers raise anything from ValueError to their own types
            raise SolverError(f"QP backend {self.spec!r} raised: {e}") from e
        if not sol.found or sol.x is None:
            raise self._fail(f"no solution found ({sol.extras})", looks_infeasible(sol.extras))
        return QPSolution(np.asarray(sol.x, dtype=float), "solved", 0)
