"""The typed per-cycle report: fields, the read-only mapping view, and typo errors."""

import json

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import ControlStatus, CycleInfo, KinematicState, make_controller


def test_mapping_view_of_set_fields():
    info = CycleInfo(dropped=[1], stop_reason="why")
    assert dict(info) == {"dropped": [1], "stop_reason": "why"}
    assert info["dropped"] == [1] and "gate" not in info and len(info) == 2
    assert info.get("gate") is None and info.get("gate", 3) == 3
    assert {**info} == {"dropped": [1], "stop_reason": "why"}
    assert json.loads(json.dumps(dict(info))) == {"dropped": [1], "stop_reason": "why"}
    with pytest.raises(KeyError):
        info["gate"]


def test_typo_is_an_error_not_none():
    info = CycleInfo(dropped=[0])
    with pytest.raises(KeyError, match="did you mean 'dropped'"):
        info.get("droped")
    with pytest.raises(KeyError, match="valid keys"):
        info["stopreason"]
    with pytest.raises(TypeError):
        info.replace(droped=[1])
    with pytest.raises((TypeError, AttributeError)):
        info["dropped"] = [2]  # type: ignore[index]


@pytest.mark.parametrize("accelerate", ["numpy", "auto"])
def test_qp_reports_a_control_status(panda, accelerate):
    ctrl = make_controller(panda, "qp", accelerate=accelerate)
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s = panda.rig.features(kin.points_world(panda.points_tool))
    out = ctrl.compute(panda.q_start, s, goal_features(panda))
    assert isinstance(out.info, CycleInfo)
    assert out.info.status is ControlStatus.OK and out.info["status"] == "ok"
    assert out.info.qp_fallback is False and out.info.solve_time_s > 0.0
    s_lost = s.copy()
    s_lost[:4] = np.nan
    red = ctrl.compute(panda.q_start, s_lost, goal_features(panda))
    assert red.status is ControlStatus.REDUCED and red.info.dropped == [0]
