"""The images study on its smallest size: detected tags in rendered images (seeded)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from constrained_servo.exceptions import InvalidInputError
from constrained_servo.studies import images as img
from constrained_servo.studies import run_study
from constrained_servo.studies.framework import VERDICTS, Context, parse_options
from constrained_servo.studies.images import (
    MAIN_LAWS,
    OUTCOMES,
    STUDY,
    TAG_MARGIN_PX,
    clusters,
    condition_summary,
    outliers,
    visible_rigs,
)
from constrained_servo.studies.verdicts import MIN_BOOTSTRAP_N, NOT_TESTABLE

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("images")
    assert (
        run_study("images", ["--quick", "--out", str(out), "--no-progress", "--workers", "2"]) == 0
    )
    return out, json.loads((out / "summary.json").read_text())


def test_quick_design_and_the_apriltag_library_default(summary):
    _, s = summary
    assert s["detector"] == "apriltag"  # the AprilTag library is the study's default
    assert s["seeds_per_position"] == 1 and s["positions"] == 3
    assert set(s["conditions"]) == {"detected", "paper"}
    assert set(s["extras"]) == {"estimated"}
    assert s["goal_noise_px"] == 1.0 and s["trial_cpu_s"] > 0
    line = STUDY.headline(s)
    assert "mono / stereo" in line and "settled left" in line and "n too small" in line
    # every run is kept in summary.json and summarizes again to the same numbers
    again = condition_summary(
        [r for r in img.outcomes_from_runs(s["runs"]) if r.condition == "detected"],
        MAIN_LAWS,
        s["seed"] + 1000,
    )
    assert again["ratio_mono_over_stereo"] == pytest.approx(
        s["conditions"]["detected"]["ratio_mono_over_stereo"], rel=1e-12
    )
    for key in ("detected", "paper"):
        acc = s["conditions"][key]
        assert acc["positions"] == 3 and acc["runs"] == 3
        assert set(acc["laws"]) == set(MAIN_LAWS)


def test_outcome_fractions_per_law(summary):
    _, s = summary
    for acc in [*s["conditions"].values(), *s["extras"].values()]:
        for law, p in acc["laws"].items():
            o = p["outcomes"]
            assert set(o) == set(OUTCOMES), law
            assert sum(o.values()) == pytest.approx(1.0)  # every run has exactly one outcome
            k = round(o["reached"] * p["runs"])
            assert p["reached_runs"] == k
            assert 0.0 <= p["settled_fraction"] <= 1.0
            # unsettled runs are exactly the runs that did not settle and reached nothing
            assert o["unsettled"] <= 1.0 - p["settled_fraction"] + 1e-12
            assert 0 < p["mean_duration_s"] <= s["duration_cap_s"] + 1e-9
            assert p["detected_fraction"] == 1.0  # the kept rigs see every tag all along


def test_detected_features_servo_to_millimetres_and_the_paper_model_is_worse(summary):
    _, s = summary
    det, pap = s["conditions"]["detected"]["laws"], s["conditions"]["paper"]["laws"]
    for law in MAIN_LAWS:  # detection at 2 grey levels: well under a centimetre, above zero
        assert 0 < det[law]["mean_3d_error_m"] < 5e-3, law
        assert det[law]["mean_3d_error_m"] == pytest.approx(
            np.mean(det[law]["errors_3d_m"]), rel=1e-12
        )
        # 1 px on s* costs far more than detection noise: the paper's error model
        assert pap[law]["mean_3d_error_m"] > 2 * det[law]["mean_3d_error_m"], law
    # reached-run statistics beside the all-run ones: a reached run is within 5 mm
    for acc in (det, pap):
        for p in acc.values():
            if p["reached_runs"]:
                assert p["reached_mean_3d_error_m"] <= 5e-3


def test_no_interval_below_twenty_positions(summary):
    out, s = summary
    report = (out / "report.md").read_text()
    assert "n too small" in report
    for acc in [*s["conditions"].values(), *s["extras"].values()]:
        assert acc["positions"] < MIN_BOOTSTRAP_N
        assert acc["ratio_mono_over_stereo_ci95"] is None
        for p in acc["laws"].values():
            assert p["mean_3d_error_m_ci95"] is None and p["var_3d_error_m2_ci95"] is None
    # and no verdict other than 'not testable' rests on n < 20
    for c in s["claims"]:
        assert c["verdict"] in VERDICTS
        assert c["n"] is not None and c["n"] < MIN_BOOTSTRAP_N
        assert c["verdict"] == NOT_TESTABLE and "n too small" in c["evidence"]
    assert len(s["claims"]) >= 5


def test_outliers_listed_and_the_ratio_without_them(summary):
    out, s = summary
    report = (out / "report.md").read_text()
    assert "## Outlier positions" in report
    for acc in s["conditions"].values():
        flagged = set()
        for law in MAIN_LAWS:
            p = acc["laws"][law]
            mask, z = outliers(np.array(p["errors_3d_m"]))
            want = [acc["position_ids"][i] for i in np.flatnonzero(mask)]
            assert [o["position"] for o in p["outliers"]] == want
            flagged |= set(want)
        assert acc["outlier_positions"] == sorted(flagged)
        assert acc["positions_without_outliers"] == acc["positions"] - len(flagged)
        assert "ratio_mono_over_stereo_without_outliers" in acc


def test_report_has_the_figures_and_tables(summary):
    out, _ = summary
    report = (out / "report.md").read_text()
    for fig in (
        "images_errors_per_position.png",
        "images_screws_estimated.png",
        "images_paths.png",
    ):
        assert (out / fig).stat().st_size > 1000 and f"({fig})" in report
    for head in (
        "## Outcomes per law",
        "reached [%]",
        "stalled [%]",
        "unsettled [%]",
        "mean 3-D error, reached [mm]",
        "mono / stereo without outliers",
    ):
        assert head in report


def test_outlier_rule():
    x = np.array([1.0, 1.1, 0.9, 1.05, 0.95, 1.02, 5.0])
    mask, z = outliers(x)
    assert mask.tolist() == [False] * 6 + [True]
    med = np.median(x)
    assert z[-1] == pytest.approx((5.0 - med) / (1.4826 * np.median(np.abs(x - med))))
    assert not outliers(np.array([1.0, 1.0, 1.0, 9.0]))[0].any()  # MAD 0: no rule


def _outcome(err, outcome="reached", px=0.1):
    return img.RunOutcome(
        err, px, outcome, outcome != "unsettled", 1.0, outcome == "stalled", None, 1.0, 0, 0.0
    )


def test_positions_are_the_bootstrap_units_and_twenty_give_an_interval():
    rng = np.random.default_rng(3)
    rs = []
    for i in range(24):  # 24 positions x 3 seeds; stereo 1 mm, mono 2.5 mm on average
        base = rng.uniform(0.5, 1.5)
        for j in range(3):
            e = {"left": 2e-3 * base, "right": 3e-3 * base, "stereo": 1e-3 * base}
            rs.append(
                img.ImageOutcome(
                    i,
                    j,
                    "detected",
                    {law: _outcome(v * (1 + 0.05 * rng.standard_normal())) for law, v in e.items()},
                    {},
                    None,
                )
            )
    d = condition_summary(rs, MAIN_LAWS, 0)
    assert d["positions"] == 24 and d["runs"] == 72
    lo, hi = d["ratio_mono_over_stereo_ci95"]
    assert lo < d["ratio_mono_over_stereo"] < hi and 2.2 < d["ratio_mono_over_stereo"] < 2.8
    x = np.array([1.0, 2.0, 4.0, 7.0])
    assert img._var_of(x, x * x, np.ones(4)) == pytest.approx(np.var(x, ddof=1))
    assert np.isnan(img._var_of(np.array([3.0]), np.array([9.0]), np.array([1.0])))  # one run
    c = clusters({0: [1.0, 2.0], 2: [4.0]}, [0, 1, 2])  # position 1 has no run
    assert c.nruns.tolist() == [2.0, 0.0, 1.0] and c.s1.tolist() == [3.0, 0.0, 4.0]
    assert c.s2.tolist() == [5.0, 0.0, 16.0]
    assert d["laws"]["left"]["mean_3d_error_m"] == pytest.approx(
        np.mean([r.outcomes["left"].error_3d_m for r in rs])
    )
    # 19 positions: no interval
    d19 = condition_summary([r for r in rs if r.position < 19], MAIN_LAWS, 0)
    assert d19["ratio_mono_over_stereo_ci95"] is None
    assert math.isfinite(d19["ratio_mono_over_stereo"])


def test_reached_and_all_runs_differ_when_some_runs_do_not_reach():
    rs = [
        img.ImageOutcome(
            i,
            0,
            "detected",
            {
                "left": _outcome(
                    1e-3 if i % 2 else 8e-3, "reached" if i % 2 else "settled elsewhere"
                ),
                "right": _outcome(1e-3),
                "stereo": _outcome(5e-4),
            },
            {},
            None,
        )
        for i in range(4)
    ]
    d = condition_summary(rs, MAIN_LAWS, 0)
    left = d["laws"]["left"]
    assert left["mean_3d_error_m"] == pytest.approx(4.5e-3)
    assert left["reached_mean_3d_error_m"] == pytest.approx(1e-3)
    assert left["reached_runs"] == 2 and left["outcomes"]["settled elsewhere"] == 0.5


@pytest.mark.parametrize(
    "argv",
    [
        ["--seeds", "0"],
        ["--noise", "-1"],
        ["--goal-noise", "60"],
        ["--detector", "sift"],
        ["--extras", "bogus"],
        ["--settle-speed", "0"],
        ["--duration", "100"],
    ],
)
def test_an_option_out_of_range_is_one_line_before_any_trial(argv, tmp_path):
    with pytest.raises(InvalidInputError) as e:
        run_study("images", [*argv, "--out", str(tmp_path / "x"), "--workers", "1"])
    assert "\n" not in str(e.value) and argv[0] in str(e.value)
    # refused while parsing: before the output folder is made, so before any trial
    assert not (tmp_path / "x").exists()


def test_kept_rigs_see_every_tag_with_the_margin(panda, tmp_path):
    args = parse_options(STUDY, ["--quick", "--out", str(tmp_path / "x")])
    ctx = Context(STUDY, args, args.out)
    rigs = visible_rigs(ctx)
    assert len(rigs) == 3
    from constrained_servo.robot.kinematics import KinematicState

    kin = KinematicState(panda.model, panda.tool_frame)
    for q in (panda.q_start, panda.q_goal):
        kin.update(q)
        pts = kin.points_world(panda.points_tool)
        for rig in rigs:
            assert rig.in_images(rig.features(pts), TAG_MARGIN_PX).all()


def test_default_design_is_thirty_positions_by_three_seeds(tmp_path):
    args = parse_options(STUDY, ["--out", str(tmp_path / "x")])
    ctx = Context(STUDY, args, args.out)
    assert ctx.positions >= 30 and ctx.seeds >= 3 and ctx.detector == "apriltag"


class _Zeros:
    ambiguous_ids: list[int] = []

    def reset(self):
        pass

    def __call__(self, frame):
        return np.zeros(16), np.ones(4, bool)


def test_the_paper_error_model_is_one_seeded_error_on_s_star_only():
    a, b, c = (img._GoalError(_Zeros(), 1.0, seed) for seed in (5, 5, 6))
    ga, gb, gc = a(None)[0], b(None)[0], c(None)[0]
    assert np.array_equal(ga, gb) and not np.array_equal(ga, gc)  # same seed, same s* error
    assert np.array_equal(a.goal, ga) and 0.5 < np.std(ga) < 1.6
    assert not a(None)[0].any()  # the measured features after the goal get no error
    assert a.fractions == [1.0]
    z = img._GoalError(_Zeros(), 0.0, 5)
    assert not z(None)[0].any()


def test_grey_noise_is_seeded_gaussian_on_the_grey_image():
    class World:
        def render(self):
            from constrained_servo.world.world import StereoFrame

            rgb = np.full((120, 160, 3), 100, np.uint8)
            return StereoFrame(rgb, rgb.copy(), 0.0)

    f1, f2 = (img._GreyNoise(World(), 2.0, 3).render() for _ in range(2))
    assert f1.left.shape == (120, 160) and f1.left.dtype == np.uint8
    assert np.array_equal(f1.left, f2.left) and not np.array_equal(f1.left, f1.right)
    d = f1.left.astype(float) - 100
    assert abs(d.mean()) < 0.1 and 1.8 < d.std() < 2.2
    assert np.array_equal(img._GreyNoise(World(), 0.0, 3).render().left, np.full((120, 160), 100))
