r"""Closed-form servo laws: the readable reference implementations.

All three are least-squares solutions of :math:`W (J T + g e) \approx 0`:

- monocular (eq. 2): :math:`T = -g J_c^+ e_c`;
- stacked stereo (eq. 4): :math:`T = -g J^+ e`;
- constrained (eq. 9): :math:`T = -g (J^\top P J)^{-1} J^\top P e`.

The controller uses a fused, allocation-light version of the same algebra
(:mod:`constrained_servo.laws.fused`); tests compare both.
"""

from __future__ import annotations

from enum import Enum

import numpy as np
from numpy.typing import ArrayLike

from .._checks import as_array, positive
from .._types import FloatArray
from ..exceptions import InvalidInputError, SingularTaskError, UnknownNameError


class Law(str, Enum):
    """Names of the control laws."""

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
            choices = ", ".join(x.value for x in cls)
            raise UnknownNameError(f"unknown law {name!r}; valid choices: {choices}") from e


CLOSED_FORM_LAWS = (Law.LEFT, Law.RIGHT, Law.STEREO, Law.CONSTRAINED)


def _check(J: ArrayLike, error: ArrayLike, gain: float) -> tuple[FloatArray, FloatArray, float]:
    J = as_array(J, "J", (None, 6))
    e = as_array(error, "error", (J.shape[0],))
    return J, e, positive(gain, "gain [1/s]")


def stacked_screw(J: ArrayLike, error: ArrayLike, gain: float) -> FloatArray:
    r"""Stacked stereo law (eq. 4), :math:`T = -g J^+ e`.

    Args:
        J: (k, 6) image Jacobian [px/m, px/rad].
        error: (k,) feature error s - s* [px].
        gain: g [1/s].

    Returns:
        The screw (v [m/s], w [rad/s]), world-aligned at the tool origin.
    """
    J, e, g = _check(J, error, gain)
    screw: FloatArray = -g * (np.linalg.pinv(J) @ e)
    return screw


def monocular_screw(J_c: ArrayLike, error_c: ArrayLike, gain: float) -> FloatArray:
    """Monocular law (eq. 2): the stacked law on one camera's 2m rows."""
    return stacked_screw(J_c, error_c, gain)


def constrained_screw(J: ArrayLike, P: ArrayLike, error: ArrayLike, gain: float) -> FloatArray:
    r"""Epipolar-constrained law (eq. 9), :math:`T = -g (J^\top P J)^{-1} J^\top P e`.

    Raises:
        SingularTaskError: if :math:`J^\top P J` is singular (an under-constrained
            task: too few points); use the QP law with secondary tasks then.
    """
    J, e, g = _check(J, error, gain)
    P = as_array(P, "P", (J.shape[0], J.shape[0]))
    A = J.T @ P @ J
    if np.linalg.matrix_rank(A, tol=1e-10 * max(1.0, np.abs(A).max())) < 6:
        raise SingularTaskError(
            "J^T P J is singular: the task constrains fewer than 6 DOF (too few points?); "
            "use law 'qp' with secondary tasks for under-constrained tasks"
        )
    return np.asarray(-g * np.linalg.solve(A, J.T @ (P @ e)), dtype=np.float64)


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
