"""The constrained-vs-stacked study on small sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from constrained_servo.studies import run_study


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("cvs")
    assert (
        run_study(
            "constrained-vs-stacked",
            [
                "--positions",
                "3",
                "--steps",
                "40",
                "--large-noise",
                "2",
                "--out",
                str(out),
                "--workers",
                "1",
                "--no-progress",
            ],
        )
        == 0
    )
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


def test_claims_are_ruled_with_their_sample_size(summary):
    from constrained_servo.studies.constrained_vs_stacked import claims
    from constrained_servo.studies.verdicts import VERDICTS

    cs = claims(summary)
    assert len(cs) == 3
    assert all(c.verdict in VERDICTS and c.n == 3 for c in cs)
    # true by construction with the exact F: a check, never "reproduced"
    assert cs[0].verdict == "check" and cs[0].kind == "check" and "TOST" in cs[0].evidence
    assert cs[1].verdict == "check" and "predicted 0" in cs[1].evidence
    assert summary["claims"][0]["n"] == 3


def _variant(stacked, constrained, **extra):
    d = np.asarray(constrained) - np.asarray(stacked)
    row = {
        "errors_3d_stacked_m": list(stacked),
        "errors_3d_constrained_m": list(constrained),
        "position_ids": list(range(len(stacked))),
        "positions_ok": len(stacked),
        "max_abs_difference_m": float(np.abs(d).max()),
        "mean_difference_m": float(d.mean()),
        "mean_difference_m_ci95": [float(d.min()), float(d.max())],
        "mean_gj_ratio": 0.0,
        "goal_sampson_rms_px": 1.0,
    }
    row.update(extra)
    return row


def _summary(paper, corrected=None):
    t = {"paper (noise)": paper}
    if corrected is not None:
        t["goal corrected"] = corrected
    return {"variants": t, "equivalence_margin_m": 1e-4, "noise_px": 0.05, "seed": 0}


def test_a_tiny_consistent_gap_is_equivalence_not_a_difference():
    from constrained_servo.studies.constrained_vs_stacked import claims
    from constrained_servo.studies.stats import compare_sentence, difference_ci

    rng = np.random.default_rng(0)
    es = rng.uniform(3e-3, 8e-3, 30)
    ec = es + rng.normal(3e-9, 1e-9, 30)  # 3e-6 mm
    # the old sentence called this gap significant
    assert compare_sentence("c", "s", difference_ci(ec, es), "e").significant
    assert claims(_summary(_variant(es, ec)))[0].verdict == "check"


def test_a_small_maximum_is_not_enough_for_equivalence():
    """The old rule passed on max |difference| < 0.1 mm; three noisy differences do not
    show equivalence within the margin."""
    from constrained_servo.studies.constrained_vs_stacked import claims

    es = np.array([5e-3, 6e-3, 7e-3])
    row = _variant(es, es + np.array([9e-5, -9e-5, 9e-5]))
    assert row["max_abs_difference_m"] < 1e-4  # the old rule's "well under 1 mm"
    c = claims(_summary(row))[0]
    assert c.verdict == "not testable" and c.n == 3


def test_the_goal_correction_needs_a_benefit_beyond_the_margin():
    from constrained_servo.studies.constrained_vs_stacked import claims

    rng = np.random.default_rng(2)
    es = rng.uniform(3e-3, 8e-3, 20)
    raw = _variant(es, es)
    tiny = _variant(es - 1.6e-7, es - rng.normal(1.6e-7, 1e-8, 20), goal_sampson_rms_px=0.0)
    c = claims(_summary(raw, tiny))[-1]
    # J^T G^T = 0: no practical effect is the identity holding, a check (not "contradicted")
    assert "a priori correction" in c.claim and c.verdict == "check" and c.n == 20
    assert "J^T G^T = 0" in c.why and "smaller than the margin" in c.evidence
    big = _variant(es - 1e-3, es - rng.normal(1e-3, 1e-4, 20), goal_sampson_rms_px=0.0)
    assert claims(_summary(raw, big))[-1].verdict == "check failed"


@pytest.mark.parametrize("margin", ["0", "-1e-4"])
def test_a_margin_that_is_not_positive_fails_before_any_trial(margin, tmp_path):
    from constrained_servo import InvalidInputError

    with pytest.raises(InvalidInputError, match="--margin"):
        run_study(
            "constrained-vs-stacked",
            ["--margin", margin, "--out", str(tmp_path / "o"), "--no-progress", "--workers", "1"],
        )
    assert not (tmp_path / "o" / "summary.json").exists()


def test_every_variant_says_how_its_runs_ended(summary):
    from constrained_servo.loops.simulation import REACHED_3D_M
    from constrained_servo.studies.trials import OUTCOMES

    for v in summary["variants"].values():
        for law, errors in (
            ("stereo", v["errors_3d_stacked_m"]),
            ("constrained", v["errors_3d_constrained_m"]),
        ):
            o = v["outcomes"][law]
            assert o["n"] == len(errors) == v["positions_ok"]
            assert sum(o[k.replace(" ", "_")] for k in OUTCOMES) == pytest.approx(1.0)
            assert o["all_runs"]["mean_3d_error_m"] == pytest.approx(np.mean(errors))
            if o["reached_runs"]["n"]:
                assert o["reached_runs"]["mean_3d_error_m"] <= REACHED_3D_M
