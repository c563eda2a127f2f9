"""CasADi's conic interface: one ``casadi.conic`` function per problem structure.

Plugin osqp by default; qpoases (and the other conic plugins of the installed CasADi
build) on request. Warm-started from the previous primal and dual solution.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ...constants import INFINITY
from ...exceptions import BackendNotInstalledError, SolverError
from ..problem import QPProblem
from .base import QPBackend, QPSolution, SolveBudget, looks_infeasible, register
from .proxsuite_backend import PROXQP_MAX_ITER_IN

#: Conic plugins worth offering for a small dense QP, in order of preference.
PLUGINS = ("osqp", "qpoases", "proxqp", "daqp", "qrqp", "highs", "hpipm")

DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "osqp": {
        "osqp": {
            "verbose": False,
            "eps_abs": 1e-10,
            "eps_rel": 1e-10,
            "max_iter": 20000,
            "polishing": False,
        },
        "warm_start_primal": True,
        "warm_start_dual": True,
    },
    "qpoases": {"printLevel": "none", "sparse": False, "schur": False},
    "proxqp": {"proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0}},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "hpipm": {"hpipm": {"tol_stat": 1e-10, "tol_eq": 1e-10, "tol_ineq": 1e-10, "tol_comp": 1e-10}},
}


def _merge(*dicts: Mapping[str, Any]) -> dict[str, Any]:
    """Merge option dicts, one level deep for nested solver options (``{"osqp": {...}}``)."""
    out: dict[str, Any] = {}
    for d in dicts:
        for k, v in d.items():
            if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
                out[k] = {**out[k], **v}
            else:
                out[k] = dict(v) if isinstance(v, Mapping) else v
    return out


@register
class CasadiBackend(QPBackend):
    """Backend ``casadi[:PLUGIN]`` (default plugin osqp)."""

    name = "casadi"
    package = "casadi"
    default_solver = "osqp"

    def __init__(
        self,
        solver: str | None = None,
        settings: Mapping[str, Any] | None = None,
        budget: SolveBudget | None = None,
    ) -> None:
        super().__init__(solver, settings, budget)
        self._ca = self.load()
        if not self._has(self.solver):
            have = [p for p in PLUGINS if self._has(p)]
            raise BackendNotInstalledError(
                f"CasADi conic plugin {self.solver!r} is not available in this CasADi build "
                f"(available: {', '.join(have)}); pip install casadi ships osqp and qpoases"
            )
        self._opts = _merge(
            DEFAULT_OPTIONS.get(self.solver or "", {}), {"error_on_fail": False}, self.settings
        )
        self.reset()

    def budget_settings(self) -> dict[str, Any]:
        t, it = float(self.budget.time_limit or 0.0), self.max_iter
        if self.solver == "osqp":  # CasADi's OSQP has no time limit: cap the iterations
            return {"osqp": {"max_iter": 20000 if self.budget.max_iter is None else it}}
        if self.solver == "qpoases":  # working-set recalculations and CPU seconds
            return {"nWSR": it, **({"CPUtime": t} if t else {})}
        if self.solver == "proxqp":
            return {"proxqp": {"max_iter": it, "max_iter_in": PROXQP_MAX_ITER_IN}}
        if self.solver == "daqp":
            return {"daqp": {"iter_limit": it, **({"time_limit": t} if t else {})}}
        return {}

    def _has(self, plugin: str | None) -> bool:
        try:
            return bool(self._ca.has_conic(str(plugin)))
        except RuntimeError:
            return False

    @classmethod
    def _variants(cls, ca: Any) -> list[str]:
        return [f"{cls.name}:{p}" for p in ("osqp", "qpoases") if ca.has_conic(p)]

    def reset(self) -> None:
        self._fn: Any = None
        self._structure: tuple[int, int, int, bool] | None = None
        self._warm: dict[str, Any] = {}

    def _setup(self, problem: QPProblem) -> None:
        ca = self._ca
        n, k, p, boxed = problem.structure
        rows = k + p
        sp = {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(rows, n)}
        try:
            self._fn = ca.conic("servo_qp", self.solver, sp, self._opts)
        except RuntimeError as e:
            raise SolverError(f"QP backend {self.spec!r}: CasADi setup failed: {e}") from e
        self._C = np.zeros((rows, n))
        self._lc = np.full(rows, -INFINITY)
        self._uc = np.full(rows, INFINITY)
        self._lx = np.full(n, -INFINITY)
        self._ux = np.full(n, INFINITY)
        self._structure = problem.structure
        self._warm = {}

    def solve(self, problem: QPProblem) -> QPSolution:
        if self._structure != problem.structure:
            self._setup(problem)
        n, k, p, boxed = problem.structure
        if k:
            self._C[:k] = problem.G
            self._uc[:k] = problem.h
        if p:
            self._C[k:] = problem.A
            self._lc[k:] = self._uc[k:] = problem.b
        if boxed:
            self._lx[:], self._ux[:] = problem.lb, problem.ub
        try:
            r = self._fn(
                h=problem.P,
                g=problem.q,
                a=self._C,
                lba=self._lc,
                uba=self._uc,
                lbx=self._lx,
                ubx=self._ux,
                **self._warm,
            )
        except RuntimeError as e:
            self._warm = {}
            raise SolverError(f"QP backend {self.spec!r} raised: {e}") from e
        stats = self._fn.stats()
        if not stats.get("success", False):
            self._warm = {}
            status = stats.get("return_status", "unknown")
            raise self._fail(str(status), looks_infeasible(status))
        x = np.asarray(r["x"], dtype=float).reshape(-1)
        self._warm = {"x0": r["x"], "lam_x0": r["lam_x"], "lam_a0": r["lam_a"]}
        return QPSolution(
            x, str(stats.get("return_status", "solved")), int(stats.get("iter_count", 0) or 0)
        )
