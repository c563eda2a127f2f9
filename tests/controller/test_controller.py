import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import (
    KinematicState,
    Law,
    Scenario,
    StereoServoController,
    constrained_screw,
    epipolar_gradient,
    epipolar_projector,
    make_controller,
    simulate,
)

CLOSED = ["left", "right", "stereo", "constrained"]


def _starts(setup, rng, n=3):
    """The robot's start and random starts around it, whose points stay visible."""
    kin = KinematicState(setup.model, setup.tool_frame)
    out = [setup.q_start]
    while len(out) < n:
        q = setup.q_start + rng.normal(scale=0.12, size=setup.model.nq)
        kin.update(q)
        if setup.rig.in_images(setup.rig.features(kin.points_world(setup.points_tool)), 40).all():
            out.append(q)
    return out


@pytest.mark.parametrize("law", CLOSED)
def test_closed_loop_converges(setup, law, rng):
    for q0 in _starts(setup, rng):
        sc = Scenario.from_setup(setup, q_start=q0)
        tr = simulate(sc, make_controller(setup, law, gain=2.0), steps=300)
        assert tr.converged
        assert tr.final_error_px < 0.05
        assert tr.final_error_3d_m < 1e-4
        assert np.all(tr.q >= setup.model.lowerPositionLimit - 1e-12)
        assert np.all(tr.q <= setup.model.upperPositionLimit + 1e-12)


def test_controller_matches_reference_law_along_a_run(panda):
    """The fused controller law equals eq. 9 built from the public reference functions."""
    c = make_controller(panda, "constrained", gain=1.5)
    rng = np.random.default_rng(3)
    kin = KinematicState(panda.model, panda.tool_frame)
    sg = goal_features(panda)
    q = panda.q_start.copy()
    for _ in range(30):
        kin.update(q)
        pts = kin.points_world(panda.points_tool)
        s = panda.rig.features(pts) + rng.normal(scale=0.3, size=sg.size)
        out = c.compute(q, s, sg)
        J = panda.rig.image_jacobian(pts, kin.tool_position)
        P = epipolar_projector(epipolar_gradient(panda.rig.F, s))
        ref = constrained_screw(J, P, s - sg, 1.5)
        np.testing.assert_allclose(c.closed_form_screw(J, s - sg, s), ref, rtol=1e-9)
        # the joint mapping realises the screw (up to the small damping)
        np.testing.assert_allclose(out.screw, ref, rtol=1e-3, atol=1e-6)
        q = q + out.qdot * c.dt


def test_stereo_and_constrained_identical_noiseless_differ_with_noise(panda):
    base = Scenario.from_setup(panda, goal_noise_px=2.0, seed=1)
    a = simulate(base, make_controller(panda, "stereo"), 60)
    b = simulate(base, make_controller(panda, "constrained"), 60)
    np.testing.assert_allclose(a.screw, b.screw, rtol=1e-8, atol=1e-12)
    noisy = Scenario.from_setup(panda, goal_noise_px=2.0, noise_px=1.0, seed=1)
    a = simulate(noisy, make_controller(panda, "stereo"), 60)
    b = simulate(noisy, make_controller(panda, "constrained"), 60)
    assert np.abs(a.screw - b.screw).max() > 1e-7


@pytest.mark.parametrize("jacobian", ["desired", "estimated", "mean", "broyden"])
def test_other_jacobians_converge(panda, jacobian):
    for law in ("left", "constrained"):
        tr = simulate(
            Scenario.from_setup(panda), make_controller(panda, law, 2.0, jacobian=jacobian), 300
        )
        assert tr.converged and tr.final_error_3d_m < 1e-4


def test_posture_term_moves_only_the_self_motion(panda):
    c0 = make_controller(panda, "constrained")
    c1 = make_controller(panda, "constrained", posture_gain=2.0)
    kin = KinematicState(panda.model, panda.tool_frame)
    q = panda.q_start + np.array([0.3, -0.2, 0.4, 0.1, -0.3, 0.2, 0.5])
    kin.update(q)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    o0, o1 = c0.compute(q, s, goal_features(panda)), c1.compute(q, s, goal_features(panda))
    assert np.linalg.norm(o1.qdot - o0.qdot) > 1e-3
    np.testing.assert_allclose(o1.screw, o0.screw, atol=1e-5)


def test_goal_beyond_a_joint_limit_stops_at_the_bound(panda):
    """The goal has joint 1 at 0.35 rad; its upper bound is moved to the start, 0 rad."""
    import dataclasses

    import pinocchio as pin

    model = pin.Model(panda.model)
    upper = model.upperPositionLimit.copy()
    upper[0] = 0.0
    model.upperPositionLimit = upper
    tight = dataclasses.replace(panda, model=model)
    tr = simulate(Scenario.from_setup(tight), make_controller(tight, "constrained", 2.0), 200)
    assert np.all(tr.q <= upper + 1e-12)
    assert np.all(tr.q >= model.lowerPositionLimit - 1e-12)
    assert np.isclose(tr.q[:, 0].max(), 0.0, atol=1e-12)  # pressed against the bound
    assert any(0 in a for a in tr.extra["at_limit"])


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda s: np.where(np.arange(s.size) == 5, np.inf, s), "infinite"),
        (lambda s: np.where(np.arange(s.size) == 5, -np.inf, s), "infinite"),
        (lambda s: s[:-4], "length 16, got shape .12,."),
        (lambda s: s[:, None], "length 16, got shape .16, 1."),
    ],
)
def test_bad_features_raise(panda, bad, match):
    c = make_controller(panda, "constrained")
    sg = goal_features(panda)
    with pytest.raises(ValueError, match=match):
        c.compute(panda.q_start, bad(sg.copy()), sg)


def test_bad_configuration_and_names(panda):
    c = make_controller(panda, "stereo")
    sg = goal_features(panda)
    with pytest.raises(ValueError, match=r"q must be a vector of length 7"):
        c.compute(np.zeros(6), sg, sg)
    with pytest.raises(ValueError, match="valid choices"):
        make_controller(panda, "telepathy")
    with pytest.raises(ValueError, match="unknown frame .nope."):
        StereoServoController(panda.model, "nope", panda.rig, panda.points_tool)
    with pytest.raises(ValueError, match="jacobian"):
        make_controller(panda, "stereo", jacobian="sideways")


def test_law_names():
    assert [x.value for x in Law] == ["left", "right", "stereo", "constrained", "qp"]


@pytest.mark.parametrize("law", CLOSED)
def test_too_few_points_is_a_clear_error(panda, law):
    import dataclasses

    from constrained_servo import SingularTaskError

    two = dataclasses.replace(panda, points_tool=panda.points_tool[:2])
    c = make_controller(two, law)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(two.points_tool))
    with pytest.raises(SingularTaskError, match="fewer than 6 DOF"):
        c.compute(panda.q_start, s, s + 1.0)


@pytest.mark.parametrize("law", ["constrained", "qp"])
def test_a_new_controller_starts_at_rest_under_an_acceleration_limit(panda, law):
    """No reset() needed: the first command of a new controller is within a_max dt of zero."""
    from conftest import goal_features

    from constrained_servo import KinematicState, make_controller

    c = make_controller(panda, law, gain=5.0, acceleration_limit=2.0)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    out = c.compute(
        panda.q_start, panda.rig.features(kin.points_world(panda.points_tool)), goal_features(panda)
    )
    assert np.abs(out.qdot).max() > 0.0
    assert np.all(np.abs(out.qdot) <= 2.0 * c.dt * (1 + 1e-12))


def test_mean_jacobian_is_the_mean_of_current_and_desired(panda):
    cur = make_controller(panda, "stereo", jacobian="current", accelerate="numpy")
    des = make_controller(panda, "stereo", jacobian="desired", accelerate="numpy")
    mean = make_controller(panda, "stereo", jacobian="mean", accelerate="numpy")
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s, sg = panda.rig.features(kin.points_world(panda.points_tool)), goal_features(panda)
    for c in (cur, des, mean):
        c.kin.update(panda.q_start)
    Jc, Jd, Jm = (c.image_jacobian(s, sg) for c in (cur, des, mean))
    assert np.abs(Jc - Jd).max() > 1.0  # start and goal differ
    np.testing.assert_allclose(Jm, 0.5 * (Jc + Jd), rtol=1e-12)


def test_broyden_jacobian_learns_from_the_motion(panda):
    """From a model with every depth doubled, the online estimate converges and ends nearer
    the true Jacobian than it started, in the directions the arm moved."""
    c = make_controller(panda, "stereo", 2.0, jacobian="broyden")
    c.__init__(
        panda.model,
        panda.tool_frame,
        panda.rig,
        panda.points_tool,
        law="stereo",
        gain=2.0,
        dt=panda.dt,
        jacobian="broyden",
        broyden_depth_factor=2.0,
    )
    assert c.implementation == "numpy"
    est = c.law_step.jacobian
    sc = Scenario.from_setup(panda)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_goal)
    J_goal = panda.rig.image_jacobian(kin.points_world(panda.points_tool), kin.tool_position)
    tr = simulate(sc, c, 400)
    assert tr.reached and est.broyden_updates > 50
    kin.update(tr.q[-1])
    J_true = panda.rig.image_jacobian(kin.points_world(panda.points_tool), kin.tool_position)
    moved = tr.screw[: len(tr.screw) // 2]
    before = np.linalg.norm((J_goal / 2.0 - J_true) @ moved.T)
    after = np.linalg.norm((est._broyden_J - J_true) @ moved.T)
    assert after < 0.3 * before
    c.reset()
    assert est.broyden_updates == 0
