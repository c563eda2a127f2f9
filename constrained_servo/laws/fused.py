r"""Fused closed-form laws for the control loop.

Every closed-form law solves the normal equations
:math:`(J^\top W J) T = -g J^\top W e`, with W = I (stacked, monocular rows)
or W = P (constrained). P is block diagonal with 4x4 blocks
:math:`I - g_i g_i^\top / \|g_i\|^2`, so with :math:`n_i = J_i^\top g_i`:

.. math::
    J^\top P J = J^\top J - \sum_i n_i n_i^\top / \|g_i\|^2, \qquad
    J^\top P e = J^\top e - \sum_i n_i (g_i^\top e_i) / \|g_i\|^2

which never forms the 4m x 4m projector. Both products come from one matrix
:math:`[J \mid e]^\top W [J \mid e]` (7 x 7): its top-left block is the normal
matrix and its last column the right-hand side.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from .._types import FloatArray
from ..constants import DEGENERATE_GRADIENT_TOL
from ..geometry.epipolar import check_gradient_rank
from ..linalg import solve_spd

_dposv = lapack.dposv
_sum = np.add.reduce
_min = np.minimum.reduce
_prod = np.multiply.reduce


def stacked_normal_matrix(Je: FloatArray) -> FloatArray:
    """[J | e]^T [J | e]."""
    return Je.T @ Je


def constrained_normal_matrix(
    Je: FloatArray, s: FloatArray, B: FloatArray, b0: FloatArray
) -> FloatArray:
    """[J | e]^T P [J | e], with P taken at the measured features s."""
    m = Je.shape[0] // 4
    g = s.reshape(m, 4) @ B + b0
    norms2 = _sum(g * g, axis=1)  # ufunc reduce: no Python wrapper in the hot path
    if not _min(norms2) > DEGENERATE_GRADIENT_TOL**2:  # F has unit norm: an absolute scale
        check_gradient_rank(g)  # raises with the offending points
    n = np.matmul(g[:, None, :], Je.reshape(m, 4, Je.shape[1])).reshape(m, Je.shape[1])
    return Je.T @ Je - (n.T / norms2) @ n


def screw_from_normal_matrix(M: FloatArray, gain: float, what: str) -> FloatArray:
    """T = -g A^{-1} b from the 7x7 matrix [[A, b], [b^T, .]]."""
    return solve_spd(M[:6, :6], M[:6, 6] * -gain, what, check_rank=True)
