"""The target study: registration, bad input, a tiny run, and claims that can fail."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from constrained_servo import InvalidInputError
from constrained_servo.cli.main import main as cli_main
from constrained_servo.studies import STUDIES
from constrained_servo.studies import target as t
from constrained_servo.studies import verdicts as vd
from constrained_servo.studies.common import robot
from constrained_servo.studies.suite import SIZES


def test_registered_in_the_studies_and_the_suite():
    assert STUDIES["target"] == "target" and "target" in SIZES


@pytest.mark.parametrize(
    "argv",
    [
        ["--extrinsic", "1:x"],
        ["--extrinsic", "1,10"],
        ["--extrinsic", "20:10"],
        ["--focal", "abc"],
        ["--focal=-2"],
        ["--distances", "1,,0"],
        ["--speeds", "fast"],
        ["--calibration-tol", "0"],
        ["--cancel-margin", "-0.001"],
        ["--endpoint-tol", "0"],
        ["--draws", "0"],
        ["--parts", "sideways"],
    ],
)
def test_bad_input_is_rc_2_before_any_trial(argv, tmp_path, monkeypatch, capsys):
    from constrained_servo.studies import framework

    class NoTrials:  # pragma: no cover - must not be used
        def __init__(self, *a, **k):
            raise AssertionError("trials started")

    monkeypatch.setattr(framework, "TrialRunner", NoTrials)
    rc = cli_main(["study", "target", *argv, "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "error" in err


def test_help_lists_the_options(capsys):
    rc = cli_main(["study", "target", "--help"])
    out = capsys.readouterr().out
    assert rc == 0 and "--extrinsic" in out and "--distances" in out


def test_parsers():
    assert t.parse_extrinsic("0:0,1:10") == [(0.0, 0.0), (1.0, 10.0)]
    assert t.parse_numbers("0,2.5", "--focal", 0, 20, "%") == [0.0, 2.5]
    with pytest.raises(InvalidInputError, match="--extrinsic"):
        t.parse_extrinsic("1;10")
    assert t.motion_speed("line:0.03,0.04,0") == pytest.approx(0.05)
    assert t.motion_speed("circle:0.04,8") == pytest.approx(2 * math.pi * 0.04 / 8)


def test_scaled_goal_puts_the_centroid_over_the_part():
    setup = robot("panda")
    spec = setup.target
    P = np.asarray(setup.points_tool, float)
    T1 = t.scaled_goal(spec, P, 1.0)
    np.testing.assert_allclose(T1, spec.tool_in_target)
    T0 = t.scaled_goal(spec, P, 0.0)
    c = T0[:3, :3] @ P.mean(axis=0) + T0[:3, 3]
    np.testing.assert_allclose(c[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(T0[:3, :3], spec.tool_in_target[:3, :3])


def test_focal_rig_scales_the_focal_lengths_only():
    rig = robot("panda").rig
    r = t.focal_rig(rig, 5.0)
    signs = {round(t.focal_rig(rig, 5.0, k).left.K[0, 0] / rig.left.K[0, 0], 9) for k in range(8)}
    assert signs == {0.95, 1.05}
    assert r.left.K[0, 0] == pytest.approx(1.05 * rig.left.K[0, 0])
    assert r.right.K[1, 1] == pytest.approx(1.05 * rig.right.K[1, 1])
    assert r.left.K[0, 2] == rig.left.K[0, 2]
    np.testing.assert_allclose(r.right.world_T_camera, rig.right.world_T_camera)


def test_a_tiny_run_writes_the_summary(tmp_path):
    out = tmp_path / "target"
    argv = ["--quick", "--positions", "1", "--draws", "2", "--epipolar-runs", "2"]
    argv += ["--out", str(out), "--no-progress", "--workers", "1"]
    assert cli_main(["study", "target", *argv]) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("static", "calibration", "moving", "epipolar", "claims"):
        assert key in s
    assert s["static"]["live_reached_n"] == 1
    cal = s["calibration"]
    # the fixed goal taught through the true cameras is reached at 2 deg / 20 mm ...
    assert cal["cells"]["2:20|1|fixed"]["error_m"] < 1e-4
    # ... the target-relative goal is not, and is better nearer the target
    far = cal["cells"]["2:20|1|target"]["error_m"]
    near = cal["cells"]["2:20|0|target"]["error_m"]
    assert far > 5e-3 and near < far
    mv = s["moving"]["motions"]["line:-0.03,0,0"]
    # without feed-forward the lag is about v/g; feed-forward removes most of it
    assert mv["no_ff_rms_mean_m"] == pytest.approx(mv["predicted_lag_m"], rel=0.25)
    assert mv["ff_rms_mean_m"] < 0.25 * mv["no_ff_rms_mean_m"]
    assert {c["verdict"] for c in s["claims"]} <= set(vd.VERDICTS)
    assert (out / "report.md").exists() and (out / "calibration.png").exists()


def _cal_summary(fixed: list[float], near: list[float], far: list[float]) -> dict:
    cells = {}
    for d, m, e in ((0.0, "fixed", fixed), (1.0, "fixed", fixed), (0.0, "target", near)):
        cells[f"2:20|{d:g}|{m}"] = {"errors_m": e}
    cells["2:20|1|target"] = {"errors_m": far}
    return {
        "calibration": {
            "cells": cells,
            "distances": [1.0, 0.0],
            "largest_extrinsic": "2:20",
            "largest_focal": 0.0,
            "calibration_tol_m": t.CALIBRATION_TOL_M,
            "cancel_margin_m": t.CANCEL_MARGIN_M,
            "endpoint_tol_m": t.ENDPOINT_TOL_M,
        }
    }


def test_calibration_verdicts_fail_on_false_data_and_pass_on_true_data():
    rng = np.random.default_rng(0)
    small = list(1e-5 + 1e-6 * rng.random(20))
    big = list(0.02 + 1e-3 * rng.random(20))
    good = _cal_summary(small, list(5e-4 + 1e-4 * rng.random(20)), big)
    bad = _cal_summary(big, big, small)
    assert t.calibration_ruling(good).verdict == vd.QUALITATIVE
    assert t.calibration_ruling(bad).verdict == vd.CONTRADICTED
    assert t.endpoint_ruling(good).verdict == vd.QUALITATIVE
    assert t.endpoint_ruling(bad).verdict == vd.CONTRADICTED


def test_lag_verdict_fails_when_the_lag_is_not_v_over_g():
    rng = np.random.default_rng(1)
    lag = 0.0075

    def summary(no_ff_ratio: float, ff_ratio: float) -> dict:
        return {
            "moving": {
                "motions": {
                    "line": {
                        "predicted_lag_m": lag,
                        "no_ff_rms_m": list(lag * (no_ff_ratio + 0.01 * rng.standard_normal(10))),
                        "ff_rms_m": list(lag * (ff_ratio + 0.01 * rng.standard_normal(10))),
                    }
                }
            }
        }

    assert t.lag_ruling(summary(1.0, 0.05)).verdict == vd.QUALITATIVE
    assert t.lag_ruling(summary(2.0, 0.05)).verdict == vd.CHECK_FAILED
    assert t.lag_ruling(summary(1.0, 0.9)).verdict == vd.CONTRADICTED


def test_epipolar_verdict_can_pass_and_fail():
    rng = np.random.default_rng(2)
    raw = 1e-3 + 1e-5 * rng.standard_normal(20)
    jit = 0.3 + 0.001 * rng.standard_normal(20)

    def summary(err: np.ndarray, jitter: np.ndarray) -> dict:
        e = {
            "raw_error_m": list(raw),
            "corrected_error_m": list(err),
            "raw_jitter": list(jit),
            "corrected_jitter": list(jitter),
        }
        return {"epipolar": {"constrained": e}}

    assert t.epipolar_ruling(summary(raw * 0.5, jit * 0.5), "constrained").verdict == vd.QUALITATIVE
    assert t.epipolar_ruling(summary(raw, jit), "constrained").verdict == vd.CONTRADICTED
