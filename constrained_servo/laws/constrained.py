r"""The epipolar-constrained law (eq. 9): :math:`T = -g (J^\top P J)^{-1} J^\top P e`.

P is block diagonal with 4x4 blocks :math:`I - g_i g_i^\top / \|g_i\|^2`, the epipolar
gradient :math:`g_i` taken at the measured features, so with :math:`n_i = J_i^\top g_i`:

.. math::
    J^\top P J = J^\top J - \sum_i n_i n_i^\top / \|g_i\|^2, \qquad
    J^\top P e = J^\top e - \sum_i n_i (g_i^\top e_i) / \|g_i\|^2

which never forms the 4m x 4m projector. A lost point (rows zeroed) has :math:`n_i = 0`:
its projector term vanishes with it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._checks import as_array
from ..constants import DEGENERATE_GRADIENT_TOL
from ..exceptions import SingularTaskError
from ..geometry.epipolar import check_gradient_rank, epipolar_gradient, epipolar_projector
from .base import ClosedFormLaw, FloatArray, Sym, check_screw_inputs
from .registry import register

__all__ = ["CONSTRAINED", "ConstrainedLaw", "constrained_normal_matrix", "constrained_screw"]

_sum = np.add.reduce
_min = np.minimum.reduce


def constrained_screw(J: ArrayLike, P: ArrayLike, error: ArrayLike, gain: float) -> FloatArray:
    r"""Epipolar-constrained law (eq. 9), :math:`T = -g (J^\top P J)^{-1} J^\top P e`.

    Raises:
        SingularTaskError: if :math:`J^\top P J` is singular (an under-constrained
            task: too few points); use the QP law with secondary tasks then.
    """
    J, e, g = check_screw_inputs(J, error, gain)
    P = as_array(P, "P", (J.shape[0], J.shape[0]))
    A = J.T @ P @ J
    if np.linalg.matrix_rank(A, tol=1e-10 * max(1.0, np.abs(A).max())) < 6:
        raise SingularTaskError(
            "J^T P J is singular: the task constrains fewer than 6 DOF (too few points?); "
            "use law 'qp' with secondary tasks for under-constrained tasks"
        )
    return np.asarray(-g * np.linalg.solve(A, J.T @ (P @ e)), dtype=np.float64)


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


class ConstrainedLaw(ClosedFormLaw):
    """Eq. 9: all 4m features weighted by the epipolar projector P at the measurement."""

    name = "constrained"

    def normal_matrix(
        self, Je: FloatArray, s: FloatArray, B: FloatArray, b0: FloatArray
    ) -> FloatArray:
        """[J | e]^T P [J | e] (see :func:`constrained_normal_matrix`)."""
        return constrained_normal_matrix(Je, s, B, b0)

    def weigh(self, aug: FloatArray, s: FloatArray, B: FloatArray, b0: FloatArray) -> FloatArray:
        """P applied per point to (m, 4, k) rows, in place (P is idempotent: its own root)."""
        m = aug.shape[0]
        g = s.reshape(m, 4) @ B + b0
        norms2 = _sum(g * g, axis=1)
        if not _min(norms2) > DEGENERATE_GRADIENT_TOL**2:
            check_gradient_rank(g)  # raises DegenerateRigError naming the points
        aug -= (g / norms2[:, None])[:, :, None] * np.matmul(g[:, None, :], aug)
        return aug

    def screw(self, J: FloatArray, e: FloatArray, s: FloatArray, F: FloatArray, gain: float) -> Any:
        """:func:`constrained_screw` with P formed at s."""
        return constrained_screw(J, epipolar_projector(epipolar_gradient(F, s)), e, gain)

    def point_share(self, J: Sym, e: Sym, s: Sym, B: Sym, b0: Sym) -> tuple[Sym, Sym, Sym, Sym]:
        """The point's share of [J | e]^T P [J | e]; the flag: its gradient vanishes."""
        import casadi as ca

        A, b, ee = J.T @ J, J.T @ e, ca.dot(e, e)
        g = (s.T @ B).T + b0
        g2 = ca.dot(g, g)
        bad_grad = ca.logic_not(g2 > DEGENERATE_GRADIENT_TOL**2)
        g2 = ca.if_else(bad_grad, 1.0, g2)
        n_i = J.T @ g
        ge = ca.dot(g, e)
        A = A - (n_i @ n_i.T) / g2
        b = b - n_i * (ge / g2)
        ee = ee - ge * ge / g2
        return A, b, ee, bad_grad

    def weigh_point(self, J: Sym, e: Sym, s: Sym, B: Sym, b0: Sym) -> tuple[Sym, Sym, Sym | None]:
        """P J and P e of one point, and its squared gradient norm."""
        import casadi as ca

        g = (s.T @ B).T + b0
        n2 = ca.dot(g, g)
        return J - g @ (g.T @ J) / n2, e - g * (ca.dot(g, e) / n2), n2


CONSTRAINED = register(ConstrainedLaw())
