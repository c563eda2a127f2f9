"""Feed-forward of the goal's image velocity: ``compute(..., s_goal_rate=)``.

The law sees the shifted goal s* + rate/g, so the command adds L+ rate to -g L+ e; the error
reported stays s - s*; the compiled and numpy paths agree; and on a target moving on a line the
lag v/g that a law without it leaves (the prediction, in the image) shrinks several times."""

from __future__ import annotations

import numpy as np
import pytest

from constrained_servo import ControlStatus, load_robot, make_controller
from constrained_servo.geometry.target_goal import goal_features_and_rate
from constrained_servo.laws.reference import AdaptiveGain
from constrained_servo.loops.image_loop import CameraTiming, simulate_images
from constrained_servo.robot.target import parse_motion
from constrained_servo.servo import TargetGoalSource
from constrained_servo.world.kinematic import KinematicWorld

LAWS = ("left", "right", "stereo", "constrained", "qp")


@pytest.fixture(scope="module")
def panda():  # type: ignore[no-untyped-def]
    return load_robot("panda")


def _inputs(setup, seed=0):  # type: ignore[no-untyped-def]
    from constrained_servo import KinematicState

    rng = np.random.default_rng(seed)
    kin = KinematicState(setup.model, setup.tool_frame)
    q = setup.q_start + rng.normal(0, 0.05, setup.model.nq)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    kin.update(q)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    rate = rng.normal(0.0, 20.0, s.size)  # [px/s]
    return q, s, s_goal, rate


@pytest.mark.parametrize("law", LAWS)
def test_compiled_and_numpy_agree_with_a_goal_rate(panda, law: str) -> None:  # type: ignore[no-untyped-def]
    q, s, s_goal, rate = _inputs(panda)
    outs = []
    for acc in ("numpy", "compiled"):
        c = make_controller(panda, law, gain=2.0, accelerate=acc)
        outs.append(c.compute(q, s, s_goal, s_goal_rate=rate))
    np.testing.assert_allclose(outs[0].qdot, outs[1].qdot, atol=1e-8, rtol=0)
    np.testing.assert_allclose(outs[0].error, outs[1].error, atol=1e-8, rtol=0)


@pytest.mark.parametrize("law", LAWS)
def test_the_rate_is_the_shifted_goal_and_the_error_stays_true(panda, law: str) -> None:  # type: ignore[no-untyped-def]
    q, s, s_goal, rate = _inputs(panda, 1)
    g = 2.0
    a = make_controller(panda, law, gain=g)
    b = make_controller(panda, law, gain=g)
    ff = a.compute(q, s, s_goal, s_goal_rate=rate)
    shifted = b.compute(q, s, s_goal + rate / g)
    np.testing.assert_allclose(ff.qdot, shifted.qdot, atol=1e-10)
    np.testing.assert_allclose(ff.error, s - s_goal, atol=1e-9)  # s - s*, not the shifted one
    plain = make_controller(panda, law, gain=g).compute(q, s, s_goal)
    zero = make_controller(panda, law, gain=g).compute(q, s, s_goal, s_goal_rate=np.zeros(s.size))
    np.testing.assert_allclose(zero.qdot, plain.qdot, atol=1e-12)
    assert not np.allclose(ff.qdot, plain.qdot, atol=1e-6)  # the rate does act


def test_closed_form_adds_the_rate_before_the_projector(panda) -> None:  # type: ignore[no-untyped-def]
    """For the stereo law far from limits: qdot(rate) - qdot(0) = J+ L+ rate (linear)."""
    q, s, s_goal, rate = _inputs(panda, 2)
    small = 1e-3 * rate  # stays inside the velocity limits
    outs = [
        make_controller(panda, "stereo", gain=2.0).compute(q, s, s_goal, s_goal_rate=r * small)
        for r in (0.0, 1.0, 2.0)
    ]
    d1, d2 = outs[1].screw - outs[0].screw, outs[2].screw - outs[0].screw
    np.testing.assert_allclose(d2, 2 * d1, atol=1e-9)
    assert np.linalg.norm(d1) > 0


def test_adaptive_gain_uses_the_gain_at_the_true_error(panda) -> None:  # type: ignore[no-untyped-def]
    q, s, s_goal, rate = _inputs(panda, 3)
    gain = AdaptiveGain(4.0, 1.0, 0.05)
    g = gain(float(np.linalg.norm(s - s_goal)))
    ff = make_controller(panda, "constrained", gain=gain).compute(q, s, s_goal, s_goal_rate=rate)
    shifted = make_controller(panda, "constrained", gain=gain).compute(q, s, s_goal + rate / g)
    np.testing.assert_allclose(ff.qdot, shifted.qdot, atol=1e-10)


@pytest.mark.parametrize("law", ("stereo", "constrained", "qp"))
@pytest.mark.parametrize("accelerate", ("numpy", "compiled"))
@pytest.mark.parametrize("bad", (np.nan, np.inf, -np.inf))
def test_a_non_finite_rate_is_refused(panda, law, accelerate, bad) -> None:  # type: ignore[no-untyped-def]
    from constrained_servo.exceptions import InvalidInputError

    q, s, s_goal, rate = _inputs(panda)
    rate[3] = bad
    qp = {"backend": "daqp"} if law == "qp" else None
    c = make_controller(panda, law, accelerate=accelerate, qp=qp)
    with pytest.raises(InvalidInputError, match="s_goal_rate"):
        c.compute(q, s, s_goal, s_goal_rate=rate)
    with pytest.raises(InvalidInputError, match="s_goal_rate"):
        c.compute(q, s, s_goal, s_goal_rate=rate[:-1])
    assert c.previous_qdot is None or np.all(np.isfinite(c.previous_qdot))


@pytest.mark.parametrize("law", ("constrained", "qp"))
def test_moving_target_lag_is_v_over_g_without_feedforward(panda, law: str) -> None:  # type: ignore[no-untyped-def]
    """A target on a line at 30 mm/s, gain 4, a frame every 20 ms cycle, 0.2 px noise; from
    the goal, 2 s, the last 1 s (four time constants after the start) measured."""
    g, n, dt = 4.0, 100, panda.dt
    target = panda.target
    motion = parse_motion("line:0.03,0,0", target.world_T_target)
    rms = {}
    for ff in (False, True):
        world = KinematicWorld(panda, noise_px=0.2, seed=1, target=target, motion=motion)
        ctrl = make_controller(panda, law, gain=g)
        source = TargetGoalSource(target, panda.rig, panda.points_tool, feedforward=ff)
        trace = simulate_images(
            panda,
            ctrl,
            world,
            n,
            q_start=panda.q_goal,
            timing=CameraTiming(rate_hz=1 / dt, latency_s=0.0),
            goal_source=source,
        )
        assert ControlStatus.STALLED.value not in trace.extra["status"]
        assert set(trace.extra["status"]) == {"ok"}
        err, lag = [], []
        for k in range(50, n + 1):
            t = k * dt
            s_star, rate = goal_features_and_rate(
                panda.rig,
                motion.pose_at(t),
                target.tool_in_target,
                panda.points_tool,
                motion.twist_at(t),
            )
            err.append(trace.features[k] - s_star)
            lag.append(rate / g)
        rms[ff] = float(np.sqrt(np.mean(np.square(err))))
        predicted = float(np.sqrt(np.mean(np.square(lag))))
        tail = np.mean(trace.extra["target_error_3d_m"][50:])
        if not ff:
            # measured 3.876 px against 3.939 px predicted; 3-D 7.53 mm against v/g = 7.5 mm
            assert rms[ff] == pytest.approx(predicted, rel=0.05)
            assert tail == pytest.approx(0.03 / g, rel=0.05)
    # measured 0.122 px with it: 32 times smaller
    assert rms[True] < rms[False] / 10


@pytest.mark.parametrize("law", ("constrained", "qp"))
@pytest.mark.parametrize("gate", (False, True))
@pytest.mark.parametrize("bad", (np.nan, np.inf))
def test_a_non_finite_rate_with_a_lost_point_and_the_gate_is_refused_by_name(panda, law, gate, bad):  # type: ignore[no-untyped-def]
    """A few cycles of a run (the gate in C from the second), a point lost on some: a NaN or
    infinite rate is refused naming ``s_goal_rate`` by the compiled and the numpy step alike,
    the previous command kept; the cycles after it command alike (compiled and numpy)."""
    from constrained_servo import KinematicState
    from constrained_servo.exceptions import NonFiniteError

    q, _, s_goal, rate = _inputs(panda, 4)
    kin = KinematicState(panda.model, panda.tool_frame)
    qp = {"backend": "daqp"} if law == "qp" else None
    ctrl = {
        acc: make_controller(panda, law, gain=2.0, accelerate=acc, qp=qp, gate=gate)
        for acc in ("compiled", "numpy")
    }
    assert ctrl["compiled"].implementation == "compiled"
    rng = np.random.default_rng(9)
    bad_rate = rate.copy()
    bad_rate[5] = bad
    for k in range(8):
        kin.update(q)
        s = panda.rig.features(kin.points_world(panda.points_tool)) + rng.normal(0, 0.05, 16)
        if k in (3, 4):
            s[8:12] = np.nan  # point 2 lost
        outs = {}
        for acc, c in ctrl.items():
            if k in (2, 4):
                before = None if c.previous_qdot is None else c.previous_qdot.copy()
                with pytest.raises(NonFiniteError, match="s_goal_rate"):
                    c.compute(q, s, s_goal, now=k * panda.dt, s_goal_rate=bad_rate)
                assert (before is None and c.previous_qdot is None) or np.array_equal(
                    before, c.previous_qdot
                )
            outs[acc] = c.compute(q, s, s_goal, now=k * panda.dt, s_goal_rate=rate)
        a, b = outs["compiled"], outs["numpy"]
        assert a.status == b.status, k
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=1e-7, atol=1e-9, err_msg=str(k))
        true = s - s_goal
        true[np.isnan(true)] = 0.0
        np.testing.assert_allclose(a.error, true, rtol=0, atol=1e-9, err_msg=str(k))
        q = kin.integrate(q, a.qdot, panda.dt)


def test_a_cycle_without_the_rate_after_one_with_it_feeds_nothing(panda) -> None:  # type: ignore[no-untyped-def]
    """The compiled step's rate input is zeroed when the next cycle has none."""
    q, s, s_goal, rate = _inputs(panda, 5)
    c = make_controller(panda, "constrained", gain=2.0, accelerate="compiled")
    fresh = make_controller(panda, "constrained", gain=2.0, accelerate="compiled")
    fed = c.compute(q, s, s_goal, s_goal_rate=rate)
    after = c.compute(q, s, s_goal)
    np.testing.assert_array_equal(after.qdot, fresh.compute(q, s, s_goal).qdot)
    assert not np.allclose(fed.qdot, after.qdot, atol=1e-6)


def test_adaptive_gain_compiled_and_numpy_agree_with_a_rate(panda) -> None:  # type: ignore[no-untyped-def]
    """A gain schedule keeps the controller's shift at the true error's gain, both ways."""
    q, s, s_goal, rate = _inputs(panda, 6)
    gain = AdaptiveGain(4.0, 1.0, 0.05)
    outs = [
        make_controller(panda, "constrained", gain=gain, accelerate=acc).compute(
            q, s, s_goal, s_goal_rate=rate
        )
        for acc in ("numpy", "compiled")
    ]
    np.testing.assert_allclose(outs[0].qdot, outs[1].qdot, atol=1e-8, rtol=0)
    g = gain(float(np.linalg.norm(s - s_goal)))
    shifted = make_controller(panda, "constrained", gain=gain, accelerate="compiled")
    np.testing.assert_allclose(
        outs[1].qdot, shifted.compute(q, s, s_goal + rate / g).qdot, atol=1e-10, rtol=0
    )
    np.testing.assert_allclose(outs[1].error, s - s_goal, atol=1e-9, rtol=0)


@pytest.mark.parametrize(
    "options",
    (
        {"secondary": ["posture"], "priority": "strict"},
        {"secondary": ["posture"], "priority": "weighted", "visibility_margin": 10.0},
    ),
)
@pytest.mark.parametrize("lost", (False, True))
def test_compiled_qp_variants_feed_the_rate_as_numpy(panda, options, lost) -> None:  # type: ignore[no-untyped-def]
    """Strict priority and visibility rows (a lost point filled with the shifted goal, as in
    numpy): the compiled QP with the rate commands as the numpy QP on the shifted goal."""
    q, s, s_goal, rate = _inputs(panda, 7)
    if lost:
        s[4:8] = np.nan
    g = 2.0
    qp = {"backend": "daqp", **options}
    c = make_controller(panda, "qp", gain=g, accelerate="compiled", qp=qp)
    assert c.implementation == "compiled"
    fed = c.compute(q, s, s_goal, s_goal_rate=rate)
    ref = make_controller(panda, "qp", gain=g, accelerate="numpy", qp=qp)
    shifted = ref.compute(q, s, s_goal + rate / g)
    assert fed.status == shifted.status and c.law_step.fallbacks == 0
    np.testing.assert_allclose(fed.qdot, shifted.qdot, atol=1e-8, rtol=0)
    true = s - s_goal
    true[np.isnan(true)] = 0.0
    np.testing.assert_allclose(fed.error, true, atol=1e-9, rtol=0)
