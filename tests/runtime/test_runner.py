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
from conftest import goal_features, no_gl
from runtime_fakes import CycleRecorder, FakeCamera, FakeClock, FakeRobot

from constrained_servo import ControlStatus, KinematicState, make_controller
from constrained_servo.exceptions import DeviceError, InvalidInputError
from constrained_servo.runtime import (
    FixedRate,
    FrameMonitor,
    JointReading,
    MujocoRealtime,
    OpenCVStereoCamera,
    Robot,
    ServoRunner,
    StampedStereoFrame,
    StereoCamera,
)


def _features(setup, q):
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    return setup.rig.features(kin.points_world(setup.points_tool))


@pytest.fixture(scope="module")
def start_features(panda):
    return _features(panda, panda.q_start)


def _measure(s):
    valid = np.ones(len(s) // 4, bool)
    return lambda frame: (s.copy(), valid)


# -- logic on an injected clock -----------------------------------------------------------
def test_fixed_rate_counts_missed_deadlines_and_never_bursts():
    clock = FakeClock(10.0)
    rate = FixedRate(0.01, clock, clock.sleep, spin_s=0.0)
    rate.start()
    work = [0.002, 0.002, 0.025, 0.002, 0.002]  # the third cycle overruns two deadlines
    wakes = []
    for w in work:
        tick = rate.wait()
        wakes.append(tick.now)
        clock.t += w
        rate.finish()
    assert rate.cycles == 5 and rate.misses == 2
    np.testing.assert_allclose(np.diff(wakes), [0.01, 0.01, 0.03, 0.01], atol=1e-9)
    with pytest.raises(InvalidInputError, match="period"):
        FixedRate(0.0)


def test_frame_monitor_gaps_skew_desync_and_fault():
    mon = FrameMonitor(max_skew_s=0.005, desync_after=3, fault_after=2)
    assert mon.is_new(1) and not mon.is_new(1) and mon.is_new(4)  # 2 and 3 never seen
    assert mon.gaps == 2 and mon.frames == 2
    for _ in range(2):
        assert not mon.usable(0.0, 0.006)
    assert not mon.desync
    assert not mon.usable(0.0, 0.006) and mon.desync
    assert mon.usable(0.0, 0.004) and mon.desync  # usable, but not yet published
    mon.good()
    assert not mon.desync and mon.skewed == 3
    mon.error()
    assert not mon.camera_fault
    mon.refuse()
    assert mon.camera_fault and mon.drops == 2 + 3 + 1 + 1
    mon.good()
    assert not mon.camera_fault
    assert not mon.usable(0.0, float("nan"))


def _fake_runner(panda, start_features, clock, camera, robot, sleep=None, **kw):
    ctrl = make_controller(panda, "constrained", 2.0, 0.004, accelerate="numpy")
    kw.setdefault("max_feature_age", 0.1)
    return ServoRunner(
        ctrl,
        camera,
        robot,
        goal_features(panda),
        measure=_measure(start_features),
        camera_rate_hz=50.0,
        clock=clock,
        sleep=sleep or clock.sleep,
        **kw,
    )


def test_watchdog_stale_desync_and_camera_fault_on_injected_clock(panda, start_features):
    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock)
    robot = FakeRobot(panda, clock=clock)
    runner = _fake_runner(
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
    runner = _fake_runner(panda, start_features, clock, cam, FakeRobot(panda, clock=clock))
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
    runner = _fake_runner(panda, start_features, clock, cam, FakeRobot(panda, clock=clock))
    cam.start()
    runner.detect_once()
    assert runner.features is None and runner.monitor.refused == 1


def test_a_driver_repeating_its_buffer_is_a_frozen_camera(panda, start_features):
    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock, repeat_images=True)
    runner = _fake_runner(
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


def test_prediction_integrates_the_commands_since_capture():
    from constrained_servo.runtime.runner import MotionIntegral

    motion = MotionIntegral(horizon=10.0)
    assert motion.since(0.0, 1.0) is None
    a, b = np.full(16, 1.0), np.full(16, 10.0)
    motion.add(0.0, a)
    motion.add(1.0, b)
    # capture at 0.5: half of a's interval, then b until now = 2
    np.testing.assert_allclose(motion.since(0.5, 2.0), 0.5 * a + 1.0 * b)
    # a capture after both commands started: b from the capture on only
    np.testing.assert_allclose(motion.since(1.5, 2.0), 0.5 * b)
    # a capture before the first command: nothing moved before it
    np.testing.assert_allclose(motion.since(-1.0, 2.0), 1.0 * a + 1.0 * b)
    # commands older than the horizon are forgotten, the one in force at its start kept
    short = MotionIntegral(horizon=0.1)
    for k in range(1000):
        short.add(0.01 * k, a)
    assert len(short) <= 12
    np.testing.assert_allclose(short.since(9.95, 10.0), 0.05 * a)


def test_loop_hygiene_restores_the_collector_and_the_scheduler():
    import gc
    import os

    from constrained_servo.runtime.hygiene import GC_EVERY, LoopHygiene

    enabled = gc.isenabled()
    policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    with LoopHygiene(priority=10) as h:
        assert not gc.isenabled()
        # granted (root, CAP_SYS_NICE) or refused with the reason: never an exception
        assert h.scheduling == "SCHED_FIFO 10" or h.scheduling.startswith("normal (")
        h.collect(GC_EVERY, slack_s=0.0)  # no room: no collection
        h.collect(GC_EVERY - 1, slack_s=1.0)  # not its turn
        assert h.collections == 0
        h.collect(GC_EVERY, slack_s=1.0)
        assert h.collections == 1
    assert gc.isenabled() == enabled
    if policy is not None:
        assert os.sched_getscheduler(0) == policy


def test_realtime_priority_is_checked(panda, start_features):
    clock = FakeClock()
    for bad in (0, 100):
        with pytest.raises(InvalidInputError, match="realtime_priority"):
            _fake_runner(
                panda,
                start_features,
                clock,
                FakeCamera(clock=clock),
                FakeRobot(panda, clock=clock),
                realtime_priority=bad,
            )


def test_protocols_are_runtime_checkable(panda):
    assert isinstance(FakeCamera(), StereoCamera) and isinstance(FakeRobot(panda), Robot)


# -- short wall-clock runs without rendering ------------------------------------------------
def test_frozen_camera_gives_zero_within_age_plus_one_period(panda, start_features):
    cam = FakeCamera(rate_hz=50.0)
    robot = FakeRobot(panda)
    rec = CycleRecorder()
    records = rec.records

    runner = _fake_runner(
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
    runner = _fake_runner(panda, start_features, time.monotonic, cam, robot, time.sleep)
    summary = runner.run(0.6)
    assert summary.camera_errors > 0 and summary.drops >= summary.camera_errors
    assert summary.robot_errors > 0 and summary.frames > 0
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    # a robot failing on every command ends the run with the project's error, arm stopped
    bad = FakeRobot(panda, raise_every=1)
    runner = _fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), bad, time.sleep, fault_after=3
    )
    with pytest.raises(DeviceError, match="3 times in a row"):
        runner.run(2.0)
    assert bad.stopped == 1


def test_persistent_skew_is_a_desync_stop(panda, start_features):
    cam = FakeCamera(rate_hz=50.0, skew_s=0.05)
    robot = FakeRobot(panda)
    summary = _fake_runner(
        panda, start_features, time.monotonic, cam, robot, time.sleep, desync_after=3
    ).run(0.5)
    assert summary.skewed >= 3 and summary.stops.get("stopped-desync", 0) > 0
    assert summary.statuses.get("ok", 0) == 0  # no skewed pair was ever obeyed
    assert not any(q.any() for _, q in robot.commands)


def test_a_failing_detection_thread_ends_the_run_with_the_arm_stopped(panda, start_features):
    from constrained_servo.exceptions import LoopAbortedError

    class Broken:
        def frame(self, frame, features):
            raise OSError("disk full (fake)")

        def cycle(self, record):
            pass

    robot = FakeRobot(panda)
    runner = _fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep, recorder=Broken()
    )
    with pytest.raises(LoopAbortedError, match="disk full"):
        runner.run(10.0)
    assert robot.stopped == 1 and not robot.commands[-1][1].any()


def test_ctrl_c_stops_the_arm_and_returns_a_summary(panda, start_features):
    robot = FakeRobot(panda, interrupt_after=30)
    runner = _fake_runner(panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep)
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
    runner = _fake_runner(panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep)
    # a shell starts background jobs with SIGINT ignored, and Python keeps that: give this
    # test the handler an interactive Ctrl-C meets
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        summary = runner.run(30.0)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert summary.interrupted and summary.duration_s < 20.0 and summary.cycles < 60
    assert robot.stopped == 1 and not robot.commands[-1][1].any()


# -- the simulated world in wall-clock time ----------------------------------------------------
@pytest.fixture(scope="module")
def served(tmp_path_factory, panda):
    """One 5 s run of ``serve --world mujoco-realtime`` with a log and a JSON summary."""
    from constrained_servo.cli.main import main
    from constrained_servo.exceptions import RenderError

    out = tmp_path_factory.mktemp("serve")
    try:  # main() reports a missing OpenGL as rc 2: find out first
        MujocoRealtime(panda).close()
    except RenderError as e:
        no_gl(e)
    # light rates: the test must converge on a machine shared with other work
    rc = main(
        [
            "serve",
            "--world",
            "mujoco-realtime",
            "--seconds",
            "5",
            "--rate",
            "100",
            "--camera-rate",
            "10",
            "--gain",
            "2.5",
            "--log",
            str(out / "bag"),
            "--json",
            str(out / "summary.json"),
        ]
    )
    return rc, out


def test_serve_mujoco_realtime_converges_in_5_s(served):
    rc, out = served
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_error_3d_m"] < 3e-3
    # counts with wide margins: the machine may be loaded
    assert summary["cycles"] > 0.1 * 5 * 100 and summary["frames"] > 0.1 * 5 * 10
    assert summary["stops"].get("stopped-desync", 0) == 0


def test_log_has_the_topics_and_counts(served):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader

    from constrained_servo.runtime.log import TOPICS

    _, out = served
    summary = json.loads((out / "summary.json").read_text())
    with Reader(out / "bag") as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types == TOPICS
    n = summary["cycles"]
    for topic in (
        "/joint_states",
        "/servo/command",
        "/servo/features",
        "/servo/mask",
        "/servo/status",
        "/servo/cycle",
    ):
        assert counts[topic] == n
    assert (
        counts["/camera/left/image_raw"] == counts["/camera/right/image_raw"] == summary["frames"]
    )
    assert counts["/servo/config"] == counts["/servo/goal"] == 1
    # the mcap library decodes it independently
    mcap_file = next((out / "bag").glob("*.mcap"))
    seen: dict[str, int] = {}
    with open(mcap_file, "rb") as f:
        for _, channel, _, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == "/camera/left/image_raw" and seen[channel.topic] == 1:
                assert (msg.width, msg.height, msg.encoding) == (640, 480, "mono8")
    assert seen == counts


def test_replay_is_identical_and_another_law_differs(served, capsys):
    from constrained_servo.cli.main import main
    from constrained_servo.runtime.log import read_log, replay

    _, out = served
    bag = out / "bag"
    assert main(["replay", str(bag), "--plot", str(out / "replay.png")]) == 0
    assert "| commands identical | yes |" in capsys.readouterr().out
    assert (out / "replay.png").stat().st_size > 1000
    other = replay(read_log(bag), law="left")
    assert not other.identical and other.max_abs_diff > 1e-6


# -- the OpenCV camera on video files, and the real-rig CLI path --------------------------------
@pytest.fixture(scope="module")
def videos(tmp_path_factory, panda):
    """Two MJPG files of the world's start images, 6 frames at 20 fps, and the goal images
    as PNG files."""
    import cv2

    from constrained_servo.exceptions import RenderError
    from constrained_servo.world import MujocoWorld

    out = tmp_path_factory.mktemp("videos")
    try:
        with MujocoWorld(panda) as w:
            frame = w.render()
            w.reset(panda.q_goal)
            goal = w.render()
    except RenderError as e:
        no_gl(e)
    paths = []
    for name, img in (("left", goal.left), ("right", goal.right)):
        cv2.imwrite(str(out / f"goal_{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    for name, img in (("left", frame.left), ("right", frame.right)):
        path = out / f"{name}.avi"
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (640, 480))
        for _ in range(6):
            vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        vw.release()
        paths.append(str(path))
    return paths


def test_opencv_camera_plays_a_file_at_its_rate_then_stops(videos):
    cam = OpenCVStereoCamera(*videos)
    assert cam.fps == pytest.approx(20.0)
    cam.start()
    t0 = time.monotonic()
    frames: dict[int, StampedStereoFrame] = {}
    while not cam.ended and time.monotonic() - t0 < 10.0:
        f = cam.latest()
        if f is not None:
            frames[f.seq] = f
        time.sleep(0.005)
    elapsed = time.monotonic() - t0
    time.sleep(0.1)  # the right side's last frame
    last = cam.latest()
    cam.stop()
    assert last is not None and last.seq == 6 and last.left.shape == (480, 640, 3)
    frames[last.seq] = last
    # paced at 20 fps: frame k stamped at start + k / 20, released no earlier
    stamps = sorted((s, f.t_left) for s, f in frames.items())
    np.testing.assert_allclose(
        np.diff([t for _, t in stamps]), np.diff([s for s, _ in stamps]) / 20.0, atol=1e-9
    )
    assert elapsed >= 0.8 * 5 / 20.0  # played in wall-clock time, not read at once
    assert last.t_left == last.t_right


class _SlowCapture:
    """A capture whose reads take longer than a frame period (a loaded machine's decoder)."""

    def __init__(self, cap, delay: float) -> None:
        self.cap, self.delay = cap, delay

    def read(self):
        time.sleep(self.delay)
        return self.cap.read()

    def __getattr__(self, name):
        return getattr(self.cap, name)


def test_opencv_camera_pairs_two_files_without_skew_when_one_decodes_slowly(videos):
    cam = OpenCVStereoCamera(*videos)
    cam._sides[1].cap = _SlowCapture(cam._sides[1].cap, 2.0 / cam.fps)
    cam.start()
    t0 = time.monotonic()
    seen: list[StampedStereoFrame] = []
    while not cam.ended and time.monotonic() - t0 < 10.0:
        f = cam.latest()
        if f is not None and (not seen or f.seq != seen[-1].seq):
            seen.append(f)
        time.sleep(0.002)
    cam.stop()
    assert len(seen) >= 3
    assert all(f.t_left == f.t_right for f in seen)  # frame k of both, never k with k - 1


def test_opencv_camera_that_cannot_open_fails_before_motion(tmp_path):
    with pytest.raises(DeviceError, match="cannot open the left camera"):
        OpenCVStereoCamera(str(tmp_path / "missing.avi"), str(tmp_path / "missing.avi"))


@pytest.mark.parametrize("goal_images", [False, True])
def test_serve_with_video_files_and_a_robot_driver(videos, goal_images, tmp_path, capsys):
    from pathlib import Path

    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    folder = Path(videos[0]).parent
    goal = ["--goal-images", f"{folder / 'goal_left.png'},{folder / 'goal_right.png'}"]
    rc = main(
        [
            "serve",
            "--camera",
            f"opencv:{videos[0]},{videos[1]}",
            "--robot-driver",
            "runtime_fakes:FakeRobot",
            "--seconds",
            "0.6",
            "--json",
            str(tmp_path / "s.json"),
        ]
        + (goal if goal_images else [])
    )
    assert rc == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["frames"] >= 3 and summary["final_error_3d_m"] is None
    # the tags were found and the law ran toward the goal (rendered, or the rig's projection)
    assert summary["statuses"].get("ok", 0) > 0 and summary["final_error_px"] > 5.0
    # the files end after 0.25 s: no new frame, and the age limit (0.2 s) stops the arm
    assert summary["stops"].get("stopped-stale", 0) > 0
    robot = FakeRobot.instances[-1]
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    assert "cycles" in capsys.readouterr().out


def test_serve_with_a_camera_driver_and_ctrl_c_exits_0(tmp_path, capsys):
    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    rc = main(
        [
            "serve",
            "--camera-driver",
            "runtime_fakes:FakeCamera",
            "--robot-driver",
            "runtime_fakes:InterruptingRobot",
            "--seconds",
            "20",
            "--json",
            str(tmp_path / "s.json"),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "interrupted (Ctrl-C)" in out and "stopped-no-points" in out  # blank images
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["interrupted"] and summary["cycles"] < 60
    robot = FakeRobot.instances[-1]
    assert robot.stopped == 1 and not robot.commands[-1][1].any()


def test_log_camera_replays_at_the_recorded_times(served):
    from constrained_servo.runtime.log import LogCamera

    _, out = served
    cam = LogCamera(out / "bag")
    assert cam.latest() is None
    frames = cam.log.frames
    cam.start()
    first = cam.latest()
    assert first.seq == frames[0].seq
    time.sleep(frames[3].stamp - frames[0].stamp + 0.05)
    later = cam.latest()
    cam.stop()
    # the recorded spacing, on this run's clock
    assert later.seq >= frames[3].seq
    k = next(i for i, f in enumerate(frames) if f.seq == later.seq)
    assert later.stamp - first.stamp == pytest.approx(frames[k].stamp - frames[0].stamp, abs=1e-9)
    assert abs(first.stamp - time.monotonic()) < 5.0


def test_a_failure_after_the_robot_connected_holds_it(videos, tmp_path, capsys):
    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    rc = main(
        [
            "serve",
            "--camera",
            f"opencv:{videos[0]},{videos[1]}",
            "--robot-driver",
            "runtime_fakes:FakeRobot",
            "--seconds",
            "1",
            "--log",
            str(tmp_path / "missing" / "bag"),
        ]
    )
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    robot = FakeRobot.instances[-1]
    assert robot.calls == 0 and robot.stopped == 1


@pytest.mark.parametrize(
    "argv, message",
    [
        (["serve", "--world", "gazebo", "--seconds", "1"], "invalid choice: 'gazebo'"),
        (
            ["serve", "--camera", "usb:0,1", "--robot-driver", "runtime_fakes:FakeRobot"],
            "valid choices: opencv:LEFT,RIGHT",
        ),
        (
            [
                "serve",
                "--camera",
                "opencv:/nonexistent/l.avi,/nonexistent/r.avi",
                "--robot-driver",
                "runtime_fakes:FakeRobot",
            ],
            "cannot open the left camera",
        ),
        (
            ["serve", "--camera", "opencv:0,1", "--robot-driver", "no_such_module_xyz:Arm"],
            "cannot import module",
        ),
        (
            ["serve", "--camera", "opencv:0,1", "--robot-driver", "runtime_fakes:NoMethods"],
            "lacks the robot protocol's method(s) command, stop",
        ),
        (
            [
                "serve",
                "--camera-driver",
                "runtime_fakes:Missing",
                "--robot-driver",
                "runtime_fakes:FakeRobot",
            ],
            "has no class 'Missing'",
        ),
        (["serve", "--robot-driver", "runtime_fakes:FakeRobot"], "serve needs --world"),
        *[
            (
                [
                    "serve",
                    "--camera-driver",
                    "runtime_fakes:FakeCamera",
                    "--robot-driver",
                    f"runtime_fakes:{cls}",
                ],
                message,
            )
            for cls, message in (
                ("WrongShapeRobot", "WrongShapeRobot: read() returned q of shape (3,)"),
                ("NaNRobot", "NaNRobot: read() returned a non-finite q"),
                ("WallClockRobot", "on time.monotonic()"),
            )
        ],
        (["serve", "--world", "mujoco-realtime", "--camera", "opencv:0,1"], "not with --world"),
        (["serve", "--world", "mujoco-realtime", "--log", "."], "exists; a bag is written"),
    ],
)
def test_bad_specs_are_one_line_rc_2_before_motion(argv, message, capsys):
    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert all(r.calls == 0 for r in FakeRobot.instances)  # no command reached a robot


def test_help_of_serve_and_replay(capsys):
    from constrained_servo.cli.main import main

    assert main(["serve", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in (
        "--world",
        "--seconds",
        "--log",
        "--json",
        "--rate",
        "--camera-rate",
        "--camera",
        "--robot-driver",
        "--camera-driver",
        "--goal-images",
        "--law",
        "--rig",
    ):
        assert flag in out, flag
    assert main(["replay", "--help"]) == 0
    assert "LOG" in capsys.readouterr().out


def test_replay_of_something_that_is_not_a_bag_is_rc_2(tmp_path, capsys):
    from constrained_servo.cli.main import main

    junk = tmp_path / "run.mcap"
    junk.write_text("not a bag")
    for target in (junk, tmp_path / "missing", tmp_path):
        assert main(["replay", str(target)]) == 2
        err = capsys.readouterr().err
        assert (
            err.startswith("constrained-servo: error: LOG") and len(err.strip().splitlines()) == 1
        )


# -- drivers as users write them, and watched ----------------------------------------------
def test_a_plain_tuple_reading_is_a_reading(panda, start_features):
    from runtime_fakes import TupleRobot

    from constrained_servo.runtime import as_reading
    from constrained_servo.runtime.drivers import check_reading

    clock = FakeClock()
    cam = FakeCamera(rate_hz=50.0, clock=clock)
    robot = TupleRobot(panda, clock=clock)
    reading = check_reading(robot, "runtime_fakes:TupleRobot", 7, clock=clock)
    assert reading.q.shape == (7,) and reading.time == clock()
    runner = _fake_runner(panda, start_features, clock, cam, robot, predict=False)
    cam.start()
    runner.detect_once()
    out = runner.control_once(clock())
    assert out is not None and out.status == ControlStatus.OK and runner.robot_errors == 0
    with pytest.raises(InvalidInputError, match="JointReading or a"):
        as_reading(3.0)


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
    runner = _fake_runner(panda, start_features, clock, cam, robot, max_feature_age=10.0)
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
