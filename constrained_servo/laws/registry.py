"""The closed-form laws by name: :func:`register` one, :func:`get_law` it back.

The built-in laws (``left``, ``right``: :mod:`.monocular`; ``stereo``: :mod:`.stereo`;
``constrained``: :mod:`.constrained`) register themselves when :mod:`constrained_servo.laws`
is imported. A new law is one module with a :class:`~.base.ClosedFormLaw` subclass and a
``register(MyLaw())`` line (see ``docs/laws.md``); from then on ``Law.parse("my-law")``,
``StereoServoController(law="my-law")``, the compiled step and the pink task take it.

This module imports no law: what a compiled step's cache key hashes is the law's own
module, not every registered one.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import TypeVar

from ..exceptions import InvalidInputError, UnknownNameError
from .base import ClosedFormLaw, IntArray

#: Names no closed-form law may take (the QP law is not one).
RESERVED = ("qp",)

_LAWS: dict[str, ClosedFormLaw] = {}
LAWS: Mapping[str, ClosedFormLaw] = MappingProxyType(_LAWS)
"""The registered closed-form laws by name (read-only; :func:`register` adds one)."""

L = TypeVar("L", bound=ClosedFormLaw)


def register(law: L, replace: bool = False) -> L:
    """Register ``law`` under ``law.name`` and return it.

    Raises:
        InvalidInputError: if ``law`` is not a :class:`ClosedFormLaw`, its name is not a
            non-empty string or is reserved, or the name is taken (and not ``replace``).
    """
    if not isinstance(law, ClosedFormLaw):
        raise InvalidInputError(f"a law must be a ClosedFormLaw, got {type(law).__name__}")
    name = law.name
    if not isinstance(name, str) or not name or name != name.strip():
        raise InvalidInputError(f"a law's name must be a non-empty string, got {name!r}")
    if name in RESERVED:
        raise InvalidInputError(f"law name {name!r} is reserved; choose another name")
    if name in _LAWS and _LAWS[name] is not law and not replace:
        raise InvalidInputError(
            f"law {name!r} is already registered ({_LAWS[name]!r}); pass replace=True"
        )
    _LAWS[name] = law
    return law


def unregister(name: str) -> None:
    """Remove the law registered as ``name`` (a no-op if none is)."""
    _LAWS.pop(name, None)


def _find(law: object) -> ClosedFormLaw | None:
    if isinstance(law, ClosedFormLaw):
        return law
    name = getattr(law, "value", law)
    return _LAWS.get(name) if isinstance(name, str) else None


def get_law(law: object, default: str | None = None) -> ClosedFormLaw:
    """The closed-form law for a name, a :class:`~.reference.Law` or a law object.

    Args:
        law: The law.
        default: The name of the law to return when ``law`` has no closed form (the QP
            law), or None to raise then.

    Raises:
        UnknownNameError: if no closed-form law has that name (the QP law has none) and no
            default is given.
    """
    found = _find(law)
    if found is None and default is not None:
        found = _find(default)
    if found is None:
        name = getattr(law, "value", law)
        raise UnknownNameError(
            f"no closed-form law named {name!r}; valid choices: {', '.join(_LAWS)}"
        )
    return found


def camera_of(law: object) -> str | None:
    """The camera a law reads alone ('left' or 'right'), None for one reading both (the QP
    law's objective is a stereo one)."""
    found = _find(law)
    return None if found is None else found.camera


def rows_of(law: object, m: int) -> IntArray | None:
    """Indices of the features a law reads in the 4m vector (None: all, as the QP law's)."""
    found = _find(law)
    return None if found is None else found.rows(m)
