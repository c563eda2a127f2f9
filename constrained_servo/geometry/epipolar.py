r"""Epipolar geometry in the paper's convention.

The fundamental matrix satisfies :math:`\tilde s^{l\top} F \tilde s^r = 0`
(left pixel on the left). OpenCV's ``findFundamentalMat(left, right)`` returns
:math:`F^\top`. With ``right_T_left`` = (R, t),
:math:`F \propto (K_r^{-\top} [t]_\times R K_l^{-1})^\top`, stored with unit
Frobenius norm.

Features are laid out per point: :math:`s_i = (u^l_i, v^l_i, u^r_i, v^r_i)`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from .._checks import as_array, as_feature_vector
from .._types import FloatArray
from ..constants import DEGENERATE_GRADIENT_TOL
from ..exceptions import DegenerateRigError, NonFiniteError, ShapeError

if TYPE_CHECKING:
    from .camera import Camera


def skew(v: ArrayLike) -> FloatArray:
    r"""The matrix :math:`[v]_\times` with :math:`[v]_\times w = v \times w`."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def fundamental_matrix(left: Camera, right: Camera) -> FloatArray:
    r"""Fundamental matrix of a calibrated pair, paper convention, unit Frobenius norm.

    Raises:
        DegenerateRigError: if both cameras share a centre (F undefined).
    """
    baseline = float(np.linalg.norm(right.center - left.center))
    scale = max(float(np.linalg.norm(left.center)), float(np.linalg.norm(right.center)), 1.0)
    if baseline < 1e-9 * scale:
        raise DegenerateRigError(
            "the two cameras have the same centre (baseline "
            f"{baseline:.3g} m): the fundamental matrix is undefined"
        )
    # right_T_left = right_T_world @ world_T_left
    R = right.rotation.T @ left.rotation
    t = right.rotation.T @ (left.center - right.center)
    E = skew(t) @ R  # x_r^T E x_l = 0
    F = (right.K_inv.T @ E @ left.K_inv).T
    return F / np.linalg.norm(F)


def _split(s: FloatArray) -> tuple[FloatArray, FloatArray]:
    pts = s.reshape(-1, 4)
    return pts[:, 0:2], pts[:, 2:4]


def epipolar_residual(F: ArrayLike, s: ArrayLike) -> FloatArray:
    r"""Residuals :math:`h_i = \tilde s^{l\top}_i F \tilde s^r_i`, shape (m,)."""
    F = as_array(F, "F", (3, 3))
    s = as_feature_vector(s, "s")
    left, right = _split(s)
    Fr = right @ F[:, :2].T + F[:, 2]  # (m, 3) = F s~r
    return np.einsum("mi,mi->m", left, Fr[:, :2]) + Fr[:, 2]


def gradient_operator(F: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(B, b0) such that the per-point epipolar gradients are ``s.reshape(m, 4) @ B + b0``."""
    B = np.zeros((4, 4))
    B[2:4, 0:2] = F[:2, :2].T  # dh/d(u_l, v_l) = (F s~r)[:2]
    B[0:2, 2:4] = F[:2, :2]  # dh/d(u_r, v_r) = (F^T s~l)[:2]
    b0 = np.array([F[0, 2], F[1, 2], F[2, 0], F[2, 1]])
    return B, b0


def epipolar_gradient_rows(F: FloatArray, s: FloatArray) -> FloatArray:
    """Per-point gradients (m, 4): the non-zero entries of G, unchecked."""
    B, b0 = gradient_operator(F)
    return s.reshape(-1, 4) @ B + b0


def epipolar_gradient(F: ArrayLike, s: ArrayLike) -> FloatArray:
    r"""Gradient :math:`G = \partial h / \partial s`, shape (m, 4m), block diagonal (eq. 5)."""
    F = as_array(F, "F", (3, 3))
    s = as_feature_vector(s, "s")
    g = epipolar_gradient_rows(F, s)
    m = g.shape[0]
    G = np.zeros((m, 4 * m))
    G.reshape(m, m, 4)[np.arange(m), np.arange(m)] = g
    return G


def check_gradient_rank(g: FloatArray) -> FloatArray:
    """Squared row norms of G; raise if a row vanishes (the paper's degenerate case, eq. 7)."""
    norms2 = np.einsum("mi,mi->m", g, g)
    if not np.all(np.isfinite(norms2)):
        raise NonFiniteError(
            f"features of points {np.flatnonzero(~np.isfinite(norms2)).tolist()} are not finite "
            "or absurdly large: their epipolar gradient overflows"
        )
    bad = ~(norms2 > DEGENERATE_GRADIENT_TOL**2)
    if np.any(bad):
        raise DegenerateRigError(
            f"epipolar gradient vanishes for points {np.flatnonzero(bad).tolist()}: both "
            "epipolar lines are of the form (0, 0, c) (each camera's focal point lies on the "
            "other's focal plane), so G loses rank and the projector P is undefined"
        )
    return norms2


def epipolar_projector(G: ArrayLike) -> FloatArray:
    r"""Projector :math:`P = I - G^\top (G G^\top)^{-1} G`, shape (4m, 4m).

    Raises:
        DegenerateRigError: if G is rank deficient.
    """
    G = as_array(G, "G", (None, None))
    m, n = G.shape
    if n != 4 * m:
        raise ShapeError(f"G must have shape (m, 4m), got {G.shape}")
    sv = np.linalg.svd(G, compute_uv=False)
    if m and sv[-1] <= DEGENERATE_GRADIENT_TOL * max(1.0, sv[0]):
        raise DegenerateRigError(
            f"G is rank deficient (singular values {sv}): some point has both epipolar lines "
            "of the form (0, 0, c), the projector P is undefined"
        )
    return np.eye(n) - G.T @ np.linalg.solve(G @ G.T, G)


def correct_goal(F: ArrayLike, s_goal: ArrayLike, iterations: int = 3) -> FloatArray:
    r"""Move a goal onto the epipolar manifold by first-order (Sampson) steps.

    Each step is :math:`s^* \leftarrow s^* - G^\top (G G^\top)^{-1} h(s^*)`, which
    is the smallest correction that zeroes the linearised residual.
    """
    F = as_array(F, "F", (3, 3))
    s = as_feature_vector(s_goal, "s_goal").copy()
    for _ in range(iterations):
        g = epipolar_gradient_rows(F, s)
        norms2 = check_gradient_rank(g)
        h = epipolar_residual(F, s)
        s -= (g * (h / norms2)[:, None]).reshape(-1)
    return s
