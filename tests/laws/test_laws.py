import numpy as np
import pytest
from conftest import random_points, random_rig

from constrained_servo import (
    AdaptiveGain,
    SingularTaskError,
    constrained_screw,
    epipolar_gradient,
    epipolar_projector,
    stacked_screw,
)
from constrained_servo.geometry.epipolar import gradient_operator
from constrained_servo.laws.fused import (
    constrained_normal_matrix,
    screw_from_normal_matrix,
    stacked_normal_matrix,
)


def _real(rng, m=4):
    rig = random_rig(rng)
    pts = random_points(rng, m)
    s = rig.features(pts)
    J = rig.image_jacobian(pts, pts.mean(axis=0))
    return rig, s, J


def test_equivalence_when_GJ_is_zero_for_any_error(rng):
    """Eqs. 10-12: with real points G J = 0, so the laws agree for ANY error vector."""
    for _ in range(20):
        rig, s, J = _real(rng)
        P = epipolar_projector(epipolar_gradient(rig.F, s))
        e = rng.normal(scale=20.0, size=s.size)  # inconsistent goal included
        T1, T2 = stacked_screw(J, e, 0.7), constrained_screw(J, P, e, 0.7)
        np.testing.assert_allclose(T2, T1, rtol=1e-8, atol=1e-12 * np.abs(T1).max())


def test_laws_differ_with_noise_or_desired_jacobian(rng):
    rig, s, J = _real(rng)
    e = rng.normal(scale=5.0, size=s.size)
    noisy = s + rng.normal(scale=1.0, size=s.size)
    P_noisy = epipolar_projector(epipolar_gradient(rig.F, noisy))
    d_noise = np.linalg.norm(constrained_screw(J, P_noisy, e, 1) - stacked_screw(J, e, 1))
    # J taken at another pose (the 'desired' Jacobian) while P is at the measured s
    pts2 = random_points(rng, 4)
    J2 = rig.image_jacobian(pts2, pts2.mean(axis=0))
    P = epipolar_projector(epipolar_gradient(rig.F, s))
    d_desired = np.linalg.norm(constrained_screw(J2, P, e, 1) - stacked_screw(J2, e, 1))
    scale = np.linalg.norm(stacked_screw(J, e, 1))
    assert d_noise > 1e-4 * scale
    assert d_desired > 1e-3 * scale


@pytest.mark.parametrize("m", [4, 16, 50])
def test_fused_laws_match_reference(rng, m):
    rig, s, J = _real(rng, m)
    s_meas = s + rng.normal(scale=0.5, size=s.size)
    e = rng.normal(scale=5.0, size=s.size)
    Je = np.column_stack([J, e])
    P = epipolar_projector(epipolar_gradient(rig.F, s_meas))
    B, b0 = gradient_operator(rig.F)
    fused_c = screw_from_normal_matrix(constrained_normal_matrix(Je, s_meas, B, b0), 1.3, "c")
    fused_s = screw_from_normal_matrix(stacked_normal_matrix(Je), 1.3, "s")
    np.testing.assert_allclose(fused_c, constrained_screw(J, P, e, 1.3), rtol=1e-8)
    np.testing.assert_allclose(fused_s, stacked_screw(J, e, 1.3), rtol=1e-8)


def test_under_constrained_task_is_singular(rng):
    rig, s, J = _real(rng, m=1)
    P = epipolar_projector(epipolar_gradient(rig.F, s))
    with pytest.raises(SingularTaskError, match="fewer than 6"):
        constrained_screw(J, P, s * 0 + 1.0, 1.0)
    assert np.linalg.matrix_rank(J.T @ P @ J) == 3  # one point fixes 3 DOF


def test_bad_gain_and_shapes(rng):
    _, s, J = _real(rng)
    with pytest.raises(ValueError, match="gain"):
        stacked_screw(J, s, -1.0)
    with pytest.raises(ValueError, match="shape"):
        stacked_screw(J, s[:-1], 1.0)


def test_adaptive_gain():
    g = AdaptiveGain(at_zero=4.0, at_infinity=0.5, slope_at_zero=30.0)
    assert g(0.0) == pytest.approx(4.0)
    assert g(1e6) == pytest.approx(0.5)
    h = 1e-6
    assert (g(h) - g(0.0)) / h == pytest.approx(-30.0, rel=1e-4)
    with pytest.raises(ValueError):
        AdaptiveGain(0.5, 4.0, 1.0)
