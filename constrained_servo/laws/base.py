r"""What a closed-form law is: its rows, its normal equations, its CasADi graph.

Every closed-form law is a weighted least-squares solution of :math:`W^{1/2} (J T + g e)
\approx 0` over the features it reads, whose normal equations are
:math:`(J^\top W J)\, T = -g\, J^\top W e`. A law is one subclass of
:class:`ClosedFormLaw` in one module of :mod:`constrained_servo.laws`, registered by name
(:func:`constrained_servo.laws.registry.register`); everything that runs a law (the numpy
step, the compiled step, the pink task, the stall monitor, the image Jacobian's pose
estimate) asks the law object, never its name. Each law gives:

* its rows: :attr:`ClosedFormLaw.point_rows`, the features of a point it reads
  (:math:`(u^l, v^l, u^r, v^r)` indices), and :attr:`ClosedFormLaw.camera`, the camera
  of a monocular law (where its pose is estimated);
* its normal equations in numpy: :meth:`ClosedFormLaw.normal_matrix`, the 7x7
  :math:`[J \mid e]^\top W [J \mid e]` (no W formed), and :meth:`ClosedFormLaw.weigh`,
  :math:`W^{1/2}` applied per point (pink's task error and Jacobian);
* the same in CasADi, per point: :meth:`ClosedFormLaw.point_share` (the point's share
  of the normal matrix, for the compiled step and the QP's objective) and
  :meth:`ClosedFormLaw.weigh_point` (the pink task's compiled graph).

The defaults are the unweighted law on :attr:`~ClosedFormLaw.point_rows` (W = I): the
stacked stereo law (eq. 4) reads all four rows, a monocular law (eq. 2) one camera's two.
A law whose graph depends on parameters puts them in its ``repr``: the compiled step's
cache key includes it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array, positive
from .._types import FloatArray
from ..linalg import solve_spd

IntArray = NDArray[np.intp]
#: A CasADi SX expression (casadi is imported only where a graph is built).
Sym = Any


def stacked_normal_matrix(Je: FloatArray) -> FloatArray:
    """[J | e]^T [J | e]."""
    return Je.T @ Je


def screw_from_normal_matrix(M: FloatArray, gain: float, what: str) -> FloatArray:
    """T = -g A^{-1} b from the 7x7 matrix [[A, b], [b^T, .]]."""
    return solve_spd(M[:6, :6], M[:6, 6] * -gain, what, check_rank=True)


def check_screw_inputs(
    J: ArrayLike, error: ArrayLike, gain: float
) -> tuple[FloatArray, FloatArray, float]:
    """(J, e, g) of a reference law checked: J (k, 6), e (k,), g finite and positive [1/s]."""
    J = as_array(J, "J", (None, 6))
    e = as_array(error, "error", (J.shape[0],))
    g = positive(gain, "gain [1/s]")
    return J, e, g


class ClosedFormLaw:
    """One closed-form law (see the module docstring); subclass it to add a law.

    Attributes:
        name: The law's name (``--law``, ``Law.parse``, traces).
        camera: 'left' or 'right' for a law reading one camera's features (its pose is
            estimated in that camera), None for a stereo law.
        point_rows: The features of a point the law reads, indices into
            :math:`(u^l, v^l, u^r, v^r)`.
    """

    name: str = ""
    camera: str | None = None
    point_rows: tuple[int, ...] = (0, 1, 2, 3)

    def rows(self, m: int) -> IntArray | None:
        """Indices of the law's features in the 4m stereo vector (None: all of them)."""
        if self.point_rows == (0, 1, 2, 3):
            return None
        base = 4 * np.arange(m)[:, None] + np.asarray(self.point_rows)[None, :]
        return base.reshape(-1).astype(np.intp)

    def size(self, m: int) -> int:
        """Number of features the law reads with m points."""
        return len(self.point_rows) * m

    # -- numpy ---------------------------------------------------------------------------
    def normal_matrix(
        self, Je: FloatArray, s: FloatArray, B: FloatArray, b0: FloatArray
    ) -> FloatArray:
        r"""The 7x7 :math:`[J \mid e]^\top W [J \mid e]`.

        Args:
            Je: [J | e] on the law's rows (:meth:`rows`; lost points' rows zeroed).
            s: (4m,) measured features [px] (lost points filled with the goal's).
            B: Epipolar gradient operator of the rig (see
                :func:`~constrained_servo.geometry.epipolar.gradient_operator`).
            b0: Its offset.
        """
        return stacked_normal_matrix(Je)

    def weigh(self, aug: FloatArray, s: FloatArray, B: FloatArray, b0: FloatArray) -> FloatArray:
        r""":math:`W^{1/2}` applied to every point's 4 rows of :math:`[J \mid e]`, (m, 4, k)
        (in place allowed); the caller keeps the law's rows afterwards."""
        return aug

    def screw(self, J: FloatArray, e: FloatArray, s: FloatArray, F: FloatArray, gain: float) -> Any:
        """The readable reference law (a pseudo-inverse or a dense solve) on all 4m rows of
        J [px/m, px/rad] and e [px], at measured features s [px] and fundamental matrix F:
        what the tests compare :meth:`normal_matrix` with."""
        rows = self.rows(J.shape[0] // 4)
        if rows is not None:
            J, e = J[rows], e[rows]
        J, e, g = check_screw_inputs(J, e, gain)
        return -g * (np.linalg.pinv(J) @ e)

    # -- CasADi ----------------------------------------------------------------------------
    def point_share(self, J: Sym, e: Sym, s: Sym, B: Sym, b0: Sym) -> tuple[Sym, Sym, Sym, Sym]:
        r"""One point's share of the normal equations, as CasADi SX expressions.

        Args:
            J: (4, 6) the point's image Jacobian rows.
            e: (4,) its error [px].
            s: (4,) its features [px] (its goal when lost).
            B: (4, 4) symbolic epipolar gradient operator.
            b0: (4,) its offset.

        Returns:
            (A (6, 6), b (6,), e^T W e, a flag that is 1 when the weight is undefined).
        """
        import casadi as ca

        sel = list(self.point_rows)
        Jc, ec = J[sel, :], e[sel]
        return Jc.T @ Jc, Jc.T @ ec, ca.dot(ec, ec), ca.SX(0.0)

    def weigh_point(self, J: Sym, e: Sym, s: Sym, B: Sym, b0: Sym) -> tuple[Sym, Sym, Sym | None]:
        r""":meth:`weigh` of one point in CasADi: (J', e', the squared norm that must stay
        above the degeneracy threshold, or None)."""
        return J, e, None

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"
