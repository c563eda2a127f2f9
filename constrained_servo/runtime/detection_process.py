"""The tag tracker in a process of its own: a measure function off the control loop's GIL.

:class:`ProcessMeasure` is a drop-in ``measure`` of
:class:`~constrained_servo.runtime.ServoRunner` (frame -> features (4m,) [px], mask (m,)). The
runner's detection thread still does everything else as before (new pairs, skew, frame
checks, frozen-camera test, stamps, publishing): only the tracker's work moves. Per pair the
thread copies both images into a shared segment, sends one small message, and waits on the
pipe, which releases the interpreter lock; the worker process detects and answers with the
features. The control loop's interpreter then never runs the tracker's Python code (tag
decoding, corner refinement, stereo assembly), which on two cores delayed its wake-ups.

The worker builds its measure from a picklable ``factory`` (e.g.
``functools.partial(Measurement, setup, detector)``), runs it once on blank images (the
detector's first call initialises it) and resets it, then sees the pairs in the order the
runner sends them, one at a time, so its tracker's state evolves exactly as an in-process
one would: a log's replay, which reruns an in-process tracker on the pairs used, recomputes
the same features and commands.

A failure of the tracker in the worker is raised in the parent as the project's exception
(the runner drops that pair, counted); a worker that dies or stops answering is a
:class:`~constrained_servo.exceptions.DeviceError` for every later pair, which the runner's
``fault_after`` turns into status 'stopped-camera-fault'.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
import weakref
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .. import exceptions
from ..exceptions import ConstrainedServoError, DeviceError, ShapeError
from .shm import end_child

FloatArray = NDArray[np.float64]
Sizes = tuple[tuple[int, int], tuple[int, int]]

#: Longest wait for the worker to import and build its measure [s].
START_TIMEOUT_S = 120.0
#: Longest wait for the features of one pair [s] (then the pair counts as failed).
MEASURE_TIMEOUT_S = 5.0


class _Frame(NamedTuple):
    left: NDArray[np.uint8]
    right: NDArray[np.uint8]


def _capacity(sizes: Sizes) -> tuple[int, int]:
    return tuple(w * h * 3 for w, h in sizes)  # type: ignore[return-value]


def _worker_main(conn: Connection, shm_name: str, sizes: Sizes, factory: Callable[[], Any]) -> None:
    """The worker: build the measure, then answer ``(id, shapes)`` requests until EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when this ends
    shm = SharedMemory(name=shm_name)
    cap_l, _ = _capacity(sizes)
    try:
        try:
            measure = factory()
            # the first detection of a fresh process initialises the detector (a burst of
            # work that would make the run's first pair late): on blank images, forgotten
            blank = [np.zeros((h, w, 3), np.uint8) for w, h in sizes]
            measure(_Frame(blank[0], blank[1]))
            if hasattr(measure, "reset"):
                measure.reset()
        except BaseException as e:  # noqa: BLE001 -- raised again in the parent
            conn.send((0, "error", (type(e).__name__, str(e))))
            return
        conn.send((0, "ok", None))
        want_tags = bool(getattr(measure, "target_ids", None))
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if request is None:
                break
            rid, op, shapes = request
            try:
                if op == "reset":
                    if hasattr(measure, "reset"):
                        measure.reset()
                    result: Any = None
                else:
                    (shape_l, shape_r) = shapes
                    left = np.ndarray(shape_l, np.uint8, shm.buf, 0)
                    right = np.ndarray(shape_r, np.uint8, shm.buf, cap_l)
                    s, valid = measure(_Frame(left, right))
                    del left, right  # no view of the segment outlives the request
                    # a target's tags go back too (only with a target: nothing more otherwise)
                    tags = getattr(measure, "last_tags", None) if want_tags else None
                    result = (np.asarray(s, dtype=float), np.asarray(valid, dtype=bool), tags)
            except BaseException as e:  # noqa: BLE001
                conn.send((rid, "error", (type(e).__name__, str(e))))
            else:
                conn.send((rid, "ok", result))
    finally:
        shm.close()


class ProcessMeasure:
    """A measure function (frame -> (s, valid)) running in a worker process.

    Args:
        factory: Builds the measure in the worker (picklable: a class and its arguments,
            e.g. ``functools.partial(Measurement, setup, detector)``).
        sizes: ((width, height) left, right) of the images [px] (the rig's).
        timeout_s: Longest wait for one pair's features [s].

    Raises:
        ConstrainedServoError: The factory's error in the worker, as the project's class.
        DeviceError: The worker did not start.
    """

    def __init__(
        self, factory: Callable[[], Any], sizes: Sizes, timeout_s: float = MEASURE_TIMEOUT_S
    ) -> None:
        self.sizes = sizes
        self.timeout_s = float(timeout_s)
        self.last_tags: Any = None
        """The worker's measure's ``last_tags`` of the last pair (the detections per camera,
        a target's included; see :class:`~constrained_servo.servo.Measurement`), or None."""
        self._cap = _capacity(sizes)
        self._shm = SharedMemory(create=True, size=sum(self._cap))
        self._left = np.ndarray((self._cap[0],), np.uint8, self._shm.buf, 0)
        self._right = np.ndarray((self._cap[1],), np.uint8, self._shm.buf, self._cap[0])
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker_main,
            name="servo-detection-worker",
            args=(child, self._shm.name, sizes, factory),
            daemon=True,
        )
        self._finalizer = weakref.finalize(self, end_child, self._proc, self._shm, self._conn, True)
        self._lock = threading.Lock()  # one request in flight
        self._rid = 0
        self._broken: str | None = None
        try:
            self._proc.start()
            child.close()
            self._request("start", None, START_TIMEOUT_S, send=False)
        except BaseException:
            self.close()
            raise

    def _request(self, op: str, shapes: Any, timeout: float, send: bool = True) -> Any:
        if self._broken is not None:
            raise DeviceError(self._broken)
        try:
            if send:
                self._rid += 1
                self._conn.send((self._rid, op, shapes))
            while True:
                if not self._conn.poll(timeout):
                    # an answer may still come: it is recognised by its id and skipped
                    raise DeviceError(f"the detection process did not answer within {timeout:g} s")
                rid, kind, payload = self._conn.recv()
                if rid == self._rid:
                    break
        except (EOFError, OSError) as e:
            self._proc.join(timeout=1.0)
            self._broken = f"the detection process ended (exit code {self._proc.exitcode})"
            raise DeviceError(self._broken) from e
        if kind == "error":
            name, message = payload
            cls = getattr(exceptions, name, None)
            if isinstance(cls, type) and issubclass(cls, ConstrainedServoError):
                raise cls(message)
            raise DeviceError(f"the tracker failed in the detection process: {name}: {message}")
        return payload

    def __call__(self, frame: Any) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Features (4m,) [px] (NaN where lost) and the (m,) mask of ``frame``'s pair.

        Raises:
            ShapeError: An image that is not uint8 or larger than the rig's.
            DeviceError: The worker ended or did not answer in time.
        """
        with self._lock:
            shapes = []
            for img, buf, cap in (
                (frame.left, self._left, self._cap[0]),
                (frame.right, self._right, self._cap[1]),
            ):
                img = np.ascontiguousarray(img)
                if img.dtype != np.uint8 or img.size > cap:
                    raise ShapeError(
                        f"image of dtype {img.dtype} and shape {img.shape} does "
                        f"not fit the rig's {self.sizes}"
                    )
                buf[: img.size] = img.reshape(-1)
                shapes.append(img.shape)
            s, valid, self.last_tags = self._request("measure", tuple(shapes), self.timeout_s)
        return s, valid

    def reset(self) -> None:
        """Forget the tracker's last frames (a new run)."""
        with self._lock:
            self._request("reset", None, self.timeout_s)

    @property
    def alive(self) -> bool:
        """Whether the worker process is running."""
        return self._proc.is_alive()

    def close(self) -> None:
        """End the worker and free the shared segment (idempotent; also at exit)."""
        self._broken = self._broken or "the detection process was closed"
        if hasattr(self, "_left"):
            del self._left, self._right
        self._finalizer()

    def __enter__(self) -> ProcessMeasure:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
