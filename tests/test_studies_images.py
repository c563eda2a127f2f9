"""The images study on its smallest size: detected tags in rendered images (seeded)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from constrained_servo.studies import run_study
from constrained_servo.studies.framework import VERDICTS, Context, parse_options
from constrained_servo.studies.images import LAWS, STUDY, TAG_MARGIN_PX, visible_rigs

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("images")
    assert (
        run_study("images", ["--quick", "--out", str(out), "--no-progress", "--workers", "2"]) == 0
    )
    return out, json.loads((out / "summary.json").read_text())


def _inside(x, ci):
    return ci[0] - 1e-12 <= x <= ci[1] + 1e-12


def test_every_interval_contains_its_estimate(summary):
    _, s = summary
    acc = s["fixed_gain"]["2"]
    assert acc["positions"] == 2
    for law in LAWS:
        p = acc["laws"][law]
        assert len(p["errors_3d_m"]) == 2
        assert p["mean_3d_error_m"] == pytest.approx(np.mean(p["errors_3d_m"]), rel=1e-12)
        assert _inside(p["mean_3d_error_m"], p["mean_3d_error_m_ci95"])
        assert _inside(p["var_3d_error_m2"], p["var_3d_error_m2_ci95"])
        assert p["detected_fraction"] == 1.0  # the kept rigs see every tag all along
    mp = acc["mono_pooled"]
    assert _inside(mp["ratio_to_stereo"], mp["ratio_to_stereo_ci95"])
    assert _inside(acc["ratio_right_over_left"], acc["ratio_right_over_left_ci95"])
    for law in ("left", "right", "stereo"):
        p = s["estimated_jacobian"][law]
        assert _inside(p["mean_peaks"], p["mean_peaks_ci95"])


def test_detected_features_servo_to_millimetres_and_stereo_beats_mono(summary):
    _, s = summary
    for acc in (s["fixed_gain"]["2"], s["adaptive_gain_results"]):
        laws = acc["laws"]
        for law in LAWS:  # detection at 2 grey levels: well under a centimetre, above zero
            assert 0 < laws[law]["mean_3d_error_m"] < 5e-3, law
        for law in ("stereo", "constrained"):  # both stereo laws beat either camera
            assert laws[law]["mean_3d_error_m"] < min(laws["left"]["mean_3d_error_m"],
                                                      laws["right"]["mean_3d_error_m"])


def test_dim_light_and_the_apriltag_library_conditions(summary):
    _, s = summary
    keys = {"dim"} | (
        {"apriltag"} if __import__("importlib").util.find_spec("pupil_apriltags") else set()
    )
    assert set(s["other_conditions"]) == keys
    for key in keys:
        acc = s["other_conditions"][key]
        assert acc["positions"] == 2
        for law in LAWS:
            p = acc["laws"][law]
            assert p["detected_fraction"] == 1.0  # a quarter of the light: every tag still seen
            assert 0 < p["mean_3d_error_m"] < 5e-3
            assert _inside(p["mean_3d_error_m"], p["mean_3d_error_m_ci95"])
        assert key in s["sentences"]


def test_report_has_the_figures_and_claims(summary):
    out, s = summary
    report = (out / "report.md").read_text()
    for fig in ("images_error_vs_noise.png", "images_screws_estimated.png", "images_paths.png"):
        assert (out / fig).stat().st_size > 1000 and f"({fig})" in report
    assert len(s["claims"]) >= 3
    assert all(c["verdict"] in VERDICTS for c in s["claims"])


def test_kept_rigs_see_every_tag_with_the_margin(panda, tmp_path):
    args = parse_options(STUDY, ["--quick", "--out", str(tmp_path / "x")])
    ctx = Context(STUDY, args, args.out)
    rigs = visible_rigs(ctx)
    assert len(rigs) == 2
    from constrained_servo.robot.kinematics import KinematicState

    kin = KinematicState(panda.model, panda.tool_frame)
    for q in (panda.q_start, panda.q_goal):
        kin.update(q)
        pts = kin.points_world(panda.points_tool)
        for rig in rigs:
            assert rig.in_images(rig.features(pts), TAG_MARGIN_PX).all()
