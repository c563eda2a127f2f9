"""The feature-age watchdog of the controller, on an injected clock (no timing)."""

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import ControlStatus, InvalidInputError, KinematicState, make_controller


def _features(setup, q):
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    return setup.rig.features(kin.points_world(setup.points_tool))


@pytest.mark.parametrize("accelerate", ["numpy", "auto"])
@pytest.mark.parametrize("law", ["constrained", "qp"])
def test_fresh_features_obeyed_stale_ones_stop(panda, law, accelerate):
    ctrl = make_controller(panda, law, accelerate=accelerate, max_feature_age=0.1)
    s, s_goal = _features(panda, panda.q_start), goal_features(panda)
    fresh = ctrl.compute(panda.q_start, s, s_goal, features_stamp=10.0, now=10.05)
    assert fresh.status == ControlStatus.OK and np.abs(fresh.qdot).max() > 1e-3
    stale = ctrl.compute(panda.q_start, s, s_goal, features_stamp=10.0, now=10.1001)
    assert stale.status == ControlStatus.STOPPED_STALE == "stopped-stale"
    assert np.array_equal(stale.qdot, np.zeros(panda.model.nv))
    assert stale.info["feature_age_s"] == pytest.approx(0.1001)
    # a NaN stamp is never fresh
    nan = ctrl.compute(panda.q_start, s, s_goal, features_stamp=float("nan"), now=10.0)
    assert nan.status == ControlStatus.STOPPED_STALE


def test_stale_stop_under_acceleration_limit_is_fastest_allowed(panda):
    a_max = 5.0
    ctrl = make_controller(
        panda, "constrained", accelerate="numpy", max_feature_age=0.1, acceleration_limit=a_max
    )
    s, s_goal = _features(panda, panda.q_start), goal_features(panda)
    q = panda.q_start.copy()
    for k in range(30):  # speed up from rest
        out = ctrl.compute(q, s, s_goal, features_stamp=float(k), now=float(k))
    moving = out.qdot.copy()
    assert np.abs(moving).max() > 2 * a_max * ctrl.dt
    stop = ctrl.compute(q, s, s_goal, features_stamp=0.0, now=100.0)
    assert stop.status == ControlStatus.STOPPED_STALE
    # the fastest stop the acceleration limit allows: each joint slows by a_max dt, toward zero
    expected = np.sign(moving) * np.maximum(np.abs(moving) - a_max * ctrl.dt, 0.0)
    np.testing.assert_allclose(stop.qdot, expected, atol=1e-12)


def test_no_stamp_no_check_and_bad_limit(panda):
    ctrl = make_controller(panda, "stereo", accelerate="numpy", max_feature_age=0.01)
    out = ctrl.compute(panda.q_start, _features(panda, panda.q_start), goal_features(panda))
    assert out.status == ControlStatus.OK
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(InvalidInputError, match="max_feature_age"):
            make_controller(panda, "stereo", accelerate="numpy", max_feature_age=bad)
