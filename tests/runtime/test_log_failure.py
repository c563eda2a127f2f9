"""A log writer that fails mid-run (a full disk): the arm stops with 'stopped-log-failed',
the bag keeps what was written and reads back, ``serve`` prints one line and exits 3."""

from __future__ import annotations

import errno
import io
import json
import time
from pathlib import Path

import numpy as np
import pytest
from runtime_fakes import FakeCamera, FakeRobot
from runtime_helpers import count_bag_mcap as _read_mcap
from runtime_helpers import count_bag_rosbags as _read_rosbags
from runtime_helpers import fake_runner

ENOSPC = OSError(errno.ENOSPC, "No space left on device")


def _full_after(monkeypatch, n: int, failed_at: list[float]) -> None:
    """Every ``rosbags`` writer raises ENOSPC from its ``n``-th message on (the time of the
    first failure in ``failed_at``), in this process and in a log writer process (its
    start-up hook)."""
    import functools

    from rosbags.rosbag2 import Writer
    from runtime_fakes import fill_disk_after

    from constrained_servo.runtime.log_process import RecorderProcess

    monkeypatch.setattr(RecorderProcess, "child_init", functools.partial(fill_disk_after, n))

    real = Writer.write
    count = [0]

    def write(self, connection, timestamp, data):
        count[0] += 1
        if count[0] >= n:
            if not failed_at:
                failed_at.append(time.monotonic())
            raise ENOSPC
        return real(self, connection, timestamp, data)

    monkeypatch.setattr(Writer, "write", write)


def _recorder(panda, bag: Path):
    """The writer itself, in a thread of this process (what a log writer process runs;
    tests/runtime/test_log_process.py: the same failures through the process)."""
    from constrained_servo.runtime.log import BagRecorder

    m = len(panda.points_tool)
    return BagRecorder(
        bag,
        panda.joint_names,
        np.zeros(4 * m),
        {},
        image_encoding="rgb8",
        setup=panda,
        in_process=True,
    )


def test_a_full_disk_stops_the_arm_within_a_cycle_and_keeps_the_bag_readable(
    panda, start_features, tmp_path, monkeypatch
):
    failed_at: list[float] = []
    _full_after(monkeypatch, 400, failed_at)
    rec = _recorder(panda, tmp_path / "bag")
    robot = FakeRobot(panda)
    runner = fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep, recorder=rec
    )
    t0 = time.monotonic()
    summary = runner.run(20.0)  # returns, no traceback
    assert time.monotonic() - t0 < 10.0 and failed_at
    # one last cycle with the status (a loaded machine may add stale features before it)
    assert summary.stops["stopped-log-failed"] == 1
    assert "OSError" in summary.log_error and "No space left on device" in summary.log_error
    assert ("log failed", summary.log_error) in summary.rows()
    assert runner.last_output.status == "stopped-log-failed"
    # the failure reached the loop within a cycle: at most the cycle under way when the
    # writer failed commanded motion after it; then zeros, and stop()
    moving_after = [t for t, qd in robot.commands if t > failed_at[0] and np.any(qd)]
    assert len(moving_after) <= 1, moving_after
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    assert all(np.all(np.isfinite(qd)) for _, qd in robot.commands)
    assert isinstance(rec.failure, OSError) and rec.failure.errno == errno.ENOSPC
    rec.close(check=False)
    assert rec.close_error is None
    written = {t: n for t, n in rec.counts.items() if n}
    assert sum(written.values()) == 399  # every message before the failure
    assert _read_rosbags(tmp_path / "bag") == written
    assert _read_mcap(tmp_path / "bag") == written
    assert written["/servo/cycle"] > 0 and written["/camera/left/image_raw"] > 0
    assert "ENOSPC" in rec.failure_message() or "No space" in rec.failure_message()


def test_close_raises_by_default_after_a_failure(panda, tmp_path, monkeypatch):
    from constrained_servo.exceptions import LogFormatError
    from constrained_servo.runtime import CycleRecord

    _full_after(monkeypatch, 5, [])
    rec = _recorder(panda, tmp_path / "bag")
    m, t = len(panda.points_tool), time.monotonic()
    s, valid = np.full(4 * m, np.nan), np.zeros(m, bool)
    for k in range(5):
        rec.cycle(CycleRecord(t + k, panda.q_start, t + k, np.zeros(7), s, valid, -1, t, "ok"))
    with pytest.raises(LogFormatError, match="No space left on device"):
        rec.close()
    assert _read_rosbags(tmp_path / "bag")["/servo/config"] == 1


class _FullFile(io.RawIOBase):
    """A file on a disk that fills up after ``budget`` bytes: a write past it writes what
    fits and raises ENOSPC (as ``write(2)`` does)."""

    def __init__(self, inner, budget: int) -> None:
        self.inner, self.budget = inner, budget

    def write(self, b) -> int:
        room = self.budget - self.inner.tell()
        if len(b) > room:
            self.inner.write(bytes(b)[: max(room, 0)])
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.inner.write(b)

    def tell(self) -> int:
        return self.inner.tell()

    def flush(self) -> None:
        self.inner.flush()

    def close(self) -> None:
        self.inner.close()


def _frames_into(rec, panda, n: int) -> None:
    from constrained_servo.runtime import CycleRecord, Features, StampedStereoFrame

    m = len(panda.points_tool)
    rng = np.random.default_rng(3)
    s, valid = np.full(4 * m, 300.0), np.ones(m, bool)
    t = time.monotonic()
    for k in range(n):  # noise images: each chunk holds about one pair
        img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        tk = t + k / 30
        rec.frame(StampedStereoFrame(img, img, tk, tk, k), Features(s, valid, tk, k, tk))
        rec.cycle(CycleRecord(tk, panda.q_start, tk, np.zeros(7), s, valid, k, tk, "ok"))


def _wait_failure(rec) -> None:
    until = time.monotonic() + 30
    while rec.failure is None and time.monotonic() < until:
        time.sleep(0.01)
    assert rec.failure is not None


def test_a_chunk_half_written_when_the_disk_filled_is_cut_off(panda, tmp_path):
    """The disk fills in the middle of a chunk; the space is there again at close (files
    deleted meanwhile): the bag ends at its last complete chunk, index and counts right."""
    rec = _recorder(panda, tmp_path / "bag")
    storage = rec._writer.storage
    storage.bio = _FullFile(storage.bio, 6_000_000)  # a few chunks, then a half one
    _frames_into(rec, panda, 12)
    _wait_failure(rec)
    rec.close(check=False)
    assert rec.close_error is None
    written = {t: n for t, n in rec.counts.items() if n}
    assert 0 < written["/camera/left/image_raw"] < 12
    assert _read_rosbags(tmp_path / "bag") == written
    assert _read_mcap(tmp_path / "bag") == written
    meta = (tmp_path / "bag" / "metadata.yaml").read_text()
    assert f"message_count: {sum(written.values())}" in meta


def test_a_disk_still_full_at_close_leaves_the_complete_chunks_readable(
    panda, tmp_path, monkeypatch
):
    """Nothing more can be written (no index, no metadata.yaml): the MCAP file ends at its
    last complete chunk, which a reader without the index reads."""
    from mcap.reader import NonSeekingReader
    from rosbags.rosbag2 import Writer

    rec = _recorder(panda, tmp_path / "bag")
    storage = rec._writer.storage
    storage.bio = _FullFile(storage.bio, 6_000_000)
    _frames_into(rec, panda, 12)
    _wait_failure(rec)
    monkeypatch.setattr(Writer, "close", lambda self: (_ for _ in ()).throw(ENOSPC))
    rec.close(check=False)
    assert isinstance(rec.close_error, OSError)
    assert "mcap recover" in rec.failure_message()
    (path,) = (tmp_path / "bag").glob("*.mcap")
    topics: dict[str, int] = {}
    with path.open("rb") as f:
        try:
            for _, channel, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
        except Exception:  # noqa: BLE001 -- the end of a file without its footer
            pass
    assert topics["/camera/left/image_raw"] > 0 and topics["/servo/config"] == 1
    assert path.stat().st_size == rec._good["end"]


def test_a_recorder_that_raises_stops_the_arm_with_the_status(panda, start_features):
    class Broken:
        def __init__(self) -> None:
            self.frames = 0

        def frame(self, frame, features):
            self.frames += 1
            raise OSError(errno.ENOSPC, "No space left on device")

        def cycle(self, record):
            pass

    robot, rec = FakeRobot(panda), Broken()
    runner = fake_runner(
        panda, start_features, time.monotonic, FakeCamera(), robot, time.sleep, recorder=rec
    )
    summary = runner.run(10.0)
    assert summary.stops["stopped-log-failed"] == 1 and summary.duration_s < 5.0
    assert runner.last_output.status == "stopped-log-failed"
    assert rec.frames == 1  # not called again after it failed
    assert "No space left on device" in summary.log_error
    assert robot.stopped == 1 and not robot.commands[-1][1].any()


def test_serve_with_a_full_disk_prints_one_line_and_exits_3(tmp_path, capsys, monkeypatch):
    from constrained_servo.cli.main import main
    from constrained_servo.cli.serve import LOG_FAILED_EXIT

    FakeRobot.instances.clear()
    _full_after(monkeypatch, 300, [])
    rc = main(
        [
            "serve",
            "--camera-driver",
            "runtime_fakes:FakeCamera",
            "--robot-driver",
            "runtime_fakes:FakeRobot",
            "--detection",
            "thread",
            "--seconds",
            "20",
            "--log",
            str(tmp_path / "bag"),
            "--json",
            str(tmp_path / "s.json"),
        ]
    )
    assert rc == LOG_FAILED_EXIT == 3
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("constrained-servo: error: --log ")
    assert "No space left on device" in lines[0] and "stopped-log-failed" in lines[0]
    assert "stopped-log-failed 1" in out and "log written" not in out
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["stops"]["stopped-log-failed"] == 1 and summary["cycles"] < 20 * 250
    assert "No space left" in summary["log_failed"] and summary["log_error"]
    robot = FakeRobot.instances[-1]
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    counts = _read_rosbags(tmp_path / "bag")
    assert sum(counts.values()) == 299 and counts["/servo/cycle"] > 0


# -- the writer thread beside a real-time control thread ------------------------------------
def test_the_writer_thread_goes_on_sched_fifo_and_back(panda, tmp_path):
    import os

    rec = _recorder(panda, tmp_path / "bag")
    tid = rec._thread.native_id
    got = rec.realtime(1)
    if got.startswith("SCHED_FIFO"):
        assert got == "SCHED_FIFO 1" and os.sched_getscheduler(tid) == os.SCHED_FIFO
        assert os.sched_getparam(tid).sched_priority == 1
    else:  # not allowed here (no root, no CAP_SYS_NICE): said, and nothing changed
        assert got.startswith("normal (SCHED_FIFO 1 refused")
    assert rec.realtime(None) == "normal" and os.sched_getscheduler(tid) == os.SCHED_OTHER
    rec.close()


def test_the_runner_puts_the_recorder_on_sched_fifo_while_its_loop_is(panda, start_features):
    from runtime_fakes import CycleRecorder

    class RealtimeRecorder(CycleRecorder):
        def __init__(self) -> None:
            super().__init__()
            self.calls: list = []

        def realtime(self, priority):
            self.calls.append(priority)
            return "normal" if priority is None else f"SCHED_FIFO {priority}"

    from constrained_servo.runtime.runner import RECORDER_FIFO_PRIORITY

    rec = RealtimeRecorder()
    runner = fake_runner(
        panda,
        start_features,
        time.monotonic,
        FakeCamera(),
        FakeRobot(panda),
        time.sleep,
        recorder=rec,
        realtime_priority=10,
    )
    summary = runner.run(0.2)
    if runner.scheduling.startswith("SCHED_FIFO"):
        assert rec.calls == [RECORDER_FIFO_PRIORITY, None] == [1, None]
        assert summary.extra["recorder_scheduling"] == "SCHED_FIFO 1"
    else:  # the control thread was refused SCHED_FIFO: the recorder stays as it is
        assert rec.calls == [] and summary.extra["recorder_scheduling"] == "normal"
    assert len(rec.records) == summary.cycles > 0
