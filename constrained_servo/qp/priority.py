r"""Strict priority: the secondary tasks act only where the primary task is indifferent.

After the first stage gives :math:`\dot q_1`, every optimum of the primary task within
the limits is :math:`\dot q_1 + Z z` with Z a basis of the null space of the primary
Hessian (the primary cost is strictly convex in :math:`W J_q \dot q`). The second
stage minimises the secondary costs over z subject to the same limits:

.. math::
    \min_z \sum_k \tfrac{w_k}{2} \|A_k (\dot q_1 + Z z) - b_k\|^2 + \tfrac{\delta}{2}\|z\|^2
    \quad\text{s.t.}\quad lb \le \dot q_1 + Z z \le ub,\; G (\dot q_1 + Z z) \le h

so the primary task's image velocity (and, with enough points, its screw) is
untouched: a lexicographic QP solved in the null space.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .._types import FloatArray
from ..constants import NULL_SPACE_ACTION_TOL, NULL_SPACE_TOL, PINNED_TOL
from ..exceptions import UnsafeQPDataError
from .problem import QPProblem
from .tasks import TaskGram, TaskRows, task_gram


def null_space_basis(H: FloatArray, tol: float = NULL_SPACE_TOL) -> FloatArray:
    """Orthonormal basis (n, k) of the directions the symmetric PSD matrix H ignores."""
    w, V = np.linalg.eigh(H)
    return V[:, w <= tol * max(float(w[-1]), 0.0)]


class SecondaryStage(NamedTuple):
    """The second-stage QP over z and its null-space basis."""

    problem: QPProblem
    Z: FloatArray
    """(n, k) null-space basis: qdot = qdot_1 + Z z."""
    acts: bool = True
    """Whether the tasks act in the null space at all (:data:`NULL_SPACE_ACTION_TOL`); if
    not, z = 0 and the stage needs no solve."""


def secondary_stage(
    Z: FloatArray,
    x1: FloatArray,
    tasks: TaskGram | Sequence[tuple[float, TaskRows]],
    stage1: QPProblem,
    damping: float,
) -> SecondaryStage:
    r"""Build the second stage around the first stage's solution x1 (n,).

    ``tasks``: their Gram form (T, t), or (weight, rows) pairs: the cost over z is
    :math:`\tfrac12 z^\top Z^\top T Z z + z^\top Z^\top (T x_1 - t)`.
    """
    k = Z.shape[1]
    gram = tasks if isinstance(tasks, TaskGram) else task_gram(tuple(tasks), Z.shape[0])
    TZ = gram.H @ Z
    P = Z.T @ TZ
    P = 0.5 * (P + P.T)  # exactly symmetric for the solvers
    q = TZ.T @ x1 - Z.T @ gram.g
    acts = float(np.trace(P)) > NULL_SPACE_ACTION_TOL * float(np.trace(gram.H))
    P.flat[:: k + 1] += damping * max(float(np.trace(P)) / k, 1.0) + 1e-12
    G, h = stage_rows(stage1, x1, Z)
    return SecondaryStage(QPProblem(P, q, G, h), Z, acts)


def stage_rows(stage1: QPProblem, x1: FloatArray, Z: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Stage 1's bounds and rows on :math:`x = x_1 + Z z`, as rows on z: ``G z <= h``.

    ``Z`` is (n, k), or (n,) for one direction (then G is a vector of rows, one entry each).
    h is clipped at 0: x1 is feasible up to the solver's tolerance, so z = 0 always is.
    """
    lb, ub = stage1.box()
    G_parts, h_parts = [Z, -Z], [ub - x1, x1 - lb]
    rows1 = stage1.rows()
    if rows1 is not None:
        G1, h1 = rows1
        G_parts.append(G1 @ Z)
        h_parts.append(h1 - G1 @ x1)
    G = np.concatenate(G_parts)  # along the rows, whether Z is (n, k) or (n,)
    return G, np.maximum(np.concatenate(h_parts), 0.0)


def line_stage(
    z_dir: FloatArray,
    x1: FloatArray,
    tasks: TaskGram | Sequence[tuple[float, TaskRows]],
    stage1: QPProblem,
    damping: float,
) -> float:
    r"""The second stage when the null space is one direction ``z_dir`` (n,), solved exactly.

    The same QP as :func:`secondary_stage` builds, over a scalar z: the minimiser
    :math:`-c / p` of :math:`\tfrac12 p z^2 + c z` clipped to the interval its rows allow
    (it holds 0, since x1 is feasible; a stage pinned at its bounds gives [0, 0]).
    Returns 0 when the tasks do not act along ``z_dir`` (:data:`NULL_SPACE_ACTION_TOL`).

    Raises:
        UnsafeQPDataError: the stage's data is not finite.
    """
    gram = tasks if isinstance(tasks, TaskGram) else task_gram(tuple(tasks), x1.size)
    Tz = gram.H @ z_dir
    p = float(z_dir @ Tz)
    c = float(Tz @ x1 - z_dir @ gram.g)
    if not (np.isfinite(p) and np.isfinite(c)):
        raise UnsafeQPDataError("stage-2 QP data rejected: not finite")
    if not p > NULL_SPACE_ACTION_TOL * float(np.trace(gram.H)):
        return 0.0
    p += damping * max(p, 1.0) + 1e-12
    a, b = stage_rows(stage1, x1, z_dir)
    if not np.isfinite(a.sum() + b.sum()):
        raise UnsafeQPDataError("stage-2 QP data rejected: not finite")
    up, down = a > 0.0, a < 0.0
    hi = float(np.min(b[up] / a[up], initial=np.inf))
    lo = float(np.max(b[down] / a[down], initial=-np.inf))
    return min(max(-c / p, lo), hi)


def stage_is_pinned(stage2: QPProblem, tol: float = PINNED_TOL) -> bool:
    r"""Whether z = 0 is the only feasible point of a second stage (rows G z <= h, h >= 0).

    The feasible set near 0 is the cone :math:`\{z : A z \le 0\}` of the rows A active at 0
    (slack below ``tol``). It is {0} iff A's rows positively span the space: A has full
    column rank and :math:`A^\top y = 0` has a solution with every :math:`y_i \ge 1`
    (a linear programme, scipy's HiGHS; closed form for one null-space direction).
    Such a stage is feasible, not failed: stage 1 sits on bounds that leave no self-motion.
    """
    rows2 = stage2.rows()
    if rows2 is None:
        return False
    G, h = rows2
    k = G.shape[1]
    A = G[h <= tol]
    if A.shape[0] < k + 1:
        return False
    scale = max(float(np.abs(A).max()), 1e-300)
    if k == 1:
        a = A[:, 0] / scale
        return bool(a.max() > 1e-9 and a.min() < -1e-9)
    if np.linalg.matrix_rank(A) < k:
        return False
    from scipy.optimize import linprog

    res = linprog(
        np.zeros(A.shape[0]),
        A_eq=A.T / scale,
        b_eq=np.zeros(k),
        bounds=[(1.0, None)] * A.shape[0],
        method="highs",
    )
    return bool(res.status == 0)
