"""The drivers' protocols, and readings as plain tuples."""

from __future__ import annotations

import pytest
from runtime_fakes import FakeCamera, FakeClock, FakeRobot
from runtime_helpers import fake_runner

from constrained_servo import ControlStatus
from constrained_servo.exceptions import InvalidInputError
from constrained_servo.runtime import (
    Robot,
    StereoCamera,
)


def test_protocols_are_runtime_checkable(panda):
    assert isinstance(FakeCamera(), StereoCamera) and isinstance(FakeRobot(panda), Robot)


def test_a_plain_tuple_reading_is_a_reading(panda, start_features):
    from runtime_fakes import TupleRobot

    from constrained_servo.runtime import as_reading
    from constrained_servo.runtime.drivers import check_reading

    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock)
    robot = TupleRobot(panda, clock=clock)
    reading = check_reading(robot, "runtime_fakes:TupleRobot", 7, clock=clock)
    assert reading.q.shape == (7,) and reading.time == clock()
    runner = fake_runner(panda, start_features, clock, cam, robot, predict=False)
    cam.start()
    runner.detect_once()
    out = runner.control_once(clock())
    assert out is not None and out.status == ControlStatus.OK and runner.robot_errors == 0
    with pytest.raises(InvalidInputError, match="JointReading or a"):
        as_reading(3.0)
