"""Stationary points of a law: reported as 'stalled', never at the goal, command unchanged."""

import numpy as np
import pytest

from constrained_servo import KinematicState, Scenario, make_controller, simulate
from constrained_servo.controller.stall import STALL_CYCLES
from constrained_servo.laws.output import ControlStatus

#: world-notes: start and goal each moved by up to 0.12 rad per joint; this seeded pair
#: leaves the right-camera law ~30 mm from its goal, its screw vanished.
STALL_SEED = 129


def _stalling_pair(panda):
    rng = np.random.default_rng(STALL_SEED)
    q_start = panda.q_start + rng.uniform(-0.12, 0.12, panda.model.nq)
    q_goal = panda.q_goal + rng.uniform(-0.12, 0.12, panda.model.nq)
    return Scenario.from_setup(panda, q_start=q_start, q_goal=q_goal)


@pytest.mark.parametrize("accelerate", ["numpy", "compiled"])
def test_right_law_stalls_and_is_reported_stereo_reaches(panda, accelerate):
    sc = _stalling_pair(panda)
    right = simulate(
        sc, make_controller(panda, "right", 2.0, accelerate=accelerate), 600, stop_joint_step=1e-9
    )
    assert 0.02 < right.final_error_3d_m < 0.04  # a stationary point, ~3 cm from the goal
    assert np.abs(right.screw[-1]).max() < 1e-6
    assert right.stalled and right.extra["status"][-1] == "stalled"
    assert 0.0 < right.stall_time_s < right.dt * len(right.screw)
    err = right.extra["stall_error_px"][-1]
    assert 0.25 < err < 2.0  # about a pixel per coordinate left in its own image
    d = right.to_dict()
    assert d["stalled"] is True and d["stall_time_s"] == pytest.approx(right.stall_time_s)
    stereo = simulate(
        sc, make_controller(panda, "stereo", 2.0, accelerate=accelerate), 600, stop_joint_step=1e-9
    )
    assert stereo.reached and stereo.final_error_3d_m < 1e-4
    assert not stereo.stalled and "stalled" not in stereo.extra["status"]
    assert np.isnan(stereo.stall_time_s) and stereo.to_dict()["stall_time_s"] is None


def test_the_report_does_not_change_the_command(panda):
    sc = _stalling_pair(panda)
    a = simulate(sc, make_controller(panda, "right", 2.0, accelerate="numpy"), 400)
    c = make_controller(panda, "right", 2.0, accelerate="numpy")
    c.stall.floor_px = None  # the monitor off
    b = simulate(sc, c, 400)
    assert a.stalled and not b.stalled
    np.testing.assert_array_equal(a.qdot, b.qdot)


@pytest.mark.parametrize("law", ["left", "right", "stereo", "constrained", "qp"])
def test_a_run_at_its_goal_is_never_stalled(panda, law):
    sc = Scenario.from_setup(panda, q_start=panda.q_goal)
    tr = simulate(sc, make_controller(panda, law, 2.0), 3 * STALL_CYCLES + 5)
    assert not tr.stalled and "stalled" not in tr.extra["status"]
    assert tr.final_error_px < 1e-9


def test_stalled_status_counts_consecutive_cycles_and_resets(panda):
    """Fed the stalled state over and over: reported from the STALL_CYCLES-th cycle on; a
    reset starts the count again; a bad floor is refused."""
    sc = _stalling_pair(panda)
    tr = simulate(
        sc, make_controller(panda, "right", 2.0, accelerate="numpy"), 600, stop_joint_step=1e-9
    )
    q = tr.q[-1]
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(q)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    c = make_controller(panda, "right", 2.0)
    outs = [c.compute(q, s, tr.goal_features) for _ in range(STALL_CYCLES + 1)]
    assert [o.status for o in outs] == [ControlStatus.OK] * (STALL_CYCLES - 1) + [
        ControlStatus.STALLED
    ] * 2
    assert outs[-1].info["stall_error_px"] > 0.25 and outs[0].info is None
    c.reset()
    assert c.compute(q, s, tr.goal_features).status == "ok"
    from constrained_servo import InvalidInputError

    with pytest.raises(InvalidInputError, match="stall_floor_px"):
        make_controller(panda, "right").__class__(
            panda.model, panda.tool_frame, panda.rig, panda.points_tool, stall_floor_px=-1.0
        )


@pytest.mark.parametrize("law", ["right", "stereo"])
@pytest.mark.parametrize("dropped", [None, [1]])
def test_with_a_goal_rate_the_monitor_tests_the_shifted_error(panda, law, dropped):
    """Given the true error s - s* and the rate fed forward, the monitor decides on the error
    the law acted on, e - rate / g (zero for a dropped point), as when handed that error."""
    from constrained_servo.controller.stall import StallMonitor
    from constrained_servo.laws.output import ControlOutput, CycleInfo

    c = make_controller(panda, law, 2.0)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    rng = np.random.default_rng(4)
    e = rng.normal(0.0, 5.0, 16)
    rate = rng.normal(0.0, 30.0, 16)
    e_ff = e - rate / 2.0
    if dropped:
        e.reshape(4, 4)[dropped] = 0.0
        e_ff.reshape(4, 4)[dropped] = 0.0
    info = None if dropped is None else CycleInfo(dropped=dropped)
    status = ControlStatus.OK if dropped is None else ControlStatus.REDUCED

    def out(error, screw):
        return ControlOutput(
            qdot=np.zeros(7),
            screw=screw,
            error=error,
            at_limit=np.zeros(0, dtype=np.intp),
            info=info,
            status=status,
        )

    fed, handed = StallMonitor(c.config), StallMonitor(c.config)
    for k, screw in enumerate([np.full(6, 1e-7)] * STALL_CYCLES + [np.full(6, 0.05)]):
        a = fed.check(out(e, screw), lambda: kin, rate)
        b = handed.check(out(e_ff, screw), lambda: kin)
        assert a.status == b.status and fed.count == handed.count, k
        assert fed.last_ratio == pytest.approx(handed.last_ratio, rel=1e-12), k
        if k == STALL_CYCLES - 1:
            assert a.status == ControlStatus.STALLED
            assert a.info.stall_error_px == pytest.approx(b.info.stall_error_px, rel=1e-12)
    # the true error alone gives another ratio: the rate is what the monitor corrects for
    plain = StallMonitor(c.config)
    plain.check(out(e, np.full(6, 0.05)), lambda: kin)
    assert plain.last_ratio != pytest.approx(fed.last_ratio, rel=1e-3)
