"""The smoothness study (re-estimated Jacobian) on small sizes, and its peak measure."""

from __future__ import annotations

import json

import numpy as np
import pytest

from constrained_servo.studies import run_study
from constrained_servo.studies.smoothness import screw_measures


def test_peaks_count_jumps_above_the_fraction_of_the_initial_speed():
    T = np.zeros((10, 6))
    T[:, 0] = 1.0  # |v0| = 1 m/s
    T[:, 3] = 0.5  # |w0| = 0.5 rad/s
    T[4, 0] = 1.5  # up 0.5 then down 0.5: two translational jumps
    T[7, 3] = 0.6  # rotational jumps of 0.1 rad/s = 0.2 |w0|: below 0.25
    m = screw_measures(T, 0.25)
    assert m.peaks == 2
    assert m.total_variation_v == pytest.approx(1.0)
    assert m.total_variation_w == pytest.approx(0.2)
    assert m.max_jump_v == pytest.approx(0.5)
    assert screw_measures(T, 0.15).peaks == 4


def test_monocular_reestimated_screws_have_more_peaks(tmp_path):
    out = tmp_path / "sm"
    # Four rig positions: with three, one rig where stereo triangulation jitters decides alone.
    assert (
        run_study(
            "smoothness",
            [
                "--positions",
                "4",
                "--steps",
                "60",
                "--out",
                str(out),
                "--workers",
                "1",
                "--no-progress",
                "--seed",
                "1",
            ],
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    laws = s["laws"]
    assert set(laws) == {"left", "right", "stereo"}
    assert set(s["controls_exact_jacobian"]) == {"left", "right", "stereo"}
    for mono in ("left", "right"):
        assert laws[mono]["mean_peaks"] > laws["stereo"]["mean_peaks"]
        assert (
            laws[mono]["mean_total_variation_v_m_s"] > laws["stereo"]["mean_total_variation_v_m_s"]
        )
    assert s["mono_more_peaks_than_stereo"] is True
    assert len(laws["left"]["peaks"]) == 4
    assert (out / "fig8_screws.png").stat().st_size > 1000
    assert "(fig8_screws.png)" in (out / "report.md").read_text()
    report = (out / "report.md").read_text()
    for fig in ("fig4_image_trajectories_desired.png", "fig4_image_trajectories_estimated.png"):
        assert (out / fig).stat().st_size > 1000 and f"({fig})" in report
    # the claims, each with its n, in the study's own summary (study all collects them)
    cs = {c["claim"][:40]: c for c in s["claims"]}
    assert len(s["claims"]) == 3 and all(c["n"] == 4 for c in s["claims"])
    peaks = next(c for k, c in cs.items() if k.startswith("With the Jacobian re-estimated"))
    assert peaks["verdict"] in ("reproduced qualitatively", "not testable")
    assert any(k.startswith("Stereo image trajectories") for k in cs)
    assert "deviation from straight" in report
    for law in laws.values():
        assert len(law["image_deviation_px"]) == 4 and law["image_deviation_left_px"] >= 0
    _crafted_summaries_contradict(s)


def _crafted_summaries_contradict(s):
    from constrained_servo.studies.smoothness import claims

    bad = json.loads(json.dumps(s))
    bad["peaks_mono_minus_stereo"], bad["peaks_mono_minus_stereo_ci95"] = -3.0, [-5.0, -1.0]
    bad["deviation_mono_over_stereo"], bad["deviation_mono_over_stereo_ci95"] = 0.5, [0.4, 0.6]
    bad["peaks_mono_exact_over_estimated_ci95"] = [0.7, 0.95]  # most peaks stay: not the cause
    assert [c.verdict for c in claims(bad)] == ["contradicted"] * 3
    bad["peaks_mono_minus_stereo_ci95"] = [-1.0, 2.0]
    assert claims(bad)[0].verdict == "not testable"
    # the 0.05 px rerun (issue 26): 0.17 [0.017, 0.55] excluded 0 and read "reproduced";
    # against the declared margin of 0.5 peaks per run it is not shown, inside it none
    bad["peaks_mono_minus_stereo"], bad["peaks_mono_minus_stereo_ci95"] = 0.17, [0.017, 0.55]
    assert claims(bad)[0].verdict == "not testable"
    bad["peaks_mono_minus_stereo_ci95"] = [0.017, 0.4]
    assert claims(bad)[0].verdict == "contradicted"
    bad["peaks_mono_minus_stereo"], bad["peaks_mono_minus_stereo_ci95"] = 2.0, [0.8, 3.1]
    assert claims(bad)[0].verdict == "reproduced qualitatively"
