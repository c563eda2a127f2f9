"""The closed-form-vs-qp study on small sizes."""

from __future__ import annotations

import json

import pytest

from constrained_servo.studies import run_study


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("qp")
    assert (
        run_study(
            "closed-form-vs-qp",
            [
                "--positions",
                "2",
                "--steps",
                "120",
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


def test_without_active_limits_the_qp_matches_the_closed_form(summary):
    laws = summary["cases"]["limits inactive"]["laws"]
    assert laws["closed-form"]["mean_final_3d_error_m"] < 1e-6
    assert laws["qp"]["mean_final_3d_error_m"] == pytest.approx(
        laws["closed-form"]["mean_final_3d_error_m"], rel=1e-2, abs=1e-9
    )
    assert laws["qp"]["mean_iterations"] == pytest.approx(
        laws["closed-form"]["mean_iterations"], abs=1
    )


def test_a_goal_beyond_a_limit_needs_the_qp_and_its_joint_limit_task(summary):
    laws = summary["cases"]["goal beyond a limit"]["laws"]
    assert laws["closed-form"]["mean_final_3d_error_m"] > 1e-3  # stuck at the bound
    assert laws["closed-form"]["min_joint_limit_margin_rad"] >= 0.0
    assert laws["qp + joint-limits"]["mean_final_3d_error_m"] < 1e-5
    assert laws["qp + joint-limits"]["mean_final_margin_driven_joint_rad"] > 0.1
    for law in laws.values():
        assert law["min_joint_limit_margin_rad"] >= -1e-9  # nobody leaves the limits
        assert law["median_step_time_ms"] > 0
    # the closed form stuck at the bound is not at its goal; the QP with the limit task is
    assert laws["closed-form"]["outcomes"]["reached"] < 1.0
    assert laws["qp + joint-limits"]["outcomes"]["reached"] == 1.0


def test_every_case_and_law_is_reported(summary):
    assert set(summary["cases"]) == {"limits inactive", "goal near a limit", "goal beyond a limit"}
    for case in summary["cases"].values():
        assert set(case["laws"]) == {
            "closed-form",
            "closed-form + posture",
            "qp",
            "qp + posture",
            "qp + joint-limits",
            "pink",
        }


def test_pink_column_matches_the_qp_without_active_limits(summary):
    """Our task in pink.solve_ik poses the QP law's problem (same weighting, negligible
    damping): with no limit active it reaches the same goal in the same iterations."""
    laws = summary["cases"]["limits inactive"]["laws"]
    assert laws["pink"]["failures"] == 0
    assert laws["pink"]["mean_final_3d_error_m"] == pytest.approx(
        laws["qp"]["mean_final_3d_error_m"], rel=1e-2, abs=1e-9
    )
    assert laws["pink"]["mean_iterations"] == pytest.approx(laws["qp"]["mean_iterations"], abs=1)
    assert laws["pink"]["median_step_time_ms"] > 0


def test_qp_equals_closed_form_is_an_equivalence_with_n(summary):
    from constrained_servo.studies.closed_form_vs_qp import claims

    (c,) = claims(summary)
    assert c.verdict == "reproduced" and c.n == 2 and "TOST" in c.evidence
    assert summary["claims"][0]["n"] == 2
    assert "matches (TOST)" in summary["sentences"]["reading"]


def test_the_old_point_rule_passed_a_difference_the_equivalence_does_not():
    """The reading said 'matches' when the mean errors differed by under 0.1 mm, whatever
    the spread: two positions 0.09 mm apart in opposite directions are not equivalent."""
    from constrained_servo.studies.closed_form_vs_qp import claims

    laws = {
        "qp": {"final_3d_errors_m": [1.09e-3, 0.91e-3], "position_ids": [0, 1]},
        "closed-form": {"final_3d_errors_m": [1.0e-3, 1.0e-3], "position_ids": [0, 1]},
    }
    s = {"cases": {"limits inactive": {"laws": laws}}, "equivalence_margin_m": 1e-4}
    (c,) = claims(s)
    assert c.verdict == "not testable"


def test_a_margin_that_is_not_positive_fails_before_any_trial(tmp_path):
    from constrained_servo import InvalidInputError

    with pytest.raises(InvalidInputError, match="--margin"):
        run_study(
            "closed-form-vs-qp", ["--margin", "-1", "--out", str(tmp_path / "o"), "--no-progress"]
        )
    assert not (tmp_path / "o" / "summary.json").exists()
