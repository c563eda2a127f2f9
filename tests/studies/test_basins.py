"""The basins study on tiny sizes: pairs, outcomes, the stall check, option errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo import InvalidInputError, Scenario, make_controller, simulate
from constrained_servo.studies import STUDIES, run_study
from constrained_servo.studies import basins as b
from constrained_servo.studies.common import robot
from constrained_servo.studies.suite import SIZES


def test_wilson_interval():
    p, lo, hi = b.wilson(0, 20)
    assert p == 0.0 and lo == 0.0 and 0.1 < hi < 0.2  # 16.1 % for 0 of 20
    p, lo, hi = b.wilson(10, 20)
    assert p == 0.5
    assert lo == pytest.approx(0.299, abs=1e-3) and hi == pytest.approx(0.701, abs=1e-3)
    assert all(math.isnan(x) for x in b.wilson(0, 0))


@pytest.mark.parametrize("bad", ["rz:0", "rz:181", "rx:-5", "tz:0.9", "ry:30", "rz", "tz:x"])
def test_bad_levels_are_one_line_errors(bad):
    with pytest.raises(InvalidInputError, match="not a displacement level") as e:
        b.parse_level(bad)
    assert "\n" not in str(e.value)


def test_option_errors_before_any_trial(tmp_path, monkeypatch):
    from constrained_servo.studies import framework

    class NoTrials:  # pragma: no cover - must not be used
        def __init__(self, *a, **k):
            raise AssertionError("trials started")

    monkeypatch.setattr(framework, "TrialRunner", NoTrials)
    for argv in (
        ["--levels", "rz:200"],
        ["--pairs", "0"],
        ["--laws", "nope"],
        ["--bogus"],
        ["--levels", "rz:30", "rz:30"],
    ):
        with pytest.raises(InvalidInputError) as e:
            b.STUDY.main(argv + ["--out", str(tmp_path / "o"), "--no-progress", "--workers", "1"])
        assert "\n" not in str(e.value)


def test_registered_in_the_studies_and_the_suite():
    assert STUDIES["basins"] == "basins" and "basins" in SIZES


@pytest.mark.parametrize("level", ["rz:90", "rx:45", "tz:0.2"])
def test_a_drawn_pair_is_displaced_by_its_level(level):
    setup = robot("panda")
    kind, mag = b.parse_level(level)
    pair = b.draw_pair(setup, kind, mag, np.random.default_rng(3), 40)
    assert pair is not None
    qs, qg, _ = pair
    data = setup.model.createData()
    fid = setup.model.getFrameId(setup.tool_frame)
    poses = []
    for q in (qs, qg):
        assert np.all(q >= setup.model.lowerPositionLimit)
        assert np.all(q <= setup.model.upperPositionLimit)
        pin.framesForwardKinematics(setup.model, data, q)
        poses.append(pin.SE3(data.oMf[fid]))
    dR = poses[0].rotation @ poses[1].rotation.T
    angle = math.degrees(np.linalg.norm(pin.log3(dR)))
    axis = b.optical_axis(setup.rig)
    pts = [setup.points_tool @ M.rotation.T + M.translation for M in poses]
    shift = pts[0].mean(0) - pts[1].mean(0)
    if kind == "tz":
        assert angle < 1e-2 and abs(abs(shift @ axis) - mag) < 1e-3
        assert np.linalg.norm(shift - (shift @ axis) * axis) < 1e-3
    else:
        assert angle == pytest.approx(mag, abs=0.05)
        assert np.linalg.norm(shift) < 1e-3  # about the centroid
        w = pin.log3(dR) / np.linalg.norm(pin.log3(dR))
        assert (abs(w @ axis) > 0.999) if kind == "rz" else (abs(w @ axis) < 1e-3)


def test_the_seeded_right_camera_stall_is_a_local_minimum_of_the_law():
    """The world-notes stall: s* reprojected ~0.7 px RMS at the stalled pose while the global
    pose fit reprojects it exactly: a local minimum of the law, not a second pose."""
    setup = robot("panda")
    rng = np.random.default_rng(129)
    qs = setup.q_start + rng.uniform(-0.12, 0.12, 7)
    qg = setup.q_goal + rng.uniform(-0.12, 0.12, 7)
    ctrl = b._controller("panda", "right", "current", 2.0, setup.dt)
    outcome, err3, _, q_end = b.servo_outcome(setup, ctrl, qs, qg, 600)
    assert outcome == "stalled" and 0.02 < err3 < 0.04
    check = b.pose_fit_check(setup, "right", q_end, qg, np.random.default_rng(0))
    assert check.verdict == "local minimum of the law"
    assert check.global_rms_px < 1e-3 and 0.3 < check.stall_rms_px < 2.0
    assert check.local_minimum and check.pose_distance_m > 0.01
    # the same pair with two cameras reaches the goal
    stereo = b._controller("panda", "stereo", "current", 2.0, setup.dt)
    assert b.servo_outcome(setup, stereo, qs, qg, 600)[0] == "reached"
    tr = simulate(
        Scenario.from_setup(setup, q_start=qs, q_goal=qg),
        make_controller(setup, "right", 2.0),
        600,
        stop_joint_step=1e-9,
    )
    assert tr.stalled


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("basins")
    assert (
        run_study("basins", ["--quick", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    )
    return out, json.loads((out / "summary.json").read_text())


def test_quick_run_writes_table_figure_and_fractions(quick):
    out, s = quick
    assert (out / "basins_reached.png").stat().st_size > 1000
    text = (out / "report.md").read_text()
    assert "| level | law | J | pairs |" in text and "Wilson" in text
    cells = s["cells"]
    per_level = len(b.LAWS) * len(b.JACOBIANS) + len(b.NOISY_LAWS)
    assert len(cells) == len(b.QUICK_LEVELS) * per_level
    assert s["jacobians"] == [*b.JACOBIANS, "estimated"] and s["noise_px"] == b.NOISE_PX
    noisy = [c for c in cells if c["jacobian"] == "estimated"]
    assert sorted({c["law"] for c in noisy}) == sorted(b.NOISY_LAWS)
    for c in cells:
        assert c["pairs"] == 2
        assert sum(c[o] for o in b.OUTCOMES) == pytest.approx(1.0)
        for o in b.OUTCOMES:
            lo, hi = c[f"{o}_ci95"]
            assert lo <= c[o] <= hi
    small = [c for c in cells if c["level"] == "rz:30" and c["jacobian"] != "estimated"]
    assert all(c["reached"] == 1.0 for c in small)  # a small displacement: every law reaches
    for c in cells:  # every stalled noiseless monocular run was checked, unsettled at rest
        if c["jacobian"] == "estimated":
            assert c["stall_checks"] == 0 and c["unsettled_checks"] == 0
            continue
        for outcome, pre in b.CHECKED_OUTCOMES.items():
            k = round(c[outcome] * c["pairs"]) if c["law"] in ("left", "right") else 0
            assert c[f"{pre}_checks"] == k if outcome == "stalled" else c[f"{pre}_checks"] <= k
            assert c[f"{pre}_fit_stays"] <= c[f"{pre}_checks"]
    paired = s["paired_reached"]
    assert len(paired) == len(b.QUICK_LEVELS) * (len(b.JACOBIANS) + 1) * 2
    assert all(
        sum(r[k] for k in ("both", "stereo_only", "mono_only", "neither")) == 2 for r in paired
    )


def test_stereo_against_mono_is_judged_per_jacobian_with_the_mean_in_the_headline(quick):
    """One paired claim per Jacobian (current first, the noisy re-estimated one last), each
    with its own pairs; the headline gives the mean Jacobian's result beside the current."""
    out, s = quick
    cs = [c for c in b.claims(s) if c.claim.startswith("(implied)")]
    assert [c.claim.split("(J ")[1].split(")")[0].split(" ")[0] for c in cs] == [
        "current",
        "desired",
        "mean",
        "estimated",
    ]
    assert all(c.n == 2 * len(b.QUICK_LEVELS) for c in cs)
    assert "0.5 px noisy images" in cs[-1].claim
    h = b.headline(s)
    assert "J current:" in h and "J mean:" in h and "J estimated from 0.5 px" in h
    assert h.count("stereo - left") == 3
    assert "J mean:" in (out / "report.md").read_text()


def test_the_basins_figure_names_its_wilson_intervals(quick, monkeypatch):
    from types import SimpleNamespace

    from constrained_servo.studies import ci_figures
    from constrained_servo.studies.report import Report

    seen = {}
    real = ci_figures.curves_with_ci

    def spy(*a, **k):
        fig = real(*a, **k)
        seen["title"] = fig._suptitle.get_text()
        return fig

    monkeypatch.setattr(ci_figures, "curves_with_ci", spy)
    out, s = quick
    b.report(SimpleNamespace(attempts=40), s, [], Report(out, "t"))
    assert "Wilson" in seen["title"] and "bootstrap" not in seen["title"]


def _weak(diff_mm, ci_mm, jac="current", level="rz:30", pairs=10):
    return {
        "level": level,
        "jacobian": jac,
        "pairs": pairs,
        "constrained_minus_stereo_m": diff_mm * 1e-3,
        "constrained_minus_stereo_m_ci95": [ci_mm[0] * 1e-3, ci_mm[1] * 1e-3],
    }


def _basins_summary(reached, weak_cells, pairs=10):
    """Per-law reached fractions on the same pairs; each monocular law's runs paired with
    stereo's so that the discordant pairs are as few as the fractions allow."""
    cells = [
        {"law": law, "jacobian": "current", "pairs": pairs, "reached": r, "level": "rz:30"}
        for law, r in reached.items()
    ]
    paired = []
    if "stereo" in reached:
        ks = round(reached["stereo"] * pairs)
        for mono in ("left", "right"):
            km = round(reached.get(mono, 0.0) * pairs)
            both = min(ks, km)
            paired.append(
                {
                    "level": "rz:30",
                    "jacobian": "current",
                    "mono": mono,
                    "both": both,
                    "stereo_only": ks - both,
                    "mono_only": km - both,
                    "neither": pairs - ks - km + both,
                }
            )
    return {
        "cells": cells,
        "paired_reached": paired,
        "weak": {"cells": weak_cells, "equivalence_margin_m": 1e-4},
    }


def test_a_micrometre_gain_of_eq_9_is_no_gain():
    """The old rule counted an interval below 0 as 'eq. 9 pays off' however small the gain
    (-0.007 mm beside a 1.5 mm error); the margin of 0.1 mm does not."""
    weak = [
        _weak(-0.00725, (-0.0166, -0.000917)),
        _weak(-0.0044, (-0.0224, 0.00675), "current", "rz:90"),
        _weak(-0.7, (-1.2, -0.178), "broyden"),
        _weak(-6.1, (-13.9, -2.77), "broyden", "rz:90"),
    ]
    cs = b.claims(_basins_summary({"left": 1.0, "right": 1.0, "stereo": 1.0}, weak))
    by = {c.claim.rsplit("(J ", 1)[-1].rstrip(")"): c for c in cs[1:]}
    assert by["current"].verdict == "contradicted" and by["current"].n == 20
    assert by["broyden"].verdict == "reproduced qualitatively"
    text = b.weak_sentence(_basins_summary({}, weak)["weak"])
    assert "no practical effect" in text and "pays off by more than 0.1 mm" in text


def test_stereo_against_mono_needs_an_interval_not_a_point_estimate():
    # the old rule: 0.6 > 0.5, "reproduced qualitatively"
    c = b.claims(_basins_summary({"left": 0.5, "right": 0.5, "stereo": 0.6}, []))[0]
    assert c.verdict == "not testable" and c.n == 10 and "Newcombe paired" in c.evidence
    assert "McNemar exact p" in c.evidence
    c = b.claims(_basins_summary({"left": 0.2, "right": 0.3, "stereo": 0.95}, [], 100))[0]
    assert c.verdict == "reproduced qualitatively" and c.n == 100


def test_stereo_against_mono_is_paired_and_needs_the_margin():
    """800 pairs (four levels of 200), stereo 612, each camera 600 of them, the same pairs:
    the paired interval 0.015 [0.006, 0.024] excludes 0 where the independent Newcombe
    interval (the old rule's) does not; it lies inside the 0.05 margin: no practical
    difference, though McNemar rejects."""
    from constrained_servo.studies import verdicts as vd

    s = _basins_summary({"left": 0.75, "right": 0.75, "stereo": 0.765}, [], 800)
    c = b.claims(s)[0]
    assert c.verdict == "contradicted" and c.n == 800 and "no practical difference" in c.evidence
    assert (
        "12 stereo only and 0 left only" in c.evidence and "McNemar exact p = 0.00049" in c.evidence
    )
    paired = vd.paired_proportion_difference(600, 12, 0, 188)
    independent = vd.proportion_difference(612, 800, 600, 800)
    assert 0 < paired.low and paired.high < b.REACHED_MARGIN
    assert independent.low < 0 < independent.high
    assert b.claims({"cells": [], "weak": {}})[0].verdict == "not testable"


def test_paired_reached_tables_count_the_same_pairs():
    from types import SimpleNamespace

    def run(outcome):
        return b.RunOutcome(outcome, 0.0, 1, None)

    outs = [
        b.BasinOutcome(
            "rz:30",
            i,
            True,
            1,
            {"stereo/current": run(st), "left/current": run(le), "right/current": run("reached")},
            0.1,
        )
        for i, (st, le) in enumerate(
            [("reached", "reached"), ("reached", "stalled"), ("stalled", "reached")]
            + [("reached", "stalled")] * 2
            + [("unsettled", "stalled")]
        )
    ]
    ctx = SimpleNamespace(levels=["rz:30"], jacobians=["current"])
    rows = {r["mono"]: r for r in b.paired_reached(ctx, outs)}
    assert (rows["left"]["both"], rows["left"]["stereo_only"]) == (1, 3)
    assert (rows["left"]["mono_only"], rows["left"]["neither"]) == (1, 1)
    assert (rows["right"]["both"], rows["right"]["mono_only"]) == (4, 2)


def test_the_end_pose_classification_can_fail():
    """The old rule called every stall a local minimum of the law: a stall needs > 0.25 px
    RMS, a second solution <= the global fit + 0.05 px. A pose that is no stationary point
    (a pair's start) is not a minimum; the goal pose itself reprojects s* exactly."""
    setup = robot("panda")
    rng = np.random.default_rng(129)
    qs = setup.q_start + rng.uniform(-0.12, 0.12, 7)
    qg = setup.q_goal + rng.uniform(-0.12, 0.12, 7)
    start = b.pose_fit_check(setup, "right", qs, qg, np.random.default_rng(0))
    assert start.stall_rms_px > 1.0 and not start.local_minimum
    assert start.verdict == b.NOT_MINIMUM  # the old rule: "local minimum of the law"
    goal = b.pose_fit_check(setup, "right", qg, qg, np.random.default_rng(0))
    assert goal.verdict == b.SECOND_POSE and goal.local_minimum
    assert b.classify_end_pose(0.7, 1e-4, True) == b.LOCAL_MINIMUM
    assert b.classify_end_pose(0.7, 1e-4, False) == b.NOT_MINIMUM
    assert b.classify_end_pose(0.03, 1e-4, False) == b.SECOND_POSE


def test_the_pose_checks_are_counted_with_the_nearby_fit():
    checks = [
        b.StallCheck(0.7, 0.0, 0.02, True, b.LOCAL_MINIMUM),
        b.StallCheck(0.9, 0.0, 0.03, False, b.NOT_MINIMUM),
        b.StallCheck(0.01, 0.0, 0.04, True, b.SECOND_POSE),
    ]
    d = b.check_counts(checks, "unsettled")
    assert d["unsettled_checks"] == 3 and d["unsettled_fit_stays"] == 2
    assert (d["unsettled_local_minima"], d["unsettled_not_minimum"]) == (1, 1)
    assert d["unsettled_second_pose"] == 1
    cell = {"stall_checks": 0, **d, "unsettled_global_rms_px_max": 0.0}
    text = b.stall_sentence({"cells": [cell]})
    assert "3 monocular runs ended unsettled at rest: 1 second solutions" in text
    assert "the nearby fit stayed in 2 of 3" in text and "No monocular run ended stalled" in text


def test_a_margin_that_is_not_positive_fails_before_any_trial(tmp_path):
    with pytest.raises(InvalidInputError, match="--margin"):
        run_study(
            "basins", ["--quick", "--margin", "0", "--out", str(tmp_path / "o"), "--no-progress"]
        )
    assert not (tmp_path / "o" / "summary.json").exists()
