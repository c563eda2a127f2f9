"""Lost points: the law runs on the visible points' rows only, or stops and says so."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import ControlStatus, KinematicState, make_controller
from constrained_servo.compiled.codegen import find_compiler
from constrained_servo.qp import QPOptions

LAWS = ["left", "right", "stereo", "constrained", "qp"]


def _measure(setup, q, points=None):
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    return setup.rig.features(kin.points_world(setup.points_tool if points is None else points))


def _subset(setup, keep):
    """The same setup with only the points in ``keep``."""
    return dataclasses.replace(setup, points_tool=setup.points_tool[keep])


def _qp_opts(law):
    return QPOptions(backend="daqp") if law == "qp" else None


@pytest.mark.parametrize("law", LAWS)
def test_lost_point_equals_the_law_on_the_other_points(setup, law, rng):
    """Zeroing a lost point's rows is the law of a controller that never had that point."""
    q = setup.q_start + rng.normal(scale=0.05, size=setup.model.nq)
    s_goal = _measure(setup, setup.q_goal)
    s = _measure(setup, q) + rng.normal(scale=0.2, size=s_goal.size)
    keep = np.array([0, 1, 3])
    s_lost = s.copy()
    s_lost[4 * 2 : 4 * 2 + 2] = np.nan  # point 2 lost in the left image only
    full = make_controller(setup, law, qp=_qp_opts(law))
    out = full.compute(q, s_lost, s_goal)
    assert out.status == ControlStatus.REDUCED
    assert out.info["dropped"] == [2]
    assert np.all(np.isfinite(out.qdot))
    ref = make_controller(_subset(setup, keep), law, qp=_qp_opts(law)).compute(
        q, s.reshape(-1, 4)[keep].reshape(-1), s_goal.reshape(-1, 4)[keep].reshape(-1)
    )
    np.testing.assert_allclose(out.screw, ref.screw, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(out.error.reshape(-1, 4)[2], 0.0)


def test_mask_argument_and_nan_combine(panda):
    s_goal = _measure(panda, panda.q_goal)
    s = _measure(panda, panda.q_start)
    c = make_controller(panda, "constrained")
    s_nan = s.copy()
    s_nan[1] = np.nan
    out = c.compute(panda.q_start, s_nan, s_goal, visible=np.array([True, True, False, True]))
    assert out.info["dropped"] == [0, 2]
    assert out.status == ControlStatus.STOPPED_UNDERCONSTRAINED  # two points: rank 5
    np.testing.assert_array_equal(out.qdot, 0.0)
    full = c.compute(panda.q_start, s, s_goal, visible=np.ones(4, bool))
    assert full.status == ControlStatus.OK and full.info is None
    with pytest.raises(ValueError, match="boolean vector of length 4"):
        c.compute(panda.q_start, s, s_goal, visible=[1, 0, 1, 1])


@pytest.mark.parametrize("law", LAWS)
def test_too_few_visible_points_stop_without_exception(panda, law):
    s_goal = _measure(panda, panda.q_goal)
    s = _measure(panda, panda.q_start)
    c = make_controller(panda, law, qp=_qp_opts(law))
    two = s.copy()
    two[8:] = np.nan
    out = c.compute(panda.q_start, two, s_goal)
    assert out.status == ControlStatus.STOPPED_UNDERCONSTRAINED
    assert "6 DOF" in out.info["stop_reason"]
    np.testing.assert_array_equal(out.qdot, 0.0)
    none = c.compute(panda.q_start, np.full_like(s, np.nan), s_goal)
    assert none.status == ControlStatus.STOPPED_NO_POINTS
    np.testing.assert_array_equal(none.qdot, 0.0)


@pytest.mark.parametrize("jacobian", ["desired", "estimated"])
def test_lost_point_with_image_jacobians(panda, jacobian):
    s_goal = _measure(panda, panda.q_goal)
    s = _measure(panda, panda.q_start)
    s[4:8] = np.nan
    out = make_controller(panda, "stereo", jacobian=jacobian).compute(panda.q_start, s, s_goal)
    assert out.status == ControlStatus.REDUCED and np.all(np.isfinite(out.qdot))


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
def test_compiled_step_with_lost_points_equals_numpy(panda):
    s_goal = _measure(panda, panda.q_goal)
    s = _measure(panda, panda.q_start)
    s[4:6] = np.nan
    a = make_controller(panda, "constrained", accelerate="compiled").compute(
        panda.q_start, s, s_goal
    )
    b = make_controller(panda, "constrained").compute(panda.q_start, s, s_goal)
    np.testing.assert_allclose(a.qdot, b.qdot, rtol=1e-8, atol=1e-12)
    assert a.status == b.status == ControlStatus.REDUCED


@pytest.mark.parametrize("law", ["stereo", "constrained"])
def test_loop_survives_a_point_hidden_mid_run(panda, law):
    """One point hidden for 50 cycles mid-run: no exception, and the run still converges."""
    c = make_controller(panda, law, gain=2.0)
    kin = KinematicState(panda.model, panda.tool_frame)
    s_goal = _measure(panda, panda.q_goal)
    q = panda.q_start.copy()
    statuses = []
    for k in range(300):
        kin.update(q)
        s = panda.rig.features(kin.points_world(panda.points_tool))
        if 50 <= k < 100:
            s[12:16] = np.nan
        out = c.compute(q, s, s_goal)
        statuses.append(out.status)
        q = kin.integrate(q, out.qdot, c.dt)
    assert statuses[60] == ControlStatus.REDUCED and statuses[-1] == ControlStatus.OK
    kin.update(q)
    final = panda.rig.features(kin.points_world(panda.points_tool))
    assert np.abs(final - s_goal).max() < 0.05


@pytest.mark.parametrize("law", ["left", "stereo", "constrained", "qp"])
def test_law_step_stands_alone(panda, law):
    """A law step built from a LawConfig and a KinematicState, without any controller, gives
    the controller's command."""
    from constrained_servo.controller.config import LawConfig
    from constrained_servo.controller.law_steps import make_law_step

    ctrl = make_controller(panda, law, accelerate="numpy")
    config = LawConfig(
        law=ctrl.law,
        rig=panda.rig,
        points_tool=panda.points_tool,
        gain=ctrl.gain,
        gain_schedule=None,
        dt=ctrl.dt,
        damping=ctrl.damping,
        q_rest=panda.q_rest,
        posture_gain=0.0,
    )
    kin = KinematicState(panda.model, panda.tool_frame)
    steps = make_law_step(config, kin, "numpy", None)
    assert steps.step is steps.numpy and not steps.step.checks_inputs
    kin.update(panda.q_start)
    sg = goal_features(panda)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    alone = steps.step.step(kin.q, s, sg, None, None)
    with_ctrl = ctrl.compute(panda.q_start, s, sg)
    np.testing.assert_allclose(alone.qdot, with_ctrl.qdot, rtol=1e-12, atol=1e-15)
    assert alone.status == with_ctrl.status == "ok"
    assert np.abs(alone.qdot).max() > 1e-3
