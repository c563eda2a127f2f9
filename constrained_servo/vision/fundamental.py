r"""Fundamental matrix from point correspondences, in the paper's convention.

:math:`[u_l\ v_l\ 1]\, F\, [u_r\ v_r\ 1]^\top = 0`, unit Frobenius norm, sign fixed so that
the entry of largest magnitude is positive. OpenCV's ``findFundamentalMat(left, right)``
returns the transpose of this matrix.

Pipeline: OpenCV's normalised 8-point inside RANSAC (or LMedS, or USAC-MAGSAC++) rejects
the outliers; the normalised 8-point solution on the inliers starts a Gauss-Newton
refinement of the Sampson distances (``scipy.optimize.least_squares``) over rank-2 matrices
:math:`F = U\,\mathrm{diag}(\cos\theta, \sin\theta, 0)\,V^\top`.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .._checks import as_array
from .._types import FloatArray
from ..exceptions import DegenerateRigError, InvalidInputError, ShapeError, UnknownNameError

#: Robust estimators: name -> OpenCV method flag.
METHODS: dict[str, int] = {
    "ransac": cv2.FM_RANSAC,
    "lmeds": cv2.FM_LMEDS,
    "magsac": cv2.USAC_MAGSAC,
    "8point": cv2.FM_8POINT,  # every correspondence, no outlier rejection
}

#: Smallest number of correspondences accepted (normalised 8-point algorithm).
MIN_CORRESPONDENCES = 8


class FundamentalEstimate(NamedTuple):
    """A fundamental matrix with the correspondences it was fitted to."""

    F: FloatArray
    """(3, 3) paper convention, unit Frobenius norm, largest-magnitude entry positive."""
    inliers: NDArray[np.bool_]
    """(N,) correspondences kept by the robust estimator."""
    sampson_rms_px: float
    """RMS Sampson distance of the inliers to F [px]."""


def normalise_fundamental(F: ArrayLike) -> FloatArray:
    """Scale F to unit Frobenius norm and make its largest-magnitude entry positive."""
    F = as_array(F, "F", (3, 3))
    n = np.linalg.norm(F)
    if n < 1e-300:
        raise DegenerateRigError("the fundamental matrix is zero")
    F = F / n
    return F if F.flat[np.argmax(np.abs(F))] > 0 else -F


def sampson_distances(F: ArrayLike, pixels_left: ArrayLike, pixels_right: ArrayLike) -> FloatArray:
    r"""Signed Sampson distances [px] of correspondences to F (paper convention), shape (N,).

    :math:`e / \|\nabla e\|` with :math:`e = \tilde x_l^\top F \tilde x_r`, the first-order
    distance of the 4-D point :math:`(x_l, x_r)` to the variety :math:`e = 0`.
    """
    F = as_array(F, "F", (3, 3))
    left, right = _check_pairs(pixels_left, pixels_right, minimum=1)
    return _sampson(F, left, right)


def _sampson(F: FloatArray, left: FloatArray, right: FloatArray) -> FloatArray:
    Fr = right @ F[:, :2].T + F[:, 2]  # F x_r, (N, 3)
    Ftl = left @ F[:2, :2] + F[2, :2]  # (F^T x_l)[:2]
    e = np.einsum("ni,ni->n", left, Fr[:, :2]) + Fr[:, 2]
    g2 = Fr[:, 0] ** 2 + Fr[:, 1] ** 2 + Ftl[:, 0] ** 2 + Ftl[:, 1] ** 2
    return e / np.sqrt(np.maximum(g2, 1e-300))


def _check_pairs(
    pixels_left: ArrayLike, pixels_right: ArrayLike, minimum: int = MIN_CORRESPONDENCES
) -> tuple[FloatArray, FloatArray]:
    left = as_array(pixels_left, "pixels_left", (None, 2))
    right = as_array(pixels_right, "pixels_right", (None, 2))
    if left.shape != right.shape:
        raise ShapeError(
            f"pixels_left and pixels_right must have the same shape, got {left.shape} "
            f"and {right.shape}"
        )
    if left.shape[0] < minimum:
        raise InvalidInputError(
            f"at least {minimum} correspondences are needed, got {left.shape[0]}"
        )
    return left, right


def _rank2(F: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    U, s, Vt = np.linalg.svd(F)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    return U, Vt.T, float(np.arctan2(s[1], s[0]))


def _compose(U0: FloatArray, V0: FloatArray, x: FloatArray) -> FloatArray:
    U = U0 @ Rotation.from_rotvec(x[0:3]).as_matrix()
    V = V0 @ Rotation.from_rotvec(x[3:6]).as_matrix()
    return (U * np.array([np.cos(x[6]), np.sin(x[6]), 0.0])) @ V.T


def refine_fundamental(F: ArrayLike, pixels_left: ArrayLike, pixels_right: ArrayLike) -> FloatArray:
    r"""Minimise the Sampson distances over rank-2 matrices, starting from F.

    Args:
        F: (3, 3) initial estimate, paper convention.
        pixels_left: (N, 2) inlier pixels in the left image [px], N >= 8.
        pixels_right: (N, 2) matching pixels in the right image [px].

    Returns:
        The refined F, unit Frobenius norm, sign fixed.
    """
    F0 = normalise_fundamental(F)
    left, right = _check_pairs(pixels_left, pixels_right)
    U0, V0, theta = _rank2(F0)
    x0 = np.array([0.0] * 6 + [theta])
    sol = least_squares(
        lambda x: _sampson(_compose(U0, V0, x), left, right),
        x0,
        method="lm",
        xtol=1e-12,
        ftol=1e-12,
    )
    F1 = normalise_fundamental(_compose(U0, V0, sol.x))
    rms0 = np.sqrt(np.mean(_sampson(F0, left, right) ** 2))
    rms1 = np.sqrt(np.mean(_sampson(F1, left, right) ** 2))
    return F1 if rms1 <= rms0 else F0


def _eight_point(left: FloatArray, right: FloatArray) -> FloatArray:
    # OpenCV's normalised 8-point on every pair; transpose to the paper's convention.
    try:
        Fcv, _ = cv2.findFundamentalMat(left, right, cv2.FM_8POINT)
    except cv2.error as e:
        raise DegenerateRigError(f"8-point algorithm failed: {e}") from e
    if Fcv is None or Fcv.shape != (3, 3):
        raise DegenerateRigError(
            f"the 8-point algorithm found no fundamental matrix for these {len(left)} "
            "correspondences (degenerate configuration: coincident, collinear or coplanar "
            "points without noise)"
        )
    return cast(FloatArray, Fcv.T)  # OpenCV returns F as CV_64F


def _check_spread(left: FloatArray, right: FloatArray) -> None:
    # The 8-point problem has a unique solution only if the design matrix has rank 8.
    def norm(p: FloatArray) -> FloatArray:
        c = p - p.mean(axis=0)
        d = np.sqrt((c**2).sum(axis=1)).mean()
        return c / max(d, 1e-300) * np.sqrt(2.0)

    a, b = norm(left), norm(right)
    ha = np.column_stack([a, np.ones(len(a))])
    hb = np.column_stack([b, np.ones(len(b))])
    A = np.einsum("ni,nj->nij", ha, hb).reshape(len(a), 9)
    sv = np.linalg.svd(A, compute_uv=False)
    if len(sv) < 8 or sv[7] < 1e-9 * sv[0]:  # an 8 x 9 design matrix has 8 singular values
        raise DegenerateRigError(
            "the correspondences do not determine F (the 8-point design matrix has rank < 8: "
            "too few distinct points, or all points on a line or a plane without noise)"
        )


def estimate_fundamental_with_inliers(
    pixels_left: ArrayLike,
    pixels_right: ArrayLike,
    method: str = "ransac",
    threshold_px: float = 1.0,
    confidence: float = 0.999,
    refine: bool = True,
) -> FundamentalEstimate:
    """Robust fundamental matrix and the inliers it was fitted to.

    Args:
        pixels_left: (N, 2) pixels in the left image [px], N >= 8.
        pixels_right: (N, 2) matching pixels in the right image [px].
        method: Robust estimator, a key of :data:`METHODS`.
        threshold_px: Inlier threshold [px]: OpenCV's distance to the epipolar line for
            RANSAC/MAGSAC, then the Sampson distance to the refined F (all robust
            methods). About 2-3 times the pixel noise's standard deviation.
        confidence: Probability that the robust estimator finds an outlier-free sample.
        refine: Refine on the inliers (8-point, then Sampson least squares).

    With exactly 8 correspondences every method is the 8-point algorithm on all of them.

    Raises:
        InvalidInputError: fewer than 8 correspondences (``ShapeError``: shape mismatch,
            ``NonFiniteError``: NaN/inf), a non-positive threshold.
        UnknownNameError: an unknown method.
        DegenerateRigError: the correspondences do not determine F.
    """
    if method not in METHODS:
        raise UnknownNameError(f"unknown method {method!r}; valid choices: {', '.join(METHODS)}")
    if not threshold_px > 0 or not 0 < confidence < 1:
        raise InvalidInputError(
            f"threshold_px must be > 0 and confidence in (0, 1), got {threshold_px}, {confidence}"
        )
    left, right = _check_pairs(pixels_left, pixels_right)
    _check_spread(left, right)
    n = len(left)
    if method == "8point" or n == MIN_CORRESPONDENCES:
        # A minimal set has no redundancy: no estimator can tell an outlier in it, and
        # RANSAC/LMedS would only reject good points after the rank-2 projection.
        F = _eight_point(left, right)
        inliers = np.ones(n, dtype=bool)
    else:
        try:
            Fcv, mask = cv2.findFundamentalMat(
                left, right, METHODS[method], float(threshold_px), float(confidence), 10000
            )
        except cv2.error as e:
            raise DegenerateRigError(f"OpenCV findFundamentalMat failed: {e}") from e
        if Fcv is None or Fcv.shape != (3, 3) or mask is None:
            raise DegenerateRigError(
                f"OpenCV found no fundamental matrix ({method}) for these {n} correspondences"
            )
        inliers = mask.ravel().astype(bool)
        if inliers.sum() < MIN_CORRESPONDENCES:
            raise DegenerateRigError(
                f"only {int(inliers.sum())} of {n} correspondences are inliers "
                f"(threshold {threshold_px} px); at least {MIN_CORRESPONDENCES} are needed"
            )
        F = cast(FloatArray, Fcv.T)  # OpenCV returns F as CV_64F
    if refine:
        F = _eight_point(left[inliers], right[inliers])
        F = refine_fundamental(F, left[inliers], right[inliers])
        if method != "8point" and n > MIN_CORRESPONDENCES:
            # OpenCV's inlier test (distance to the epipolar lines, at F from a minimal
            # sample) drops many good points at a 1 px threshold; re-select with the
            # refined F and the Sampson distance, and refit until the set is stable.
            for _ in range(3):
                again = np.abs(_sampson(F, left, right)) <= threshold_px
                if again.sum() < MIN_CORRESPONDENCES or np.array_equal(again, inliers):
                    break
                inliers = again
                F = refine_fundamental(F, left[inliers], right[inliers])
    F = normalise_fundamental(F)
    rms = float(np.sqrt(np.mean(_sampson(F, left[inliers], right[inliers]) ** 2)))
    return FundamentalEstimate(F, inliers, rms)


def estimate_fundamental(
    pixels_left: ArrayLike,
    pixels_right: ArrayLike,
    method: str = "ransac",
    threshold_px: float = 1.0,
) -> FloatArray:
    r"""Fundamental matrix F (3, 3) with :math:`\tilde x_l^\top F \tilde x_r = 0` from pixels.

    Unit Frobenius norm, largest-magnitude entry positive. See
    :func:`estimate_fundamental_with_inliers` for the arguments, the inliers and the errors.
    """
    return estimate_fundamental_with_inliers(pixels_left, pixels_right, method, threshold_px).F
