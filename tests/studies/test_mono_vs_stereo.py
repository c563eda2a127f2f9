"""The mono-vs-stereo study and the helpers it rests on (small sizes, seeded)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from constrained_servo import Scenario, UnknownNameError, make_controller, simulate
from constrained_servo.cli import main as cli_main
from constrained_servo.studies import STUDIES, run_study
from constrained_servo.studies.fitting import fit_error_distributions
from constrained_servo.studies.loop import servo
from constrained_servo.studies.rigs import (
    RigGeometry,
    generate_rigs,
    perturb_rig,
    with_rig,
    workspace_view,
)

REPO = Path(__file__).resolve().parents[2]
LAW_KEYS = {"mean_3d_error_m", "var_3d_error_m2", "errors_3d_m", "mean_2d_error_px"}


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("mvs")
    code = run_study(
        "mono-vs-stereo",
        [
            "--positions",
            "8",
            "--seed",
            "3",
            "--out",
            str(out),
            "--workers",
            "1",
            "--no-progress",
            "--sweep-positions",
            "3",
        ],
    )
    return code, out, json.loads((out / "summary.json").read_text())


def test_summary_has_the_prescribed_keys(small_study):
    code, _, s = small_study
    assert code == 0
    assert s["positions"] == 8 and s["seed"] == 3 and s["goal_noise_px"] == 1.0
    assert set(s["laws"]) == {"left", "right", "stereo", "constrained"}
    for law in s["laws"].values():
        assert LAW_KEYS <= set(law)
        assert len(law["errors_3d_m"]) == 8
        assert law["mean_3d_error_m"] == pytest.approx(np.mean(law["errors_3d_m"]), rel=1e-12)
        assert law["var_3d_error_m2"] == pytest.approx(
            np.var(law["errors_3d_m"], ddof=1), rel=1e-12
        )
    pooled = s["laws"]["left"]["errors_3d_m"] + s["laws"]["right"]["errors_3d_m"]
    assert s["mono_pooled"]["mean_3d_error_m"] == pytest.approx(np.mean(pooled), rel=1e-12)
    assert s["mono_pooled"]["var_3d_error_m2"] == pytest.approx(np.var(pooled, ddof=1), rel=1e-12)


def test_stereo_beats_each_camera_in_3d_but_not_in_2d(small_study):
    _, _, s = small_study
    laws = s["laws"]
    assert laws["stereo"]["mean_3d_error_m"] < laws["left"]["mean_3d_error_m"]
    assert laws["stereo"]["mean_3d_error_m"] < laws["right"]["mean_3d_error_m"]
    assert laws["stereo"]["mean_2d_error_px"] > s["mono_pooled"]["mean_2d_error_px"]
    assert s["ratio_mono_over_stereo"] == pytest.approx(
        s["mono_pooled"]["mean_3d_error_m"] / laws["stereo"]["mean_3d_error_m"]
    )
    assert 1.0 < s["ratio_mono_over_stereo"] < 10.0
    # 1 px of goal noise at 1 m: millimetres, not microns nor decimetres.
    assert 1e-3 < laws["stereo"]["mean_3d_error_m"] < 2e-2


def test_noiseless_measurements_make_constrained_and_stacked_identical(small_study):
    _, _, s = small_study
    np.testing.assert_allclose(
        s["laws"]["constrained"]["errors_3d_m"],
        s["laws"]["stereo"]["errors_3d_m"],
        rtol=1e-9,
        atol=1e-12,
    )


def test_sweep_ratio_grows_with_the_baseline(small_study):
    _, _, s = small_study
    base = [p["ratio"] for p in s["sweep"]["baseline"]]
    assert len(base) == 4 and base[-1] > base[0]
    assert {"goal noise", "baseline", "distance"} == set(s["sweep"])


def test_report_and_figures_are_written(small_study):
    _, out, _ = small_study
    report = (out / "report.md").read_text()
    assert "0.0047" in report and "0.0108" in report  # the paper's numbers beside ours
    for fig in (
        "fig4_image_trajectories.png",
        "fig5_error_2d_densities.png",
        "fig6_error_3d_histograms.png",
        "fig7_mono_pooled_vs_stereo.png",
        "ratio_sweep.png",
    ):
        assert (out / fig).stat().st_size > 1000
        assert f"({fig})" in report


def test_same_seed_same_rigs_other_seed_other_rigs(panda):
    a = generate_rigs(panda, 5, 11)
    b = generate_rigs(panda, 5, 11)
    c = generate_rigs(panda, 5, 12)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.rig.right.world_T_camera, y.rig.right.world_T_camera)
    assert not np.allclose(a[0].rig.left.world_T_camera, c[0].rig.left.world_T_camera)


def test_generated_rigs_see_every_point_with_the_requested_geometry(panda):
    geo = RigGeometry(distance_m=1.2, baseline_m=0.3)
    view = workspace_view(panda)
    for p in generate_rigs(panda, 10, 0, geo):
        assert p.rig.baseline == pytest.approx(0.3, rel=1e-9)
        centre = 0.5 * (p.rig.left.center + p.rig.right.center)
        assert np.linalg.norm(centre - p.target) == pytest.approx(1.2, rel=1e-9)
        for cam in (p.rig.left, p.rig.right):
            assert cam.visible(view.points, geo.margin_px).all()
        assert geo.elevation_deg[0] <= p.elevation_deg <= geo.elevation_deg[1]


def test_perturbed_rig_moves_only_the_right_camera_by_the_requested_amount(panda):
    rig = panda.rig
    wrong = perturb_rig(rig, 2.0, 0.01, np.random.default_rng(0))
    np.testing.assert_array_equal(wrong.left.world_T_camera, rig.left.world_T_camera)
    R = rig.right.rotation.T @ wrong.right.rotation
    assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) == pytest.approx(2.0, rel=1e-6)
    assert np.linalg.norm(wrong.right.center - rig.right.center) == pytest.approx(0.01, rel=1e-9)


def test_study_loop_reproduces_simulate(panda):
    sc = Scenario.from_setup(panda, goal_noise_px=1.0, noise_px=0.3, seed=5)
    ref = simulate(sc, make_controller(panda, "constrained", 5.0, 0.05), 30)
    tr = servo(
        panda,
        make_controller(panda, "constrained", 5.0, 0.05),
        30,
        goal_noise_px=1.0,
        noise_px=0.3,
        seed=5,
        stop_joint_step=None,
    )
    np.testing.assert_array_equal(tr.q, ref.q)
    np.testing.assert_array_equal(tr.screw, ref.screw)
    assert len(tr.extra["step_time_s"]) == 30


def test_study_loop_projects_with_the_true_rig(panda):
    wrong = perturb_rig(panda.rig, 1.0, 0.01, np.random.default_rng(1))
    ctrl = make_controller(with_rig(panda, wrong), "stereo", 5.0, 0.05)
    tr = servo(panda, ctrl, 5, true_rig=panda.rig, stop_joint_step=None)
    np.testing.assert_allclose(tr.features[0], panda.rig.features(tr.points_world[0]))
    assert not np.allclose(tr.features[0], wrong.features(tr.points_world[0]), atol=0.5)


def test_early_stop_only_once_still(panda):
    ctrl = make_controller(panda, "stereo", 6.0, 0.05)
    tr = servo(panda, ctrl, 200)
    assert len(tr.screw) < 120
    assert tr.converged and tr.final_error_3d_m < 1e-5


def test_fits_recognise_a_maxwell_sample():
    x = stats.maxwell.rvs(scale=0.004, size=400, random_state=np.random.default_rng(2))
    f = fit_error_distributions(x)
    assert f.maxwell_norm.params[-1] == pytest.approx(0.004, rel=0.1)
    assert f.maxwell_norm.accepted
    # Maxwell on |e| and chi2(3) on |e|^2 are the same model: both MLE scales are
    # mean(x^2)/3 (up to the optimiser's tolerance), and with that scale KS is identical.
    a2 = np.mean(x * x) / 3
    assert f.maxwell_norm.params[-1] ** 2 == pytest.approx(a2, rel=1e-3)
    assert f.chi2_squared.params[-1] == pytest.approx(a2, rel=1e-3)
    d_norm = stats.kstest(x, "maxwell", args=(0, np.sqrt(a2))).statistic
    d_sq = stats.kstest(x * x, "chi2", args=(3, 0, a2)).statistic
    assert d_sq == pytest.approx(d_norm, rel=1e-9)
    assert f.chi_free_norm.params[0] == pytest.approx(3.0, rel=0.2)
    assert not f.chi2_norm.accepted  # chi2(3) of the norm itself is the wrong shape


def test_unknown_study_lists_the_valid_names():
    with pytest.raises(UnknownNameError) as err:
        run_study("mono-vs-mono", [])
    for name in STUDIES:
        assert name in str(err.value)
    assert cli_main(["study", "nope"]) == 2


@pytest.mark.parametrize("script", sorted(STUDIES.values()))
def test_scripts_have_help(script):
    r = subprocess.run(
        [sys.executable, str(REPO / "studies" / f"{script}.py"), "--help"],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert "--out" in r.stdout and "--seed" in r.stdout and "--positions" in r.stdout
    assert "--scheduler" in r.stdout


# -- the claims: every one with its rule, an interval and n ---------------------------------------
def _claim(s, start):
    from constrained_servo.studies.mono_vs_stereo import claims

    return next(c for c in claims(s) if c.claim.startswith(start))


def test_summary_carries_every_claim_with_its_sample_size(small_study):
    _, out, s = small_study
    cs = {c["claim"]: c for c in s["claims"]}
    for start in (
        "Stereo is about 2.3",
        "2-D error at convergence",
        "Mean 3-D error left",
        "Mean 3-D error right",
        "Variance of the 3-D error mono",
        "The 3-D error norm is chi2(3) (section 5.2.3): the Gaussian model",
        "The 3-D error norm is chi2(3) (section 5.2.3): the literal",
        "The 3-D error is isotropic",
        "Stereo forces a straight 3-D path",
        "The right camera is about twice",
        "With a worse right camera",
        "With the right goal error",
    ):
        hits = [c for k, c in cs.items() if k.startswith(start)]
        assert hits, start
        for c in hits:
            assert isinstance(c["n"], int) and c["n"] >= 3, c
    assert "Claims, checks and own results tested here" in (out / "report.md").read_text()
    assert s["bias"]["positions"] == 8 and s["bias"]["factor"] == 2.0


def test_the_2d_check_is_predicted_from_the_setup(small_study):
    from constrained_servo.studies.mono_vs_stereo import predicted_2d_ratio

    _, _, s = small_study
    assert predicted_2d_ratio(4) == pytest.approx(np.sqrt(2.5))  # (16-6)/8 over (8-6)/4
    assert s["rms_2d"]["predicted_ratio"] == pytest.approx(np.sqrt(2.5))
    c = _claim(s, "2-D error at convergence")
    assert "predicted 1.58" in c.evidence
    lo, hi = s["rms_2d"]["ratio_stereo_over_mono_ci95"]
    # 8 positions: the interval is wider than the ±10 % band, and a check needs it inside
    assert c.verdict == ("check" if 1.58 * 0.9 <= lo and hi <= 1.58 * 1.1 else "check failed")
    good = json.loads(json.dumps(s))
    good["rms_2d"]["ratio_stereo_over_mono_ci95"] = [1.5, 1.7]
    assert _claim(good, "2-D error at convergence").verdict == "check"
    good["rms_2d"]["ratio_stereo_over_mono_ci95"] = [1.5, 1.8]  # meets the band, not inside
    assert _claim(good, "2-D error at convergence").verdict == "check failed"
    bad = json.loads(json.dumps(s))
    bad["rms_2d"]["ratio_stereo_over_mono_ci95"] = [0.9, 1.1]
    assert _claim(bad, "2-D error at convergence").verdict == "check failed"


def test_the_per_camera_bias_scales_the_right_law_only(small_study):
    _, _, s = small_study
    b = s["bias"]
    assert b["left_biased_over_unbiased"] == pytest.approx(1.0, abs=1e-6)
    assert b["right_biased_over_unbiased"] == pytest.approx(2.0, rel=0.15)
    assert 1.0 < b["stereo_biased_over_unbiased"] < 2.0
    assert _claim(s, "With the right goal error").verdict == "check"
    bad = json.loads(json.dumps(s))
    bad["bias"]["right_over_left"], bad["bias"]["right_over_left_ci95"] = 0.6, [0.5, 0.7]
    # linear propagation makes it so: a check, failed when right / left does not follow
    assert _claim(s, "With a worse right camera").kind == "check"
    assert _claim(bad, "With a worse right camera").verdict == "check failed"


def test_crafted_summaries_contradict_the_value_claims(small_study):
    _, _, s = small_study
    bad = json.loads(json.dumps(s))
    bad["mono_pooled"]["ratio_to_stereo"], bad["mono_pooled"]["ratio_to_stereo_ci95"] = (
        0.8,
        [0.7, 0.9],
    )
    assert _claim(bad, "Stereo is about 2.3").verdict == "contradicted"
    # the variance ratio is checked against the squared mean ratio (no independent claim)
    m = bad["ratios_to_stereo"]["left"]["mean_ratio"] ** 2
    bad["ratios_to_stereo"]["left"]["var_ratio"] = m
    bad["ratios_to_stereo"]["left"]["var_ratio_ci95"] = [0.9 * m, 1.1 * m]
    assert _claim(bad, "Variance of the 3-D error left").verdict == "check"
    bad["ratios_to_stereo"]["left"]["var_ratio_ci95"] = [2.0 * m, 2.2 * m]
    assert _claim(bad, "Variance of the 3-D error left").verdict == "check failed"
    bad["isotropy"]["stereo"]["eig_ratio_max_min_ci95"] = [1.2, 2.5]
    assert (
        _claim(
            bad, "The 3-D error is isotropic, as a chi2(3) model of its norm requires, stereo"
        ).verdict
        == "reproduced"
    )
    bad["straightness_3d"]["stereo_minus_mono_ci95"] = [-0.02, -0.01]
    assert _claim(bad, "Stereo forces a straight").verdict == "contradicted"
    bad["fit_tests"]["stereo"]["model"]["ks_pvalue_parametric"] = 0.001
    assert (
        _claim(
            bad,
            "The 3-D error norm is chi2(3) (section 5.2.3): the Gaussian model (norm "
            "chi with 3 DOF = Maxwell, squared norm chi2(3)), stereo",
        ).verdict
        == "contradicted"
    )


def test_isotropy_sees_an_elongated_error_and_passes_a_round_one():
    from constrained_servo.studies.mono_vs_stereo import ISOTROPY_BAND, isotropy

    rng = np.random.default_rng(4)
    iso = isotropy(rng.normal(size=(400, 3)), 0)
    assert ISOTROPY_BAND.contains(stats_iv(iso))
    depth = isotropy(rng.normal(size=(99, 3)) * [1.0, 1.0, 6.0], 0)
    assert stats_iv(depth).low > ISOTROPY_BAND.high
    assert depth["principal_axis_to_optical_axis_deg"] < 15


def stats_iv(d):
    from constrained_servo.studies.stats import Interval

    return Interval(d["eig_ratio_max_min"], *d["eig_ratio_max_min_ci95"])


def test_outcomes_and_reached_statistics_are_reported(small_study):
    _, out, s = small_study
    for law in s["laws"].values():
        o = law["outcomes"]
        fr = [o[k] for k in ("reached", "stalled", "settled_elsewhere", "unsettled")]
        assert sum(fr) == pytest.approx(1.0) and o["n"] == 8
        assert o["all_runs"]["n"] == 8 and o["reached_runs"]["n"] <= 8
    report = (out / "report.md").read_text()
    assert "reached runs [mm]" in report and "settled elsewhere" in report


def test_the_quick_run_of_study_all_carries_the_claims_with_n(tmp_path):
    from constrained_servo.studies.suite import SIZES

    out = tmp_path / "q"
    assert (
        run_study(
            "mono-vs-stereo",
            ["--out", str(out), "--workers", "1", "--no-progress", *SIZES["mono-vs-stereo"][1]],
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert len(s["claims"]) == 17
    # 20 positions: enough for the quick suite to judge (n >= 20, not "n too small")
    assert all(isinstance(c["n"], int) and c["n"] >= 20 for c in s["claims"])
    assert s["sweep"] == {} and s["bias"]["positions"] == 20 and s["quick"]


def _position_errors(seed, n=99):
    """3-D errors of n positions: stereo, and the two cameras sharing a per-position factor
    (a position hard for one camera is hard for the other), independent of stereo's."""
    rng = np.random.default_rng(seed)
    st = rng.gamma(9.0, 0.001, n)
    hard = rng.gamma(4.0, 0.005, n)
    left = hard * rng.normal(1.0, 0.05, n)
    right = 1.3 * hard * rng.normal(1.0, 0.05, n)
    return {"left": left, "right": right, "stereo": st}


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_mono_variance_ratio_resamples_the_positions(seed):
    """The old bootstrap resampled 198 rows (left and right pooled, stereo duplicated): an
    interval too narrow for 99 positions ([3.62, 7.40] where resampling the positions gives
    [3.56, 9.04]). The positions' own percentile bootstrap agrees with the new interval."""
    from constrained_servo.studies import mono_vs_stereo as m
    from constrained_servo.studies import stats as st

    e = _position_errors(seed)
    new = m.mono_variance_ratio_ci(e, seed)
    rows = st.bootstrap_ci(
        [np.concatenate([e["left"], e["right"]]), np.concatenate([e["stereo"], e["stereo"]])],
        m._var_ratio,
        seed,
        paired=True,
    )
    assert np.log(rows.high / rows.low) < 0.85 * np.log(new.high / new.low)  # too narrow
    rng = np.random.default_rng(seed + 100)
    vals = []
    for _ in range(2000):
        i = rng.integers(0, 99, 99)
        pooled = np.concatenate([e["left"][i], e["right"][i]])
        vals.append(np.var(pooled, ddof=1) / np.var(e["stereo"][i], ddof=1))
    lo, hi = np.percentile(vals, [2.5, 97.5])
    assert new.low == pytest.approx(lo, rel=0.15) and new.high == pytest.approx(hi, rel=0.15)


def test_the_mono_variance_claim_rests_on_the_positions(small_study):
    _, _, s = small_study
    c = _claim(s, "Variance of the 3-D error mono")
    assert c.n == s["paired_positions"] == 8  # not 2 n: the pooled rows are not units
