"""The compiled control step against the numpy reference."""

import dataclasses

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import (
    DegenerateRigError,
    KinematicState,
    SingularTaskError,
    make_controller,
)
from constrained_servo.codegen import find_compiler

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler (apt-get install gcc)")


@pytest.mark.parametrize("law", ["left", "right", "stereo", "constrained"])
def test_compiled_step_equals_numpy_step(setup, law):
    a = make_controller(setup, law, gain=1.5, posture_gain=0.7)
    b = make_controller(setup, law, gain=1.5, posture_gain=0.7, accelerate="compiled")
    kin = KinematicState(setup.model, setup.tool_frame)
    sg = goal_features(setup)
    rng = np.random.default_rng(5)
    q = setup.q_start.copy()
    for _ in range(40):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool)) + rng.normal(0, 0.5, sg.size)
        x, y = a.compute(q, s, sg), b.compute(q, s, sg)
        np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-8, atol=1e-10 * np.abs(x.qdot).max())
        np.testing.assert_allclose(y.screw, x.screw, rtol=1e-8, atol=1e-10 * np.abs(x.screw).max())
        np.testing.assert_array_equal(y.at_limit, x.at_limit)
        q = q + x.qdot * a.dt


def test_compiled_step_clips_at_limits_like_numpy(panda):
    import pinocchio as pin

    model = pin.Model(panda.model)
    upper = model.upperPositionLimit.copy()
    upper[0] = panda.q_start[0] + 1e-3
    model.upperPositionLimit = upper
    tight = dataclasses.replace(panda, model=model)
    a = make_controller(tight, "constrained", gain=3.0)
    b = make_controller(tight, "constrained", gain=3.0, accelerate="compiled")
    kin = KinematicState(model, tight.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    x, y = a.compute(panda.q_start, s, goal_features(panda)), b.compute(panda.q_start, s, goal_features(panda))
    assert 0 in x.at_limit.tolist()
    np.testing.assert_array_equal(y.at_limit, x.at_limit)
    np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-8)


def test_compiled_errors(panda):
    one = dataclasses.replace(panda, points_tool=panda.points_tool[:1])
    c = make_controller(one, "constrained", accelerate="compiled")
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = one.rig.features(kin.points_world(one.points_tool))
    with pytest.raises(SingularTaskError, match="fewer than 6"):
        c.compute(panda.q_start, s, s + 1.0)
    with pytest.raises(ValueError, match="accelerate='compiled' supports"):
        make_controller(panda, "stereo", jacobian="desired", accelerate="compiled")
    with pytest.raises(ValueError, match="valid choices: numpy, compiled, auto"):
        make_controller(panda, "stereo", accelerate="fortran")


def test_compiled_degenerate_rig_raises():
    from test_epipolar import degenerate_features, degenerate_rig

    rig = degenerate_rig()
    from constrained_servo import load_robot

    panda = load_robot("panda")
    setup = dataclasses.replace(panda, rig=rig, points_tool=panda.points_tool[:2])
    c = make_controller(setup, "constrained", accelerate="compiled")
    good = rig.features(np.array([[0.1, 0.05, 1.0]]))
    s = np.concatenate([good, degenerate_features(rig.F)])
    with pytest.raises(DegenerateRigError, match=r"points \[1\]"):
        c.compute(panda.q_start, s, s)


@pytest.mark.parametrize("objective", ["constrained", "stacked"])
def test_compiled_qp_cost_equals_numpy_qp(setup, objective):
    from constrained_servo.qp.backends import available_backends

    backend = "daqp" if "daqp" in available_backends() else "osqp"
    opts = {"backend": backend, "objective": objective}
    a = make_controller(setup, "qp", gain=1.5, qp=opts)
    b = make_controller(setup, "qp", gain=1.5, qp=opts, accelerate="compiled")
    kin = KinematicState(setup.model, setup.tool_frame)
    sg = goal_features(setup)
    rng = np.random.default_rng(9)
    q = setup.q_start.copy()
    for _ in range(30):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool)) + rng.normal(0, 0.5, sg.size)
        x, y = a.compute(q, s, sg), b.compute(q, s, sg)
        np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-7, atol=1e-9 * np.abs(x.qdot).max())
        assert y.info["active_limits"] == x.info["active_limits"]
        q = q + x.qdot * a.dt


def test_compiled_qp_needs_a_primary_only_cost(panda):
    with pytest.raises(ValueError, match="neither secondary tasks nor visibility"):
        make_controller(panda, "qp", qp={"secondary": ["posture"]}, accelerate="compiled")
    auto = make_controller(panda, "qp", qp={"secondary": ["posture"]}, accelerate="auto")
    assert auto.implementation == "numpy"  # falls back to numpy
