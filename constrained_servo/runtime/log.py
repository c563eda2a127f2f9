"""Runs recorded as ROS 2 bags (MCAP storage, written by ``rosbags``), read back and replayed.

Topics (every stamp on ``time.monotonic`` of the run, as ``builtin_interfaces/Time``; the
bag's log times are the same instants in nanoseconds):

=========================  ===============================  ===================================
topic                      type                             content
=========================  ===============================  ===================================
/camera/left/image_raw     sensor_msgs/msg/Image            each pair the detection took, stamped
/camera/right/image_raw    sensor_msgs/msg/Image            at capture; mono8 (what the tracker
                                                            sees) unless rgb8 was asked for
/servo/frame               std_msgs/msg/Float64MultiArray   per pair: seq, t_left, t_right [s],
                                                            used (1) or dropped (0)
/joint_states              sensor_msgs/msg/JointState       per cycle: measured q [rad], stamped
                                                            at the reading
/servo/command             sensor_msgs/msg/JointState       per cycle: commanded qdot [rad/s]
                                                            (velocity), stamped at the cycle
/servo/cycle               std_msgs/msg/Float64MultiArray   per cycle: now, q time, features'
                                                            capture time [s], their pair's seq
/servo/features            std_msgs/msg/Float64MultiArray   per cycle: held features (4m) [px],
                                                            before prediction, NaN where lost
/servo/mask                std_msgs/msg/UInt8MultiArray     per cycle: (m,) points seen
/servo/status              std_msgs/msg/String              per cycle: the controller's status
/servo/goal                std_msgs/msg/Float64MultiArray   once: goal features s* [px]
/servo/config              std_msgs/msg/String              once: JSON of the run's settings
=========================  ===============================  ===================================

:func:`replay` reruns the tracker on the logged images and the controller on the logged
encoders and clock, and compares the recomputed commands with the recorded ones.
"""

from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import LogFormatError, OutputPathError
from ..laws.output import ControlStatus
from .interfaces import JointReading, StampedStereoFrame
from .runner import CycleRecord, Features, ServoRunner

TOPICS: dict[str, str] = {
    "/camera/left/image_raw": "sensor_msgs/msg/Image",
    "/camera/right/image_raw": "sensor_msgs/msg/Image",
    "/servo/frame": "std_msgs/msg/Float64MultiArray",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/servo/command": "sensor_msgs/msg/JointState",
    "/servo/cycle": "std_msgs/msg/Float64MultiArray",
    "/servo/features": "std_msgs/msg/Float64MultiArray",
    "/servo/mask": "std_msgs/msg/UInt8MultiArray",
    "/servo/status": "std_msgs/msg/String",
    "/servo/goal": "std_msgs/msg/Float64MultiArray",
    "/servo/config": "std_msgs/msg/String",
}
"""Topic -> message type of a runtime log."""
IMAGE_ENCODINGS = ("mono8", "rgb8")
#: Messages queued at most for the writer (about a minute of a 250 Hz run with 30 Hz images):
#: beyond, new ones are dropped and counted rather than growing the memory without bound.
MAX_QUEUED = 20_000
#: Niceness added to the writer thread (serialisation is pure Python and the bag can wait).
WRITER_NICENESS = 10


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _ns(t: float) -> int:
    return round(t * 1e9) if math.isfinite(t) else 0


class _Messages:
    """Builders of the log's messages from one typestore."""

    def __init__(self, store: Any) -> None:
        self.store = store
        T = store.types
        self.Time, self.Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
        self.Image, self.JointState = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/JointState"]
        self.F64, self.U8 = T["std_msgs/msg/Float64MultiArray"], T["std_msgs/msg/UInt8MultiArray"]
        self.Layout, self.Dim = (
            T["std_msgs/msg/MultiArrayLayout"],
            T["std_msgs/msg/MultiArrayDimension"],
        )
        self.String = T["std_msgs/msg/String"]

    def header(self, t: float, frame_id: str = "") -> Any:
        ns = _ns(t)
        return self.Header(stamp=self.Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame_id)

    def f64(self, data: Any, label: str) -> Any:
        arr = np.ascontiguousarray(data, dtype=np.float64).reshape(-1)
        return self.F64(
            layout=self.Layout(
                dim=[self.Dim(label=label, size=arr.size, stride=arr.size)], data_offset=0
            ),
            data=arr,
        )

    def u8(self, data: Any, label: str) -> Any:
        arr = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
        return self.U8(
            layout=self.Layout(
                dim=[self.Dim(label=label, size=arr.size, stride=arr.size)], data_offset=0
            ),
            data=arr,
        )

    def image(self, img: NDArray[np.uint8], t: float, frame_id: str, encoding: str) -> Any:
        if encoding == "mono8":
            from ..vision import as_grey_image

            img = as_grey_image(img)
        elif img.ndim == 2:  # rgb8 asked for, grey given
            img = np.repeat(img[:, :, None], 3, axis=2)
        img = np.ascontiguousarray(img, dtype=np.uint8)
        h, w = img.shape[:2]
        return self.Image(
            header=self.header(t, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=img.strides[0],
            data=img.reshape(-1),
        )

    def joints(self, t: float, names: list[str], position: Any = (), velocity: Any = ()) -> Any:
        return self.JointState(
            header=self.header(t),
            name=list(names),
            position=np.asarray(position, np.float64),
            velocity=np.asarray(velocity, np.float64),
            effort=np.zeros(0, np.float64),
        )


class BagRecorder:
    """A :class:`~constrained_servo.runtime.runner.RunRecorder` writing a ROS 2 bag (MCAP).

    The runner's threads only queue; one writer thread serialises and writes, so a slow
    disk delays the log, not the control loop. :meth:`close` writes what is queued.

    Args:
        path: The bag folder to create (must not exist).
        joint_names: Names of the joints (JointState ``name``).
        s_goal: The goal features [px] (``/servo/goal``).
        config: The run's settings (``/servo/config``, JSON); :func:`replay` needs ``robot``,
            ``law``, ``gain``, ``dt``, ``camera_rate_hz``, ``latency_s``, ``max_feature_age``,
            ``max_skew_s``, ``predict`` and ``detector`` from it.
        image_encoding: 'mono8' (the grey image the tracker sees; a third of the size) or
            'rgb8'.

    Raises:
        OutputPathError: When ``path`` exists or cannot be created.
    """

    def __init__(
        self,
        path: str | Path,
        joint_names: list[str],
        s_goal: Any,
        config: dict[str, Any],
        image_encoding: str = "mono8",
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if image_encoding not in IMAGE_ENCODINGS:
            raise LogFormatError(
                f"unknown image encoding {image_encoding!r}; valid choices: "
                f"{', '.join(IMAGE_ENCODINGS)}"
            )
        self.path = Path(path)
        if self.path.exists():
            raise OutputPathError(f"--log: {self.path} exists; a bag is written to a new folder")
        if not self.path.parent.is_dir():
            raise OutputPathError(f"--log: the folder {self.path.parent} does not exist")
        self.joint_names = list(joint_names)
        self.encoding = image_encoding
        self._msgs = _Messages(_typestore())
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns = {
            t: self._writer.add_connection(t, ty, typestore=self._msgs.store)
            for t, ty in TOPICS.items()
        }
        self.counts: dict[str, int] = {t: 0 for t in TOPICS}
        """Messages written per topic."""
        self._queue: queue.Queue[tuple[str, Any] | None] = queue.Queue(MAX_QUEUED)
        self.dropped = 0
        """Frames and cycles not logged: the writer had fallen ``MAX_QUEUED`` behind."""
        t = time.monotonic()
        self._write("/servo/config", t, self._msgs.String(data=json.dumps(config, default=float)))
        self._write("/servo/goal", t, self._msgs.f64(s_goal, "goal features [px]"))
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._drain, name="bag-writer", daemon=True)
        self._thread.start()

    # -- the recorder protocol (any thread) ---------------------------------------------
    def frame(self, frame: StampedStereoFrame, features: Features | None) -> None:
        self._put(("frame", (frame, features is not None)))

    def cycle(self, record: CycleRecord) -> None:
        self._put(("cycle", record))

    def _put(self, item: tuple[str, Any]) -> None:
        try:
            self._queue.put_nowait(item)  # never block the caller's thread
        except queue.Full:
            self.dropped += 1

    # -- the writer thread ------------------------------------------------------------------
    def _write(self, topic: str, t: float, msg: Any) -> None:
        data = self._msgs.store.serialize_cdr(msg, TOPICS[topic])
        self._writer.write(self._conns[topic], _ns(t), data)
        self.counts[topic] += 1

    def _drain(self) -> None:
        M = self._msgs
        try:  # Linux: nice this thread only, so that the control and detection threads come first
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WRITER_NICENESS)
        except (AttributeError, OSError):
            pass  # not Linux, or not allowed: the writer competes on equal terms
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is not None:
                continue  # keep draining so that close() does not wait on a full queue
            kind, payload = item
            try:
                if kind == "frame":
                    frame, used = payload
                    self._write(
                        "/camera/left/image_raw",
                        frame.t_left,
                        M.image(frame.left, frame.t_left, "left", self.encoding),
                    )
                    self._write(
                        "/camera/right/image_raw",
                        frame.t_right,
                        M.image(frame.right, frame.t_right, "right", self.encoding),
                    )
                    self._write(
                        "/servo/frame",
                        frame.stamp,
                        M.f64(
                            [frame.seq, frame.t_left, frame.t_right, 1.0 if used else 0.0],
                            "seq, t_left [s], t_right [s], used",
                        ),
                    )
                else:
                    r: CycleRecord = payload
                    self._write(
                        "/joint_states",
                        r.q_time,
                        M.joints(r.q_time, self.joint_names, position=r.q),
                    )
                    self._write(
                        "/servo/command", r.now, M.joints(r.now, self.joint_names, velocity=r.qdot)
                    )
                    self._write(
                        "/servo/cycle",
                        r.now,
                        M.f64(
                            [r.now, r.q_time, r.stamp, r.seq],
                            "now [s], q time [s], features capture time [s], seq",
                        ),
                    )
                    self._write(
                        "/servo/features", r.now, M.f64(r.s, "(u_l, v_l, u_r, v_r) per point [px]")
                    )
                    self._write("/servo/mask", r.now, M.u8(r.valid, "point seen in both images"))
                    self._write("/servo/status", r.now, M.String(data=r.status))
            except Exception as e:  # noqa: BLE001 -- reported by close()
                self._error = e

    def close(self) -> None:
        """Write what is queued and close the bag.

        Raises:
            LogFormatError: If a message could not be written.
        """
        if self._thread.is_alive():
            self._queue.put(None)  # blocks until there is room: the end of the queue
            self._thread.join()
        self._writer.close()
        if self._error is not None:
            raise LogFormatError(f"--log {self.path}: writing failed: {self._error}")
        if self.dropped:
            warnings.warn(
                f"--log {self.path}: {self.dropped} frames or cycles were not logged "
                "(the writer fell behind); a replay of this log is not complete",
                RuntimeWarning,
                stacklevel=2,
            )


# -- reading ----------------------------------------------------------------------------
@dataclass
class RunLog:
    """A runtime log read back."""

    path: Path
    config: dict[str, Any]
    s_goal: FloatArray
    frames: list[StampedStereoFrame]
    """The pairs the detection took, in order (images as logged)."""
    frame_used: list[bool]
    now: FloatArray
    """(n,) cycle times [s]."""
    q: FloatArray
    """(n, nq) measured joint positions [rad]."""
    q_time: FloatArray
    qdot: FloatArray
    """(n, nv) commanded joint velocities [rad/s]."""
    stamp: FloatArray
    seq: NDArray[np.int64]
    features: FloatArray
    """(n, 4m) held features [px]."""
    mask: NDArray[np.bool_]
    status: list[str]
    counts: dict[str, int] = field(default_factory=dict)
    """Messages per topic."""


def _messages(path: Path) -> Iterator[tuple[str, int, Any]]:
    from rosbags.rosbag2 import Reader

    store = _typestore()
    try:
        with Reader(path) as reader:
            for conn, t, raw in reader.messages():
                yield conn.topic, t, store.deserialize_cdr(raw, conn.msgtype)
    except LogFormatError:
        raise
    except Exception as e:  # rosbags' errors for a missing or foreign file
        raise LogFormatError(
            f"LOG {path}: not a readable ROS 2 bag ({type(e).__name__}: {e}); "
            "expected the folder 'serve --log' wrote"
        ) from e


def read_log(path: str | Path) -> RunLog:
    """Read a log written by :class:`BagRecorder`.

    Raises:
        LogFormatError: When ``path`` is not a ROS 2 bag, or lacks the runtime's topics.
    """
    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"LOG {p}: no such file or folder")
    by_topic: dict[str, list[Any]] = {t: [] for t in TOPICS}
    counts: dict[str, int] = {}
    for topic, _, msg in _messages(p):
        counts[topic] = counts.get(topic, 0) + 1
        if topic in by_topic:
            by_topic[topic].append(msg)
    if not by_topic["/servo/config"] or not by_topic["/servo/goal"]:
        raise LogFormatError(
            f"LOG {p}: a ROS 2 bag, but not a runtime log (no /servo/config "
            "or /servo/goal); topics: "
            + ", ".join(sorted(counts))
            or "none"
        )

    def image(msg: Any) -> NDArray[np.uint8]:
        shape = (msg.height, msg.width) if msg.encoding == "mono8" else (msg.height, msg.width, 3)
        return np.asarray(msg.data, np.uint8).reshape(shape)

    frames, used = [], []
    for l_msg, r_msg, f_msg in zip(
        by_topic["/camera/left/image_raw"],
        by_topic["/camera/right/image_raw"],
        by_topic["/servo/frame"],
    ):
        seq, t_l, t_r, u = (float(x) for x in f_msg.data)
        frames.append(StampedStereoFrame(image(l_msg), image(r_msg), t_l, t_r, int(seq)))
        used.append(u > 0.5)
    cyc = np.array([m.data for m in by_topic["/servo/cycle"]], float).reshape(-1, 4)
    goal = np.asarray(by_topic["/servo/goal"][0].data, float)
    n = len(cyc)
    return RunLog(
        path=p,
        config=json.loads(by_topic["/servo/config"][0].data),
        s_goal=goal,
        frames=frames,
        frame_used=used,
        now=cyc[:, 0],
        q_time=cyc[:, 1],
        stamp=cyc[:, 2],
        seq=cyc[:, 3].astype(np.int64),
        q=np.array([m.position for m in by_topic["/joint_states"]], float).reshape(n, -1),
        qdot=np.array([m.velocity for m in by_topic["/servo/command"]], float).reshape(n, -1),
        features=np.array([m.data for m in by_topic["/servo/features"]], float).reshape(n, -1),
        mask=np.array([m.data for m in by_topic["/servo/mask"]], bool).reshape(n, -1),
        status=[m.data for m in by_topic["/servo/status"]],
        counts=counts,
    )


# -- a camera replaying a log -------------------------------------------------------------
class LogCamera:
    """A :class:`~constrained_servo.runtime.interfaces.StereoCamera` replaying a log's pairs at
    their recorded times (relative to the first), stamped on this run's clock.

    Args:
        log: A log (:func:`read_log`) or its path.
        clock: Monotonic clock [s].
    """

    def __init__(self, log: RunLog | str | Path, clock: Any = time.monotonic) -> None:
        self.log = log if isinstance(log, RunLog) else read_log(log)
        if not self.log.frames:
            raise LogFormatError(f"LOG {self.log.path}: no images to replay")
        self.clock = clock
        self._t0 = self.log.frames[0].stamp
        self._times = np.array([f.stamp - self._t0 for f in self.log.frames])
        self._start: float | None = None

    def start(self) -> None:
        self._start = self.clock()

    def latest(self) -> StampedStereoFrame | None:
        if self._start is None:
            return None
        k = int(np.searchsorted(self._times, self.clock() - self._start, side="right")) - 1
        if k < 0:
            return None
        f = self.log.frames[k]
        shift = self._start - self._t0
        return f._replace(t_left=f.t_left + shift, t_right=f.t_right + shift)

    def stop(self) -> None:
        self._start = None


# -- replay -------------------------------------------------------------------------------
@dataclass
class ReplayResult:
    """Recomputed against recorded commands."""

    now: FloatArray
    recorded: FloatArray
    """(n, nv) recorded commands [rad/s]."""
    recomputed: FloatArray
    """(n, nv) recomputed commands [rad/s]."""
    features_max_diff_px: float
    """Largest |recomputed - recorded| held feature [px] (NaN-aware)."""
    statuses_equal: int
    """Cycles whose recomputed status equals the recorded one."""
    law: str
    recorded_law: str

    @property
    def max_abs_diff(self) -> float:
        """Largest |recomputed - recorded| command [rad/s]."""
        return float(np.max(np.abs(self.recomputed - self.recorded), initial=0.0))

    @property
    def identical(self) -> bool:
        """Bit-identical commands."""
        return bool(np.array_equal(self.recomputed, self.recorded))


class _Nothing:
    """Camera and robot stand-ins of a replay (the replay feeds each cycle directly)."""

    def start(self) -> None:
        """Nothing to start."""

    def latest(self) -> None:
        """No live frames."""

    def read(self) -> JointReading:
        """Never called: the replay reads the log."""
        raise LogFormatError("a replay reads the log, not a robot")

    def command(self, qdot: Any) -> None:
        """Commands go nowhere."""

    def stop(self) -> None:
        """Nothing to stop."""


def replay(
    log: RunLog | str | Path, law: str | None = None, accelerate: str | None = None
) -> ReplayResult:
    """Rerun the tracker and the controller on a log; compare with the recorded commands.

    The controller is rebuilt from ``/servo/config`` (``law`` replaces the recorded law;
    other settings are the recorded ones), the tracker runs on the logged pairs in order
    (the pairs the run used; a pair whose tracking raised in the run is skipped, though the
    tracker had seen it), and each cycle gets the recorded encoders, clock,
    pair and stop condition. With the recorded settings the commands are identical.
    """
    from ..loops.image_loop import Measurement
    from ..loops.simulation import make_controller
    from ..loops.world_run import believed_rig, with_rig
    from ..robot.setup import load_robot

    run = log if isinstance(log, RunLog) else read_log(log)
    cfg = run.config
    try:
        setup = load_robot(cfg["robot"])
        rig_file = cfg.get("rig_file")
        believed = with_rig(
            setup, believed_rig(setup, None if rig_file is None else Path(rig_file))
        )
        use_law = cfg["law"] if law is None else law
        controller = make_controller(
            believed,
            use_law,
            cfg["gain"],
            cfg["dt"],
            accelerate=accelerate or cfg.get("accelerate", "auto"),
            max_feature_age=cfg["max_feature_age"],
        )
        measure = Measurement(setup, cfg.get("detector", "opencv"))
        runner = ServoRunner(
            controller,
            _Nothing(),
            _Nothing(),
            run.s_goal,
            measure=measure,  # type: ignore[arg-type]
            camera_rate_hz=cfg["camera_rate_hz"],
            latency_s=cfg["latency_s"],
            max_skew_s=cfg["max_skew_s"],
            predict=cfg["predict"],
        )
    except KeyError as e:
        raise LogFormatError(f"LOG {run.path}: /servo/config lacks {e}") from e
    feats: dict[int, Features] = {}
    for frame, used in zip(run.frames, run.frame_used):
        if not used:  # skewed, repeated or refused in the run: its features were never used
            continue
        s, valid = measure(frame)
        feats[frame.seq] = Features(
            np.asarray(s, float), np.asarray(valid, bool), frame.stamp, frame.seq, math.nan
        )
    out = np.zeros_like(run.qdot)
    statuses_equal = 0
    fdiff = 0.0
    for k in range(len(run.now)):
        f = feats.get(int(run.seq[k]))
        status = run.status[k]
        if f is not None:
            # the held features: the recorded stamp (bit-exact) with the recomputed pixels
            f = f._replace(stamp=float(run.stamp[k]))
            d = np.abs(f.s - run.features[k])
            if np.any(np.isfinite(d)):
                fdiff = max(fdiff, float(np.nanmax(d)))
        res = runner.cycle_output(
            run.q[k],
            f,
            float(run.now[k]),
            status == ControlStatus.STOPPED_CAMERA_FAULT,
            status == ControlStatus.STOPPED_DESYNC,
        )
        out[k] = res.qdot
        statuses_equal += res.status.value == status
    return ReplayResult(run.now, run.qdot, out, fdiff, statuses_equal, use_law, cfg["law"])


def plot_replay(result: ReplayResult, path: str | Path) -> Path:
    """A PNG: recorded and recomputed commands per joint, and their difference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.now - (result.now[0] if len(result.now) else 0.0)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j in range(result.recorded.shape[1]):
        (line,) = ax1.plot(t, result.recorded[:, j], lw=1.5, label=f"joint {j + 1}")
        ax1.plot(t, result.recomputed[:, j], "--", color=line.get_color(), lw=1.0)
    ax1.set_ylabel("qdot [rad/s]")
    ax1.set_title(
        f"recorded (solid, law {result.recorded_law}) vs recomputed (dashed, law {result.law})"
    )
    ax1.legend(fontsize=7, ncol=4)
    ax2.plot(t, np.abs(result.recomputed - result.recorded).max(axis=1) if len(t) else t)
    ax2.set_ylabel("max |difference| [rad/s]")
    ax2.set_xlabel("time [s]")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
