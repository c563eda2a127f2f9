r"""The target's pose from one frame's corner pairs as generated C, in one call.

The same steps as :class:`~constrained_servo.vision.target.TargetEstimator`'s numpy path for a
frame that sees every tag of a flat target (the tags' corners in one plane, as on the shipped
parts): Lindstrom's optimal correction of each pair onto the epipolar constraint, the midpoint
of the corrected rays, and the rigid fit. The fit without an SVD: the model's centred corners
in its plane's frame, :math:`b_i \in \mathbb R^2`, and the world points' centred
:math:`a_i` give :math:`A = \sum_i a_i b_i^\top` (3 x 2); the rotation's first two columns are
the orthonormal factor :math:`A (A^\top A)^{-1/2}` (the closed-form square root of a 2 x 2
symmetric matrix) and the third their cross product, which is Kabsch's solution for planar
points (the reflection case cannot occur). Compiled through
:mod:`constrained_servo.compiled.build` (cached per number of corners), so the numpy path's
seventy-odd array operations become one C call.

Buffer: x = the corners as the detector gives them, left then right (2 x n x 2, row-major:
pair i is ``[x[2i], x[2i+1], x[2n+2i], x[2n+2i+1]]``); p = the correction's maps
(5 x 4 + 5 and 4 x 4, row-major), the rays' (6 x 4 + 6), the baseline (3), the centres' sum
(3), the model's centred plane coordinates (n x 2), its plane frame (3 x 3, rows) and mean
(3); out = world_T_target (16, row-major 4 x 4), the fit's RMS residual [m], the smallest
depth along either ray [m] and the sum of the corners [px] (not finite: a corner is not).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from .._types import FloatArray
from ..compiled.codegen import row_major

#: Out size: T (16), rms, smallest depth, the corners' sum.
_N_OUT = 19
#: A model is flat when its smallest spread is below this fraction of its largest.
FLAT_TOL = 1e-9


def _p_size(n: int) -> int:
    return 20 + 5 + 16 + 24 + 6 + 3 + 3 + 2 * n + 9 + 3


def pose_function(n: int) -> ca.Function:
    """``(x, p) -> out`` for n corner pairs (see the module)."""
    x, p = ca.SX.sym("x", 4 * n), ca.SX.sym("p", _p_size(n))
    at = [0]

    def take(size: int) -> Any:
        v = p[at[0] : at[0] + size]
        at[0] += size
        return v

    lin = row_major(take(20), 4, 5)
    off = take(5)
    G = row_major(take(16), 4, 4)
    ray_lin = row_major(take(24), 4, 6)
    ray_off = take(6)
    base, csum = take(3), take(3)
    b2 = row_major(take(2 * n), n, 2)
    plane = row_major(take(9), 3, 3)  # rows: the plane's axes in the model frame
    cb = take(3)
    pts, depths = [], []
    for i in range(n):
        xi = ca.horzcat(x[2 * i], x[2 * i + 1], x[2 * n + 2 * i], x[2 * n + 2 * i + 1])
        Y = xi @ lin + off.T  # (1, 5)
        N = Y[0, :4]
        c = xi[0, 0] * N[0, 0] + xi[0, 1] * N[0, 1] + Y[0, 4]
        NG = N @ G
        a = 0.5 * ca.dot(N, NG)
        b = 0.5 * ca.dot(N, N)
        d = ca.sqrt(ca.fmax(b * b - a * c, 0.0))
        lam = c / (b + d)
        N2 = N - lam * NG
        lam2 = lam * 2.0 * d / ca.dot(N2, N2)
        xc = xi - lam2 * N2
        D = xc @ ray_lin + ray_off.T
        dl, dr = D[0, :3].T, D[0, 3:].T
        aa, bb, cc = ca.dot(dl, dl), ca.dot(dl, dr), ca.dot(dr, dr)
        e, f = ca.dot(dl, base), ca.dot(dr, base)
        den = aa * cc - bb * bb
        ll = (cc * e - bb * f) / den
        lr = (bb * e - aa * f) / den
        depths.append(ca.fmin(ll, lr))
        pts.append(0.5 * (dl * ll + dr * lr + csum))
    P = ca.horzcat(*pts).T  # (n, 3)
    ca_ = ca.sum1(P).T / n  # (3, 1)
    A = (P - ca.repmat(ca_.T, n, 1)).T @ b2  # (3, 2)
    M = A.T @ A
    s = ca.sqrt(ca.fmax(M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0], 0.0))
    t = ca.sqrt(M[0, 0] + M[1, 1] + 2.0 * s)
    # (A^T A)^{-1/2} = t (M + s I)^{-1}
    S = M + s * ca.SX.eye(2)
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    inv = ca.vertcat(ca.horzcat(S[1, 1], -S[0, 1]), ca.horzcat(-S[1, 0], S[0, 0])) * (t / det)
    Q2 = A @ inv  # (3, 2) orthonormal columns
    r1, r2 = Q2[:, 0], Q2[:, 1]
    Rp = ca.horzcat(r1, r2, ca.cross(r1, r2))  # plane frame -> world
    R = Rp @ plane  # model frame -> world
    tr = ca_ - R @ cb
    b3 = ca.horzcat(b2, ca.SX.zeros(n, 1))  # centred model in the plane frame
    res = b3 @ Rp.T - (P - ca.repmat(ca_.T, n, 1))
    rms = ca.sqrt(ca.sumsqr(res) / n)
    T = ca.vertcat(ca.horzcat(R, tr), ca.DM([[0.0, 0.0, 0.0, 1.0]]))
    out = ca.vertcat(ca.reshape(T.T, 16, 1), rms, ca.mmin(ca.vertcat(*depths)), ca.sum1(x))
    return ca.Function(f"cs_target_pose_{n}", [x, p], [out])


class CompiledPose:
    """One frame's pose of a flat target as a C call (see the module).

    Args:
        lin, off, G: The correction's maps (:class:`~constrained_servo.vision.target.
            TargetEstimator`'s ``_lin``, ``_off``, ``_G``).
        ray_lin, ray_off: The rays' map.
        baseline, centre_sum: The cameras' baseline and the sum of their centres [m].
        model: (n, 3) the target's corners in its frame [m], every tag.

    Raises:
        BackendNotInstalledError: no C compiler and no library built before.
        ValueError: a model that is not flat.
    """

    def __init__(
        self,
        lin: FloatArray,
        off: FloatArray,
        G: FloatArray,
        ray_lin: FloatArray,
        ray_off: FloatArray,
        baseline: FloatArray,
        centre_sum: FloatArray,
        model: FloatArray,
    ) -> None:
        from ..compiled.build import Entry, load_library

        n = len(model)
        cb = model.mean(axis=0)
        B = model - cb
        _, spread, Vt = np.linalg.svd(B, full_matrices=False)
        if not spread[2] <= FLAT_TOL * spread[0]:
            raise ValueError("the target's corners are not in one plane")
        if np.linalg.det(Vt) < 0:
            Vt[2] = -Vt[2]
        b2 = B @ Vt[:2].T
        self.n = n
        n_x, n_p = 4 * n, _p_size(n)
        status = n_x + n_p + _N_OUT

        def build() -> tuple[list[Any], int, dict[str, Any]]:
            f = pose_function(n)
            return [Entry("cs_target_pose", f, (0, n_x), n_x + n_p, status)], status + 1, {}

        lib = load_library(
            f"cs_target_pose_{n}",
            build,
            f"target pose {n}",
            ("vision.target_compiled",),
            ("cs_target_pose",),
        )
        self._lib, self._fn, self._ptr = lib, lib.functions[0], lib.pointer
        mem = lib.mem
        mem[n_x : n_x + n_p] = np.concatenate(
            [
                lin.reshape(-1),
                off,
                G.reshape(-1),
                ray_lin.reshape(-1),
                ray_off,
                baseline,
                centre_sum,
                b2.reshape(-1),
                Vt.reshape(-1),
                cb,
            ]
        )
        self.corners = mem[:n_x].reshape(2, n // 4, 4, 2)
        """The input: (2 cameras, tags, 4, 2) corners [px] (write them, then :meth:`run`)."""
        self._out = mem[n_x + n_p : n_x + n_p + _N_OUT]
        self._T = self._out[:16].reshape(4, 4)

    def run(self) -> tuple[FloatArray, float, float]:
        """(world_T_target (4, 4), RMS residual [m], smallest depth [m]) of the corners in
        :attr:`corners`; NaN for an evaluation error or a corner that is not finite."""
        out = self._out
        if self._fn(self._ptr) != 0 or not math.isfinite(out[18]):
            return np.full((4, 4), np.nan), float("nan"), float("nan")
        return self._T.copy(), float(out[16]), float(out[17])

    def __call__(self, X: FloatArray) -> tuple[FloatArray, float, float]:
        """:meth:`run` on corner rows (n, 4) ``[x_l, y_l, x_r, y_r]`` [px]."""
        c = self.corners.reshape(2, -1, 2)
        np.copyto(c[0], X[:, :2])
        np.copyto(c[1], X[:, 2:])
        return self.run()
