r"""The stacked stereo law (eq. 4): :math:`T = -g J^+ e` on all 4m features (W = I)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .base import ClosedFormLaw, FloatArray, check_screw_inputs, stacked_normal_matrix
from .registry import register

__all__ = ["STEREO", "StereoLaw", "stacked_normal_matrix", "stacked_screw"]


def stacked_screw(J: ArrayLike, error: ArrayLike, gain: float) -> FloatArray:
    r"""Stacked stereo law (eq. 4), :math:`T = -g J^+ e`.

    Args:
        J: (k, 6) image Jacobian [px/m, px/rad].
        error: (k,) feature error s - s* [px].
        gain: g [1/s].

    Returns:
        The screw (v [m/s], w [rad/s]), world-aligned at the tool origin.
    """
    J, e, g = check_screw_inputs(J, error, gain)
    screw: FloatArray = -g * (np.linalg.pinv(J) @ e)
    return screw


class StereoLaw(ClosedFormLaw):
    """Eq. 4: both cameras' features, unweighted (every default of :class:`ClosedFormLaw`)."""

    name = "stereo"


STEREO = register(StereoLaw())
