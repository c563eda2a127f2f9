"""The rotations study: the free-flying integration, the laws, a tiny run, bad input, claims."""

from __future__ import annotations

import json
import math

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo import InvalidInputError
from constrained_servo.cli.main import main as cli_main
from constrained_servo.geometry.epipolar import (
    epipolar_gradient,
    epipolar_projector,
    gradient_operator,
)
from constrained_servo.geometry.stereo import camera_rows
from constrained_servo.laws.reference import (
    Law,
    constrained_screw,
    monocular_screw,
    stacked_screw,
)
from constrained_servo.studies import STUDIES
from constrained_servo.studies import rotations as r
from constrained_servo.studies.common import robot
from constrained_servo.studies.suite import SIZES


def _pose(seed: int) -> pin.SE3:
    rng = np.random.default_rng(seed)
    return pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))


# -- the free-flying tool -----------------------------------------------------------------


def test_a_pure_rotation_keeps_the_origin_and_rotates_in_world_axes():
    pose = _pose(1)
    w = np.array([0.3, -0.2, 0.5])
    out = r.integrate_screw(pose, np.concatenate([np.zeros(3), w]), 0.7)
    np.testing.assert_allclose(out.translation, pose.translation, atol=1e-12)
    np.testing.assert_allclose(out.rotation, pin.exp3(0.7 * w) @ pose.rotation, atol=1e-12)


def test_a_pure_translation_moves_the_origin_in_world_axes():
    pose = _pose(2)
    v = np.array([0.1, 0.4, -0.3])
    out = r.integrate_screw(pose, np.concatenate([v, np.zeros(3)]), 0.5)
    np.testing.assert_allclose(out.translation, pose.translation + 0.5 * v, atol=1e-12)
    np.testing.assert_allclose(out.rotation, pose.rotation, atol=1e-12)


def test_a_constant_screw_is_the_exp6_motion_of_its_world_twist():
    # T = (v, w) at the tool origin p, world axes: the world twist is (v - w x p, w), and a
    # screw held for t moves the pose by exp6(t * twist) on the left
    pose = _pose(3)
    T = np.array([0.2, -0.1, 0.3, 0.4, 0.1, -0.6])
    p = pose.translation
    twist = pin.Motion(T[:3] - np.cross(T[3:], p), T[3:])
    for t in (1e-3, 0.05, 1.3):
        out = r.integrate_screw(pose, T, t)
        ref = pin.exp6(twist * t) * pose
        np.testing.assert_allclose(out.homogeneous, ref.homogeneous, atol=1e-12)


def test_the_integration_is_a_free_flyer_joints():
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "free")
    pose = _pose(4)
    T = np.array([0.05, 0.2, -0.1, -0.3, 0.2, 0.1])
    data = model.createData()
    q = pin.SE3ToXYZQUAT(pose)
    pin.forwardKinematics(model, data, q)
    J = pin.computeJointJacobian(model, data, q, j)  # LOCAL
    Jw = np.kron(np.eye(2), pose.rotation) @ J  # LOCAL_WORLD_ALIGNED at the origin
    v = np.linalg.solve(Jw, T)
    q2 = pin.integrate(model, q, v * 0.4)
    ref = pin.XYZQUATToSE3(q2)
    np.testing.assert_allclose(r.integrate_screw(pose, T, 0.4).homogeneous, ref.homogeneous, 1e-10)


def test_the_image_motion_is_j_times_the_screw():
    setup = robot("panda")
    pair = r.draw_pair(setup, "optical", 90.0, np.random.default_rng(5), 50)
    assert pair is not None
    pose = pair.start
    rig, P = setup.rig, setup.points_tool
    pts = r.world_points(pose, P)
    J = rig.features_and_jacobian(pts, pose.translation).jacobian
    T = np.array([0.02, -0.03, 0.01, 0.2, -0.1, 0.3])
    h = 1e-6
    ds = (
        rig.features(r.world_points(r.integrate_screw(pose, T, h), P))
        - rig.features(r.world_points(r.integrate_screw(pose, T, -h), P))
    ) / (2 * h)
    np.testing.assert_allclose(ds, J @ T, rtol=1e-5, atol=1e-4)
    assert np.linalg.norm(J @ T) > 10.0  # px/s: not a vacuous comparison


def test_the_fused_screws_equal_the_reference_laws():
    setup = robot("panda")
    rng = np.random.default_rng(6)
    pair = r.draw_pair(setup, "image", 60.0, rng, 50)
    assert pair is not None
    rig, P = setup.rig, setup.points_tool
    fj = rig.features_and_jacobian(r.world_points(pair.start, P), pair.start.translation)
    s, J = fj.features, fj.jacobian
    e = s - rig.features(r.world_points(pair.goal, P)) + rng.normal(0, 2.0, s.shape)
    op = gradient_operator(rig.F)
    m = len(P)
    for law in (Law.LEFT, Law.RIGHT):
        rows = camera_rows(law.value, m)
        np.testing.assert_allclose(
            r.screw(law, J, e, s, op, 3.0), monocular_screw(J[rows], e[rows], 3.0), rtol=1e-8
        )
    np.testing.assert_allclose(r.screw(Law.STEREO, J, e, s, op, 3.0), stacked_screw(J, e, 3.0))
    Pm = epipolar_projector(epipolar_gradient(rig.F, s))
    np.testing.assert_allclose(
        r.screw(Law.CONSTRAINED, J, e, s, op, 3.0), constrained_screw(J, Pm, e, 3.0), rtol=1e-7
    )


@pytest.mark.parametrize("axis", r.AXES)
@pytest.mark.parametrize("level", [0.0, 90.0, 180.0])
def test_a_pair_is_rotated_by_its_level_about_its_axis(axis, level):
    setup = robot("panda")
    pair = r.draw_pair(setup, axis, level, np.random.default_rng(7), 100)
    assert pair is not None
    assert r.visible(setup.rig, r.world_points(pair.start, setup.points_tool))
    assert r.visible(setup.rig, r.world_points(pair.goal, setup.points_tool))
    dR = pair.start.rotation @ pair.goal.rotation.T
    angle = math.degrees(np.linalg.norm(pin.log3(dR)))
    assert abs(angle - level) <= r.PERTURB_DEG + 1e-9
    assert angle == pytest.approx(pair.angle_deg)
    if axis == "optical":
        assert abs(pair.axis @ setup.rig.left.rotation[:, 2]) == pytest.approx(1.0)
    if axis == "image":
        assert abs(pair.axis @ setup.rig.left.rotation[:, 2]) < 1e-12
    if level == 90.0:  # the rotation's own axis is the drawn one, up to the perturbation
        w = pin.log3(dR)
        assert math.degrees(math.acos(abs(w @ pair.axis) / np.linalg.norm(w))) < 5.0


@pytest.mark.parametrize("bad", ["0,200", "0,x", "0,-10", "", "90,90", "nan"])
def test_bad_levels_are_one_line_errors(bad):
    with pytest.raises(InvalidInputError, match="--levels") as e:
        r.parse_levels(bad)
    assert "\n" not in str(e.value)


def test_levels_parse():
    assert r.parse_levels("0, 30,180") == [0.0, 30.0, 180.0]


# -- the study ----------------------------------------------------------------------------


def test_registered_in_the_studies_and_the_suite():
    assert STUDIES["rotations"] == "rotations" and "rotations" in SIZES


@pytest.mark.parametrize(
    "argv",
    [
        ["--levels", "0,200"],
        ["--levels", "0,abc"],
        ["--levels=-30,90"],
        ["--pairs", "0"],
        ["--small-pairs", "-1"],
        ["--margin", "0"],
        ["--retreat-margin", "-0.1"],
        ["--axes", "sideways"],
    ],
)
def test_bad_input_is_rc_2_before_any_trial(argv, tmp_path, monkeypatch, capsys):
    from constrained_servo.studies import framework

    class NoTrials:  # pragma: no cover - must not be used
        def __init__(self, *a, **k):
            raise AssertionError("trials started")

    monkeypatch.setattr(framework, "TrialRunner", NoTrials)
    out = tmp_path / "o"
    rc = cli_main(["study", "rotations", *argv, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "error" in err


def test_help_lists_the_options(capsys):
    rc = cli_main(["study", "rotations", "--help"])
    out = capsys.readouterr().out
    assert rc == 0 and "--levels" in out and "--small-pairs" in out


def test_a_tiny_run_stereo_converges_from_180_about_the_optical_axis(tmp_path):
    out = tmp_path / "rot"
    argv = ["--levels", "0,180", "--axes", "optical", "--pairs", "4", "--small-pairs", "2"]
    argv += ["--out", str(out), "--no-progress", "--workers", "1", "--seed", "3"]
    assert r.STUDY.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("cells", "paired_reached", "per_pair", "claims", "level_stats", "identities"):
        assert key in s
    assert (out / "rotations_reached.png").exists() and (out / "rotations_retreat.png").exists()
    cells = {(c["level_deg"], c["law"], c["jacobian"]): c for c in s["cells"]}
    assert len(cells) == 2 * len(r.law_keys())
    top = cells[(180.0, "stereo", "current")]
    assert top["pairs"] == 4 and top["reached"] == 1.0 and top["reached_ci95"][1] == 1.0
    assert top["retreat_m"] < r.RETREAT_MARGIN_M
    left = cells[(180.0, "left", "current")]
    assert left["reached"] == 0.0 and left["retreated"] == 1.0  # Chaumette: off to infinity
    assert left["retreat_m"] > r.RETREAT_STOP_M
    for law in r.law_keys():  # from 0 deg (the perturbation alone) everything converges
        a, b = law.split("/")
        assert cells[(0.0, a, b)]["reached"] == 1.0 and cells[(0.0, a, b)]["pairs"] == 2
    assert s["identities"]["constrained_minus_stacked_max_abs_m"] < 1e-9
    claims = {c["claim"]: c for c in s["claims"]}
    assert len(claims) == len(r.JACOBIANS) + 1 and all(c["n"] for c in claims.values())
    report = (out / "report.md").read_text()
    assert "McNemar" in report and "retreat [mm]" in report


# -- the claims' rules --------------------------------------------------------------------


def _summary(stereo, left, right, retreat_mono, retreat_stereo):
    keys = r.law_keys()
    per = {}
    for key in keys:
        law = key.split("/")[0]
        reached = {"left": left, "right": right}.get(law, stereo)
        per[key] = {
            "reached": list(reached),
            "retreat_m": list(retreat_stereo if law in r.STEREO_LAWS else retreat_mono),
        }
    return {
        "seed": 0,
        "jacobians": list(r.JACOBIANS),
        "margin": r.REACHED_MARGIN,
        "retreat_margin_m": r.RETREAT_MARGIN_M,
        "per_pair": {"optical:180": per},
    }


def test_the_convergence_claim_is_contradicted_when_stereo_fails_as_often_as_mono():
    n = 100
    fails = [i >= 30 for i in range(n)]  # the same 30 pairs fail under every law
    ruling = r.convergence_ruling(fails, fails)
    assert ruling.verdict == "contradicted" and ruling.n == n
    other = [i < 70 for i in range(n)]  # as often, on other pairs
    assert r.convergence_ruling(fails, other).verdict in ("contradicted", "not testable")
    small = list(0.01 * np.random.default_rng(1).random(n))
    claims = r.claims(_summary(fails, fails, fails, small, small[::-1]))
    assert [c.verdict for c in claims[:-1]] == ["contradicted"] * len(r.JACOBIANS)
    assert claims[-1].verdict == "contradicted"  # no retreat either


def test_the_claims_pass_where_stereo_converges_and_mono_retreats():
    n = 100
    rng = np.random.default_rng(0)
    claims = r.claims(
        _summary(
            [True] * n,
            [False] * n,
            [False] * n,
            list(2.0 + rng.random(n)),
            list(0.02 * rng.random(n)),
        )
    )
    assert [c.verdict for c in claims] == ["reproduced qualitatively"] * (len(r.JACOBIANS) + 1)


def test_stereo_must_itself_converge():
    n = 100
    stereo = [i < 60 for i in range(n)]
    ruling = r.stereo_converges_ruling(stereo)
    assert ruling.verdict == "magnitude contradicted"  # above a coin flip, far below 0.9
    assert r.stereo_converges_ruling([True] * n).verdict == "reproduced"


def test_paired_counts_need_the_same_pairs():
    with pytest.raises(InvalidInputError):
        r.paired_counts([True], [True, False])
    assert r.paired_counts([True, True, False], [True, False, False]) == {
        "both": 1,
        "stereo_only": 1,
        "mono_only": 0,
        "neither": 1,
    }


def test_a_run_with_a_wrong_jacobian_is_refused():
    setup = robot("panda")
    pose = r.goal_pose(setup)
    with pytest.raises(InvalidInputError):
        r.servo_free(setup.rig, setup.points_tool, "stereo", "mean", pose, pose, 5, 3.0, 0.05)


def test_measurement_noise_separates_the_estimated_jacobian_from_the_current_one():
    setup = robot("panda")
    pair = r.draw_pair(setup, "optical", 60.0, np.random.default_rng(8), 50)
    assert pair is not None
    args = (setup.rig, setup.points_tool)
    run = lambda law, jac, noise: r.servo_free(  # noqa: E731
        *args, law, jac, pair.start, pair.goal, 60, 6.0, 0.05, noise, 11
    )
    exact, pnp = run("left", "current", 0.0), run("left", "estimated", 0.0)
    assert exact.outcome == pnp.outcome and exact.cycles == pnp.cycles  # PnP: the true pose
    assert pnp.error_3d_m == pytest.approx(exact.error_3d_m, abs=1e-9)
    assert exact.outcome == "reached" and exact.cycles < 60  # stopped early, at the goal
    cur, est = run("left", "current", 0.5), run("left", "estimated", 0.5)
    assert cur.cycles == est.cycles == 60  # with noise every cycle runs
    assert abs(cur.error_3d_m - est.error_3d_m) > 1e-6
    assert run("left", "current", 0.5) == cur  # the draws come from the seed
    st, co = run("stereo", "current", 0.5), run("constrained", "current", 0.5)
    assert st.outcome == co.outcome == "reached"
    assert abs(st.error_3d_m - co.error_3d_m) > 1e-9  # G J != 0 under noise
