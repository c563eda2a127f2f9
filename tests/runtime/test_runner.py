"""The wall-clock runtime: its logic on an injected clock, and short runs in wall-clock time.

Timing-dependent tests assert on what the loop decided (statuses, counts, the clock values it
used), with generous margins, never on how fast the machine was.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from runtime_fakes import CycleRecorder, FakeCamera, FakeClock, FakeRobot
from runtime_helpers import fake_runner

from constrained_servo import ControlStatus
from constrained_servo.exceptions import DeviceError

# -- logic on an injected clock -----------------------------------------------------------


def test_watchdog_stale_desync_and_camera_fault_on_injected_clock(panda, start_features):
    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock)
    robot = FakeRobot(panda, clock=clock)
    runner = fake_runner(
        panda, start_features, clock, cam, robot, desync_after=2, fault_after=2, predict=False
    )
    assert runner.control_once(clock()).status == ControlStatus.STOPPED_NO_POINTS
    cam.start()
    assert runner.detect_once() and not runner.detect_once()  # one new pair, then none
    out = runner.control_once(clock())
    assert out.status == ControlStatus.OK and np.abs(out.qdot).max() > 1e-3
    # no new pair for longer than the age limit: the defined stop
    cam.freeze()
    clock.t += 0.1005
    runner.detect_once()
    out = runner.control_once(clock())
    assert out.status == ControlStatus.STOPPED_STALE and not out.qdot.any()
    assert robot.commands[-1][1].tolist() == [0.0] * 7
    # fresh pairs again, but skewed: not used, then (persisting) a desync
    cam.frozen_at = None
    cam.skew_s = 0.02
    for _ in range(2):
        clock.t += 0.02
        runner.detect_once()
    out = runner.control_once(clock())
    assert out.status == ControlStatus.STOPPED_DESYNC and not out.qdot.any()
    assert runner.monitor.skewed == 2
    cam.skew_s = 0.0
    clock.t += 0.02
    runner.detect_once()
    assert runner.control_once(clock()).status == ControlStatus.OK
    # a camera that raises, twice in a row: a camera fault until a good pair
    cam.raise_every = 1
    runner.detect_once()
    runner.detect_once()
    assert runner.control_once(clock()).status == ControlStatus.STOPPED_CAMERA_FAULT
    cam.raise_every = 0
    clock.t += 0.02
    runner.detect_once()
    assert runner.control_once(clock()).status == ControlStatus.OK
    assert runner.monitor.errors == 2


def test_latencies_are_measured_from_capture_and_from_arrival(panda, start_features):
    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock)
    runner = fake_runner(panda, start_features, clock, cam, FakeRobot(panda, clock=clock))
    cam.start()
    clock.t += 0.015  # the pair of the start arrives 15 ms after its capture
    assert runner.detect_once()
    clock.t += 0.003  # the next cycle
    runner.control_once(clock())
    stamp = runner.features.stamp
    assert runner.frame_to_command[-1] == pytest.approx(clock() - stamp)
    assert runner.arrival_to_command[-1] == pytest.approx(0.003)
    assert runner.detection_s[-1] == 0.0  # the injected clock did not move during it
    runner.control_once(clock())  # the same pair again: counted once
    assert len(runner.frame_to_command) == len(runner.arrival_to_command) == 1


def test_wrong_image_size_is_refused(panda, start_features):
    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock, width=320, height=240)
    runner = fake_runner(panda, start_features, clock, cam, FakeRobot(panda, clock=clock))
    cam.start()
    runner.detect_once()
    assert runner.features is None and runner.monitor.refused == 1


def test_a_driver_repeating_its_buffer_is_a_frozen_camera(panda, start_features):
    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock, repeat_images=True)
    runner = fake_runner(
        panda, start_features, clock, cam, FakeRobot(panda, clock=clock), predict=False
    )
    cam.start()
    assert runner.detect_once()
    clock.t += 0.02  # never commanded to move yet: a repeat is what a still scene looks like
    runner.detect_once()
    assert runner.features.seq == 1 and runner.monitor.repeated == 0
    assert runner.control_once(clock()).status == ControlStatus.OK  # the arm now moves
    for _ in range(6):  # new stamps and numbers, the same bytes: not new while moving
        clock.t += 0.02
        runner.detect_once()
        out = runner.control_once(clock())
    assert runner.monitor.repeated == 6 and runner.features.seq == 1
    assert out.status == ControlStatus.STOPPED_STALE and not out.qdot.any()
    # still after the stop, but it moved since the last new frame: the repeats stay refused
    clock.t += 0.02
    runner.detect_once()
    assert runner.features.seq == 1 and runner.control_once(clock()).status == "stopped-stale"


def test_summary_shows_misses_captures_refusals_and_suggests_rt_priority(panda):
    from constrained_servo.runtime import RunSummary

    s = RunSummary(
        cycles=921,  # and 79 deadlines skipped: 7.9 % of 1000
        misses=79,
        frames=150,
        drops=4,
        stops={"stopped-stale": 3},
        statuses={"ok": 997, "stopped-stale": 3},
        duration_s=4.0,
        rate_hz=250.0,
        max_feature_age_s=0.1,
        refused=2,
        extra={"missed_captures": 21, "scheduling": "normal"},
    )
    rows = dict(s.rows())
    assert rows["deadline misses"] == "79 (7.90 %)"
    assert rows["missed captures"] == "21" and rows["refused frames"] == "2"
    assert rows["dropped frames"].startswith("4 (") and rows["stops by status"] == "stopped-stale 3"
    advice = s.advice()
    assert advice is not None and "7.9 %" in advice and "--rt-priority" in advice
    assert "CAP_SYS_NICE" in advice and "rtprio" in advice
    data = json.loads(json.dumps(s.to_dict()))
    assert data["miss_percent"] == pytest.approx(7.9) and data["missed_captures"] == 21
    assert data["refused"] == 2 and data["stops"] == {"stopped-stale": 3}
    s.cycles, s.misses = 990, 10  # 1 %: no advice; none either under SCHED_FIFO
    assert s.advice() is None
    s.cycles, s.misses, s.extra["scheduling"] = 921, 79, "SCHED_FIFO 80"
    assert s.advice() is None
    s.extra.pop("missed_captures")
    assert dict(s.rows())["missed captures"] == "n/a" and s.to_dict()["missed_captures"] is None


# -- short wall-clock runs without rendering ------------------------------------------------


def test_frozen_camera_gives_zero_within_age_plus_one_period(panda, start_features):
    cam = FakeCamera(rate_hz=50.0)
    robot = FakeRobot(panda)
    rec = CycleRecorder()
    records = rec.records

    runner = fake_runner(
        panda, start_features, time.monotonic, cam, robot, time.sleep, recorder=rec
    )
    timer = threading.Timer(0.4, cam.freeze)
    timer.start()
    summary = runner.run(0.9)
    timer.join()
    age = runner.max_feature_age
    assert summary.cycles > 20 and summary.stops.get("stopped-stale", 0) > 0
    last_stamp = max(r.stamp for r in records if r.seq >= 0)
    moving = [r for r in records if r.qdot.any()]
    assert moving, "the arm never moved before the freeze"
    # every cycle later than the age limit commanded zero ...
    assert all(not r.qdot.any() for r in records if r.now - last_stamp > age)
    # ... and the first of them came within one control period of the limit (plus that
    # cycle's own wake-up lateness, which the loop measured)
    k = next(i for i, r in enumerate(records) if r.now - last_stamp > age)
    assert records[k].now - (last_stamp + age) <= runner.period + runner.lateness[k] + 1e-9
    assert robot.stopped == 1 and not robot.commands[-1][1].any() and cam.stopped


def test_raising_drivers_are_counted_and_the_arm_ends_at_zero(panda, start_features):
    cam = FakeCamera(rate_hz=50.0, raise_every=3)
    robot = FakeRobot(panda, raise_every=7)
    runner = fake_runner(panda, start_features, time.monotonic, cam, robot, time.sleep)
    summary = runner.run(0.6)
    assert summary.camera_errors > 0 and summary.drops >= summary.camera_errors
    assert summary.robot_errors > 0 and summary.frames > 0
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    # a robot failing on every command ends the run with the project's error, arm stopped
    bad = FakeRobot(panda, raise_every=1)
    runner = fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), bad, time.sleep, fault_after=3
    )
    with pytest.raises(DeviceError, match="3 times in a row"):
        runner.run(2.0)
    assert bad.stopped == 1


def test_persistent_skew_is_a_desync_stop(panda, start_features):
    cam = FakeCamera(rate_hz=50.0, skew_s=0.05)
    robot = FakeRobot(panda)
    summary = fake_runner(
        panda, start_features, time.monotonic, cam, robot, time.sleep, desync_after=3
    ).run(0.5)
    assert summary.skewed >= 3 and summary.stops.get("stopped-desync", 0) > 0
    assert summary.statuses.get("ok", 0) == 0  # no skewed pair was ever obeyed
    assert not any(q.any() for _, q in robot.commands)


def test_a_failing_detection_thread_ends_the_run_with_the_arm_stopped(panda, start_features):
    """(A recorder that raises is a failed log instead: tests/runtime/test_log_failure.py.)"""
    from constrained_servo.exceptions import LoopAbortedError

    robot = FakeRobot(panda)
    runner = fake_runner(panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep)

    def take(frame, received):
        raise RuntimeError("intake bug (fake)")

    runner.cycle.take = take
    with pytest.raises(LoopAbortedError, match="intake bug"):
        runner.run(10.0)
    assert robot.stopped == 1 and not robot.commands[-1][1].any()


def test_ctrl_c_stops_the_arm_and_returns_a_summary(panda, start_features):
    robot = FakeRobot(panda, interrupt_after=30)
    runner = fake_runner(panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep)
    summary = runner.run(5.0)
    assert summary.interrupted and summary.cycles < 40
    assert robot.stopped == 1 and not robot.commands[-1][1].any()


def test_sigint_during_a_run_stops_the_arm(panda, start_features):
    import os
    import signal

    class CtrlCRobot(FakeRobot):
        """Sends this process a real SIGINT, as a terminal's Ctrl-C does, at its 50th command
        (tied to the loop, not to a wall-clock timer that a loaded machine could outrun)."""

        def command(self, qdot) -> None:
            super().command(qdot)
            if self.calls == 50:
                os.kill(os.getpid(), signal.SIGINT)

    robot = CtrlCRobot(panda)
    runner = fake_runner(panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep)
    # a shell starts background jobs with SIGINT ignored, and Python keeps that: give this
    # test the handler an interactive Ctrl-C meets
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        summary = runner.run(30.0)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert summary.interrupted and summary.duration_s < 20.0 and summary.cycles < 60
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
