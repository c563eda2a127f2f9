"""A live view of a run: the log's topics streamed to Foxglove over its WebSocket protocol.

:class:`LiveView` is a :class:`~constrained_servo.runtime.runner.RunRecorder` serving the
run on ``ws://127.0.0.1:PORT`` with ``foxglove-sdk`` (its WebSocket server, the Foxglove
WebSocket protocol). The channels are the bag's topics with the bag's types
(:data:`~constrained_servo.runtime.bag_messages.TOPICS`): ROS 2 messages, CDR-encoded by the
same typestore and built by the same code as the bag's
(:class:`~constrained_servo.runtime.log.RunTopics`), advertised with their ``ros2msg``
definitions, which Foxglove decodes natively. So the live view and the bag show the same
things in the same panels (images with the detections and goals drawn, joint states, tf,
status), and no second set of message builders has to agree with the first.

The control loop and the detection thread only queue (never block: a full queue drops the
item and counts it); one publisher thread, niced like the bag writer, serialises and sends,
and only what a client subscribed to. Cycles are sent at most ``cycle_rate_hz`` (a viewer
needs no 250 Hz), and at once when the status changes. The topics a ROS user gets
"latched" (``/tf_static``, ``/robot_description``, ``/servo/goal``) are sent again every
second, so that a client connecting late sees them.
"""

from __future__ import annotations

import functools
import math
import os
import queue
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from .._types import FloatArray
from ..exceptions import BackendNotInstalledError, LoopAbortedError, ViewerError
from .bag_messages import LATCHED, TOPICS
from .interfaces import StampedStereoFrame
from .log import RunTopics
from .log_process import RING_SLOTS, WRITER_NICENESS, RecorderProcess
from .runner import CycleRecord, Features

if TYPE_CHECKING:
    from ..geometry.stereo import StereoRig
    from ..robot.setup import RobotSetup

__all__ = [
    "DEFAULT_LIVE_PORT",
    "LIVE_HOST",
    "LiveRun",
    "LiveView",
    "LiveViewProcess",
    "RecorderTee",
    "simulated_cycle",
]

#: Port of the live view unless given (Foxglove's default).
DEFAULT_LIVE_PORT = 8765
#: The live view listens on the loopback interface only.
LIVE_HOST = "127.0.0.1"
#: Frames and cycles queued at most for the publisher; beyond, new ones are dropped.
MAX_LIVE_QUEUED = 256
#: Cycles sent per second at most (and every change of status).
DEFAULT_CYCLE_RATE_HZ = 30.0
#: Period of the latched topics' repetition [s].
LATCHED_EVERY_S = 1.0
#: Topics the live view serves: the log's, except the run's configuration.
LIVE_TOPICS = tuple(t for t in TOPICS if t != "/servo/config")


class LiveView(RunTopics):
    """Stream a run to Foxglove on ``ws://127.0.0.1:PORT`` (see the module's docstring).

    Args:
        joint_names: Names of the joints.
        s_goal: The goal features [px].
        setup: The robot (tf, CameraInfo, annotations, robot description); None: none.
        rig: The rig the controller believes (default the setup's).
        port: TCP port (0: any free port; :attr:`port` says which).
        cycle_rate_hz: Cycles sent per second at most [Hz].
        max_queued: Frames and cycles queued at most (more are dropped and counted).
        image_encoding: 'mono8' or 'rgb8'.
        in_process: Serve from threads of this process (what the child process runs);
            False (default): ``LiveView(...)`` is a
            :class:`~constrained_servo.runtime.log_process.LiveViewProcess`, this view in a
            child process, so that serialising never holds the control loop's interpreter
            lock.

    Raises:
        BackendNotInstalledError: ``foxglove-sdk`` is not installed.
        ViewerError: The port cannot be bound (in use, or not allowed): one line.
    """

    def __new__(cls, *args: Any, in_process: bool = False, **kwargs: Any) -> LiveView:
        """Without ``in_process``: a
        :class:`~constrained_servo.runtime.log_process.LiveViewProcess` (this view served
        from a child process)."""
        if cls is LiveView and not in_process:
            return super().__new__(LiveViewProcess)
        return super().__new__(cls)

    def __init__(
        self,
        joint_names: list[str],
        s_goal: Any,
        *,
        setup: RobotSetup | None = None,
        rig: StereoRig | None = None,
        port: int = DEFAULT_LIVE_PORT,
        cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ,
        max_queued: int = MAX_LIVE_QUEUED,
        image_encoding: str = "mono8",
        in_process: bool = False,
    ) -> None:
        try:
            import foxglove
        except ImportError as e:  # pragma: no cover -- a dependency of the package
            raise BackendNotInstalledError(
                "--live needs foxglove-sdk: pip install foxglove-sdk"
            ) from e
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ViewerError(f"--live-port must be a TCP port 0-65535, got {port!r}")
        if not (math.isfinite(cycle_rate_hz) and cycle_rate_hz > 0):
            raise ViewerError(f"cycle_rate_hz [Hz] must be finite and > 0, got {cycle_rate_hz}")
        super().__init__(joint_names, s_goal, image_encoding, setup=setup, rig=rig)
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name="constrained-servo", host=LIVE_HOST, port=port, context=self._context
            )
        except RuntimeError as e:  # FoxgloveError: e.g. the address is in use
            raise ViewerError(
                f"--live-port {port}: cannot serve the live view on {LIVE_HOST}:{port} ({e})"
            ) from e
        self.port: int = int(self._server.port)
        """The port served."""
        store = self._msgs.store
        self._channels = {
            topic: foxglove.Channel(
                topic,
                message_encoding="cdr",
                schema=foxglove.Schema(
                    name=TOPICS[topic],
                    encoding="ros2msg",
                    data=store.generate_msgdef(TOPICS[topic], ros_version=2)[0].encode(),
                ),
                context=self._context,
            )
            for topic in LIVE_TOPICS
        }
        self._period = 1.0 / float(cycle_rate_hz)
        self._last_cycle = -math.inf
        self._last_status: str | None = None
        self._queue: queue.Queue[tuple[str, Any] | None] = queue.Queue(int(max_queued))
        self.dropped = 0
        """Frames and cycles not sent: the publisher had fallen ``max_queued`` behind."""
        self.taken = 0
        """Frames and cycles the publisher took off the queue (sent to the subscribers)."""
        self.sent: dict[str, int] = {t: 0 for t in LIVE_TOPICS}
        """Messages sent per topic (to at least one subscribed client)."""
        self.error: Exception | None = None
        """What stopped the publisher, if anything did (the run goes on without a view)."""
        t = self.wall(time.monotonic())
        self._latched = [
            (topic, bytes(store.serialize_cdr(msg, TOPICS[topic])))
            for topic, _, msg in self.latched_messages(t)
            if topic in LATCHED
        ]
        self._latched_at = -math.inf
        self._thread = threading.Thread(target=self._publish, name="live-view", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The WebSocket URL (Foxglove: Open connection, Foxglove WebSocket)."""
        return f"ws://{LIVE_HOST}:{self.port}"

    def app_url(self) -> str:
        """A Foxglove app link that opens the live view."""
        return str(self._server.app_url() or self.url)

    # -- the recorder protocol (any thread; never blocks) ---------------------------------
    def frame(self, frame: StampedStereoFrame, features: Features | None) -> None:
        """A new pair (queued)."""
        self._put(("frame", (frame, features)))

    def cycle(self, record: CycleRecord) -> None:
        """A control cycle (queued at most ``cycle_rate_hz``, and on a change of status)."""
        if record.now - self._last_cycle < self._period and record.status == self._last_status:
            return
        self._last_cycle, self._last_status = record.now, record.status
        self._put(("cycle", record))

    def _put(self, item: tuple[str, Any]) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    # -- the publisher thread -------------------------------------------------------------
    def _send(self, topic: str, ns: int, msg: Any) -> None:
        ch = self._channels.get(topic)
        if ch is None or not ch.has_sinks():
            return  # nobody watches it: not even serialised
        ch.log(bytes(self._msgs.store.serialize_cdr(msg, TOPICS[topic])), log_time=max(ns, 0))
        self.sent[topic] += 1

    def _send_latched(self) -> None:
        now = time.monotonic()
        if now - self._latched_at < LATCHED_EVERY_S:
            return
        self._latched_at = now
        ns = time.time_ns()
        for topic, data in self._latched:
            ch = self._channels[topic]
            if ch.has_sinks():
                ch.log(data, log_time=ns)
                self.sent[topic] += 1

    def _publish(self) -> None:
        try:  # nice this thread only: the control and detection threads come first
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WRITER_NICENESS)
        except (AttributeError, OSError):
            pass
        while True:
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                item = ("idle", None)
            if item is None:
                return
            if self.error is not None:
                continue  # keep draining: close() must not wait on a full queue
            kind, payload = item
            try:
                self._send_latched()
                if kind != "idle":
                    self.taken += 1
                if kind == "frame":
                    for topic, ns, msg in self.frame_messages(*payload):
                        self._send(topic, ns, msg)
                elif kind == "cycle":
                    for topic, ns, msg in self.cycle_messages(payload):
                        self._send(topic, ns, msg)
            except Exception as e:  # noqa: BLE001 -- the view fails, never the run
                self.error = e

    # -- in a writer process (constrained_servo.runtime.log_process) ----------------------
    def _child_info(self) -> dict[str, Any]:
        """What the parent learns at the start: the port served and the app's link."""
        return {"port": self.port, "app_url": self.app_url()}

    def _child_close(self) -> None:
        """Send what is queued and stop the server."""
        self.close()

    def _child_report(self) -> dict[str, Any]:
        """What the parent learns at the end (JSON-ready)."""
        return {
            "dropped": int(self.dropped),
            "taken": int(self.taken),
            "sent": dict(self.sent),
            "error": None if self.error is None else f"{type(self.error).__name__}: {self.error}",
        }

    def close(self) -> None:
        """Send what is queued, then stop the server."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout=10.0)
        self._server.stop()


class LiveViewProcess(RecorderProcess, LiveView):
    """What ``LiveView(...)`` builds (without ``in_process=True``): the live view served by
    a :class:`~constrained_servo.runtime.live.LiveView` in a child process, with the same
    arguments and attributes (:attr:`port`, :attr:`url`, :meth:`app_url`,
    :attr:`dropped`; :attr:`taken`, :attr:`sent` and :attr:`error` after :meth:`close`).
    Cycles are thinned to ``cycle_rate_hz`` here, before the pipe.

    Raises:
        ViewerError: The port cannot be bound (the child's one line), or a bad argument.
    """

    def __init__(
        self,
        joint_names: list[str],
        s_goal: Any,
        *,
        setup: RobotSetup | None = None,
        rig: StereoRig | None = None,
        port: int = DEFAULT_LIVE_PORT,
        cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ,
        max_queued: int = MAX_LIVE_QUEUED,
        image_encoding: str = "mono8",
        in_process: bool = False,
    ) -> None:
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ViewerError(f"--live-port must be a TCP port 0-65535, got {port!r}")
        if not (math.isfinite(cycle_rate_hz) and cycle_rate_hz > 0):
            raise ViewerError(f"cycle_rate_hz [Hz] must be finite and > 0, got {cycle_rate_hz}")
        self._goal = np.asarray(s_goal, float).reshape(-1)
        self._period = 1.0 / float(cycle_rate_hz)
        self._last_cycle = -math.inf
        self._last_status: str | None = None
        self.taken = 0
        """Frames and cycles the child's publisher took (after :meth:`close`)."""
        self.sent: dict[str, int] = {}
        """Messages sent per topic (after :meth:`close`)."""
        self.error: Exception | None = None
        """What stopped the publisher, if anything did (after :meth:`close`)."""
        self._child_dropped = 0
        factory = functools.partial(
            LiveView,
            list(joint_names),
            self._goal,
            setup=setup,
            rig=rig,
            port=port,
            cycle_rate_hz=cycle_rate_hz,
            max_queued=max_queued,
            image_encoding=image_encoding,
            in_process=True,
        )
        info = self._start(
            "live",
            factory,
            min(int(max_queued), RING_SLOTS),
            rig if rig is not None or setup is None else setup.rig,
        )
        self.port = int(info["port"])
        self._app_url = str(info["app_url"])
        self.sent = {t: 0 for t in LIVE_TOPICS}

    @property  # type: ignore[override]
    def s_goal(self) -> FloatArray:
        """The goal features [px] drawn when a frame has no goal of its own."""
        return self._goal

    @s_goal.setter
    def s_goal(self, value: Any) -> None:
        self._goal = np.asarray(value, float).reshape(-1)
        self._control("goal", [float(x) for x in self._goal])

    def app_url(self) -> str:
        """A Foxglove app link that opens the live view."""
        return self._app_url

    @property
    def dropped(self) -> int:  # type: ignore[override]
        """Frames and cycles not sent: the pipe or the ring was full here, or the child's
        publisher had fallen ``max_queued`` behind."""
        return self._dropped_here + max(self._child_dropped, self._child_counter(0))

    def cycle(self, record: CycleRecord) -> None:
        """A control cycle (sent at most ``cycle_rate_hz``, and on a change of status)."""
        if record.now - self._last_cycle < self._period and record.status == self._last_status:
            return
        self._last_cycle, self._last_status = record.now, record.status
        RecorderProcess.cycle(self, record)

    def close(self) -> None:
        """Send what is queued, then stop the server (in the child), and end the child."""
        report = self._finish()
        if report:
            self.taken = int(report["taken"])
            self.sent.update(report["sent"])
            self._child_dropped = int(report["dropped"])
            if report["error"] is not None:
                self.error = LoopAbortedError(report["error"])
        elif self._failure is not None:
            self.error = self._failure


class RecorderTee:
    """Several :class:`~constrained_servo.runtime.runner.RunRecorder` as one (e.g. the bag
    and the live view)."""

    def __init__(self, *recorders: Any) -> None:
        self.recorders = [r for r in recorders if r is not None]

    def frame(self, frame: StampedStereoFrame, features: Features | None) -> None:
        for r in self.recorders:
            r.frame(frame, features)

    def cycle(self, record: CycleRecord) -> None:
        for r in self.recorders:
            r.cycle(record)

    def realtime(self, priority: int | None) -> str:
        """Each recorder's thread on SCHED_FIFO ``priority`` (None: the normal scheduler),
        where it has a ``realtime`` method; what they run on."""
        out = [str(r.realtime(priority)) for r in self.recorders if hasattr(r, "realtime")]
        return "; ".join(dict.fromkeys(out)) or "normal"

    @property
    def failure(self) -> BaseException | None:
        """The first failure a recorder reports on its ``failure`` (a bag whose writing
        failed), which stops the run; None while they work (the live view reports its own
        errors on ``error`` and never stops a run)."""
        for r in self.recorders:
            f = getattr(r, "failure", None)
            if isinstance(f, BaseException):
                return f
        return None


def simulated_cycle(
    now: float, q: Any, qdot: Any, status: str, s: Any = None, valid: Any = None
) -> CycleRecord:
    """A :class:`~constrained_servo.runtime.runner.CycleRecord` of a simulated run's cycle
    (``run --live``): time ``now`` [s] on the monotonic clock, the reading of now."""
    q = np.asarray(q, dtype=float)
    s = np.full(0, np.nan) if s is None else np.asarray(s, dtype=float)
    valid = np.zeros(s.size // 4, bool) if valid is None else np.asarray(valid, bool)
    return CycleRecord(now, q, now, np.asarray(qdot, dtype=float), s, valid, -1, now, status)


class LiveRun:
    """``run --live``: a simulated run's cycles (and its frames, in a rendered world)
    streamed to a :class:`LiveView`, on the monotonic clock from the run's start.

    Args:
        view: The live view.
        dt: Control period [s].
        realtime: Sleep so that the run goes at the control rate (off when another viewer,
            meshcat, paces it already).
    """

    def __init__(self, view: LiveView, dt: float, realtime: bool = True) -> None:
        self.view = view
        self.dt = float(dt)
        self.realtime = bool(realtime)
        self.t0 = time.monotonic()
        self._k = 0

    def on_step(self, k: int, q: Any, output: Any) -> None:
        """After cycle ``k``: its encoders [rad], command and status."""
        self._k = k
        now = self.t0 + k * self.dt
        self.view.cycle(simulated_cycle(now, q, output.qdot, str(output.status)))
        if self.realtime:
            delay = now + self.dt - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def on_frame(self, index: int, frame: Any, s: Any, valid: Any) -> None:
        """A frame taken (a rendered one has ``left``/``right`` images)."""
        left, right = getattr(frame, "left", None), getattr(frame, "right", None)
        if left is None or right is None:
            return  # a frame of features: nothing to show
        t = self.t0 + self._k * self.dt
        seq = index + 1
        feats = Features(np.asarray(s, float), np.asarray(valid, bool), t, seq, t, t)
        self.view.frame(StampedStereoFrame(left, right, t, t, seq), feats)
