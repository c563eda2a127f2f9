"""The calibration study on tiny sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from constrained_servo import InvalidInputError
from constrained_servo.studies import run_study
from constrained_servo.studies.calibration import believed_rig
from constrained_servo.studies.common import robot
from constrained_servo.studies.mono_vs_stereo import DEFAULT_GEOMETRY
from constrained_servo.studies.rigs import generate_rigs


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal")
    assert (
        run_study(
            "calibration",
            ["--quick", "--out", str(out), "--workers", "1", "--no-progress", "--force"],
        )
        == 0
    )
    return json.loads((out / "summary.json").read_text())


def test_every_statistic_has_an_interval_containing_it(summary):
    for kind in summary["kinds"].values():
        for pts in kind["goals"].values():
            for p in pts:
                for key in ("ratio_mono_over_stereo", "gj_ratio"):
                    lo, hi = p[key + "_ci95"]
                    assert lo <= p[key] <= hi
                for law in p["laws"].values():
                    lo, hi = law["error_3d_m_mean_ci95"]
                    assert lo <= law["error_3d_m_mean"] <= hi


def test_3d_error_grows_with_the_focal_error_for_a_modelled_goal(summary):
    pts = summary["kinds"]["focal"]["goals"]["modelled"]
    small, large = pts[0]["laws"]["stereo"], pts[-1]["laws"]["stereo"]
    assert pts[0]["level"] < pts[-1]["level"]
    assert large["error_3d_m_mean"] > 2 * small["error_3d_m_mean"]


def test_exact_rig_laws_coincide_and_estimated_f_separates_them(summary):
    assert summary["exact"]["gj_ratio"] < 1e-12
    f = summary["kinds"]["fundamental"]["goals"]["taught"]
    assert all(p["gj_ratio"] > 1e-6 for p in f)
    # more correspondences, a better F: G J shrinks
    assert f[-1]["gj_ratio"] < f[0]["gj_ratio"]


def test_believed_rig_has_the_asked_focal_error():
    rig = generate_rigs(robot("panda"), 1, 0, DEFAULT_GEOMETRY)[0].rig
    wrong = believed_rig(rig, "focal", 5.0, np.random.default_rng(0), np.zeros(3), 0.5)
    for a, b in ((rig.left, wrong.left), (rig.right, wrong.right)):
        assert np.isclose(abs(b.K[0, 0] / a.K[0, 0] - 1), 0.05)
        assert np.allclose(a.world_T_camera, b.world_T_camera)


def test_estimated_f_is_close_to_the_true_one_with_many_points():
    rig = generate_rigs(robot("panda"), 1, 0, DEFAULT_GEOMETRY)[0].rig
    est = believed_rig(
        rig, "fundamental", 200, np.random.default_rng(1), np.array([0.5, 0, 0.4]), 0.1
    )
    F, Fe = rig.F, est.F
    assert min(np.linalg.norm(F - Fe), np.linalg.norm(F + Fe)) < 0.05


@pytest.mark.parametrize(
    "argv",
    [
        ["--steps", "0"],
        ["--goal-noise", "-1"],
        ["--steps", "x"],
        ["--positions", "0"],
        ["--workers", "0"],
    ],
)
def test_bad_options_fail_before_any_trial(argv, tmp_path):
    with pytest.raises(InvalidInputError):
        run_study("calibration", [*argv, "--out", str(tmp_path / "o"), "--no-progress"])
    assert not (tmp_path / "o" / "summary.json").exists()


def test_output_folder_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InvalidInputError, match="is a file"):
        run_study("calibration", ["--quick", "--out", str(f)])


def _cond(level, ratio, ci, diff=0.0, diff_ci=(0.0, 0.0), gj=0.0):
    return {
        "level": level,
        "ratio_mono_over_stereo": ratio,
        "ratio_mono_over_stereo_ci95": ci,
        "constrained_minus_stacked_abs_m": diff,
        "constrained_minus_stacked_abs_m_ci95": list(diff_ci),
        "gj_ratio": gj,
        "n": 40,
        "n_pairs": 40,
    }


def _crafted(taught_f, modelled=None):
    exact = _cond(0.0, 2.2, [2.0, 2.4], 1e-13, (0.0, 2e-13), 1e-16)
    kinds = {"fundamental": {"label": "F", "unit": "N", "goals": {"taught": taught_f}}}
    if modelled:
        kinds["focal"] = {
            "label": "focal",
            "unit": "%",
            "goals": {"modelled": modelled, "taught": modelled},
        }
    return {"exact": exact, "kinds": kinds, "equivalence_margin_m": 1e-4}


def test_largest_f_error_is_the_fewest_correspondences():
    """Bug: the largest-error condition of F was N = 200 correspondences, the smallest error."""
    from constrained_servo.studies.calibration import claims, largest_error

    pts = [
        _cond(8.0, 2.2, [2.0, 2.4], 8e-4, (6e-4, 1e-3), 0.03),
        _cond(200.0, 2.2, [2.0, 2.4], 2e-5, (1e-5, 3e-5), 8e-4),
    ]
    assert largest_error("fundamental", pts)["level"] == 8.0
    assert largest_error("focal", [_cond(1.0, 1, [1, 1]), _cond(5.0, 1, [1, 1])])["level"] == 5.0
    cs = claims(_crafted(pts))
    assert "fundamental 8 N" in cs[0].evidence and "200" not in cs[0].evidence
    differ = cs[-1]
    assert "N = 8 " in differ.evidence and differ.verdict == "reproduced qualitatively"


def test_taught_goal_claim_is_a_check_not_a_finding():
    """The taught-goal ratio equals the exact rig's by construction: 'check', never
    'reproduced' (the old rule), and 'check failed' when it leaves the prediction's band."""
    from constrained_servo.studies.calibration import claims

    same = [_cond(8.0, 2.2, [2.1, 2.3])]
    c = claims(_crafted(same))[0]
    assert c.verdict == "check" and "predicted 2.2" in c.evidence and c.n == 40
    moved = [_cond(8.0, 4.0, [3.8, 4.2])]
    assert claims(_crafted(moved))[0].verdict == "check failed"


def test_modelled_goal_claim_checks_the_direction_of_every_condition():
    from constrained_servo.studies.calibration import claims

    f = [_cond(8.0, 2.2, [2.1, 2.3])]
    above = [_cond(1.0, 1.2, [1.15, 1.4]), _cond(5.0, 1.3, [1.2, 1.6])]
    below = [_cond(1.0, 1.2, [1.15, 1.4]), _cond(5.0, 0.6, [0.4, 0.8])]
    assert claims(_crafted(f, above))[1].verdict == "reproduced qualitatively"
    # the old rule looked at the interval only, not at the largest-error condition's direction
    assert claims(_crafted(f, below))[1].verdict == "contradicted"
    # a ratio above 1 by less than the practical margin is no advantage (the old rule:
    # "reproduced qualitatively", the interval excluded 1)
    tiny = [_cond(1.0, 1.2, [1.15, 1.4]), _cond(5.0, 1.05, [1.02, 1.08])]
    assert claims(_crafted(f, tiny))[1].verdict == "contradicted"
    edge = [_cond(1.0, 1.2, [1.15, 1.4]), _cond(5.0, 1.3, [1.05, 1.6])]
    assert claims(_crafted(f, edge))[1].verdict == "not testable"


def test_the_error_figure_plots_the_law_a_right_camera_error_moves():
    """The figure plotted the left law only, for errors of the right camera (which leave the
    left law untouched): both monocular laws now, stereo and constrained."""
    from constrained_servo.studies.calibration import KINDS, figure_laws

    for kind, (label, _, _) in KINDS.items():
        laws = figure_laws(kind)
        assert {"stereo", "constrained"} <= set(laws)
        if label.startswith("right-camera"):
            assert "right" in laws and "left" in laws
    assert "left" not in figure_laws("fundamental") and "right" not in figure_laws("fundamental")


def test_a_tiny_law_difference_with_estimated_f_is_not_a_difference():
    from constrained_servo.studies.calibration import claims

    f = [_cond(8.0, 2.2, [2.1, 2.3], 3e-9, (2e-9, 4e-9), 0.01)]
    assert claims(_crafted(f))[-1].verdict == "contradicted"  # below the 0.1 mm margin


def test_reconciling_sentence_is_computed_from_the_numbers(summary):
    txt = summary["sentences"]["few_correspondences"]
    p = summary["kinds"]["fundamental"]["goals"]["taught"][0]
    assert f"{1e3 * p['constrained_minus_stacked_abs_m']:.2g} mm" in txt and "G J = 0" in txt


@pytest.mark.parametrize("margin", ["0", "-0.001"])
def test_a_margin_that_is_not_positive_fails_before_any_trial(margin, tmp_path):
    with pytest.raises(InvalidInputError, match="--margin"):
        run_study(
            "calibration",
            ["--quick", "--margin", margin, "--out", str(tmp_path / "o"), "--no-progress"],
        )
    assert not (tmp_path / "o" / "summary.json").exists()


def test_law_difference_sentences_test_equivalence_not_significance(summary):
    """'The interval excludes 0: significant' called a micrometre gap a difference; the
    sentence is now TOST against the margin."""
    for key, text in summary["sentences"].items():
        if "/" in key:
            assert (
                "TOST against ±0.1 mm" in text
                and "significant at 95 % " not in text[text.index("Constrained - stacked") :]
            )


def test_every_condition_says_how_its_runs_ended(summary):
    from constrained_servo.loops.simulation import REACHED_3D_M
    from constrained_servo.studies.trials import OUTCOMES

    conds = [p for k in summary["kinds"].values() for pts in k["goals"].values() for p in pts]
    for p in [summary["exact"], *conds]:
        for law in p["laws"].values():
            o = law["outcomes"]
            assert o["n"] == law["n"]
            assert sum(o[k.replace(" ", "_")] for k in OUTCOMES) == pytest.approx(1.0)
            r = o["reached_runs"]
            assert r["n"] == round(o["reached"] * o["n"])
            if r["n"]:  # the reached runs' statistics are of runs within the tolerance
                assert r["mean_3d_error_m"] <= REACHED_3D_M
