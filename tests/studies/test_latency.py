"""The latency study and its delayed loop on tiny sizes."""

from __future__ import annotations

import json
import math

import pytest

from constrained_servo.controller.controller import StereoServoController
from constrained_servo.studies import run_study
from constrained_servo.studies.common import robot
from constrained_servo.studies.delayed_loop import delayed_servo
from constrained_servo.studies.latency import theory_gain
from constrained_servo.studies.mono_vs_stereo import DEFAULT_GEOMETRY
from constrained_servo.studies.rigs import generate_rigs


@pytest.fixture(scope="module")
def rig():
    return generate_rigs(robot("panda"), 1, 0, DEFAULT_GEOMETRY)[0].rig


def _run(rig, gain, latency, predict=False, rate=60.0, duration=1.5):
    s = robot("panda")
    c = StereoServoController(
        s.model,
        s.tool_frame,
        rig,
        s.points_tool,
        law="stereo",
        gain=gain,
        dt=0.005,
        damping=s.damping,
    )
    return delayed_servo(s, c, rig, duration, rate, latency, predict)


def test_theory_gain_is_pi_over_two_tau():
    assert math.isclose(theory_gain(0.1, 10.0), math.pi / 2 / 0.15)


def test_delay_beyond_the_theory_gain_is_unstable_and_below_it_stable(rig):
    g = theory_gain(0.1, 60.0)
    assert _run(rig, 0.6 * g, 0.1).stable()
    assert not _run(rig, 1.6 * g, 0.1).stable()


def test_prediction_removes_the_delay_of_a_perfect_model(rig):
    g = 1.6 * theory_gain(0.1, 60.0)
    assert _run(rig, g, 0.1, predict=True).stable()


def test_latency_adds_overshoot(rig):
    assert _run(rig, 8.0, 0.1).overshoot > _run(rig, 8.0, 0.0).overshoot + 0.05


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("lat")
    assert (
        run_study("latency", ["--quick", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    )
    return json.loads((out / "summary.json").read_text())


def test_summary_has_intervals_and_the_gain_falls_with_latency(summary):
    for c in summary["grid"]:
        lo, hi = c["overshoot_ci95"]
        assert lo <= c["overshoot"] <= hi
    no_pred = [g for g in summary["stable_gain"] if not g["predict"]]
    assert no_pred[0]["latency_s"] < no_pred[-1]["latency_s"]
    assert no_pred[-1]["stable_gain"] < no_pred[0]["stable_gain"]
    assert 0.5 < no_pred[-1]["stable_gain"] / no_pred[-1]["theory_gain"] < 1.5


def test_a_search_that_ends_at_exp_log_cap_is_at_the_cap():
    """Bug: 199.99999999999991 (= exp(log(200))) read as below the 200 /s cap."""
    from constrained_servo.studies.latency import GAIN_RANGE, at_cap, search_resolution

    top = math.exp(math.log(GAIN_RANGE[1]))
    assert top < GAIN_RANGE[1] and at_cap(top, 7) and at_cap(top, 3)
    below = math.exp(math.log(GAIN_RANGE[1]) - search_resolution(7))  # one bracket lower
    assert not at_cap(below, 7) and not at_cap(100.0, 7) and not at_cap(math.nan, 7)


def test_the_summary_counts_searches_at_the_cap(summary):
    pred = [g for g in summary["stable_gain"] if g["predict"]]
    # a perfect predictor removes the delay: those searches end at the cap
    assert any(g["at_search_cap"] > 0 and g["censored"] for g in pred)
    assert all(g["n"] == summary["positions"] for g in summary["stable_gain"])


def _gain_summary(gain, ci, at_cap_fraction, latency=0.01):
    th = theory_gain(latency, 60.0)
    cell = {
        "latency_s": latency,
        "predict": False,
        "rate_hz": 60.0,
        "theory_gain": th,
        "stable_gain": gain * th,
        "stable_gain_ci95": [ci[0] * th, ci[1] * th],
        "n": 6,
        "at_search_cap": at_cap_fraction,
    }
    cell["censored"] = at_cap_fraction > 0 or ci[1] * th >= 199.9
    return {"stable_gain": [cell], "theory_band": [0.5, 2.0]}


def test_a_censored_interval_gets_no_passing_verdict():
    """Bug: 1.94 x the theory with the interval reaching the cap was 'reproduced
    qualitatively' (the old rule looked at the point estimate, 0.5 < 1.94 < 2)."""
    from constrained_servo.studies.latency import claims

    th = theory_gain(0.01, 60.0)
    s = _gain_summary(1.94, (1.5, 200.0 / th), 0.5)
    (c,) = claims(s)
    assert c.verdict == "not testable" and "censored" in c.evidence and c.n == 6
    assert "10 ms" in c.claim


def test_the_theory_claim_judges_the_whole_interval():
    from constrained_servo.studies.latency import claims

    assert claims(_gain_summary(0.9, (0.8, 1.1), 0.0))[0].verdict == "reproduced"
    # the point estimate inside the old factor-2 window, the interval not
    assert claims(_gain_summary(1.8, (1.2, 2.6), 0.0))[0].verdict == "not testable"
    assert claims(_gain_summary(3.0, (2.5, 3.5), 0.0, 0.1))[0].verdict == "contradicted"
