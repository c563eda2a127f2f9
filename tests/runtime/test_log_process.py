"""The bag writer and the live view in a child process: what crosses (bit for bit), the same
bag as the writer in a thread, a full disk and a dead child stopping the arm by name."""

from __future__ import annotations

import errno
import functools
import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from runtime_fakes import FakeCamera, FakeRobot, fill_disk_after
from runtime_helpers import count_bag_mcap as _read_mcap
from runtime_helpers import count_bag_rosbags as _read_rosbags
from runtime_helpers import fake_runner, segment_exists

from constrained_servo.runtime import CycleRecord, Features, StampedStereoFrame
from constrained_servo.runtime.live import LiveViewProcess
from constrained_servo.runtime.log import BagRecorderProcess
from constrained_servo.runtime.log_process import (
    MAX_MESSAGE,
    RecorderProcess,
    pack_cycle,
    pack_frame,
    unpack_cycle,
    unpack_frame,
)
from constrained_servo.runtime.shm import FrameRing
from constrained_servo.servo import GoalState


def _record(panda, k: int, rng, goal: GoalState | None = None) -> CycleRecord:
    m = len(panda.points_tool)
    s = rng.normal(300.0, 50.0, 4 * m)
    s[:4] = np.nan  # a lost point
    valid = rng.random(m) > 0.3
    t = 1000.0 + 0.004 * k + rng.random() * 1e-6
    q = panda.q_start + rng.normal(scale=0.1, size=panda.model.nq)
    qdot = rng.normal(size=panda.model.nv)
    return CycleRecord(
        t, q, t - 1e-4, qdot, s, valid, k, t - 0.03, "ok", goal, t if goal else math.nan
    )


def test_a_cycle_crosses_bit_for_bit(panda):
    rng = np.random.default_rng(11)
    r = _record(panda, 3, rng)
    data = pack_cycle(r)
    assert len(data) <= MAX_MESSAGE  # one atomic pipe write
    back = unpack_cycle(data)
    for name in ("now", "q_time", "stamp", "seq", "status"):
        assert getattr(back, name) == getattr(r, name)
    for name in ("q", "qdot", "s", "valid"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    assert back.goal is None and math.isnan(back.goal_time)


def test_a_targets_goal_crosses_as_the_bag_writes_it(panda):
    rng = np.random.default_rng(12)
    m = len(panda.points_tool)
    s_goal, rate = rng.normal(300, 20, 4 * m), rng.normal(0, 5, 4 * m)
    goal = GoalState(s_goal, rate, True, 999.9, 999.8, None, None, True)
    r = _record(panda, 4, rng, goal)
    back = unpack_cycle(pack_cycle(r))
    assert back.goal_time == r.goal_time
    s_at, rate_at = goal.at(r.goal_time)
    got_s, got_rate = back.goal.at(back.goal_time)
    np.testing.assert_array_equal(got_s, s_at)
    np.testing.assert_array_equal(got_rate, rate_at)
    assert (back.goal.seen, back.goal.last_seen, back.goal.feedforward) == (True, 999.8, True)


def test_a_pair_crosses_through_the_ring(panda):
    rng = np.random.default_rng(13)
    m = len(panda.points_tool)
    buf = bytearray(FrameRing.nbytes(2, 480 * 640 * 3))
    ring = FrameRing(memoryview(buf), 0, 2, 480 * 640 * 3)
    left = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (480, 640), dtype=np.uint8)  # another shape
    s_goal = rng.normal(300, 20, 4 * m)
    goal = GoalState(s_goal, np.zeros(4 * m), True, 1.0, 1.0, None, None, False)
    feats = Features(rng.normal(300, 9, 4 * m), np.ones(m, bool), 5.0, 7, 5.01, 5.02, goal)
    frame = StampedStereoFrame(left, right, 5.0, 5.0005, 7)
    k = ring.put(left, right)
    assert k is not None and ring.free == 1
    data = pack_frame(k, frame, feats)
    assert len(data) <= MAX_MESSAGE
    back, bf = unpack_frame(data, ring)
    assert ring.free == 2  # taken: the slot is free again
    np.testing.assert_array_equal(back.left, left)
    np.testing.assert_array_equal(back.right, right)
    assert (back.t_left, back.t_right, back.seq) == (5.0, 5.0005, 7)
    np.testing.assert_array_equal(bf.s, feats.s)
    np.testing.assert_array_equal(bf.goal.s_goal, s_goal)
    assert (bf.stamp, bf.seq, bf.detected_at, bf.received_at) == (5.0, 7, 5.01, 5.02)
    k = ring.put(left, right)
    _, none = unpack_frame(pack_frame(k, frame, None), ring)
    assert none is None


def test_a_full_ring_refuses_instead_of_waiting():
    buf = bytearray(FrameRing.nbytes(2, 100))
    ring = FrameRing(memoryview(buf), 0, 2, 100)
    img = np.zeros((10, 10), np.uint8)
    assert ring.put(img, img) is not None and ring.put(img, img) is not None
    assert ring.put(img, img) is None  # no slot free: the caller counts a drop
    assert ring.put(np.zeros((11, 10), np.uint8), img) is None  # larger than a slot
    with pytest.raises(Exception, match="was not filled"):
        FrameRing(memoryview(bytearray(FrameRing.nbytes(2, 100))), 0, 2, 100).take(
            0, (10, 10), (10, 10)
        )


def _feed(rec, panda, t0: float, n_cycles: int, every: int = 10) -> None:
    m = len(panda.points_tool)
    rng = np.random.default_rng(5)
    s, valid = np.full(4 * m, 300.0), np.ones(m, bool)
    for k in range(n_cycles):
        t = t0 + 0.004 * k
        if k % every == 0:
            img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
            rec.frame(StampedStereoFrame(img, img, t, t, k), Features(s + k, valid, t, k, t))
        q = panda.q_start + 0.001 * k
        rec.cycle(CycleRecord(t, q, t, np.full(7, 0.01 * k), s + k, valid, k, t, "ok"))
        time.sleep(0.001)  # a run's pace: the ring and the pipe never fill


def test_the_process_writes_the_bag_the_thread_writes(panda, tmp_path):
    from constrained_servo.runtime.log import BagRecorder, read_log

    m = len(panda.points_tool)
    logs = {}
    t0 = time.monotonic()
    for name, in_process in (("thread", True), ("process", False)):
        rec = BagRecorder(
            tmp_path / name,
            panda.joint_names,
            np.zeros(4 * m),
            {"law": "constrained"},
            setup=panda,
            in_process=in_process,
        )
        assert isinstance(rec, BagRecorder)
        assert isinstance(rec, BagRecorderProcess) is not in_process
        _feed(rec, panda, t0, 120)
        if not in_process:  # the child's count, while it writes
            until = time.monotonic() + 10.0
            while rec.written < 120 and time.monotonic() < until:
                time.sleep(0.02)
            assert rec.written >= 120
        rec.close()
        assert rec.dropped == 0 and rec.failure is None and rec.failure_message() is None
        logs[name] = (read_log(tmp_path / name), dict(rec.counts))
    (a, ca), (b, cb) = logs["thread"], logs["process"]
    assert ca == cb and cb["/servo/cycle"] == 120 and cb["/camera/left/image_raw"] == 12
    assert b.counts == a.counts
    for name in ("now", "q", "q_time", "qdot", "stamp", "seq", "features", "mask"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    assert b.status == a.status and b.frame_used == a.frame_used
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fb.left, fa.left)
        assert (fb.t_left, fb.t_right, fb.seq) == (fa.t_left, fa.t_right, fa.seq)
    assert b.config["law"] == "constrained" and "clock" in b.config


def test_an_existing_folder_is_refused_by_the_child_as_before(panda, tmp_path):
    from constrained_servo.exceptions import OutputPathError
    from constrained_servo.runtime.log import BagRecorder

    (tmp_path / "bag").mkdir()
    with pytest.raises(OutputPathError, match="exists"):
        BagRecorder(tmp_path / "bag", panda.joint_names, np.zeros(4), {}, setup=panda)


def _process_recorder(panda, bag: Path):
    from constrained_servo.runtime.log import BagRecorder

    m = len(panda.points_tool)
    return BagRecorder(bag, panda.joint_names, np.zeros(4 * m), {}, setup=panda)


def test_a_full_disk_in_the_child_stops_the_arm_and_keeps_the_bag(
    panda, start_features, tmp_path, monkeypatch
):
    monkeypatch.setattr(RecorderProcess, "child_init", functools.partial(fill_disk_after, 400))
    rec = _process_recorder(panda, tmp_path / "bag")
    robot = FakeRobot(panda)
    runner = fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep, recorder=rec
    )
    summary = runner.run(20.0)
    assert summary.stops["stopped-log-failed"] == 1 and summary.duration_s < 10.0
    assert "OSError" in summary.log_error and "No space left on device" in summary.log_error
    assert isinstance(rec.failure, OSError) and rec.failure.errno == errno.ENOSPC
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    assert all(np.all(np.isfinite(qd)) for _, qd in robot.commands)
    rec.close(check=False)
    assert rec.close_error is None and not rec.alive
    written = {t: n for t, n in rec.counts.items() if n}
    assert sum(written.values()) == 399  # every message before the failure, in the child
    assert _read_rosbags(tmp_path / "bag") == written
    assert _read_mcap(tmp_path / "bag") == written
    assert "No space left on device" in rec.failure_message()


def test_a_child_that_dies_is_a_named_failure_and_the_arm_stops(panda, start_features, tmp_path):
    rec = _process_recorder(panda, tmp_path / "bag")
    robot = FakeRobot(panda)
    runner = fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep, recorder=rec
    )
    status_segment = rec._status.name
    killed: list[float] = []

    class Killer:
        """A robot whose 200th read kills the writer process (SIGKILL: nothing flushed)."""

        def __getattr__(self, name):
            return getattr(robot, name)

        def read(self):
            if len(robot.commands) == 200 and not killed:
                os.kill(rec.pid, signal.SIGKILL)
                killed.append(time.monotonic())
            return robot.read()

    runner.robot = Killer()
    t0 = time.monotonic()
    summary = runner.run(20.0)
    assert killed and time.monotonic() - t0 < 10.0
    assert summary.stops["stopped-log-failed"] == 1
    assert "the bag writer process ended (exit code -9)" in summary.log_error
    assert runner.last_output.status == "stopped-log-failed"
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    # the failure reached the loop at the next cycle's write: at most two moved after
    moving_after = [t for t, qd in robot.commands if t > killed[0] and np.any(qd)]
    assert len(moving_after) <= 2, moving_after
    t1 = time.monotonic()
    rec.close(check=False)  # does not wait for a child that is gone
    assert time.monotonic() - t1 < 5.0
    assert "writer process ended" in rec.failure_message()
    assert not segment_exists(status_segment)  # freed
    from constrained_servo.exceptions import LogFormatError

    with pytest.raises(LogFormatError, match="writer process ended"):
        rec.close()


def test_the_live_view_in_its_process_serves_and_a_dead_one_stops_the_arm(panda, start_features):
    from conftest import goal_features

    from constrained_servo.runtime.live import LiveView

    view = LiveView(panda.joint_names, goal_features(panda), setup=panda, port=0)
    assert isinstance(view, LiveViewProcess) and view.port > 0
    assert view.url == f"ws://127.0.0.1:{view.port}" and view.app_url()
    view.s_goal = goal_features(panda) + 1.0  # forwarded to the child
    np.testing.assert_array_equal(view.s_goal, goal_features(panda) + 1.0)
    robot = FakeRobot(panda)
    runner = fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep, recorder=view
    )
    assert runner.run(0.5).stops.get("stopped-log-failed", 0) == 0
    os.kill(view.pid, signal.SIGKILL)
    view._proc.join(timeout=5.0)
    summary = runner.run(5.0)
    assert summary.stops["stopped-log-failed"] == 1
    assert "the live writer process ended" in summary.log_error
    view.close()
    assert view.error is not None


def test_a_stalled_child_never_makes_the_caller_wait_and_every_item_is_counted(panda, tmp_path):
    """The writer process stopped (SIGSTOP: a process that gets no core): the pipe and the
    ring fill, later cycles and pairs are dropped and counted, none waits; resumed, what
    was handed over is written."""
    from constrained_servo.runtime.log import BagRecorder

    m = len(panda.points_tool)
    rec = BagRecorder(tmp_path / "bag", panda.joint_names, np.zeros(4 * m), {}, setup=panda)
    s, valid = np.full(4 * m, 300.0), np.ones(m, bool)
    img = np.zeros((480, 640, 3), np.uint8)
    t0 = time.monotonic()
    n_cycles, n_pairs = 6000, 20  # more than the 1 MiB pipe and the 8 slots hold
    os.kill(rec.pid, signal.SIGSTOP)
    try:
        for k in range(n_pairs):
            t = t0 + 0.03 * k
            rec.frame(StampedStereoFrame(img, img, t, t, k), Features(s, valid, t, k, t))
        assert rec.dropped == n_pairs - 8  # no slot free
        for k in range(n_cycles):
            t = t0 + 0.002 * k
            rec.cycle(CycleRecord(t, panda.q_start, t, np.zeros(7), s, valid, -1, t, "ok"))
        assert rec.dropped > n_pairs - 8 and rec.failure is None  # the pipe was full
    finally:
        os.kill(rec.pid, signal.SIGCONT)
    with pytest.warns(RuntimeWarning, match="were not logged"):
        rec.close()
    cycles, pairs = rec.counts["/servo/cycle"], rec.counts["/camera/left/image_raw"]
    assert pairs == 8  # the ring's slots, filled while the child was stopped
    assert 0 < cycles < n_cycles
    assert cycles + pairs + rec.dropped == n_cycles + n_pairs  # each written or counted


_ORPHAN = """
import os, signal, sys, time
import numpy as np
from constrained_servo import load_robot
from constrained_servo.runtime import CycleRecord
from constrained_servo.runtime.log import BagRecorder

if __name__ == "__main__":
    setup = load_robot("panda")
    m = len(setup.points_tool)
    rec = BagRecorder(sys.argv[2], setup.joint_names, np.zeros(4 * m), {}, setup=setup)
    s, valid, t = np.full(4 * m, 300.0), np.ones(m, bool), time.monotonic()
    for k in range(50):
        rec.cycle(CycleRecord(t + k, setup.q_start, t + k, np.zeros(7), s, valid, -1, t, "ok"))
    print(rec.pid, rec._status.name, rec._rings[0].name, flush=True)
    if sys.argv[1] == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    # else: the interpreter exits with the recorder open
"""


@pytest.mark.parametrize("how", ["exit", "kill"])
def test_the_writer_ends_with_its_parent_and_closes_the_bag(tmp_path, how):
    """A control process that dies (or exits without close()): its writer process sees the
    pipe's end, writes what it was handed, closes the bag readable, and ends; the segments
    are freed."""
    import subprocess
    import sys

    from constrained_servo.runtime.log import read_log

    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    bag = tmp_path / "bag"
    out = subprocess.run(
        [sys.executable, str(script), how, str(bag)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    ).stdout.split()
    assert len(out) == 3, out
    pid, names = int(out[0]), out[1:]

    def gone() -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return not any(segment_exists(n) for n in names)
        return False

    t0 = time.monotonic()
    while not gone() and time.monotonic() - t0 < 30.0:  # the resource tracker cleans up too
        time.sleep(0.1)
    assert gone()
    log = read_log(bag)  # closed by the child: index and metadata.yaml
    assert len(log.now) == 50 and (bag / "metadata.yaml").exists()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_the_writer_child_runs_only_on_idle_cores(panda, tmp_path):
    # niced by 10 it still doubled the missed deadlines of a normal-scheduler run (docs/runtime.md)
    rec = _process_recorder(panda, tmp_path / "bag")
    try:
        assert os.sched_getscheduler(rec._proc.pid) == os.SCHED_IDLE
        assert os.sched_getscheduler(0) != os.SCHED_IDLE  # the caller is left as it was
    finally:
        rec.close()
