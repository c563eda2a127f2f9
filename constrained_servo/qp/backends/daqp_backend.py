"""DAQP directly: a dual active-set solver for small dense QPs, one workspace kept.

Each cycle updates the workspace (``daqp.Model.update``) and solves; the active set
of the last solve is the warm start.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ...constants import INFINITY
from ...exceptions import BackendNotInstalledError
from ..problem import QPProblem
from .base import QPBackend, QPSolution, SolveBudget, register

EXIT_FLAGS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -2: "cycling",
              -3: "unbounded", -4: "iteration limit", -5: "non-convex", -6: "overdetermined start"}
DEFAULT_SETTINGS: dict[str, Any] = {"primal_tol": 1e-9}


def _daqp() -> Any:
    try:
        import daqp
    except ImportError as e:
        raise BackendNotInstalledError(
            "QP backend 'daqp' needs the daqp package: pip install daqp"
        ) from e
    return daqp


@register
class DaqpBackend(QPBackend):
    """Backend ``daqp``: DAQP's own Python API, persistent workspace."""

    name = "daqp"

    def __init__(self, solver: str | None = None, settings: Mapping[str, Any] | None = None,
                 budget: SolveBudget | None = None) -> None:
        super().__init__(solver, settings, budget)
        self._daqp = _daqp()
        self._settings = {**DEFAULT_SETTINGS, **self.settings}
        self.reset()

    @classmethod
    def variants(cls) -> list[str]:
        try:
            _daqp()
        except BackendNotInstalledError:
            return []
        return [cls.name]

    def budget_settings(self) -> dict[str, Any]:
        return {"iter_limit": self.max_iter, "time_limit": float(self.budget.time_limit or 0.0)}

    def reset(self) -> None:
        self._model: Any = None
        self._structure: tuple[int, int, int, bool] | None = None

    def _fill(self, problem: QPProblem) -> None:
        n, k, p, boxed = problem.structure
        nb = n if boxed else 0
        if boxed:
            self._lo[:n], self._hi[:n] = problem.lb, problem.ub
        if k:
            self._C[:k] = problem.G
            self._hi[nb:nb + k] = problem.h
        if p:
            self._C[k:] = problem.A
            self._lo[nb + k:] = self._hi[nb + k:] = problem.b

    def solve(self, problem: QPProblem) -> QPSolution:
        n, k, p, boxed = problem.structure
        if self._structure != problem.structure:
            nb = n if boxed else 0
            self._C = np.zeros((k + p, n))
            self._lo = np.full(nb + k + p, -INFINITY)
            self._hi = np.full(nb + k + p, INFINITY)
            self._sense = np.zeros(nb + k + p, dtype=np.int32)
            self._sense[nb + k:] = 5  # equality rows
            self._fill(problem)
            self._model = self._daqp.Model()
            self._model.setup(problem.P, problem.q, self._C, self._hi, self._lo, self._sense)
            settings = self._model.settings
            settings.update(self._settings)
            self._model.settings = settings
            self._structure = problem.structure
        else:
            self._fill(problem)
            if k + p:
                self._model.update(H=problem.P, f=problem.q, A=self._C, bupper=self._hi,
                                   blower=self._lo)
            else:
                self._model.update(H=problem.P, f=problem.q, bupper=self._hi, blower=self._lo)
        x, _, flag, info = self._model.solve()
        if flag not in (1, 2):
            self.reset()
            raise self._fail(EXIT_FLAGS.get(flag, f"exit flag {flag}"), flag == -1)
        return QPSolution(np.array(x), EXIT_FLAGS[flag], int(info.get("iterations", 0)))
