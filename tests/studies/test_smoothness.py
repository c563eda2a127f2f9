"""The smoothness study (re-estimated Jacobian, flipping estimator, noise sweep) on small
sizes, its peak measures and its claims' rules."""

from __future__ import annotations

import json

import numpy as np
import pytest

from constrained_servo.cli.main import main as cli_main
from constrained_servo.studies import run_study
from constrained_servo.studies.smoothness import local_peaks, screw_measures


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


def _decaying_screw(n: int, noise: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth exponentially decaying screw [m/s, rad/s] plus white noise growing 4x over
    the run (the adaptive gain's effect on the jitter)."""
    t = np.arange(n)[:, None]
    smooth = np.array([0.1, -0.05, 0.08, 0.5, 0.2, -0.3]) * np.exp(-t / 30.0)
    grow = 1.0 + 3.0 * t / n
    return smooth + noise * grow * rng.normal(size=(n, 6)) * np.abs(smooth[0])


@pytest.mark.parametrize("noise", [0.0, 0.002, 0.02, 0.1])
def test_local_peaks_do_not_count_jitter_at_any_level(noise):
    """Gaussian jitter, growing through the run, at levels from none to 10 % of the initial
    speed: no peak against the local scale, where the old jump count counts many."""
    rng = np.random.default_rng(17)
    total, old = 0, 0
    for _ in range(20):
        screw = _decaying_screw(100, noise, rng)
        total += local_peaks(screw).n
        old += screw_measures(screw, 0.25).peaks
    assert total <= 1  # white noise: about 0.03 false peaks per run
    if noise >= 0.1:
        assert old > 100  # the old measure counts the jitter


@pytest.mark.parametrize("noise", [0.002, 0.02])
def test_local_peaks_find_isolated_excursions_above_the_noise(noise):
    """Isolated one-cycle excursions of 15 local noise sds (and above the floor) are found,
    each once and where they are."""
    rng = np.random.default_rng(23)
    screw = _decaying_screw(100, noise, rng)
    at = [15, 40, 41 + 20, 88]
    for k in at:
        sd = noise * (1.0 + 3.0 * k / 100) * abs(screw[0, 0])
        screw[k, 0] += max(15 * sd, 0.1 * np.linalg.norm(screw[0, :3]))
    lp = local_peaks(screw)
    assert lp.n == len(at)
    assert sorted(lp.cycles.tolist()) == at
    # below the floor (a tiny bump on a noiseless screw) is no peak
    quiet = _decaying_screw(100, 0.0, rng)
    quiet[50, 0] += 0.01 * np.linalg.norm(quiet[0, :3])
    assert local_peaks(quiet).n == 0
    quiet[50, 0] += 0.2 * np.linalg.norm(quiet[0, :3])
    assert local_peaks(quiet).n == 1


def test_the_flipping_estimator_returns_the_second_ippe_solution(panda):
    """Probability 1: every monocular frame gets IPPE's second pose, far from the first in
    rotation yet reprojecting the pixels nearly as well; probability 0: the plain estimator;
    a stereo law never flips."""
    from scipy.spatial.transform import Rotation

    from constrained_servo.controller.controller import StereoServoController
    from constrained_servo.controller.jacobians import ImageJacobian
    from constrained_servo.geometry.stereo import camera_rows
    from constrained_servo.robot.kinematics import KinematicState
    from constrained_servo.studies.smoothness import FlippingPoseJacobian

    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    pts = kin.points_world(panda.points_tool)
    rng = np.random.default_rng(3)
    s = panda.rig.features(pts) + rng.normal(0.0, 0.05, 4 * len(pts))

    def config(law):
        c = StereoServoController(
            panda.model,
            panda.tool_frame,
            panda.rig,
            panda.points_tool,
            law=law,
            gain=1.0,
            dt=panda.dt,
            jacobian="estimated",
        )
        return c.law_step.jacobian.config

    plain = ImageJacobian(config("left"))._estimate_pose(s, None)
    flip = FlippingPoseJacobian(config("left"), 1.0, 5)
    second = flip._estimate_pose(s, None)
    never = FlippingPoseJacobian(config("left"), 0.0, 5)._estimate_pose(s, None)
    np.testing.assert_allclose(never.homogeneous, plain.homogeneous, atol=1e-12)
    angle = np.degrees(Rotation.from_matrix(plain.rotation.T @ second.rotation).magnitude())
    assert angle > 5.0 and flip.flip_cycles == [0]
    cam = panda.rig.camera("left")
    uv = s[camera_rows("left", len(pts))].reshape(-1, 2)

    def reproj(pose):
        p = panda.points_tool @ pose.rotation.T + pose.translation
        return float(np.sqrt(np.mean((cam.project(p).pixels - uv) ** 2)))

    assert reproj(plain) < 0.1
    assert reproj(second) < 1.0  # px: a near-equivalent solution
    flip.reset()
    assert flip.flip_cycles == []
    st = FlippingPoseJacobian(config("stereo"), 1.0, 5)
    st._estimate_pose(s, None)
    assert st.flip_cycles == []


def test_flips_make_peaks_where_the_noise_is_low(tmp_path):
    out = tmp_path / "sm"
    argv = ["--positions", "4", "--steps", "60", "--noise-levels", "0.05", "1.0"]
    argv += ["--sweep-positions", "2", "--out", str(out), "--workers", "1", "--no-progress"]
    assert run_study("smoothness", [*argv, "--seed", "1"]) == 0
    s = json.loads((out / "summary.json").read_text())
    laws = s["laws"]
    assert set(laws) == {"left", "right", "stereo", "left (flips)", "right (flips)"}
    assert set(s["controls_exact_jacobian"]) == {"left", "right", "stereo"}
    assert s["noise_px"] == 0.05 and s["noise_levels_px"] == [0.05, 1.0]
    for mono in ("left (flips)", "right (flips)"):
        assert laws[mono]["mean_peaks"] > laws["stereo"]["mean_peaks"]
        assert laws[mono]["flips_injected"] > 0
        assert 0 < laws[mono]["flips_detected"] <= laws[mono]["flips_injected"]
    assert len(laws["left"]["peaks"]) == 4
    sweep = {r["noise_px"]: r for r in s["sweep"]}
    assert sweep[0.05]["positions"] == 4 and sweep[1.0]["positions"] == 2
    # at 1 px the old jump count counts the jitter, the local-scale peaks do not
    assert sweep[1.0]["jump_peaks stereo"] > 3 * max(sweep[1.0]["peaks stereo"], 1.0)
    report = (out / "report.md").read_text()
    for fig in (
        "fig8_screws.png",
        "fig8_screws_flips.png",
        "peaks_noise_sweep.png",
        "fig4_image_trajectories_desired.png",
        "fig4_image_trajectories_estimated.png",
    ):
        assert (out / fig).stat().st_size > 1000 and f"({fig})" in report
    cs = {c["claim"][:40]: c for c in s["claims"]}
    assert len(s["claims"]) == 3 and all(c["n"] == 4 for c in s["claims"])
    assert any(k.startswith("Stereo image trajectories") for k in cs)
    assert "deviation from straight" in report and "Noise sweep" in report
    for law in laws.values():
        assert len(law["image_deviation_px"]) == 4 and law["image_deviation_left_px"] >= 0
    _crafted_summaries(s)


def _crafted_summaries(s):
    """Each claim's rule fails a false claim and passes a true one at the study's n (30)."""
    from constrained_servo.studies.smoothness import claims

    c = json.loads(json.dumps(s))
    c["claim_positions"] = 30
    # true claims: peaks beyond the margin, deviation beyond it, peaks that the exact J lacks
    c["peaks_mono_minus_stereo"], c["peaks_mono_minus_stereo_ci95"] = 2.0, [0.8, 3.1]
    c["deviation_mono_over_stereo"], c["deviation_mono_over_stereo_ci95"] = 1.9, [1.6, 2.3]
    c["peaks_mono_flips_minus_exact"], c["peaks_mono_flips_minus_exact_ci95"] = 2.0, [1.2, 2.9]
    assert [x.verdict for x in claims(c)] == ["reproduced qualitatively"] * 3
    # false ones: stereo peaks more, stereo deviates more, the exact J keeps the peaks
    c["peaks_mono_minus_stereo"], c["peaks_mono_minus_stereo_ci95"] = -3.0, [-5.0, -1.0]
    c["deviation_mono_over_stereo"], c["deviation_mono_over_stereo_ci95"] = 0.5, [0.4, 0.6]
    c["peaks_mono_flips_minus_exact"], c["peaks_mono_flips_minus_exact_ci95"] = 0.1, [-0.2, 0.3]
    assert [x.verdict for x in claims(c)] == ["contradicted"] * 3
    c["peaks_mono_minus_stereo_ci95"] = [-1.0, 2.0]
    assert claims(c)[0].verdict == "not testable"
    # the 0.05 px rerun (issue 26): 0.17 [0.017, 0.55] excluded 0 and read "reproduced";
    # against the declared margin of 0.5 peaks per run it is not shown, inside it none
    c["peaks_mono_minus_stereo"], c["peaks_mono_minus_stereo_ci95"] = 0.17, [0.017, 0.55]
    assert claims(c)[0].verdict == "not testable"
    c["peaks_mono_minus_stereo_ci95"] = [0.017, 0.4]
    assert claims(c)[0].verdict == "contradicted"
    c["peaks_mono_flips_minus_exact_ci95"] = [0.017, 0.55]
    assert claims(c)[2].verdict == "not testable"


@pytest.mark.parametrize(
    "argv",
    [
        ["--noise-levels", "0"],
        ["--noise-levels", "0.05", "7"],
        ["--noise-levels", "x"],
        ["--noise", "9"],
        ["--flip-probability", "1.5"],
        ["--peak-k", "0"],
    ],
)
def test_bad_input_is_rc_2_before_any_trial(argv, tmp_path, monkeypatch, capsys):
    from constrained_servo.studies import framework

    class NoTrials:  # pragma: no cover - must not be used
        def __init__(self, *a, **k):
            raise AssertionError("trials started")

    monkeypatch.setattr(framework, "TrialRunner", NoTrials)
    rc = cli_main(["study", "smoothness", *argv, "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "error" in err
