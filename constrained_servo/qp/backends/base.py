"""The interface every QP backend implements, and the registry the backends join."""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar, NamedTuple

from ..._types import FloatArray
from ...exceptions import BackendNotInstalledError, InfeasibleProblemError, SolverError
from ..problem import QPProblem


class SolveBudget(NamedTuple):
    """How long one solve may take: every backend maps it onto its own settings."""

    time_limit: float | None = None
    """Wall-clock limit of one solve [s] (solvers check it between iterations); None: none."""
    max_iter: int | None = None
    """Iteration cap; None: the backend's own finite default
    (:attr:`QPBackend.default_max_iter`)."""


class QPSolution(NamedTuple):
    """What a backend returns."""

    x: FloatArray
    """(n,) the minimiser."""
    status: str
    """The solver's status word."""
    iterations: int
    """Solver iterations (0 when the solver does not say)."""


class QPBackend(ABC):
    """A QP solver behind one interface: :meth:`solve` one :class:`QPProblem` at a time.

    Persistent backends keep their solver object between calls (set up once per problem
    structure, then updated and warm-started); a new structure triggers a new setup.

    Args:
        solver: Sub-solver or plugin name (``qpsolvers:SOLVER``, ``casadi:PLUGIN``).
        settings: Solver settings passed through, on top of accurate defaults and the budget
            (so a setting given here overrides the budget's iteration or time limit).
        budget: Time limit and iteration cap of one solve; None: the backend's finite
            default iteration cap and no time limit.
    """

    name: ClassVar[str]
    package: ClassVar[str | None] = None
    """The Python package the backend needs, imported when it is used (None: none)."""
    default_solver: ClassVar[str | None] = None
    default_max_iter: ClassVar[int] = 1000
    """Iteration cap when the budget gives none (always finite: no solve may run unbounded)."""

    def __init__(
        self,
        solver: str | None = None,
        settings: Mapping[str, Any] | None = None,
        budget: SolveBudget | None = None,
    ) -> None:
        self.solver = solver or self.default_solver
        self.budget = budget or SolveBudget()
        self.settings = {**self.budget_settings(), **dict(settings or {})}

    @property
    def max_iter(self) -> int:
        """The iteration cap in force."""
        return int(self.budget.max_iter or self.default_max_iter)

    def budget_settings(self) -> dict[str, Any]:
        """The budget as this backend's settings (overridden per backend)."""
        return {}

    @property
    def spec(self) -> str:
        """The backend's full name, e.g. ``casadi:qpoases``."""
        return self.name if self.solver is None else f"{self.name}:{self.solver}"

    @abstractmethod
    def solve(self, problem: QPProblem) -> QPSolution:
        """Solve ``problem``.

        Raises:
            InfeasibleProblemError: the solver proved the problem infeasible.
            SolverError: any other failure (iteration limit, numerical trouble).
        """

    def reset(self) -> None:  # noqa: B027 -- optional hook: stateless backends keep this no-op
        """Forget persistent state (warm start, factorisations)."""

    @classmethod
    def load(cls) -> Any:
        """The backend's package (None if it needs none).

        Raises:
            BackendNotInstalledError: the package is missing (the message says what to
                pip install).
        """
        return None if cls.package is None else import_package(cls.name, cls.package)

    @classmethod
    def variants(cls) -> list[str]:
        """Full specs of this backend usable here (empty if its package is missing)."""
        try:
            package = cls.load()
        except BackendNotInstalledError:
            return []
        return cls._variants(package)

    @classmethod
    def _variants(cls, package: Any) -> list[str]:
        """The specs usable with the loaded package (backends with sub-solvers list them)."""
        return [cls.name]

    def _fail(self, status: str, infeasible: bool) -> SolverError:
        kind = InfeasibleProblemError if infeasible else SolverError
        return kind(f"QP backend {self.spec!r} failed: {status}")


_REGISTRY: dict[str, type[QPBackend]] = {}


def register(cls: type[QPBackend]) -> type[QPBackend]:
    """Class decorator: make a backend available under ``cls.name``."""
    _REGISTRY[cls.name] = cls
    return cls


def registry() -> Mapping[str, type[QPBackend]]:
    """Registered backends by name."""
    return _REGISTRY


def import_package(backend: str, module: str) -> Any:
    """Import the package ``module`` that QP backend ``backend`` needs.

    Raises:
        BackendNotInstalledError: it is missing; the message says what to pip install.
    """
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise BackendNotInstalledError(
            f"QP backend {backend!r} needs the {module} package: pip install {module}"
        ) from e


def looks_infeasible(status: object) -> bool:
    """Whether a solver's status text says 'infeasible'."""
    return "infeasib" in str(status).lower()
