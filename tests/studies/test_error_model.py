"""Study ``error-model``: the image error model, the fit of b, the paper's intervals, rulings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from constrained_servo.exceptions import InvalidInputError
from constrained_servo.geometry.stereo import camera_rows
from constrained_servo.robot.kinematics import KinematicState
from constrained_servo.robot.setup import load_robot
from constrained_servo.studies import error_model as em
from constrained_servo.studies import verdicts as vd
from constrained_servo.studies.mono_vs_stereo import PAPER
from constrained_servo.studies.trials import LawRun, TrialTask

QUIET = em.ImageErrorModel(distortion_residual_px=0.0, blur_gain=0.0, outlier_rate=0.0)


@pytest.fixture(scope="module")
def goal():
    setup = load_robot("panda")
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    return setup.rig, kin.points_world(setup.points_tool)


def _draws(model, rig, pts, n, seed=0):
    rng = np.random.default_rng(seed)
    return np.array([model.draw(rig, pts, rng) for _ in range(n)])


def test_common_random_numbers_scale_only_the_right_camera(goal):
    rig, pts = goal
    m = len(pts)
    a = QUIET.draw(rig, pts, np.random.default_rng(3))
    b = QUIET.with_factor(2.5).draw(rig, pts, np.random.default_rng(3))
    left, right = camera_rows("left", m), camera_rows("right", m)
    np.testing.assert_array_equal(a[left], b[left])
    np.testing.assert_allclose(b[right], 2.5 * a[right], rtol=1e-12)


def test_detection_error_has_its_deviation(goal):
    rig, pts = goal
    e = _draws(QUIET, rig, pts, 4000)
    assert e.std() == pytest.approx(QUIET.detection_px, rel=0.03)
    assert abs(e.mean()) < 0.02


def test_outliers_come_at_their_rate_and_size(goal):
    rig, pts = goal
    model = em.ImageErrorModel(
        detection_px=0.0, distortion_residual_px=0.0, blur_gain=0.0, outlier_rate=0.2
    )
    e = _draws(model.with_factor(2.0), rig, pts, 3000).reshape(3000, len(pts), 2, 2)
    size = np.linalg.norm(e, axis=-1)  # (draws, point, camera)
    hit = size > 0
    # left at the rate, right at the rate times b; 6000 trials per camera: 4 sd of a binomial
    for cam, rate in ((0, 0.2), (1, 0.4)):
        frac = hit[:, :, cam].mean()
        assert abs(frac - rate) < 4 * np.sqrt(rate * (1 - rate) / hit[:, :, cam].size)
    lo, hi = model.outlier_px
    assert np.all((size[hit] >= lo - 1e-9) & (size[hit] <= hi + 1e-9))


def test_lens_residual_vanishes_at_the_principal_point_and_grows_outward(goal):
    """Along one ray from the principal point the residual is a rho^3 + b rho^2 (radial and
    decentring): zero at the centre, and the third point follows from the first two."""
    rig, _ = goal
    cam = rig.left
    corner = 0.5 * np.hypot(cam.width, cam.height)
    fracs = np.array([0.0, 0.2, 0.4, 0.8])
    px = cam.K[:2, 2] + fracs[:, None] * corner * np.array([0.8, 0.6])
    pts_cam = (cam.K_inv @ np.c_[px, np.ones(len(px))].T).T  # depth 1 m
    pts = (cam.rotation @ pts_cam.T).T + cam.center
    model = em.ImageErrorModel(detection_px=0.0, blur_gain=0.0, outlier_rate=0.0)
    e = _draws(model, rig, pts, 50)[:, camera_rows("left", 4)].reshape(50, 4, 2)
    np.testing.assert_allclose(e[:, 0], 0.0, atol=1e-12)
    V = np.array([[f**3, f**2] for f in fracs[1:3]])
    for draw in e:
        ab = np.linalg.solve(V, draw[1:3])  # (2, 2): a and b per image axis
        np.testing.assert_allclose(draw[3], np.array([0.8**3, 0.8**2]) @ ab, rtol=1e-9)
    assert np.linalg.norm(e[:, 3], axis=1).mean() > 3 * np.linalg.norm(e[:, 1], axis=1).mean()


def test_blur_grows_the_deviation_with_defocus(goal):
    rig, pts = goal
    model = em.ImageErrorModel(distortion_residual_px=0.0, outlier_rate=0.0, blur_gain=2.0)
    depth = rig.left.project(pts, check=False).depths
    expected = 1.0 + 2.0 * np.abs(depth / model.focus_m - 1.0)
    e = _draws(model, rig, pts, 4000)[:, camera_rows("left", len(pts))]
    got = e.reshape(4000, len(pts), 2).std(axis=(0, 2))
    np.testing.assert_allclose(got, expected, rtol=0.04)


def test_crossing_interpolates_and_says_nan_when_never_reached():
    curve = np.array(em.FIT_FACTORS)  # ratio = b
    assert em.crossing(curve, 1.92) == pytest.approx(1.92)
    assert np.isnan(em.crossing(curve, 10.0))
    assert np.isnan(em.crossing(curve + 5.0, 1.92))  # already past it at the grid's start


def test_fit_recovers_a_known_factor():
    rng = np.random.default_rng(0)
    left = rng.gamma(2.0, 0.004, 60)
    true_b = 1.6  # right error = left error x b / 1.6 x 1.92: crosses 1.92 at b = 1.6
    right = left[:, None] * np.array(em.FIT_FACTORS)[None, :] * (1.92 / true_b)
    fit = em.fit_factor((left, right), seed=1)
    assert fit.value == pytest.approx(true_b * em.PAPER_RIGHT_OVER_LEFT / 1.92, rel=1e-9)
    assert fit.low <= fit.value <= fit.high


def test_paper_intervals_carry_the_papers_values():
    p = em.paper_intervals(seed=0)
    assert p["mono / stereo"].value == pytest.approx(PAPER["mono"][0] / PAPER["stereo"][0])
    assert p["var right / stereo"].value == pytest.approx(PAPER["right"][1] / PAPER["stereo"][1])
    assert p["spread left"].value == pytest.approx(PAPER["left"][1] / PAPER["left"][0] ** 2)
    for iv in p.values():
        assert iv.low < iv.value < iv.high
    # the sampling interval of a mean ratio from 99 runs per law is the delta method's
    assert p["right / left"].low == pytest.approx(1.92 * np.exp(-1.96 * 0.167), rel=0.08)


def _summary(value, low, high):
    paper = {
        k: {"value": iv.value, "value_ci95": [iv.low, iv.high]}
        for k, iv in em.paper_intervals().items()
    }
    pred = {
        k: {
            "value": value * paper[k]["value"],
            "value_ci95": [low * paper[k]["value"], high * paper[k]["value"]],
        }
        for k in em.QUANTITIES
    }
    d = {"n": 99, "predicted": pred, "factor": 1.5, "fit_n": 99}
    return {"paper": paper, "models": {"realistic": d, "gaussian": d}}


def test_rulings_pass_a_true_prediction_and_fail_a_false_one():
    good = em.rulings(_summary(1.0, 0.97, 1.03), "realistic")
    assert {r.verdict for r in good.values()} == {vd.REPRODUCED}
    bad = em.rulings(_summary(0.1, 0.09, 0.11), "realistic")
    assert bad["spread left"].verdict == vd.CONTRADICTED
    assert bad["mono / stereo"].verdict != vd.REPRODUCED
    claims = em.claims(_summary(0.1, 0.09, 0.11))
    assert len(claims) == 5 and all(c.verdict != vd.REPRODUCED for c in claims)


def test_a_trial_takes_one_goal_error_not_two():
    setup = load_robot("panda")
    with pytest.raises(InvalidInputError, match="goal_noise_px"):
        TrialTask(
            0,
            "panda",
            setup.rig,
            0,
            (LawRun("left", "left"),),
            goal_noise_px=1.0,
            goal_error_model=QUIET,
        )


def test_the_quick_study_fits_then_predicts_on_new_positions(tmp_path):
    assert em.main(["--quick", "--out", str(tmp_path), "--no-progress", "--workers", "1"]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    real = s["models"]["realistic"]
    assert real["fit_n"] == 6 and real["n"] == 8  # stage 2 ran, on its own positions
    assert np.isfinite(real["factor"]) and set(real["predicted"]) == set(em.QUANTITIES)
    assert s["trials"] == 2 * 6 * len(em.FIT_FACTORS) + 2 * 8
    assert (tmp_path / "fit.png").is_file() and (tmp_path / "predictions.png").is_file()
    assert len(s["claims"]) == 5


def test_a_bad_option_is_one_line():
    with pytest.raises(InvalidInputError, match="fit-positions"):
        em.main(["--fit-positions", "1"])
