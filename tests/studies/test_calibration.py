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


def _cond(level, ratio, ci, diff=0.0, diff_ci=(0.0, 0.0), gj=0.0, to_exact=(1.0, 0.99, 1.01)):
    return {
        "level": level,
        "ratio_to_exact": to_exact[0],
        "ratio_to_exact_ci95": list(to_exact[1:]),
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
    assert c.verdict == "check" and "predicted 1 " in c.evidence and c.n == 40
    moved = [_cond(8.0, 4.0, [3.8, 4.2], to_exact=(1.8, 1.7, 1.9))]
    assert claims(_crafted(moved))[0].verdict == "check failed"
    # the ratio's own sampling spread (n = 40) is wider than the band, but it is the same
    # positions as the exact rig's: the paired ratio decides (the unpaired rule failed this)
    wide = [_cond(8.0, 2.04, [1.71, 2.44], to_exact=(1.004, 0.998, 1.01))]
    assert claims(_crafted(wide))[0].verdict == "check"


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


# -- the paper's goal pipeline, the baseline, taught basins --------------------------------


def _goal_points():
    from constrained_servo.robot.kinematics import KinematicState

    setup = robot("panda")
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    return kin.points_world(setup.points_tool)


def test_the_reconstructed_goal_is_the_true_goal_for_an_exact_rig():
    from constrained_servo.studies.calibration_pipeline import (
        BASELINES_M,
        reconstructed_goal,
        rig_with_baseline,
    )

    X = _goal_points()
    for pl in generate_rigs(robot("panda"), 3, 0, DEFAULT_GEOMETRY):
        for b in BASELINES_M:
            rig = rig_with_baseline(pl, b, DEFAULT_GEOMETRY)
            assert np.isclose(rig.baseline, b)
            s = rig.features(X)
            assert np.max(np.abs(reconstructed_goal(rig, s) - s)) < 1e-9


def test_a_wrong_rig_reconstructs_a_goal_other_than_the_direct_one():
    """Projected back through the same wrong rig, the triangulated goal lands nearer the true
    images than the direct goal (the true points through the wrong rig), and on them for a
    shift along the baseline (the rays still meet)."""
    from constrained_servo.geometry.camera import Camera
    from constrained_servo.geometry.stereo import StereoRig
    from constrained_servo.studies.calibration_pipeline import goal_map, right_camera_error

    X = _goal_points()
    rig = generate_rigs(robot("panda"), 1, 0, DEFAULT_GEOMETRY)[0].rig
    s = rig.features(X)
    for seed in range(4):
        for kind, level in (("translation", 10.0), ("rotation", 1.0), ("focal", 5.0)):
            wrong = right_camera_error(rig, kind, level, np.random.default_rng(seed))
            assert np.allclose(wrong.left.world_T_camera, rig.left.world_T_camera)
            rec = goal_map(rig, wrong, X, "reconstructed")(s)
            direct = goal_map(rig, wrong, X, "direct")(s)
            assert np.linalg.norm(rec - s) < np.linalg.norm(direct - s)
    wrong = right_camera_error(rig, "translation", 10.0, np.random.default_rng(3))
    assert np.isclose(np.linalg.norm(wrong.right.center - rig.right.center), 0.01)
    T = rig.right.world_T_camera.copy()
    T[:3, 3] += 0.01 * (rig.right.center - rig.left.center) / rig.baseline
    along = StereoRig(rig.left, Camera(rig.right.K, T, rig.right.width, rig.right.height))
    assert np.max(np.abs(goal_map(rig, along, X, "reconstructed")(s) - s)) < 1e-6
    assert np.max(np.abs(goal_map(rig, along, X, "direct")(s) - s)) > 1.0
    focal = right_camera_error(rig, "focal", 5.0, np.random.default_rng(0))
    assert np.isclose(abs(focal.right.K[0, 0] / rig.right.K[0, 0] - 1), 0.05)
    assert np.array_equal(focal.left.K, rig.left.K)


def test_the_depth_error_of_a_shift_is_amplified_by_z_over_b():
    """A right-camera shift delta along the baseline moves the triangulated goal by
    delta Z / b along the line of sight (first order; exact for a shift in the epipolar
    plane); random directions match the first-order prediction on average within
    ZB_TOLERANCE, and the error times b is the same at every baseline."""
    from constrained_servo.geometry.camera import Camera
    from constrained_servo.geometry.stereo import StereoRig
    from constrained_servo.studies.calibration_pipeline import (
        BASELINES_M,
        ZB_TOLERANCE,
        goal_depth_error,
        rig_with_baseline,
    )
    from constrained_servo.studies.rigs import perturb_rig

    X = _goal_points()
    pl = generate_rigs(robot("panda"), 1, 0, DEFAULT_GEOMETRY)[0]
    scaled = []
    for b in BASELINES_M:
        rig = rig_with_baseline(pl, b, DEFAULT_GEOMETRY)
        x = (rig.right.center - rig.left.center) / b
        T = rig.right.world_T_camera.copy()
        T[:3, 3] += 0.01 * x
        wrong = StereoRig(rig.left, Camera(rig.right.K, T, rig.right.width, rig.right.height))
        e = goal_depth_error(rig, wrong, X, "translation")
        Z = np.linalg.norm(X - 0.5 * (rig.left.center + rig.right.center), axis=1).mean()
        assert abs(e.along_sight_m / (0.01 * Z / b) - 1) < ZB_TOLERANCE
        assert abs(e.along_sight_m / e.predicted_m - 1) < 1e-6
        scaled.append(e.along_sight_m * b)
        rand = [
            goal_depth_error(
                rig, perturb_rig(rig, 0.0, 0.01, np.random.default_rng(k)), X, "translation"
            )
            for k in range(20)
        ]
        got = np.mean([abs(r.along_sight_m) for r in rand])
        pred = np.mean([abs(r.predicted_m) for r in rand])
        assert abs(got / pred - 1) < ZB_TOLERANCE
    assert np.ptp(scaled) < ZB_TOLERANCE * np.mean(scaled)


def _pipe_cond(goal, ratio, ci):
    return {
        "goal": goal,
        "baseline_m": 0.15,
        "level": 10.0,
        "ratio_perturbed_over_stereo": ratio,
        "ratio_perturbed_over_stereo_ci95": list(ci),
        "n": 12,
    }


def _pipeline(ratio, ci):
    return {
        "default_baseline_m": 0.15,
        "kinds": {
            "translation": {
                "unit": "mm",
                "levels": [3.0, 10.0],
                "conditions": [_pipe_cond(g, ratio, ci) for g in ("direct", "reconstructed")],
            }
        },
    }


def test_less_strict_calibration_is_contradicted_when_stereo_is_worse_than_the_perturbed_camera():
    from constrained_servo.studies.calibration import claims
    from constrained_servo.studies.calibration_pipeline import RATIO_MARGIN, less_strict_ruling

    worse = _pipeline(0.5, (0.4, 0.6))  # stereo twice the perturbed camera's error
    assert less_strict_ruling(worse, "reconstructed", RATIO_MARGIN).verdict == "contradicted"
    # inside 1 +- the margin: no practical advantage either
    same = _pipeline(1.02, (0.95, 1.08))
    assert less_strict_ruling(same, "reconstructed", RATIO_MARGIN).verdict == "contradicted"
    better = _pipeline(2.0, (1.6, 2.4))
    assert less_strict_ruling(better, "reconstructed", RATIO_MARGIN).verdict == (
        "reproduced qualitatively"
    )
    # the ruling the summary stores is the claim's
    s = _crafted([_cond(8.0, 2.2, [2.1, 2.3])])
    s.update(
        pipeline=worse,
        ratio_margin=RATIO_MARGIN,
        less_strict_calibration={
            g: dict(less_strict_ruling(worse, g, RATIO_MARGIN)._asdict())
            for g in ("direct", "reconstructed")
        },
    )
    new = [c for c in claims(s) if "less strict" in c.claim]
    assert len(new) == 2 and all(c.verdict == "contradicted" for c in new)


def test_the_summary_has_the_pipeline_baselines_basins_and_verdicts(summary):
    p = summary["pipeline"]
    assert {"0.15", "0.6"} <= set(p["exact"]) and p["baselines_m"] == [0.15, 0.6]
    assert set(p["kinds"]) == {"rotation", "translation", "focal"}
    for k in p["kinds"].values():
        goals = {(c["goal"], c["baseline_m"]) for c in k["conditions"]}
        assert goals == {(g, b) for g in ("direct", "reconstructed") for b in (0.15, 0.6)}
        for c in k["conditions"]:
            for key in ("ratio_perturbed_over_stereo", "ratio_other_over_stereo"):
                lo, hi = c[key + "_ci95"]
                assert lo <= c[key] <= hi
            assert set(c["laws"]) == {"left", "right", "stereo"}
    t = p["kinds"]["translation"]["conditions"]
    assert all(c["goal_depth_predicted_abs_m"] > 0 for c in t)
    # the wider rig, the smaller the goal's depth error (Z / b)
    d = {c["baseline_m"]: c["goal_depth_along_sight_abs_m"] for c in t if c["goal"] == "direct"}
    assert d[0.6] < 0.5 * d[0.15]
    b = summary["basins"]
    assert list(b["kinds"]) == [
        "exact",
        "rotation 1",
        "rotation 10",
        "translation 10",
        "translation 100",
        "focal 5",
        "focal 50",
    ]
    assert [d["stress"] for d in b["kinds"].values()] == [False] + [False, True] * 3
    for d in b["kinds"].values():
        for law in d["laws"].values():
            lo, hi = law["reached_ci95"]
            assert lo <= law["reached"] <= hi and 0 <= lo and hi <= 1
            assert 0 < law["straightness"] <= 1
    assert set(summary["less_strict_calibration"]) == {"direct", "reconstructed"}
    assert summary["ratio_margin"] == 0.1
    assert "Z / b" in summary["sentences"]["z_over_b"]


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--rotation-levels", "1,x"], "--rotation-levels"),
        (["--translation-levels", ""], "does not parse"),
        (["--focal-levels", "0"], "outside"),
        (["--baselines", "0.15,-0.3"], "--baselines"),
        (["--baselines", "0"], "--baselines"),
        (["--ratio-margin", "0"], "--ratio-margin"),
        (["--ratio-margin", "-0.1"], "--ratio-margin"),
    ],
)
def test_bad_pipeline_options_fail_before_any_trial(argv, match, tmp_path):
    with pytest.raises(InvalidInputError, match=match):
        run_study("calibration", [*argv, "--quick", "--out", str(tmp_path / "o"), "--no-progress"])
    assert not (tmp_path / "o" / "summary.json").exists()


def test_bad_pipeline_options_exit_2_with_one_line(tmp_path, capsys):
    from constrained_servo.cli import main

    rc = main(["study", "calibration", "--baselines", "0", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "--baselines" in err and not (tmp_path / "o" / "summary.json").exists()
