"""QP backends, one module each, discovered at import.

A backend module defines a :class:`QPBackend` subclass decorated with :func:`register`
and imports its solver package only when built, so a missing package fails with a
:class:`BackendNotInstalledError` saying what to install, not at import.

Specs: ``qpsolvers[:SOLVER]``, ``osqp``, ``casadi[:PLUGIN]``, ``daqp``, ``proxsuite``.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Mapping
from typing import Any

from ...constants import INFINITY
from ...exceptions import UnknownNameError
from .base import QPBackend, QPSolution, SolveBudget, register, registry

for _mod in pkgutil.iter_modules(__path__):
    if _mod.name != "base":
        importlib.import_module(f"{__name__}.{_mod.name}")


def backend_names() -> tuple[str, ...]:
    """Names of the registered backends (without sub-solver)."""
    return tuple(sorted(registry()))


def available_backends() -> list[str]:
    """Full specs of every backend (and sub-solver) whose packages are installed."""
    out: list[str] = []
    for name in backend_names():
        out.extend(registry()[name].variants())
    return out


def make_backend(
    spec: str, settings: Mapping[str, Any] | None = None, budget: SolveBudget | None = None
) -> QPBackend:
    """A backend from its spec, e.g. ``'osqp'``, ``'qpsolvers:daqp'``, ``'casadi:qpoases'``.

    Raises:
        UnknownNameError: unknown backend or sub-solver (the message lists valid choices).
        BackendNotInstalledError: the backend's package is missing (the message says what
            to pip install).
    """
    name, _, sub = str(spec).strip().partition(":")
    cls = registry().get(name.lower())
    if cls is None:
        raise UnknownNameError(
            f"unknown QP backend {spec!r}; valid choices: {', '.join(backend_names())} "
            "(qpsolvers and casadi take :SOLVER / :PLUGIN)"
        )
    if sub and cls.default_solver is None:
        raise UnknownNameError(f"QP backend {name!r} takes no sub-solver, got {spec!r}")
    return cls(sub or None, settings, budget)


__all__ = [
    "INFINITY",
    "QPBackend",
    "QPSolution",
    "SolveBudget",
    "available_backends",
    "backend_names",
    "make_backend",
    "register",
]
