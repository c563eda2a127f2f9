import cv2
import numpy as np
import pytest
from conftest import random_points, random_rig
from degenerate_rigs import degenerate_features, degenerate_rig
from jacobian_check import assert_jacobian

from constrained_servo import (
    Camera,
    DegenerateRigError,
    StereoRig,
    correct_goal,
    epipolar_gradient,
    epipolar_projector,
    epipolar_residual,
    fundamental_matrix,
    look_at,
)


def _features(rig, m, rng):
    pts = random_points(rng, m)
    return rig.features(pts), pts


@pytest.mark.parametrize("m", [1, 4, 9])
def test_projector_properties(rng, m):
    rig = random_rig(rng)
    s = _features(rig, m, rng)[0] + rng.normal(scale=2.0, size=4 * m)
    G = epipolar_gradient(rig.F, s)
    assert G.shape == (m, 4 * m)
    P = epipolar_projector(G)
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    np.testing.assert_allclose(P @ P, P, atol=1e-12)
    assert np.linalg.matrix_rank(P) == 3 * m
    np.testing.assert_allclose(P @ G.T, 0.0, atol=1e-12)
    for factor in (-3.0, 1e-4, 250.0):
        P_scaled = epipolar_projector(epipolar_gradient(factor * rig.F, s))
        np.testing.assert_allclose(P_scaled, P, atol=1e-10)


def test_gradient_finite_differences(rng):
    rig = random_rig(rng)
    s = _features(rig, 3, rng)[0] + rng.normal(scale=3.0, size=12)
    assert_jacobian(
        lambda x: epipolar_residual(rig.F, x), s, epipolar_gradient(rig.F, s), step=1e-3
    )


def test_fundamental_matrix_convention_against_opencv(rng):
    rig = random_rig(rng)
    s, _ = _features(rig, 12, rng)
    uv = s.reshape(-1, 2, 2)
    F_cv, _ = cv2.findFundamentalMat(uv[:, 0], uv[:, 1], cv2.FM_8POINT)
    F_ours = rig.F
    F_cv_t = F_cv.T / np.linalg.norm(F_cv)  # OpenCV's is the transpose of ours
    sign = np.sign(np.sum(F_ours * F_cv_t))
    np.testing.assert_allclose(F_ours, sign * F_cv_t, atol=1e-6)
    assert np.isclose(np.linalg.norm(F_ours), 1.0)
    assert np.linalg.matrix_rank(F_ours, tol=1e-9) == 2


def test_real_points_satisfy_constraint_over_many_rigs(rng):
    """Eq. 12: h(s) = 0 and G J = 0 for features of real rigid points."""
    checked = 0
    while checked < 100:
        rig = random_rig(rng)
        pts = random_points(rng, 4)
        try:
            s = rig.features(pts)
        except ValueError:
            continue  # a random point fell behind a random camera
        checked += 1
        J = rig.image_jacobian(pts, pts.mean(axis=0) + 0.01)
        G = epipolar_gradient(rig.F, s)
        scale_h = np.abs(G).max() * np.abs(s).max()
        assert np.abs(epipolar_residual(rig.F, s)).max() <= 1e-10 * scale_h
        assert np.abs(G @ J).max() <= 1e-10 * np.abs(G).max() * np.abs(J).max()


def test_coincident_centres_raise():
    K = np.diag([500.0, 500.0, 1.0])
    K[:2, 2] = 320, 240
    a = Camera(K, look_at([1.0, 0.0, 0.0], [0.0, 0.0, 0.0]), 640, 480)
    b = Camera(K, look_at([1.0, 0.0, 0.0], [0.0, 0.3, 0.0]), 640, 480)
    with pytest.raises(DegenerateRigError, match="same centre"):
        fundamental_matrix(a, b)
    with pytest.raises(DegenerateRigError):
        StereoRig(a, b)


def test_degenerate_case_detected():
    rig = degenerate_rig()
    bad = degenerate_features(rig.F)
    G = epipolar_gradient(rig.F, bad)
    np.testing.assert_allclose(G, 0.0, atol=1e-12)  # the gradient truly vanishes there
    good = rig.features(np.array([[0.1, 0.05, 1.0]]))
    s = np.concatenate([good, bad])
    with pytest.raises(DegenerateRigError, match="epipolar lines"):
        epipolar_projector(epipolar_gradient(rig.F, s))
    with pytest.raises(DegenerateRigError, match=r"points \[1\]"):
        correct_goal(rig.F, s)


def test_sampson_correction_reaches_manifold(rng):
    rig = random_rig(rng)
    s, _ = _features(rig, 5, rng)
    noisy = s + rng.normal(scale=2.0, size=s.size)
    fixed = correct_goal(rig.F, noisy)
    G = epipolar_gradient(rig.F, noisy)
    assert np.abs(epipolar_residual(rig.F, fixed)).max() < 1e-9 * np.abs(G).max()
    # first-order optimal: the correction is no larger than the noise that caused it
    assert np.linalg.norm(fixed - noisy) <= np.linalg.norm(s - noisy)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_features_raise(rng, bad):
    rig = random_rig(rng)
    s = _features(rig, 2, rng)[0]
    s[3] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        epipolar_residual(rig.F, s)


def test_wrong_length_raises(rng):
    rig = random_rig(rng)
    with pytest.raises(ValueError, match="multiple of 4"):
        epipolar_gradient(rig.F, np.zeros(6))
