"""ControllerConfig: every tuning value of the controller checked once, naming the field."""

import dataclasses

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo import InvalidInputError, StereoServoController, UnknownNameError
from constrained_servo.controller.config import ACCELERATE_MODES, ControllerConfig
from constrained_servo.controller.gating import MeasurementGate
from constrained_servo.controller.law_steps import ACCELERATIONS
from constrained_servo.controller.stall import STALL_FLOOR_PX
from constrained_servo.laws.reference import AdaptiveGain, Law

BAD = [
    ("law", "telepathy", UnknownNameError, "valid choices"),
    ("gain", 0.0, InvalidInputError, "positive"),
    ("gain", float("nan"), InvalidInputError, "positive"),
    ("gain", "fast", InvalidInputError, "positive"),
    ("dt", -0.01, InvalidInputError, "positive"),
    ("dt", float("inf"), InvalidInputError, "positive"),
    ("dt", True, InvalidInputError, "positive"),
    ("jacobian", "sideways", UnknownNameError, "current, desired"),
    ("damping", -1e-3, InvalidInputError, ">= 0"),
    ("q_rest", [0.0, float("nan")], InvalidInputError, "finite"),
    ("q_rest", [[0.0]], InvalidInputError, "finite scalar or vector"),
    ("posture_gain", -1.0, InvalidInputError, ">= 0"),
    ("accelerate", "fast", UnknownNameError, "numpy, compiled, auto"),
    ("gate", "yes", InvalidInputError, "MeasurementGate, True, False or None"),
    ("acceleration_limit", 0.0, InvalidInputError, "positive"),
    ("acceleration_limit", [1.0, -1.0], InvalidInputError, "positive"),
    ("acceleration_limit", [1.0, float("inf")], InvalidInputError, "finite"),
    ("max_feature_age", 0.0, InvalidInputError, "positive"),
    ("max_feature_age", float("nan"), InvalidInputError, "positive"),
    ("stall_floor_px", -0.1, InvalidInputError, ">= 0"),
    ("broyden_depth_factor", 0.0, InvalidInputError, "positive"),
]


@pytest.mark.parametrize("field, value, error, expected", BAD)
def test_a_bad_value_is_rejected_naming_the_field(field, value, error, expected):
    with pytest.raises(error, match=f"ControllerConfig.{field}") as info:
        ControllerConfig(**{field: value})
    assert expected in str(info.value)
    assert repr(value) in str(info.value) or field in ("law", "jacobian", "accelerate")


def test_every_field_has_a_rejection_test():
    tested = {field for field, *_ in BAD}
    checked = {f.name for f in dataclasses.fields(ControllerConfig)} - {"qp"}  # the QP's own
    assert tested == checked


@pytest.mark.parametrize("field, value, error, expected", BAD)
def test_the_controller_keywords_reject_the_same(panda, field, value, error, expected):
    with pytest.raises(error, match=f"ControllerConfig.{field}"):
        StereoServoController(
            panda.model, panda.tool_frame, panda.rig, panda.points_tool, **{field: value}
        )


def test_frozen_normalised_and_replace_checks_again():
    cfg = ControllerConfig(law="stereo", gain=2, q_rest=[0.1, 0.2], acceleration_limit=3)
    assert cfg.law is Law.STEREO and isinstance(cfg.gain, float)
    assert not cfg.q_rest.flags.writeable and not cfg.acceleration_limit.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dt = 0.02  # type: ignore[misc]
    with pytest.raises(InvalidInputError, match="ControllerConfig.dt"):
        dataclasses.replace(cfg, dt=0.0)
    sched = AdaptiveGain(4.0, 1.0, 2.0)
    assert ControllerConfig(gain=sched).gain is sched
    assert ControllerConfig().stall_floor_px == STALL_FLOOR_PX
    assert ACCELERATE_MODES == ACCELERATIONS  # repeated in config (law_steps imports it)


def test_config_and_keywords_build_the_same_controller(panda):
    cfg = ControllerConfig(law="stereo", gain=2.0, dt=0.02, accelerate="numpy", gate=True)
    a = StereoServoController(
        panda.model, panda.tool_frame, panda.rig, panda.points_tool, config=cfg
    )
    b = StereoServoController(
        panda.model,
        panda.tool_frame,
        panda.rig,
        panda.points_tool,
        law="stereo",
        gain=2.0,
        dt=0.02,
        accelerate="numpy",
        gate=True,
    )
    assert a.settings is cfg and b.settings == dataclasses.replace(b.settings)
    assert isinstance(a.gate, MeasurementGate) and isinstance(b.gate, MeasurementGate)
    sg = goal_features(panda)
    s = sg + np.random.default_rng(0).normal(0.0, 2.0, sg.size)
    for _ in range(3):
        np.testing.assert_array_equal(
            a.compute(panda.q_start, s, sg, now=0.0).qdot,
            b.compute(panda.q_start, s, sg, now=0.0).qdot,
        )


def test_a_keyword_beside_config_is_rejected(panda):
    args = (panda.model, panda.tool_frame, panda.rig, panda.points_tool)
    with pytest.raises(InvalidInputError, match="either as config= or as keyword.*dt=0.02"):
        StereoServoController(*args, dt=0.02, config=ControllerConfig())
    with pytest.raises(InvalidInputError, match="config must be a ControllerConfig"):
        StereoServoController(*args, config={"dt": 0.02})  # type: ignore[arg-type]


def test_robot_dependent_values_are_checked_against_the_robot(panda):
    args = (panda.model, panda.tool_frame, panda.rig, panda.points_tool)
    with pytest.raises(InvalidInputError, match=r"q_rest must have shape \(7\)"):
        StereoServoController(*args, q_rest=np.zeros(3))
    with pytest.raises(InvalidInputError, match="acceleration_limit .* length 7"):
        StereoServoController(*args, acceleration_limit=np.ones(3), accelerate="numpy")
