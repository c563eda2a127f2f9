"""The bag writer and the live view in a process of their own: logging off the control GIL.

:class:`~constrained_servo.runtime.log.BagRecorder` and
:class:`~constrained_servo.runtime.live.LiveView` build the messages of a run (rosbags'
CDR serialisation, the MCAP chunks and their zstd compression, foxglove-sdk's channels) in
pure Python, which in a thread of the control process holds the interpreter lock the
control thread waits for (about 0.4 of a core for two 30 Hz cameras at 500 Hz). Built
without ``in_process=True`` they are proxies in the control process
(:class:`~constrained_servo.runtime.log.BagRecorderProcess`,
:class:`~constrained_servo.runtime.live.LiveViewProcess`: a :class:`RecorderProcess` each)
of the real recorder in a child process (forked by a fork server, :func:`_context`), as
:mod:`~constrained_servo.runtime.sim_process` and
:mod:`~constrained_servo.runtime.detection_process` move the physics and the tracker.

What the control process pays:

* per cycle (:meth:`RecorderProcess.cycle`): its record pickled as a tuple of scalars and
  its arrays' bytes (about 300 bytes, 3.5 us in a tight loop) and one ``write`` on a
  non-blocking pipe (about 2 us; ``studies/bench_runtime.py --compare``: "parent us per
  cycle" in a run);
* per stereo pair (:meth:`RecorderProcess.frame`): one copy of both images into a free slot
  of a shared-memory ring (:class:`~constrained_servo.runtime.shm.FrameRing`) and one small
  message naming the slot.

Neither ever waits: a full pipe or no free slot drops the item and counts it
(:attr:`RecorderProcess.dropped`). Every message is at most ``PIPE_BUF`` bytes, so a write
on the pipe is all or nothing even from two threads (the detection thread's frames and the
control thread's cycles).

The child owns the recorder (its writer thread, the bag, the foxglove server). A write that
fails there (ENOSPC) is posted in a shared message area, which the parent's
:attr:`RecorderProcess.failure` reads (one integer load per cycle): the runner stops the
arm with 'stopped-log-failed' as before. A child that dies is a failure too (the next write
on the pipe finds no reader): 'the bag writer process ended (exit code N)' ('live' for the
live view's). :meth:`close`
sends the end, waits for the child to write what is queued and close the bag, and takes its
counts back.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import pickle
import select
import signal
import threading
import time
import warnings
import weakref
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any, NamedTuple

import numpy as np

from .. import exceptions
from .._types import FloatArray
from ..exceptions import ConstrainedServoError, DeviceError, LogFormatError
from .interfaces import StampedStereoFrame
from .runner import CycleRecord, Features
from .shm import MESSAGE_BYTES, FrameRing, Message, _align, end_child

__all__ = [
    "CLOSE_TIMEOUT_S",
    "PIPE_BYTES",
    "POLL_S",
    "RING_SLOTS",
    "START_TIMEOUT_S",
    "WRITER_NICENESS",
    "writer_scheduling",
    "RecorderProcess",
    "pack_cycle",
    "pack_frame",
    "unpack_cycle",
    "unpack_frame",
]

#: Niceness added to a writer (the child process; a writer thread in process): serialisation is
#: pure Python and the bag can wait.
WRITER_NICENESS = 10


#: What a writer child needs, imported once by the fork server its children fork from.
FORKSERVER_PRELOAD = (
    "constrained_servo.runtime.log",
    "constrained_servo.runtime.live",
    "constrained_servo.robot",
    "rosbags.rosbag2",
)


def _context() -> Any:
    """The writers' start method: a fork server where the platform has one (its first child
    costs an interpreter's start and the imports, each later one a fork of a clean process
    that never ran a thread of the caller's), else spawn."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return ctx


def writer_scheduling(niceness: int = WRITER_NICENESS) -> str:
    """Put the calling process (a writer child) on Linux's SCHED_IDLE, else nice it by
    ``niceness``; what it runs on.

    SCHED_IDLE runs the writer only on a core nothing else wants. Measured
    (``studies/bench_runtime.py --compare``, control thread on the normal scheduler, 2 cores):
    niced by 10 the writer child still took the runtime from 176 to 398 missed deadlines per
    10^4 with ``--log``; on SCHED_IDLE 138 without and 115 with, no message dropped. A writer
    starved for longer than its ring and pipe hold drops and counts what does not fit
    (warned at :meth:`RecorderProcess.close`); the control loop never waits for it."""
    if hasattr(os, "SCHED_IDLE") and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return "SCHED_IDLE"
        except OSError:
            pass  # refused (a container's seccomp): niced as elsewhere
    try:
        os.nice(niceness)
    except (AttributeError, OSError):
        return "normal"
    return f"nice {niceness}"


#: Longest wait for the child to import and build its recorder (bind its port) [s].
START_TIMEOUT_S = 120.0
#: Longest wait at :meth:`RecorderProcess.close` for the child to write what is queued [s].
CLOSE_TIMEOUT_S = 600.0
#: Stereo slots of the shared ring (pairs handed over and not yet taken by the child).
RING_SLOTS = 8
#: Period of the child's reads of the pipe and checks of its recorder's failure [s] (at
#: 500 Hz, 5 cycles; the pipe holds about 3000 at :data:`PIPE_BYTES`).
POLL_S = 0.01
#: Size asked for the pipe [bytes] (Linux ``F_SETPIPE_SZ``; the default is 64 KiB).
PIPE_BYTES = 1 << 20
#: Bytes a message on the pipe may take: a pipe write up to PIPE_BUF is atomic, and the
#: connection adds a 4-byte length.
MAX_MESSAGE = int(getattr(select, "PIPE_BUF", 4096)) - 4

_CYCLE, _FRAME, _CONTROL = "C", "F", "P"  # the first item of each message
# the status segment: the failure message, then the child's counters (int64)
_COUNTERS = 4  # dropped by the child, taken, written, alive (1)


def _status_nbytes() -> int:
    return _align(8 + MESSAGE_BYTES) + _align(8 * _COUNTERS)


class _Goal(NamedTuple):
    """The goal a cycle or a frame took, as the messages need it (a target's; the parent
    evaluated ``at()`` already)."""

    s_goal: FloatArray
    s_goal_rate: FloatArray
    seen: bool
    last_seen: float
    feedforward: bool

    def at(self, time_s: float) -> tuple[FloatArray, FloatArray]:
        """The goal and its rate (evaluated in the parent at the cycle's goal time)."""
        return self.s_goal, self.s_goal_rate


# -- the messages on the pipe ---------------------------------------------------------------
def _f8(x: Any) -> bytes:
    """float64 bytes of an array (no copy to a new array when it is one already)."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64:
        return x.tobytes()
    return np.asarray(x, np.float64).tobytes()


def _b1(x: Any) -> bytes:
    if isinstance(x, np.ndarray) and x.dtype == np.bool_:
        return x.tobytes()
    return np.asarray(x, np.bool_).tobytes()


def _arr(b: bytes) -> FloatArray:
    return np.frombuffer(b, np.float64).copy()


def pack_cycle(r: CycleRecord) -> bytes:
    """One cycle record as bytes (:func:`unpack_cycle` reverses it, floats bit for bit): a
    pickled tuple of its scalars and its arrays' bytes (about 3.5 us; packing the arrays
    into one float64 buffer took 6). A target's goal is evaluated here at the cycle's goal
    time, as the bag writes it."""
    goal = None
    taken = r.goal_taken()
    if r.goal is not None and taken is not None:
        g, (s_goal, rate) = r.goal, taken
        goal = (bool(g.seen), float(g.last_seen), bool(g.feedforward), _f8(s_goal), _f8(rate))
    return pickle.dumps(
        (
            _CYCLE,
            float(r.now),
            float(r.q_time),
            int(r.seq),
            float(r.stamp),
            float(r.goal_time),
            _f8(r.q),
            _f8(r.qdot),
            _f8(r.s),
            _b1(r.valid),
            str(r.status),
            goal,
        ),
        protocol=pickle.HIGHEST_PROTOCOL,
    )


def unpack_cycle(data: bytes | tuple[Any, ...]) -> CycleRecord:
    """The cycle record :func:`pack_cycle` packed (its goal: a :class:`_Goal`)."""
    msg = pickle.loads(data) if isinstance(data, bytes) else data
    _, now, q_time, seq, stamp, goal_time, q, qdot, s, valid, status, g = msg
    goal: Any = None  # a stand-in with what the messages read of a GoalState
    if g is not None:
        goal = _Goal(_arr(g[3]), _arr(g[4]), g[0], g[1], g[2])
    return CycleRecord(
        now,
        _arr(q),
        q_time,
        _arr(qdot),
        _arr(s),
        np.frombuffer(valid, np.bool_).copy(),
        seq,
        stamp,
        status,
        goal,
        goal_time,
    )


def pack_frame(slot: int, frame: StampedStereoFrame, features: Features | None) -> bytes:
    """A pair's message: its ring slot, stamps, the images' shapes and what the messages use
    of its features (the features, their mask, a target's goal of this frame)."""
    feats = None
    if features is not None:
        goal = None if features.goal is None else _f8(features.goal.s_goal)
        feats = (
            float(features.stamp),
            int(features.seq),
            float(features.detected_at),
            float(features.received_at),
            _f8(features.s),
            _b1(features.valid),
            goal,
        )
    return pickle.dumps(
        (
            _FRAME,
            int(slot),
            int(frame.seq),
            float(frame.t_left),
            float(frame.t_right),
            tuple(np.shape(frame.left)),
            tuple(np.shape(frame.right)),
            feats,
        ),
        protocol=pickle.HIGHEST_PROTOCOL,
    )


def unpack_frame(
    data: bytes | tuple[Any, ...], ring: FrameRing
) -> tuple[StampedStereoFrame, Features | None]:
    """The pair :func:`pack_frame` announced, its images copied out of ``ring`` (the slot
    is free again)."""
    msg = pickle.loads(data) if isinstance(data, bytes) else data
    _, slot, seq, t_left, t_right, shape_l, shape_r, feats = msg
    left, right = ring.take(slot, shape_l, shape_r)
    frame = StampedStereoFrame(left, right, t_left, t_right, seq)
    if feats is None:
        return frame, None
    stamp, fseq, detected, received, s, valid, g = feats
    goal: Any = None
    if g is not None:
        sg = _arr(g)
        goal = _Goal(sg, np.zeros_like(sg), True, stamp, False)
    features = Features(
        _arr(s), np.frombuffer(valid, np.bool_).copy(), stamp, fseq, detected, received, goal
    )
    return frame, features


# -- the child --------------------------------------------------------------------------
def _error_text(e: BaseException) -> str:
    return json.dumps(
        {
            "type": type(e).__name__,
            "errno": getattr(e, "errno", None),
            "strerror": getattr(e, "strerror", None),
            "text": str(e),
        }
    )


def _error_from(text: str) -> Exception:
    """The exception :func:`_error_text` described, rebuilt (an OSError with its errno, a
    project exception by its class, else a LogFormatError naming the class)."""
    d = json.loads(text)
    name, msg = d["type"], d["text"]
    cls = getattr(exceptions, name, None)
    if isinstance(cls, type) and issubclass(cls, ConstrainedServoError):
        return cls(msg)
    if d.get("errno") is not None:
        return OSError(int(d["errno"]), d.get("strerror") or msg)
    return LogFormatError(f"{name}: {msg}")


def _child_main(
    conn: Connection,
    status_name: str,
    factory: Callable[[], Any],
    child_init: Callable[[], Any] | None,
    niceness: int,
) -> None:
    """The child: build the recorder (``factory()``), then hand it the pairs and cycles
    until the end. The recorder has the methods ``frame``, ``cycle``, an attribute
    ``dropped``, optionally ``failure`` and ``taken``, and ``_child_info()`` (what the parent
    learns at the start), ``_child_close()`` (close, write what is queued) and
    ``_child_report()`` (what the parent learns at the end: JSON-ready)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C ends the run; the parent ends this
    writer_scheduling(niceness)  # the control and detection processes come first
    status = SharedMemory(name=status_name)
    buf = status.buf
    assert buf is not None  # an open segment
    message = Message(buf, 0)
    counters = np.ndarray((_COUNTERS,), np.int64, buf, _align(8 + MESSAGE_BYTES))
    ring: FrameRing | None = None
    ring_shm: SharedMemory | None = None
    rec: Any = None
    try:
        try:
            if child_init is not None:
                child_init()
            rec = factory()
        except BaseException as e:  # noqa: BLE001 -- raised again in the parent
            conn.send(("error", _error_text(e)))
            return
        conn.send(("ok", rec._child_info()))
        counters[3] = 1
        reported = False
        ending = False
        while not ending:
            # a timed sleep, then what came meanwhile: waiting on the pipe instead, each
            # write of the parent would wake this process, which could preempt the
            # control thread on its core (measured: 40-230 us per cycle on two cores)
            time.sleep(POLL_S)
            while True:
                try:
                    if not conn.poll(0):
                        break
                    data = conn.recv_bytes()
                except (EOFError, OSError):  # the parent is gone: close what is written
                    ending = True
                    break
                msg = pickle.loads(data)  # from the parent, which started this process
                op = msg[0]
                if op == _CYCLE:
                    rec.cycle(unpack_cycle(msg))
                elif op == _FRAME and ring is not None:
                    rec.frame(*unpack_frame(msg, ring))
                elif op == _CONTROL:
                    _, what, payload = msg
                    if what == "close":
                        ending = True
                        break
                    if what == "ring":
                        ring_shm = SharedMemory(name=payload["name"])
                        assert ring_shm.buf is not None
                        ring = FrameRing(ring_shm.buf, 0, payload["n"], payload["capacity"])
                    elif what == "goal":
                        rec.s_goal = np.asarray(payload, float)
            counters[0] = int(rec.dropped)
            counters[1] = int(getattr(rec, "taken", 0))
            counters[2] = int(getattr(rec, "written", 0))
            failure = getattr(rec, "failure", None)
            if failure is not None and not reported:
                message.write(_error_text(failure))
                reported = True
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rec._child_close()
        report = {**rec._child_report(), "warnings": [str(w.message) for w in caught]}
        rec = None
        try:
            conn.send(("closed", report))
        except (OSError, ValueError):
            pass
    finally:
        if rec is not None:  # the parent went away: write what is queued, close the bag
            try:
                rec._child_close()
            except Exception:  # noqa: BLE001 -- nobody left to tell
                pass
        counters[3] = 0
        del counters, message
        if ring is not None:
            ring = None
        if ring_shm is not None:
            ring_shm.close()
        status.close()


# -- the parent -------------------------------------------------------------------------
class RecorderProcess:
    """A :class:`~constrained_servo.runtime.runner.RunRecorder` whose recorder runs in a
    child process (see the module's docstring); the base of the proxies
    :class:`~constrained_servo.runtime.log.BagRecorderProcess` and
    :class:`~constrained_servo.runtime.live.LiveViewProcess`, whose ``__init__`` calls
    :meth:`_start` with the arguments below.

    Args:
        kind: What it records ('bag', 'live'), for the messages.
        factory: Builds the recorder in the child (picklable, e.g. a
            ``functools.partial`` of its class with ``in_process=True``).
        slots: Stereo slots of the shared ring.
        rig: The cameras (``left``, ``right`` with ``width``, ``height`` [px]): the ring is
            made at the start for their RGB images (None: at the first pair, its size).

    Raises:
        ConstrainedServoError: The recorder's error in the child (its class), e.g. a port
            in use for the live view.
        DeviceError: The child did not start.
    """

    #: Run in the child before the recorder is built (picklable; None: nothing). A test's
    #: hook, e.g. to make the child's disk fill up.
    child_init: Callable[[], Any] | None = None
    #: Niceness added to the child.
    niceness = WRITER_NICENESS

    def _start(
        self, kind: str, factory: Callable[[], Any], slots: int, rig: Any = None
    ) -> dict[str, Any]:
        self._kind = kind
        self._slots = max(int(slots), 1)
        self._lock = threading.Lock()  # the frames' ring (one producer at a time)
        self._ring: FrameRing | None = None
        self._ring_shm: SharedMemory | None = None
        self._dead = False
        self._failure: Exception | None = None
        self._report: dict[str, Any] | None = None
        self._status = SharedMemory(create=True, size=_status_nbytes())
        buf = self._status.buf
        assert buf is not None  # an open segment
        self._message = Message(buf, 0)
        self._counters = np.ndarray((_COUNTERS,), np.int64, buf, _align(8 + MESSAGE_BYTES))
        ctx = _context()
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_child_main,
            name=f"servo-{kind}-writer",
            args=(
                child,
                self._status.name,
                factory,
                type(self).child_init,
                self.niceness,
            ),
            daemon=True,
        )
        self._rings: list[SharedMemory | None] = [None]  # the ring's segment, once made
        self._finalizer = weakref.finalize(
            self, _end, self._proc, self._status, self._conn, self._rings
        )
        try:
            self._proc.start()
            child.close()
            if not self._conn.poll(START_TIMEOUT_S):
                raise DeviceError(
                    f"the {kind} writer process did not start within {START_TIMEOUT_S:g} s"
                )
            answer, payload = self._conn.recv()
        except (EOFError, OSError) as e:
            self._finalizer()
            raise DeviceError(
                f"the {kind} writer process ended at its start (exit code {self._proc.exitcode})"
            ) from e
        except BaseException:
            self._finalizer()
            raise
        if answer == "error":
            self._finalizer()
            raise _error_from(payload)
        os.set_blocking(self._conn.fileno(), False)  # a full pipe drops, never waits
        try:  # room for a second of a 500 Hz run's cycles while the child sleeps
            import fcntl

            fcntl.fcntl(self._conn.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
        except (ImportError, OSError):
            pass  # not Linux, or more than /proc/sys/fs/pipe-max-size: the default size
        self._dropped_here = 0
        if rig is not None:  # the ring made before the run, for RGB images of the rig's sizes
            cams = (rig.left, rig.right)
            self._make_ring(max(int(c.width) * int(c.height) * 3 for c in cams))
        return dict(payload)

    # -- sending ----------------------------------------------------------------------------
    def _write_pipe(self, data: bytes) -> bool:
        """Write one message (at most PIPE_BUF bytes: all or nothing); False: the pipe is
        full (the child is behind). A child that is gone is the recorder's failure."""
        if self._dead:
            return False
        try:
            self._conn.send_bytes(data)
        except BlockingIOError:
            return False
        except (OSError, ValueError) as e:  # EPIPE: no reader any more
            self._dead = True
            self._proc.join(timeout=0.5)
            self._failure = DeviceError(
                f"the {self._kind} writer process ended (exit code {self._proc.exitcode})"
            )
            self._failure.__cause__ = e
            return False
        return True

    def _control(self, what: str, payload: Any, timeout: float = 10.0) -> None:
        """A control message, retried while the pipe is full (for at most ``timeout`` [s])."""
        data = pickle.dumps((_CONTROL, what, payload), protocol=pickle.HIGHEST_PROTOCOL)
        if len(data) > MAX_MESSAGE:
            raise LogFormatError(f"a {what} message of {len(data)} bytes exceeds {MAX_MESSAGE}")
        until = time.monotonic() + timeout
        while not self._write_pipe(data):
            if self._dead or time.monotonic() > until:
                return
            time.sleep(0.001)

    def _drop(self) -> None:
        if not self._dead:  # after the child's end nothing is written: not a drop
            self._dropped_here += 1

    # -- the recorder protocol ----------------------------------------------------------------
    def frame(self, frame: StampedStereoFrame, features: Features | None) -> None:
        """A new pair: its images copied into the ring, a message sent (never waits)."""
        left, right = np.asarray(frame.left), np.asarray(frame.right)
        with self._lock:
            if self._ring is None:
                self._make_ring(max(left.nbytes, right.nbytes))
            ring = self._ring
            assert ring is not None
            k = ring.put(left, right)
            if k is None:
                self._drop()
                return
            data = pack_frame(k, frame, features)
            if len(data) > MAX_MESSAGE or not self._write_pipe(data):
                ring.release(k)
                self._drop()

    def _make_ring(self, capacity: int) -> None:
        self._ring_shm = SharedMemory(create=True, size=FrameRing.nbytes(self._slots, capacity))
        self._rings[0] = self._ring_shm  # freed at the end too
        assert self._ring_shm.buf is not None
        self._ring = FrameRing(self._ring_shm.buf, 0, self._slots, capacity)
        self._ring.touch()  # its pages mapped now, not at a pair's copy in the run
        self._control("ring", {"name": self._ring_shm.name, "n": self._slots, "capacity": capacity})

    def cycle(self, record: CycleRecord) -> None:
        """A control cycle: packed and written on the pipe (never waits)."""
        data = pack_cycle(record)
        if len(data) > MAX_MESSAGE or not self._write_pipe(data):
            self._drop()

    @property
    def failure(self) -> Exception | None:
        """The error that ended the child's writing, or the child's end (None while it
        works): what the runner checks each cycle."""
        if self._failure is None and self._message._len[0] > 0:
            text = self._message.read()
            if text is not None:
                self._failure = _error_from(text)
        return self._failure

    def realtime(self, priority: int | None) -> str:
        """Nothing to do: the recorder runs in a process of its own, which does not hold
        the control thread's interpreter lock (on SCHED_IDLE where Linux has it, else niced:
        :func:`writer_scheduling`)."""
        idle = hasattr(os, "SCHED_IDLE") and hasattr(os, "sched_setscheduler")
        return "a process of its own (" + (
            "SCHED_IDLE where allowed)" if idle else f"nice {self.niceness})"
        )

    @property
    def alive(self) -> bool:
        """Whether the child process is running."""
        return self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._proc.pid

    def _finish(self) -> dict[str, Any]:
        """Send the end, wait for the child to close its recorder, take its report."""
        if self._report is not None:
            return self._report
        report: dict[str, Any] = {}
        if not self._dead and self._proc.is_alive():
            self._control("close", None)
            os.set_blocking(self._conn.fileno(), True)
            until = time.monotonic() + CLOSE_TIMEOUT_S
            try:  # the child writes what is queued: wait while it lives
                while time.monotonic() < until:
                    if self._conn.poll(0.2):
                        answer, payload = self._conn.recv()
                        if answer == "closed":
                            report = payload
                            break
                    elif not self._proc.is_alive():
                        break
            except (EOFError, OSError):
                pass
        self._proc.join(timeout=10.0)
        if not report and self._failure is None:
            self._failure = DeviceError(
                f"the {self._kind} writer process ended before it closed its recorder "
                f"(exit code {self._proc.exitcode})"
            )
        self._report = report
        if self._ring is not None:
            del self._ring
            self._ring = None
        del self._counters
        self._message._len = np.zeros(1, np.int64)  # no view of the segment is left
        self._message._data = np.zeros(1, np.uint8)
        self._finalizer()
        for text in report.get("warnings", []):
            if "were not logged" not in text:  # the drops: counted here with the parent's
                warnings.warn(text, RuntimeWarning, stacklevel=3)
        return report

    def _child_counter(self, k: int) -> int:
        counters = getattr(self, "_counters", None)
        return 0 if counters is None else int(counters[k])


def _end(proc: Any, status: SharedMemory, conn: Connection, rings: list[Any]) -> None:
    end_child(proc, status, conn)
    for shm in rings:
        if shm is not None:
            try:
                shm.close()
            except BufferError:
                pass
            try:
                shm.unlink()
            except FileNotFoundError:
                pass
