r"""Closed-form servo laws: the readable reference implementations.

All three are least-squares solutions of :math:`W (J T + g e) \approx 0`:

- monocular (eq. 2): :math:`T = -g J_c^+ e_c`;
- stacked stereo (eq. 4): :math:`T = -g J^+ e`;
- constrained (eq. 9): :math:`T = -g (J^\top P J)^{-1} J^\top P e`.

Each law is one module (:mod:`.monocular`, :mod:`.stereo`, :mod:`.constrained`) holding
its reference function (re-exported here), its fused, allocation-light normal equations
and its CasADi graph; tests compare the reference and the fused forms. :class:`Law` names
the laws; a law registered in :mod:`.registry` under a new name is a :class:`Law` too.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from .._checks import positive
from ..exceptions import InvalidInputError, UnknownNameError
from .constrained import constrained_screw
from .monocular import monocular_screw
from .stereo import stacked_screw

__all__ = [
    "CLOSED_FORM_LAWS",
    "AdaptiveGain",
    "Law",
    "constrained_screw",
    "monocular_screw",
    "stacked_screw",
]


class Law(str, Enum):
    """Names of the control laws: the built-in ones as members, and any closed-form law
    registered later (:func:`~.registry.register`), which ``Law(name)`` and
    :meth:`parse` return as a member of its own (as :class:`enum.Flag` makes its
    combinations), so a registered law goes wherever a built-in one does."""

    LEFT = "left"
    RIGHT = "right"
    STEREO = "stereo"
    CONSTRAINED = "constrained"
    QP = "qp"

    @classmethod
    def parse(cls, name: str | Law) -> Law:
        """Law from its name; the error lists the valid names."""
        try:
            return cls(name)
        except ValueError as e:
            from .registry import LAWS

            builtin = [x.value for x in cls]
            names = builtin + [n for n in LAWS if n not in builtin]
            choices = ", ".join(names)
            raise UnknownNameError(f"unknown law {name!r}; valid choices: {choices}") from e

    @classmethod
    def _missing_(cls, value: object) -> Law | None:
        """A registered law with no member of its own: a member made (once) for it."""
        from .registry import LAWS

        if not isinstance(value, str) or value not in LAWS:
            return None
        member = str.__new__(cls, value)
        member._name_ = value.upper().replace("-", "_")
        member._value_ = value
        return cls._value2member_map_.setdefault(value, member)  # type: ignore[return-value]


CLOSED_FORM_LAWS = (Law.LEFT, Law.RIGHT, Law.STEREO, Law.CONSTRAINED)


class AdaptiveGain:
    r"""A gain that grows as the error shrinks (speeds up the end of convergence).

    .. math::
        g(x) = (g_0 - g_\infty)\, e^{-g'_0 x / (g_0 - g_\infty)} + g_\infty

    with x the error norm [px]: :math:`g(0) = g_0`, :math:`g(\infty) = g_\infty`
    and slope :math:`-g'_0` at zero (the scheme ViSP calls an adaptive gain).

    Args:
        at_zero: g_0, gain at zero error [1/s].
        at_infinity: g_inf, gain for large errors [1/s].
        slope_at_zero: g'_0, decrease rate at zero [1/(s px)].
    """

    def __init__(self, at_zero: float, at_infinity: float, slope_at_zero: float) -> None:
        self.at_zero = positive(at_zero, "AdaptiveGain at_zero [1/s]")
        self.at_infinity = positive(at_infinity, "AdaptiveGain at_infinity [1/s]")
        self.slope_at_zero = positive(slope_at_zero, "AdaptiveGain slope_at_zero [1/(s px)]")
        if self.at_zero < self.at_infinity:
            raise InvalidInputError(
                f"AdaptiveGain needs at_zero >= at_infinity, got at_zero={at_zero}, "
                f"at_infinity={at_infinity}"
            )

    def __call__(self, error_norm: float) -> float:
        """Gain [1/s] for an error of norm ``error_norm`` [px]."""
        span = self.at_zero - self.at_infinity
        if span <= 0.0:
            return self.at_infinity
        return span * float(np.exp(-self.slope_at_zero * error_norm / span)) + self.at_infinity

    def __repr__(self) -> str:
        return (
            f"AdaptiveGain(at_zero={self.at_zero}, at_infinity={self.at_infinity}, "
            f"slope_at_zero={self.slope_at_zero})"
        )
