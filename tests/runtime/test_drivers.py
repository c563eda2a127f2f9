"""Drivers as users write them (found by module:Class), and their readings watched."""

from __future__ import annotations

import pytest
from runtime_fakes import FakeCamera, FakeClock, FakeRobot
from runtime_helpers import fake_runner

from constrained_servo import ControlStatus
from constrained_servo.runtime import JointReading


def test_a_driver_module_in_the_current_folder_is_found(tmp_path, monkeypatch):
    from constrained_servo.runtime.drivers import load_driver_class

    (tmp_path / "my_arm_live_test.py").write_text(
        "class Arm:\n    def read(self): pass\n    def command(self, qdot): pass\n"
        "    def stop(self): pass\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("sys.path", [p for p in __import__("sys").path if p not in ("", ".")])
    assert load_driver_class("my_arm_live_test:Arm", "robot").__name__ == "Arm"


class _FrozenTimeRobot(FakeRobot):
    """Its reading's time stops advancing after ``freeze_after`` reads (q keeps moving)."""

    def __init__(self, setup, clock, freeze_after):
        super().__init__(setup, clock=clock)
        self.freeze_after, self.reads = freeze_after, 0

    def read(self):
        r = super().read()
        self.reads += 1
        if self.reads > self.freeze_after:
            return JointReading(r.q, self.frozen)
        self.frozen = r.time
        return r


class _JumpingRobot(FakeRobot):
    """One joint's reading jumps by 0.5 rad after ``jump_after`` reads."""

    def __init__(self, setup, clock, jump_after):
        super().__init__(setup, clock=clock)
        self.jump_after, self.reads = jump_after, 0

    def read(self):
        r = super().read()
        self.reads += 1
        if self.reads > self.jump_after:
            q = r.q.copy()
            q[3] += 0.5
            return JointReading(q, r.time)
        return r


@pytest.mark.parametrize("fault", ["stale", "jump"])
def test_stale_and_jumping_readings_stop_the_arm(panda, start_features, fault):
    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock)
    if fault == "stale":
        robot = _FrozenTimeRobot(panda, clock, freeze_after=20)
        status = ControlStatus.STOPPED_ROBOT_STALE
    else:
        robot = _JumpingRobot(panda, clock, jump_after=20)
        status = ControlStatus.STOPPED_ROBOT_JUMP
    runner = fake_runner(panda, start_features, clock, cam, robot, max_feature_age=10.0)
    cam.start()
    got = []
    for _ in range(200):  # 0.8 s at 250 Hz
        runner.detect_once()
        got.append(runner.control_once(clock()))
        clock.t += 0.004
    statuses = [o.status for o in got]
    assert statuses[:20] == [ControlStatus.OK] * 20
    first = statuses.index(status)
    if fault == "stale":  # the time stopped at read 20: stale once 0.2 s old (50 cycles)
        assert 19 + 50 <= first <= 19 + 52
        assert "s old (limit 0.2 s)" in got[first].info.stop_reason
    else:
        assert first == 20
        assert got[first].info.stop_reason.startswith("joint 4 moved 0.5")
    assert set(statuses[first:]) == {status}
    assert all(not o.qdot.any() for o in got[first:])
    assert not robot.commands[-1][1].any()
