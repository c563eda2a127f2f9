"""The built QP, inspected without a solver: objective, bounds, visibility rows, options."""

import sys

import numpy as np
import pytest
from qp_helpers import goal_features

from constrained_servo import (
    BackendNotInstalledError,
    InvalidInputError,
    KinematicState,
    UnknownNameError,
    constrained_screw,
    epipolar_gradient,
    epipolar_projector,
    make_controller,
    stacked_screw,
)
from constrained_servo.qp import JointLimits, QPLaw, QPOptions, QPProblem, make_backend


def _cycle(setup, q, objective="constrained", **kw):
    ctrl = make_controller(setup, "constrained")
    law = QPLaw.for_controller(ctrl, QPOptions(backend="daqp", objective=objective, **kw))
    ctrl.kin.update(q)
    s_goal = goal_features(setup)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    J = ctrl.image_jacobian(s, s_goal)
    return law, law.build(ctrl.kin, J, s - s_goal, s), ctrl, J, s, s_goal


@pytest.mark.parametrize("objective", ["constrained", "stacked"])
def test_unconstrained_minimiser_is_the_closed_form_screw(setup, objective, rng):
    for _ in range(3):
        q = setup.q_start + rng.normal(scale=0.1, size=setup.model.nq)
        law, cyc, ctrl, J, s, s_goal = _cycle(setup, q, objective)
        p = cyc.problem
        p.check()
        x = np.linalg.solve(p.P, -p.q)
        screw = ctrl.kin.tool_jacobian @ x
        if objective == "constrained":
            P = epipolar_projector(epipolar_gradient(setup.rig.F, s))
            ref = constrained_screw(J, P, s - s_goal, ctrl.gain)
        else:
            ref = stacked_screw(J, s - s_goal, ctrl.gain)
        assert np.linalg.norm(screw - ref) <= 1e-6 * np.linalg.norm(ref)
        assert np.allclose(p.P, p.P.T)
        assert np.linalg.eigvalsh(p.P).min() > 0.0


def test_joint_bounds_keep_the_next_position_inside(panda, rng):
    kin = KinematicState(panda.model, panda.tool_frame)
    lim = JointLimits(
        kin.lower, kin.upper, kin.velocity_limit, 0.02, margin=1e-3, velocity_scale=0.5
    )
    for _ in range(20):
        q = rng.uniform(kin.lower + 1e-3, kin.upper - 1e-3)
        b = lim.bounds(q)
        assert b.relaxed.size == 0
        assert np.all(b.lower <= b.upper)
        assert np.all(np.abs(b.lower) <= 0.5 * kin.velocity_limit + 1e-12)
        assert np.all(np.abs(b.upper) <= 0.5 * kin.velocity_limit + 1e-12)
        for qd in (b.lower, b.upper):
            q_next = q + qd * 0.02
            assert np.all(q_next >= kin.lower + 1e-3 - 1e-12)
            assert np.all(q_next <= kin.upper - 1e-3 + 1e-12)


def test_bound_outside_the_limits_is_relaxed_toward_them(panda):
    kin = KinematicState(panda.model, panda.tool_frame)
    lim = JointLimits(kin.lower, kin.upper, kin.velocity_limit, 0.02, margin=1e-3, recovery=0.2)
    q = panda.q_start.copy()
    q[3] = kin.upper[3] + 0.5  # too far out to come back in one period
    q[1] = kin.lower[1] - 0.001  # slightly out
    b = lim.bounds(q)
    assert sorted(b.relaxed.tolist()) == [1, 3]
    assert np.all(b.lower <= b.upper)
    assert b.upper[3] < 0.0 and b.upper[3] == pytest.approx(-kin.velocity_limit[3])
    assert b.lower[1] == pytest.approx(0.2 * 0.002 / 0.02)  # recover a fifth of the excess
    assert b.upper[1] > 0.0


def test_visibility_rows_match_the_linearised_images(panda, rng):
    margin = 20.0
    law, cyc, ctrl, J, s, _ = _cycle(panda, panda.q_start, visibility_margin=margin)
    p = cyc.problem
    m = len(panda.points_tool)
    assert p.G.shape == (8 * m, panda.model.nv)
    Jq = J @ ctrl.kin.tool_jacobian
    size = np.tile([640.0, 480.0, 640.0, 480.0], m)
    for _ in range(20):
        qd = rng.normal(scale=0.3, size=panda.model.nv)
        s_next = s + Jq @ qd * ctrl.dt
        inside = np.all((s_next >= margin) & (s_next <= size - margin))
        assert inside == bool(np.all(p.G @ qd <= p.h))


def test_problem_check_and_violation():
    p = QPProblem(
        np.eye(2),
        np.zeros(2),
        G=np.array([[1.0, 0.0]]),
        h=np.array([1.0]),
        lb=-np.ones(2),
        ub=np.ones(2),
    )
    p.check()
    assert p.violation(np.array([0.5, 0.5])) == 0.0
    assert p.violation(np.array([1.5, 0.0])) == pytest.approx(0.5)
    with pytest.raises(InvalidInputError):
        QPProblem(np.eye(2), np.zeros(2), lb=np.ones(2), ub=-np.ones(2)).check()
    with pytest.raises(InvalidInputError):
        QPProblem(np.eye(2), np.array([np.nan, 0.0])).check()


def test_options_from_the_cli_dict_and_errors():
    o = QPOptions.parse(
        {
            "backend": "daqp",
            "objective": "stacked",
            "secondary": ["posture", "joint-limits"],
            "visibility_margin": None,
        }
    )
    assert o.backend == "daqp" and o.objective == "stacked"
    assert o.secondary == ("posture", "joint-limits") and o.visibility_margin is None
    assert QPOptions(secondary="posture,orientation").secondary == ("posture", "orientation")
    with pytest.raises(UnknownNameError, match="valid choices"):
        QPOptions.parse({"bakend": "osqp"})
    with pytest.raises(UnknownNameError, match="constrained, stacked"):
        QPOptions(objective="eq9")
    with pytest.raises(UnknownNameError, match="strict, weighted"):
        QPOptions(priority="lexical")
    with pytest.raises(InvalidInputError):
        QPOptions(visibility_margin=-1.0)


def test_unknown_task_and_backend_names(panda):
    ctrl = make_controller(panda, "constrained")
    with pytest.raises(UnknownNameError, match="posture"):
        QPLaw.for_controller(ctrl, QPOptions(backend="daqp", secondary=("elbow-up",)))
    with pytest.raises(UnknownNameError, match="osqp"):
        make_backend("gurobi-direct")
    with pytest.raises(UnknownNameError, match="valid choices"):
        make_backend("qpsolvers:not_a_solver")
    with pytest.raises(UnknownNameError):
        make_backend("daqp:fast")


@pytest.mark.parametrize("name", ["casadi", "daqp", "osqp", "proxsuite", "qpsolvers"])
def test_missing_backend_says_what_to_install(monkeypatch, name):
    from constrained_servo.qp.backends import registry

    monkeypatch.setitem(sys.modules, name, None)  # import NAME -> ImportError
    with pytest.raises(BackendNotInstalledError, match=f"pip install {name}$"):
        make_backend(name)
    assert registry()[name].variants() == []
