"""Fault injection through the public API: every fault class against every law and backend.

Each case runs a few closed-loop cycles and injects its fault mid-run. The behaviour asserted
on every cycle: a finite command, strictly inside the velocity and position limits (also
after ``pin.integrate``), a cycle that returns within the hard bound, and the status and
gate report that name what happened. The long randomised run is ``studies/soak.py``.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import pinocchio as pin
import pytest
from qp_helpers import BACKENDS

from constrained_servo import (
    Camera,
    ConstrainedServoError,
    KinematicState,
    PoseEstimationError,
    StereoRig,
    StereoServoController,
    VisibilityError,
    load_robot,
    make_controller,
)
from constrained_servo.qp import QPOptions

#: The hard bound on one cycle [s] (the issue's acceptance line; the budget is dt-derived).
HARD_CYCLE_S = 1.0
#: QP time budget in these tests [s]: generous, so that a loaded test machine cannot turn a
#: late solve into a fallback (timing under load is measured by studies/soak.py).
TEST_BUDGET_S = 0.5
FAULT_CYCLE = 3
CLOSED_FORM = ("left", "right", "stereo", "constrained")
QP_BACKENDS = [
    b
    for b in ("daqp", "osqp", "proxsuite", "qpsolvers:proxqp", "qpsolvers:osqp", "casadi:osqp")
    if b in BACKENDS
]
LAWS = [*CLOSED_FORM, *(f"qp:{b}" for b in QP_BACKENDS)]


@pytest.fixture(scope="module")
def robots():
    return {name: load_robot(name) for name in ("panda", "ur5")}


def _controller(setup, law, **kw):
    if law.startswith("qp:"):
        opts = QPOptions(backend=law[3:], secondary=("posture",), time_budget=TEST_BUDGET_S)
        return make_controller(setup, "qp", qp=opts, posture_gain=0.5, **kw)
    return make_controller(setup, law, posture_gain=0.5 if setup.model.nv > 6 else 0.0, **kw)


def _goal(setup, q=None):
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal if q is None else q)
    return setup.rig.features(kin.points_world(setup.points_tool))


def _check_cycle(ctrl, q, out, elapsed):
    kin = ctrl.kin
    assert elapsed < HARD_CYCLE_S
    assert np.all(np.isfinite(out.qdot)) and np.all(np.isfinite(out.screw))
    assert np.all(np.abs(out.qdot) <= kin.velocity_limit)
    q_next = pin.integrate(kin.model, q, out.qdot * ctrl.dt)
    if np.all(q >= kin.lower) and np.all(q <= kin.upper):
        assert np.all(q_next >= kin.lower) and np.all(q_next <= kin.upper)
    if ctrl.acceleration_limit is not None:
        prev = np.zeros(kin.nv) if ctrl._prev_for_test is None else ctrl._prev_for_test
        assert np.all(np.abs(out.qdot - prev) <= ctrl.acceleration_limit * ctrl.dt * (1 + 1e-12))
    ctrl._prev_for_test = out.qdot
    return q_next


def _run(ctrl, setup, fault=None, steps=FAULT_CYCLE + 3, q0=None, rng=None):
    """Closed loop with ``fault(s)`` applied to the measurement of cycle FAULT_CYCLE."""
    kin = KinematicState(setup.model, setup.tool_frame)
    s_goal = _goal(setup)
    q = (setup.q_start if q0 is None else q0).copy()
    ctrl._prev_for_test = None
    outs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(steps):
            kin.update(q)
            s = setup.rig.features(kin.points_world(setup.points_tool), check=False)
            if fault is not None and k == FAULT_CYCLE:
                s = fault(s.copy())
            t0 = time.perf_counter()
            out = ctrl.compute(q, s, s_goal)
            q = _check_cycle(ctrl, q, out, time.perf_counter() - t0)
            outs.append(out)
    return outs


def _absurd(s):
    s[0] = 1e50
    return s


def _outlier(px):
    def fault(s):
        s[0] += px  # left u of point 0
        return s

    return fault


def _epipolar(s):
    s[4 + 3] += 12.0  # right v of point 1: off its epipolar line, a small jump
    return s


def _lost(s):
    s[4:8] = np.nan
    return s


def _off_image(s):
    s[8] = -300.0  # point 2, 300 px left of the left image
    return s


FAULTS = {
    "absurd": _absurd,
    "outlier-500": _outlier(500.0),
    "outlier-50": _outlier(50.0),
    "epipolar": _epipolar,
    "lost": _lost,
    "off-image": _off_image,
}


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("fault", list(FAULTS))
def test_measurement_faults_gated(robots, law, fault):
    setup = robots["panda"]
    ctrl = _controller(setup, law, gate=True)
    outs = _run(ctrl, setup, FAULTS[fault])
    bad = outs[FAULT_CYCLE]
    assert bad.status in ("reduced", "stage1-only"), (bad.status, bad.info)
    dropped = bad.info["dropped"]
    point = {
        "absurd": 0,
        "outlier-500": 0,
        "outlier-50": 0,
        "epipolar": 1,
        "lost": 1,
        "off-image": 2,
    }[fault]
    assert dropped == [point]
    if fault not in ("lost", "absurd"):
        assert point in bad.info["gate"]  # the gate fired and says why
    # one bad cycle does not step the velocity: at most 10 % above the previous command
    prev = np.linalg.norm(outs[FAULT_CYCLE - 1].qdot)
    assert np.linalg.norm(bad.qdot) <= 1.1 * prev
    assert outs[-1].status in ("ok", "stage1-only")  # and it recovers


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("fault", ["absurd", "outlier-500", "off-image"])
def test_measurement_faults_ungated_stay_safe(robots, law, fault):
    setup = robots["panda"]
    outs = _run(_controller(setup, law), setup, FAULTS[fault])
    if fault == "absurd":  # always treated as lost, gate or not
        assert outs[FAULT_CYCLE].status == "reduced" and outs[FAULT_CYCLE].info["dropped"] == [0]


@pytest.mark.parametrize("law", LAWS)
def test_acceleration_limit_holds_through_faults(robots, law):
    setup = robots["panda"]
    ctrl = _controller(setup, law, acceleration_limit=3.0)
    for fault in ("outlier-500", "lost"):
        ctrl.reset()
        _run(ctrl, setup, FAULTS[fault], steps=FAULT_CYCLE + 2)  # _check_cycle asserts the limit


@pytest.mark.parametrize("law", LAWS)
def test_start_exactly_on_the_bounds(robots, law):
    setup = robots["panda"]
    kin = KinematicState(setup.model, setup.tool_frame)
    q0 = setup.q_start.copy()
    q0[3] = kin.upper[3]  # joint 4 on its upper bound
    q0[5] = np.nextafter(kin.lower[5], np.inf)  # joint 6 one ulp inside its lower bound
    goal_far = setup.q_goal.copy()
    ctrl = _controller(setup, law)
    s_goal = _goal(setup, goal_far)
    q = q0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ctrl._prev_for_test = None
        for _ in range(4):
            kin.update(q)
            s = setup.rig.features(kin.points_world(setup.points_tool))
            t0 = time.perf_counter()
            out = ctrl.compute(q, s, s_goal)
            q = _check_cycle(ctrl, q, out, time.perf_counter() - t0)


@pytest.mark.parametrize("law", CLOSED_FORM + ("qp:daqp",))
def test_point_behind_a_camera_is_not_obeyed_in_any_jacobian_mode(robots, law):
    setup = robots["panda"]
    s_goal = _goal(setup)
    cam = setup.rig.left
    # the tool right in front of the left camera, its points behind it
    q = setup.q_start
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    p = kin.points_world(setup.points_tool)
    centre = p.mean(axis=0)
    T = cam.world_T_camera.copy()
    T[:3, 3] = centre + 0.05 * cam.rotation[:, 2]  # camera 5 cm beyond the points, looking away
    left = Camera(cam.K, T, cam.width, cam.height)
    rig = StereoRig(left, setup.rig.right)
    s = rig.features(p, check=False)  # mirrored features
    for mode in ("current", "desired", "estimated"):
        if mode == "estimated" and law in ("left", "right"):
            continue  # monocular pose needs its own camera's view: covered by PnP checks
        kw = {"qp": QPOptions(backend="daqp")} if law.startswith("qp") else {}
        ctrl = StereoServoController(
            setup.model,
            setup.tool_frame,
            rig,
            setup.points_tool,
            law=law.split(":")[0],
            jacobian=mode,
            dt=setup.dt,
            **kw,
        )
        with pytest.raises((VisibilityError, PoseEstimationError)) as err:
            ctrl.compute(q, s, s_goal)
        assert "behind" in str(err.value)


@pytest.mark.parametrize("law", ("stereo", "constrained", "qp:daqp"))
def test_tiny_baseline_names_the_baseline(robots, law):
    setup = robots["panda"]
    left = setup.rig.left
    T = left.world_T_camera.copy()
    T[:3, 3] += 1e-6 * T[:3, 0]
    rig = StereoRig(left, Camera(left.K, T, left.width, left.height))
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = rig.features(kin.points_world(setup.points_tool))
    kin.update(setup.q_start)
    s = rig.features(kin.points_world(setup.points_tool))
    rng = np.random.default_rng(1)
    kw = {"qp": QPOptions(backend="daqp")} if law.startswith("qp") else {}
    ctrl = StereoServoController(
        setup.model,
        setup.tool_frame,
        rig,
        setup.points_tool,
        law=law.split(":")[0],
        jacobian="estimated",
        **kw,
    )
    with pytest.raises(PoseEstimationError, match="baseline") as err:
        ctrl.compute(setup.q_start, s + rng.normal(0, 0.1, s.size), s_goal)
    assert "behind" not in str(err.value)


@pytest.mark.parametrize("law", LAWS)
def test_singular_start_ur5_elbow(robots, law):
    setup = robots["ur5"]
    q0 = setup.q_start.copy()
    q0[2] = 0.0  # elbow stretched: the tool Jacobian loses rank
    ctrl = _controller(setup, law)
    outs = _run(ctrl, setup, None, steps=4, q0=q0)
    if law.startswith("qp:"):  # a pinned or degenerate second stage is not a failure
        assert all(o.status == "ok" for o in outs), [o.info.get("fallback_cause") for o in outs]
        assert all(np.abs(o.qdot).max() > 1e-5 for o in outs)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_fault_free_qp_never_locks_at_zero(robots, backend):
    for name, setup in robots.items():
        ctrl = _controller(setup, f"qp:{backend}")
        outs = _run(ctrl, setup, None, steps=8)
        assert not any(o.info["qp_fallback"] for o in outs), (
            name,
            [(o.info["status"], o.info["fallback_cause"]) for o in outs],
        )
        assert all(np.abs(o.qdot).max() > 1e-4 for o in outs)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_solver_failure_falls_back_to_the_closed_form(robots, backend):
    setup = robots["panda"]
    ctrl = make_controller(
        setup, "qp", qp=QPOptions(backend=backend, max_iter=1, time_budget=TEST_BUDGET_S)
    )
    outs = _run(ctrl, setup, None, steps=3)
    for o in outs:  # an active-set solver may finish in one iteration: then it is just ok
        assert o.status in ("ok", "closed-form-fallback")
        assert o.info["qp_fallback"] == (o.status != "ok")
        if o.status != "ok":
            assert o.info["fallback_cause"]


@pytest.mark.parametrize("accelerate", ["numpy", "compiled"])
def test_posture_does_not_leak_into_the_task(robots, accelerate):
    """A strong posture pull with a joint held at its bound: the arm still converges."""
    import dataclasses

    setup = robots["panda"]
    kin = KinematicState(setup.model, setup.tool_frame)
    q_goal = setup.q_goal
    s_goal = _goal(setup, q_goal)
    q = q_goal.copy()
    q[0] += 0.05
    # q_rest far beyond joint 3's upper bound: the posture pull pins that joint at its bound
    rest = q_goal.copy()
    rest[3] = kin.upper[3] + 1.0
    ctrl = make_controller(
        dataclasses.replace(setup, q_rest=rest),
        "constrained",
        posture_gain=5.0,
        gain=2.0,
        accelerate=accelerate,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(150):
            kin.update(q)
            s = setup.rig.features(kin.points_world(setup.points_tool))
            out = ctrl.compute(q, s, s_goal)
            q = pin.integrate(setup.model, q, out.qdot * ctrl.dt)
    kin.update(q)
    err = np.abs(setup.rig.features(kin.points_world(setup.points_tool)) - s_goal).max()
    assert err < 1.0


def test_every_error_is_from_the_tree(robots):
    """Garbage that raises raises from the project's exception tree, never a foreign one."""
    setup = robots["panda"]
    s_goal = _goal(setup)
    for law in LAWS:
        ctrl = _controller(setup, law)
        for bad in (np.full(s_goal.size, np.inf), np.zeros(3)):
            with pytest.raises(ConstrainedServoError):
                ctrl.compute(setup.q_start, bad, s_goal)


def test_compiled_posture_limiting_is_the_numpy_one(robots):
    """At a bound the posture pull is scaled, not clipped per joint, in the generated step too
    (``limit_with_secondary``, tested on its own in test_joint_mapping): the same command."""
    import dataclasses

    setup = robots["panda"]
    kin = KinematicState(setup.model, setup.tool_frame)
    s_goal = _goal(setup)
    q = setup.q_goal.copy()
    q[0] += 0.05
    q[3] = kin.upper[3] - 1e-4  # next to its bound, the posture pushing it further
    rest = setup.q_goal.copy()
    rest[3] = kin.upper[3] + 1.0
    lim = dataclasses.replace(setup, q_rest=rest)
    kin.update(q)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    a = make_controller(lim, "constrained", posture_gain=5.0, gain=2.0, accelerate="numpy")
    b = make_controller(lim, "constrained", posture_gain=5.0, gain=2.0, accelerate="compiled")
    x, y = a.compute(q, s, s_goal), b.compute(q, s, s_goal)
    assert 3 in x.at_limit.tolist()  # the case this test is about: a joint at its bound
    np.testing.assert_allclose(y.qdot, x.qdot, rtol=1e-8, atol=1e-12)
