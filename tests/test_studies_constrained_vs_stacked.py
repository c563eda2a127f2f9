"""The constrained-vs-stacked study on small sizes."""

from __future__ import annotations

import json

import pytest

from constrained_servo.studies import run_study


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("cvs")
    assert run_study("constrained-vs-stacked",
                     ["--positions", "3", "--steps", "40", "--large-noise", "2", "--out", str(out),
                      "--workers", "1", "--no-progress"]) == 0
    return json.loads((out / "summary.json").read_text())


def test_precise_detection_leaves_the_laws_well_under_a_millimetre_apart(summary):
    v = summary["variants"]["paper (noise)"]
    assert summary["noise_px"] == 0.05
    assert v["max_abs_difference_m"] < 1e-4
    assert len(v["errors_3d_stacked_m"]) == 3 and v["positions_ok"] == 3
    assert summary["well_under_1mm"] is True


def test_noiseless_laws_are_identical_and_gj_vanishes(summary):
    v = summary["variants"]["noiseless"]
    assert v["max_abs_difference_m"] < 1e-12
    assert v["mean_gj_ratio"] < 1e-12


def test_the_laws_differ_more_where_g_j_is_not_zero(summary):
    t = summary["variants"]
    paper = t["paper (noise)"]
    for name in ("desired J", "miscalibrated rig", "noise 2 px"):
        assert t[name]["mean_gj_ratio"] > 10 * paper["mean_gj_ratio"], name
        assert t[name]["mean_abs_difference_m"] > 10 * paper["mean_abs_difference_m"], name


def test_goal_correction_puts_the_goal_on_the_manifold(summary):
    t = summary["variants"]
    assert t["paper (noise)"]["goal_sampson_rms_px"] > 0.1
    assert t["goal corrected"]["goal_sampson_rms_px"] < 1e-6
