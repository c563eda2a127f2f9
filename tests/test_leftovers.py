"""Leftovers seen on a fresh clone: the replay clock, the plots' legends and notes, proxsuite."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from constrained_servo import load_robot
from constrained_servo.loops.simulation import Scenario, make_controller, simulate
from constrained_servo.viz import find_chromium
from constrained_servo.viz._meshcat import scene_html
from constrained_servo.viz.replay import build_replay


@pytest.mark.skipif(find_chromium() is None, reason="needs Chromium")
def test_a_replay_that_played_to_the_end_reads_its_end(tmp_path):
    from constrained_servo.viz.browser import page_dom

    setup = load_robot("panda")
    # 5 steps (0.1 s): headless Chromium's virtual time issues animation frames only while it
    # spends real time, a few hundred virtual ms of them, so a longer run may stop mid-play
    tr = simulate(Scenario.from_setup(setup), make_controller(setup, "constrained"), 5)
    replay = build_replay(setup, {"constrained": tr}, meshes=None)
    page = tmp_path / "replay.html"
    page.write_text(
        scene_html(
            replay.window,
            "t",
            replay.legend,
            progressive=[p._asdict() for p in replay.progressive],
            duration=replay.duration,
        )
    )
    # played (no #t=), for much longer than its 0.1 s: meshcat rewinds its actions at the end
    dom = page_dom(page, at=None, settle_ms=3000)
    readout = re.search(r'<div id="cs-time"[^>]*>([^<]*)</div>', dom).group(1)
    assert readout == f"t = {replay.duration:.2f} s / {replay.duration:.2f} s", readout


@pytest.fixture(scope="module")
def demo_traces():
    """The demo's kinematic scenario: every closed-form law, noise 0.1 px, goal noise 1 px."""
    setup = load_robot("panda")
    sc = Scenario.from_setup(setup, goal_noise_px=1.0, noise_px=0.1)
    return setup, {
        law: simulate(sc, make_controller(setup, law, gain=3.0), 150, record_measured=True)
        for law in ("left", "right", "stereo", "constrained")
    }


def _captured(monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    from constrained_servo.viz import plots

    figs = []
    real = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: (figs.append(fig), real(fig, path))[1])
    return plots, figs


def test_the_scene_panel_has_a_legend_with_the_robot_base(tmp_path, monkeypatch, demo_traces):
    plots, figs = _captured(monkeypatch)
    setup, traces = demo_traces
    plots.plot_tool_paths(traces, tmp_path / "p.png", setup.rig)
    scene = next(ax for ax in figs[-1].axes if ax.get_title().startswith("in the scene"))
    assert scene.get_legend() is not None
    assert "robot base" in [t.get_text() for t in scene.get_legend().get_texts()]


def test_the_epipolar_plot_says_why_its_curves_coincide(tmp_path, monkeypatch, demo_traces):
    plots, figs = _captured(monkeypatch)
    setup, traces = demo_traces
    plots.plot_epipolar_residual(traces, setup.rig, tmp_path / "e.png")
    note = " ".join(t.get_text() for t in figs[-1].texts).replace("\n", " ")
    assert "the 4 curves coincide" in note and "same seed in every run" in note
    # without recorded measurements the curves are the true projections: no such claim
    bare = {k: dataclasses.replace(t, extra={}) for k, t in traces.items()}
    plots.plot_epipolar_residual(bare, setup.rig, tmp_path / "e2.png")
    assert "same seed" not in " ".join(t.get_text() for t in figs[-1].texts)


# -- proxsuite called directly ---------------------------------------------------------------
def _pinned_at_zero(seed):
    """A feasible QP whose only feasible point is x = 0 (G x <= 0 and -G x <= 0, G invertible),
    with a large linear cost: ProxQP's default certificate calls some of these infeasible."""
    from constrained_servo.qp.problem import QPProblem

    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 9))
    A = rng.normal(size=(n, n))
    q = 10 ** rng.uniform(0, 4) * rng.normal(size=n)
    G = rng.normal(size=(n, n))
    return QPProblem(
        A @ A.T + 1e-3 * np.eye(n),
        q,
        G=np.vstack([G, -G]),
        h=np.zeros(2 * n),
        lb=-np.ones(n),
        ub=np.ones(n),
    )


@pytest.mark.parametrize("seed", [10, 52, 82, 85])
def test_proxsuite_agrees_that_a_single_feasible_point_is_feasible(seed):
    from constrained_servo import qp

    pytest.importorskip("proxsuite")
    p = _pinned_at_zero(seed)
    ref = qp.make_backend("daqp").solve(p.copy())
    sol = qp.make_backend("proxsuite").solve(p.copy())
    assert sol.status == "solved"
    np.testing.assert_allclose(sol.x, ref.x, atol=1e-7)
    np.testing.assert_allclose(sol.x, 0.0, atol=1e-7)


def test_proxsuite_still_reports_an_infeasible_qp():
    from constrained_servo import qp
    from constrained_servo.exceptions import InfeasibleProblemError
    from constrained_servo.qp.problem import QPProblem

    pytest.importorskip("proxsuite")
    n = 3  # x <= -1 and x >= 1
    p = QPProblem(np.eye(n), np.ones(n), G=np.vstack([np.eye(n), -np.eye(n)]), h=-np.ones(2 * n))
    with pytest.raises(InfeasibleProblemError):
        qp.make_backend("proxsuite").solve(p)
