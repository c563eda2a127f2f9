"""DAQP directly: a dual active-set solver for small dense QPs, one workspace kept.

Each cycle updates the workspace (``daqp.Model.update``) and solves; the active set
of the last solve is the warm start.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..._types import FloatArray
from ...constants import INFINITY
from ...exceptions import InfeasibleProblemError, SolverError
from ..problem import QPProblem
from .base import QPBackend, QPSolution, SolveBudget, import_package, register

EXIT_FLAGS = {
    1: "optimal",
    2: "soft optimal",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "non-convex",
    -6: "overdetermined start",
}
DEFAULT_SETTINGS: dict[str, Any] = {"primal_tol": 1e-9}
#: The exit flags of a usable solution.
SOLVED_FLAGS = (1, 2)


def exit_message(flag: int) -> str:
    """What daqp's exit ``flag`` means ('optimal', 'infeasible', ...)."""
    return EXIT_FLAGS.get(flag, f"exit flag {flag}")


def failure_error(flag: int, spec: str = "daqp") -> SolverError:
    """The error of a failed solve with exit ``flag`` (flag -1, infeasible:
    :class:`InfeasibleProblemError`)."""
    kind = InfeasibleProblemError if flag == -1 else SolverError
    return kind(f"QP backend {spec!r} failed: {exit_message(flag)}")


class DaqpWorkspace:
    """One ``daqp.Model`` kept across solves: set up at the first solve (and after a failed
    one), updated in place otherwise, so the last active set warm-starts the next solve.

    The rows are ``blower <= [x; A x] <= bupper`` (the first n entries are simple bounds on
    x), ``sense`` daqp's row kinds (5: equality).

    Args:
        settings: daqp settings (over :data:`DEFAULT_SETTINGS`).
    """

    def __init__(self, settings: Mapping[str, Any] | None = None) -> None:
        self._daqp = import_package("daqp", "daqp")
        self.settings = {**DEFAULT_SETTINGS, **(settings or {})}
        self.model: Any = None
        self.flag = 0
        """daqp's exit flag of the last solve."""

    def reset(self) -> None:
        """Forget the workspace: the next solve sets it up again."""
        self.model = None

    def solve(
        self,
        H: FloatArray,
        f: FloatArray,
        A: FloatArray,
        bupper: FloatArray,
        blower: FloatArray,
        sense: NDArray[np.int32],
    ) -> tuple[Any, int, Any]:
        """(x, exit flag, info) of min 1/2 x^T H x + f^T x on the rows; a failed solve (flag
        not in :data:`SOLVED_FLAGS`) resets the workspace."""
        model = self.model
        if model is None:
            self.model = model = self._daqp.Model()
            model.setup(H, f, A, bupper, blower, sense)
            settings = model.settings
            settings.update(self.settings)
            model.settings = settings
        elif A.shape[0]:
            model.update(H=H, f=f, A=A, bupper=bupper, blower=blower)
        else:
            model.update(H=H, f=f, bupper=bupper, blower=blower)
        x, _, flag, info = model.solve()
        self.flag = flag
        if flag != 1 and flag != 2:  # SOLVED_FLAGS, spelt out on the hot path
            self.model = None
        return x, flag, info


@register
class DaqpBackend(QPBackend):
    """Backend ``daqp``: DAQP's own Python API, persistent workspace."""

    name = "daqp"
    package = "daqp"

    def __init__(
        self,
        solver: str | None = None,
        settings: Mapping[str, Any] | None = None,
        budget: SolveBudget | None = None,
    ) -> None:
        super().__init__(solver, settings, budget)
        self._workspace = DaqpWorkspace(self.settings)
        self.reset()

    def budget_settings(self) -> dict[str, Any]:
        return {"iter_limit": self.max_iter, "time_limit": float(self.budget.time_limit or 0.0)}

    def reset(self) -> None:
        self._workspace.reset()
        self._structure: tuple[int, int, int, bool] | None = None

    def _fill(self, problem: QPProblem) -> None:
        n, k, p, boxed = problem.structure
        nb = n if boxed else 0
        if boxed:
            self._lo[:n], self._hi[:n] = problem.lb, problem.ub
        if k:
            self._C[:k] = problem.G
            self._hi[nb : nb + k] = problem.h
        if p:
            self._C[k:] = problem.A
            self._lo[nb + k :] = self._hi[nb + k :] = problem.b

    def solve(self, problem: QPProblem) -> QPSolution:
        n, k, p, boxed = problem.structure
        if self._structure != problem.structure:
            nb = n if boxed else 0
            self._C = np.zeros((k + p, n))
            self._lo = np.full(nb + k + p, -INFINITY)
            self._hi = np.full(nb + k + p, INFINITY)
            self._sense = np.zeros(nb + k + p, dtype=np.int32)
            self._sense[nb + k :] = 5  # equality rows
            self._workspace.reset()
            self._structure = problem.structure
        self._fill(problem)
        x, flag, info = self._workspace.solve(
            problem.P, problem.q, self._C, self._hi, self._lo, self._sense
        )
        if flag not in SOLVED_FLAGS:
            self.reset()
            raise failure_error(flag, self.spec)
        return QPSolution(np.array(x), EXIT_FLAGS[flag], int(info.get("iterations", 0)))
