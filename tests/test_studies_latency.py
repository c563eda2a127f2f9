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
    c = StereoServoController(s.model, s.tool_frame, rig, s.points_tool, law="stereo", gain=gain,
                              dt=0.005, damping=s.damping)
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
    assert run_study("latency", ["--quick", "--out", str(out), "--workers", "1",
                                 "--no-progress"]) == 0
    return json.loads((out / "summary.json").read_text())


def test_summary_has_intervals_and_the_gain_falls_with_latency(summary):
    for c in summary["grid"]:
        lo, hi = c["overshoot_ci95"]
        assert lo <= c["overshoot"] <= hi
    no_pred = [g for g in summary["stable_gain"] if not g["predict"]]
    assert no_pred[0]["latency_s"] < no_pred[-1]["latency_s"]
    assert no_pred[-1]["stable_gain"] < no_pred[0]["stable_gain"]
    assert 0.5 < no_pred[-1]["stable_gain"] / no_pred[-1]["theory_gain"] < 1.5
