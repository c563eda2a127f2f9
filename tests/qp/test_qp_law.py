"""The QP law in closed loop: eq. 9 when nothing is active, limits, failures, visibility,
priority."""

import dataclasses
import warnings

import numpy as np
import pytest
from qp_helpers import BACKENDS, FAST_BACKENDS, features, goal_features

from constrained_servo import (
    InfeasibleProblemError,
    KinematicState,
    Scenario,
    SolverError,
    constrained_screw,
    epipolar_gradient,
    epipolar_projector,
    make_controller,
    simulate,
)
from constrained_servo.qp import QPOptions


def _run_against_eq9(setup, backend, steps):
    ctrl = make_controller(setup, "qp", qp=QPOptions(backend=backend))
    s_goal = goal_features(setup)
    kin = KinematicState(setup.model, setup.tool_frame)
    q, screws, worst = setup.q_start.copy(), [], 0.0
    for _ in range(steps):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool))
        out = ctrl.compute(q, s, s_goal)
        assert out.info["active_limits"] == [] and not out.info["qp_fallback"]
        assert np.all(np.abs(out.qdot) < kin.velocity_limit)  # no bound active
        J = ctrl.image_jacobian(s, s_goal)
        ref = constrained_screw(
            J, epipolar_projector(epipolar_gradient(setup.rig.F, s)), s - s_goal, ctrl.gain
        )
        worst = max(worst, np.linalg.norm(out.screw - ref) / np.linalg.norm(ref))
        screws.append(out.screw)
        q = kin.integrate(q, out.qdot, ctrl.dt)
    return worst, np.array(screws)


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_qp_screw_is_eq9_and_backends_agree(robot, request):
    from constrained_servo import load_robot

    setup = load_robot(robot)
    traces = {}
    for backend in BACKENDS:
        worst, traces[backend] = _run_against_eq9(setup, backend, 60)
        assert worst <= 1e-6, (backend, worst)
    ref = traces[BACKENDS[0]]
    scale = np.linalg.norm(ref, axis=1)[:, None]
    for backend, screws in traces.items():
        assert np.all(np.abs(screws - ref) <= 1e-5 * scale), backend


def _assert_within_limits(setup, q_hist):
    assert np.all(q_hist >= setup.model.lowerPositionLimit - 1e-12)
    assert np.all(q_hist <= setup.model.upperPositionLimit + 1e-12)


def _with_limit_before_goal(setup):
    """The setup with one joint's limit moved 40 % of the way from its start to its goal."""
    j = int(np.argmax(np.abs(setup.q_goal - setup.q_start)))
    model = setup.model.copy()
    bound = setup.q_start[j] + 0.4 * (setup.q_goal[j] - setup.q_start[j])
    if setup.q_goal[j] > setup.q_start[j]:
        model.upperPositionLimit[j] = bound
    else:
        model.lowerPositionLimit[j] = bound
    return dataclasses.replace(setup, model=model), j, bound


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_goal_beyond_a_joint_limit_stops_at_the_bound(setup, backend):
    limited, j, bound = _with_limit_before_goal(setup)
    sc = Scenario.from_setup(limited)
    ctrl = make_controller(limited, "qp", gain=2.0, qp=QPOptions(backend=backend))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no relaxation warning, no fallback: a normal stop
        tr = simulate(sc, ctrl, steps=150)
    _assert_within_limits(limited, tr.q)
    side = np.sign(setup.q_goal[j] - setup.q_start[j])
    assert tr.q[-1, j] == pytest.approx(
        bound - side * 1e-3, abs=1e-6
    )  # at the bound less the margin
    assert j in tr.extra["active_limits"][-1]
    assert not any(tr.extra["qp_fallback"])
    assert len(tr.extra["solve_time_s"]) == 150 and min(tr.extra["solve_time_s"]) > 0


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_start_slightly_outside_a_limit_recovers_with_a_warning(setup, backend):
    # a joint whose excess keeps the plate in view (a point out of view is lost, as in images)
    j = 1 if setup.name == "panda" else 2
    q_start = setup.q_start.copy()
    up = setup.model.upperPositionLimit[j]
    q_start[j] = up + 0.02
    sc = Scenario.from_setup(setup, q_start=q_start)
    ctrl = make_controller(setup, "qp", qp=QPOptions(backend=backend))
    with pytest.warns(RuntimeWarning, match="outside their position limits"):
        tr = simulate(sc, ctrl, steps=60)
    assert np.all(np.isfinite(tr.qdot))
    assert np.all(np.diff(tr.q[:20, j]) < 0.0)  # moves back toward its range, never further out
    assert np.all(tr.q[:, j] <= q_start[j] + 1e-12)
    inside = np.flatnonzero(tr.q[:, j] <= up)
    assert inside.size and inside[0] < 30
    _assert_within_limits(setup, tr.q[inside[0] :])
    others = np.delete(np.arange(setup.model.nq), j)
    assert np.all(tr.q[:, others] <= setup.model.upperPositionLimit[others])


def _infeasible_case(panda):
    """A point inside the visibility margin and velocities scaled to almost nothing."""
    s = features(panda, panda.q_start)
    size = np.tile([640.0, 480.0, 640.0, 480.0], len(panda.points_tool))
    margin = float(np.minimum(s, size - s).min()) + 5.0  # the nearest border is 5 px too close
    return (
        s,
        goal_features(panda),
        QPOptions(backend="daqp", visibility_margin=margin, velocity_scale=1e-9),
    )


def test_infeasible_qp_strict_raises_default_stops(panda):
    s, s_goal, opts = _infeasible_case(panda)
    ctrl = make_controller(panda, "qp", qp=opts.with_(on_failure="raise"))
    with pytest.raises(InfeasibleProblemError), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the visibility-relaxation notice
        ctrl.compute(panda.q_start, s, s_goal)
    ctrl = make_controller(panda, "qp", qp=opts)
    with pytest.warns(RuntimeWarning, match="closed-form law clipped"):
        out = ctrl.compute(panda.q_start, s, s_goal)
    # the fallback chain: the closed form, clipped to bounds of 1e-9 of the velocity limits
    assert out.info["qp_fallback"] and out.status == "closed-form-fallback"
    assert np.all(np.abs(out.qdot) <= 1e-9 * ctrl.kin.velocity_limit)


def test_solver_failure_strict_raises_default_stops(panda):
    s, s_goal = features(panda, panda.q_start), goal_features(panda)
    opts = QPOptions(backend="osqp", settings={"max_iter": 1})
    with pytest.raises(SolverError, match="maximum iterations"):
        make_controller(panda, "qp", qp=opts.with_(on_failure="raise")).compute(
            panda.q_start, s, s_goal
        )
    ctrl = make_controller(panda, "qp", qp=opts)
    with pytest.warns(RuntimeWarning, match="closed-form law clipped"):
        out = ctrl.compute(panda.q_start, s, s_goal)
    assert np.all(np.isfinite(out.qdot)) and out.status == "closed-form-fallback"
    # the stand-in is the closed form of the QP's objective (eq. 9), within the limits
    ref = make_controller(panda, "constrained").compute(panda.q_start, s, s_goal)
    np.testing.assert_allclose(out.screw, ref.screw, rtol=1e-6, atol=1e-9)


def _goal_leaving_the_image(setup):
    """A goal with one point 30 px beyond the right border of the left image."""
    kin = KinematicState(setup.model, setup.tool_frame)
    direction = np.zeros(setup.model.nq)
    direction[0] = 1.0
    for t in np.linspace(0.0, 1.5, 301):
        for sign in (1.0, -1.0):
            q = setup.q_goal + sign * t * direction
            kin.update(q)
            s = setup.rig.features(kin.points_world(setup.points_tool)).reshape(-1, 4)
            if s[:, 0].max() > 670:
                return q
    raise AssertionError("no goal found")


def test_visibility_constraint_keeps_points_inside(panda):
    q_goal = _goal_leaving_the_image(panda)
    sc = Scenario.from_setup(panda, q_goal=q_goal)
    free = simulate(sc, make_controller(panda, "qp", gain=2.0, qp=QPOptions(backend="daqp")), 150)
    u_free = free.features.reshape(len(free.features), -1, 4)[:, :, 0]
    assert u_free.max() > 640  # the plain law carries the point out of the left image
    ctrl = make_controller(
        panda, "qp", gain=2.0, qp=QPOptions(backend="daqp", visibility_margin=10.0)
    )
    tr = simulate(sc, ctrl, 150)
    f = tr.features.reshape(len(tr.features), -1, 2)
    size = np.array([640.0, 480.0])
    assert np.all(f >= 10.0 - 0.5) and np.all(f <= size - 10.0 + 0.5)
    assert not any(tr.extra["qp_fallback"])


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_strict_priority_keeps_the_primary_screw(panda, backend, rng):
    s_goal = goal_features(panda)
    q = panda.q_start + rng.normal(scale=0.2, size=panda.model.nq)  # away from the rest posture
    s = features(panda, q)
    base = make_controller(panda, "qp", qp=QPOptions(backend=backend)).compute(q, s, s_goal)
    for task in ("posture", "joint-limits"):
        ctrl = make_controller(
            panda, "qp", qp=QPOptions(backend=backend, secondary=(task,), priority="strict")
        )
        out = ctrl.compute(q, s, s_goal)
        assert np.linalg.norm(out.screw - base.screw) <= 1e-6 * np.linalg.norm(base.screw)
        if task == "posture":
            assert np.linalg.norm(out.qdot - base.qdot) > 1e-2
            # and it moves the self-motion toward the rest posture
            assert (out.qdot - base.qdot) @ (panda.q_rest - q) > 0.0
    weighted = make_controller(
        panda,
        "qp",
        qp=QPOptions(
            backend=backend, secondary=("posture",), priority="weighted", weights={"posture": 1.0}
        ),
    )
    assert np.linalg.norm(
        weighted.compute(q, s, s_goal).screw - base.screw
    ) > 1e-3 * np.linalg.norm(base.screw)


@pytest.mark.parametrize("priority", ["strict", "weighted"])
def test_one_point_converges_while_orientation_follows_a_secondary_task(setup, priority):
    points = setup.points_tool[:1]
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    R_goal = kin.tool_rotation.copy()
    s_goal = setup.rig.features(kin.points_world(points))
    from constrained_servo import StereoServoController
    from constrained_servo.qp import OrientationTask

    def run(secondary):
        ctrl = StereoServoController(
            setup.model,
            setup.tool_frame,
            setup.rig,
            points,
            law="qp",
            gain=2.0,
            dt=setup.dt,
            q_rest=setup.q_rest,
            qp=QPOptions(backend="daqp", secondary=secondary, priority=priority),
        )
        q = setup.q_start.copy()
        for _ in range(250):
            kin.update(q)
            q = kin.integrate(
                q,
                ctrl.compute(q, setup.rig.features(kin.points_world(points)), s_goal).qdot,
                setup.dt,
            )
        kin.update(q)
        err_px = np.abs(setup.rig.features(kin.points_world(points)) - s_goal).max()
        err_rot = np.linalg.norm(OrientationTask(R_goal).rotation_error(kin))
        return err_px, err_rot

    px, rot = run((OrientationTask(R_goal, weight=1e-2, gain=2.0),))
    assert px < 0.05  # the point converges in both images
    assert rot < 2e-3  # and the free rotation follows the secondary task
    _, rot_free = run(())
    assert rot_free > 10 * rot  # without the task the orientation is left where it was
