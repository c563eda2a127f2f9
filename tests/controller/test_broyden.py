"""The recursive-least-squares Broyden estimator (Hosoda-Asada, forgetting factor)."""

from __future__ import annotations

import numpy as np
import pytest

from constrained_servo.controller.broyden import RLSBroyden
from constrained_servo.exceptions import InvalidInputError, ShapeError

L = 0.04  # [m], about the control points' distance from the tool origin


def _true_jacobian(rng: np.random.Generator) -> np.ndarray:
    """A (16, 6) Jacobian of image-Jacobian size: ~800 px/m, ~800 L px/rad."""
    return np.hstack([800.0 * rng.normal(size=(16, 3)), 800.0 * L * rng.normal(size=(16, 3))])


def _motion(rng: np.random.Generator) -> np.ndarray:
    """A 2 mm / (2 mm / L) rad motion in a random direction."""
    return np.concatenate([2e-3 * rng.normal(size=3), 2e-3 / L * rng.normal(size=3)])


def _rel(J: np.ndarray, J_true: np.ndarray) -> float:
    d = np.array([1, 1, 1, 1 / L, 1 / L, 1 / L])  # compare in px/m
    return float(np.linalg.norm((J - J_true) * d) / np.linalg.norm(J_true * d))


def test_converges_to_the_true_jacobian_of_a_linear_map():
    """Noiseless: with the default forgetting the prior is forgotten geometrically; without
    forgetting its weight falls as 1/k (the regularised least-squares solution)."""
    rng = np.random.default_rng(3)
    J_true = _true_jacobian(rng)
    J0 = 1.5 * J_true + 50.0 * rng.normal(size=J_true.shape)
    est, plain = RLSBroyden(J0, L), RLSBroyden(J0, L, forgetting=1.0)
    start = _rel(est.J, J_true)
    errs = []
    for _ in range(400):
        dx = _motion(rng)
        assert est.update(dx, J_true @ dx)
        plain.update(dx, J_true @ dx)
        errs.append(_rel(plain.J, J_true))
    assert est.updates == 400
    assert start > 0.4
    assert _rel(est.J, J_true) < 1e-6 * start
    # no forgetting: error ~ prior / (prior + information), about 1/k
    assert errs[399] < 0.02 * start
    assert errs[399] < 0.6 * errs[199] < 0.6**2 * errs[99]


def test_with_noise_it_averages_where_the_secant_update_does_not():
    """0.5 px noise on each image (so ~0.7 px on each feature change): RLS without forgetting
    ends far closer to the truth than the plain secant update on the same data."""
    rng = np.random.default_rng(5)
    J_true = _true_jacobian(rng)
    J0 = 1.5 * J_true
    est = RLSBroyden(J0, L, forgetting=1.0)
    secant = J0.copy()
    for _ in range(400):
        dx = _motion(rng)
        ds = J_true @ dx + rng.normal(0.0, 0.5 * np.sqrt(2), 16)
        est.update(dx, ds)
        secant = secant + np.outer(ds - secant @ dx, dx / (dx @ dx))
    assert _rel(est.J, J_true) < 0.05
    assert _rel(secant, J_true) > 4 * _rel(est.J, J_true)


def test_with_forgetting_it_tracks_a_changing_jacobian():
    """The Jacobian drifts from J_a to J_b over 300 steps, then stays: with forgetting
    (0.9) the estimate follows it; without, it lags behind with the old data."""
    rng = np.random.default_rng(7)
    J_a, J_b = _true_jacobian(rng), _true_jacobian(rng)
    track = RLSBroyden(J_a, L, forgetting=0.9)
    frozen = RLSBroyden(J_a, L, forgetting=1.0)
    errs = []
    for k in range(330):
        J = J_a + min(k / 300, 1.0) * (J_b - J_a)
        dx = _motion(rng)
        ds = J @ dx + rng.normal(0.0, 0.1, 16)
        track.update(dx, ds)
        frozen.update(dx, ds)
        if 100 <= k < 300:
            errs.append(_rel(track.J, J))
    assert max(errs) < 0.1  # follows the drift
    assert _rel(track.J, J_b) < 0.02
    assert _rel(frozen.J, J_b) > 5 * _rel(track.J, J_b)


def test_rotation_units_do_not_matter():
    """Rotations in mrad instead of rad (J's rotation columns / 1000, L x 1000): the same
    estimate in the same units, so the update mixes no metres with radians."""
    rng = np.random.default_rng(11)
    J_true = _true_jacobian(rng)
    scale = np.array([1, 1, 1, 1e-3, 1e-3, 1e-3])
    a = RLSBroyden(1.3 * J_true, L, forgetting=0.95)
    b = RLSBroyden(1.3 * J_true * scale, L * 1e-3, forgetting=0.95)
    for _ in range(40):
        dx = _motion(rng)
        ds = J_true @ dx + rng.normal(0.0, 0.5, 16)
        a.update(dx, ds)
        b.update(dx / scale, ds)
    np.testing.assert_allclose(b.J, a.J * scale, rtol=1e-8, atol=1e-10)


def test_small_steps_do_not_update_and_wind_up_is_bounded():
    rng = np.random.default_rng(13)
    J_true = _true_jacobian(rng)
    est = RLSBroyden(J_true, L, forgetting=0.8, min_step_m=1e-4)
    assert not est.update(np.array([5e-5, 0, 0, 0, 0, 0]), np.zeros(16))
    assert not est.update(np.array([0, 0, 0, 2e-5 / L, 0, 0]), np.zeros(16))
    assert not est.update(np.full(6, np.nan), np.zeros(16))
    assert est.updates == 0
    dx = np.array([2e-3, 0, 0, 0, 0, 0])  # only one direction excited
    for _ in range(200):
        assert est.update(dx, J_true @ dx)
    d = np.array([1, 1, 1, L, L, L])
    scaled = est.P / np.outer(d, d)
    assert np.linalg.eigvalsh(scaled).max() <= (1 / est.prior_step_m**2) * (1 + 1e-9)
    assert np.all(np.isfinite(est.J))


@pytest.mark.parametrize(
    "kw, exc, word",
    [
        ({"length_m": 0.0}, InvalidInputError, "length_m"),
        ({"forgetting": 0.0}, InvalidInputError, "forgetting"),
        ({"forgetting": 1.5}, InvalidInputError, "forgetting"),
        ({"prior_step_m": -1.0}, InvalidInputError, "prior_step_m"),
        ({"min_step_m": float("nan")}, InvalidInputError, "min_step_m"),
        ({"J0": np.zeros((4, 5))}, ShapeError, "(n, 6)"),
    ],
)
def test_bad_input(kw, exc, word):
    args = {"J0": np.zeros((4, 6)), "length_m": L}
    args.update(kw)
    with pytest.raises(exc, match=word.replace("(", r"\(").replace(")", r"\)")):
        RLSBroyden(**args)
