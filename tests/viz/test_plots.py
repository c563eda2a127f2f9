"""Figures of closed-loop runs: helpers checked against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from constrained_servo import Scenario, epipolar_residual, load_robot, make_controller, simulate
from constrained_servo.viz.plots import (
    _epipolar_segments,
    coinciding_pairs,
    plot_all,
    sampson_distance,
)


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


def test_coinciding_pairs(rng):
    a = rng.normal(size=(50, 3))
    pairs = coinciding_pairs({"a": a, "b": a + 1e-9, "c": a + 0.5, "d": a[:10]})
    assert [(p.a, p.b) for p in pairs] == [("a", "b")]
    assert pairs[0].max_difference == pytest.approx(1e-9, rel=1e-3)


def test_sampson_distance_matches_the_distance_to_the_manifold(panda, rng):
    """First-order distance vs the exact smallest feature change that zeroes h (scipy)."""
    F = panda.rig.F
    s = panda.rig.features(np.array([[0.5, 0.05, 0.3]])) + rng.normal(scale=0.8, size=4)
    d = sampson_distance(F, s)[0]
    res = minimize(
        lambda x: x @ x,
        np.zeros(4),
        method="SLSQP",
        constraints={"type": "eq", "fun": lambda x: epipolar_residual(F, s + x)},
        options={"ftol": 1e-14},
    )
    assert res.success
    assert d == pytest.approx(np.sqrt(res.fun), rel=1e-3)
    assert d > 0.05  # the noise moved the point off the manifold


def test_epipolar_segments_lie_on_the_line():
    line = np.array([0.3, -1.0, 120.0])
    seg = _epipolar_segments(line, 640, 480)
    np.testing.assert_allclose(np.column_stack([seg, np.ones(2)]) @ line, 0.0, atol=1e-9)
    steep = np.array([1.0, 0.01, -300.0])
    seg = _epipolar_segments(steep, 640, 480)
    np.testing.assert_allclose(np.column_stack([seg, np.ones(2)]) @ steep, 0.0, atol=1e-9)
    np.testing.assert_allclose(seg[:, 1], [0.0, 480.0])


def test_plot_all_writes_every_figure(panda, tmp_path):
    sc = Scenario.from_setup(panda, goal_noise_px=1.0, noise_px=0.1)
    traces = {
        law: simulate(sc, make_controller(panda, law), 40, record_measured=True)
        for law in ("left", "constrained")
    }
    paths = plot_all(traces, panda.rig, tmp_path, panda.joint_names)
    names = {p.stem for p in paths}
    assert names == {
        "image_trajectories",
        "tool_paths",
        "screws",
        "errors",
        "epipolar_residual",
        "joints",
    }
    for p in paths:
        assert p.stat().st_size > 10_000
