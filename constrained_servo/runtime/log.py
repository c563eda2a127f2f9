"""Runs recorded as ROS 2 bags (MCAP storage, written by ``rosbags``), read back and replayed.

The topics, their types and frames: :data:`~constrained_servo.runtime.bag_messages.TOPICS`
and docs/ros.md. Stamps and log times are wall-clock (``time.time_ns()``), mapped from the
``time.monotonic`` clock the runtime runs on by one offset taken when the bag is opened
(``clock.wall_minus_monotonic_ns`` in ``/servo/config``); the payloads of ``/servo/frame`` and
``/servo/cycle`` keep the monotonic times [s] bit for bit, which is what :func:`replay` uses.
Per topic the stamps strictly increase. The bag embeds the robot file, the rig file, the URDF
(on ``/robot_description``) with their sha256, the package version and the command line, so
that :func:`replay` runs anywhere.

:func:`replay` reruns the tracker on the logged images and the controller on the logged
encoders and clock, and compares the recomputed commands with the recorded ones.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import math
import os
import queue
import sys
import tempfile
import threading
import time
import warnings
import xml.etree.ElementTree as ET
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import LogFormatError, OutputPathError, RobotConfigError
from ..laws.output import ControlStatus
from ..servo.readings import Stop
from .bag_messages import SIDES, TOPICS, Messages, optical_frame, qos_profiles, typestore
from .interfaces import JointReading, StampedStereoFrame
from .log_process import RING_SLOTS, WRITER_NICENESS, RecorderProcess, _error_from
from .runner import CycleRecord, Features, ServoRunner

if TYPE_CHECKING:
    from ..geometry.stereo import StereoRig
    from ..robot.setup import RobotSetup
    from ..servo import GoalState


__all__ = [
    "TOPICS",
    "WRITER_NICENESS",
    "BagRecorder",
    "BagRecorderProcess",
    "LogCamera",
    "ReplayResult",
    "RunLog",
    "RunTopics",
    "embedded_files",
    "plot_replay",
    "read_log",
    "replay",
    "write_humble_metadata",
]

IMAGE_ENCODINGS = ("mono8", "rgb8")
#: Messages queued at most for the writer (about a minute of a 250 Hz run with 30 Hz images):
#: beyond, new ones are dropped and counted rather than growing the memory without bound.
MAX_QUEUED = 20_000
#: Version of the embedded configuration in ``/servo/config`` (absent: an older log).
EMBED_VERSION = 1
#: Statuses of the reading and response watch, replayed as recorded.
WATCH_STOPS = (
    ControlStatus.STOPPED_ROBOT_STALE.value,
    ControlStatus.STOPPED_ROBOT_JUMP.value,
    ControlStatus.STOPPED_NO_RESPONSE.value,
)
#: Layout label of ``/servo/target_goal`` (per cycle of a run servoing to a target).
TARGET_GOAL_LAYOUT = (
    "now [s], seen in its frame (1/0), last seen [s], feed-forward (1/0), goal time [s] "
    "(monotonic clock), s* (u_l, v_l, u_r, v_r per point) [px], its rate [px/s]"
)
#: rosbag2 metadata version of the ``metadata.yaml`` written: Humble's (read by every later
#: distribution too).
METADATA_VERSION = 5


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _ns(t: float) -> int:
    return round(t * 1e9) if math.isfinite(t) else 0


def embedded_files(robot: str | Path, rig: Path | None, urdf_path: Path) -> dict[str, Any]:
    """The ``embedded`` entry of ``/servo/config``: the robot file, the rig file (None) and
    the URDF's path and sha256 (its text goes on ``/robot_description``), the package
    version and the command line.

    Args:
        robot: The robot name or TOML path (as ``--robot`` gave it).
        rig: The rig file (``--rig``), or None.
        urdf_path: The robot's URDF file.
    """
    from .. import __version__
    from ..robot.setup import robot_file

    def entry(p: Path) -> dict[str, Any]:
        text = p.read_text()
        return {"path": str(p.resolve()), "text": text, "sha256": _sha256(text)}

    urdf = Path(urdf_path)
    return {
        "version": EMBED_VERSION,
        "robot": entry(robot_file(robot)),
        "rig": None if rig is None else entry(Path(rig)),
        "urdf": {"path": str(urdf.resolve()), "sha256": _sha256(urdf.read_text())},
        "package_version": __version__,
        "command_line": list(sys.argv),
    }


class _Frames:
    """The robot's tf tree: link -> parent link from the URDF, poses from Pinocchio.

    Links behind fixed (or locked) joints are static (``/tf_static``); the children of
    moving joints and the tool frame go on ``/tf`` each cycle.
    """

    def __init__(self, setup: RobotSetup, urdf_text: str) -> None:
        import pinocchio as pin

        self.pin = pin
        self.model = setup.model
        self.data = self.model.createData()
        root = ET.fromstring(urdf_text)
        parent: dict[str, str] = {}
        moving: set[str] = set()
        locked = set(setup.locked_joints)
        for j in root.findall("joint"):
            p, c = j.find("parent"), j.find("child")
            if p is None or c is None:
                continue
            parent[c.get("link", "")] = p.get("link", "")
            if j.get("type", "fixed") != "fixed" and j.get("name") not in locked:
                moving.add(c.get("link", ""))
        links = [x.get("name", "") for x in root.findall("link")]
        roots = [x for x in links if x not in parent]
        self.base = roots[0] if roots else "world"
        ids = {f.name: i for i, f in enumerate(self.model.frames)}
        self.ids = ids
        self.tool = setup.tool_frame
        # a root link Pinocchio has no frame for (e.g. 'world') is its universe: the base
        known = [
            x
            for x in links
            if x in ids and x in parent and (parent[x] in ids or parent[x] == self.base)
        ]
        self.static = [(parent[x], x) for x in known if x not in moving and x != self.tool]
        self.dynamic = [(parent[x], x) for x in known if x in moving and x != self.tool]
        if self.tool in known:
            self.dynamic.append((parent[self.tool], self.tool))
        else:  # not a URDF link: the tool's pose in the base itself
            self.dynamic.append((self.base, self.tool))

    def poses(self, q: FloatArray, pairs: list[tuple[str, str]]) -> list[tuple[str, str, Any]]:
        pin = self.pin
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        oMf = self.data.oMf
        out = []
        for p, c in pairs:
            M = oMf[self.ids[p]].actInv(oMf[self.ids[c]]) if p in self.ids else oMf[self.ids[c]]
            out.append((p, c, M.homogeneous))
        return out


class RunTopics:
    """The messages of a run on the log's topics (:data:`TOPICS`), built once for the bag
    (:class:`BagRecorder`) and the live view (:class:`~constrained_servo.runtime.live.LiveView`).

    Args:
        joint_names: Names of the joints (JointState ``name``).
        s_goal: The goal features [px] (``/servo/goal``, the goals drawn on the images).
        image_encoding: 'mono8' or 'rgb8'.
        setup: The robot (its URDF, model, tool frame; its rig unless ``rig``); None: no
            tf, CameraInfo, annotations or robot description.
        rig: The rig the controller believes.

    Raises:
        LogFormatError: An unknown image encoding.
    """

    def __init__(
        self,
        joint_names: list[str],
        s_goal: Any,
        image_encoding: str = "mono8",
        *,
        setup: RobotSetup | None = None,
        rig: StereoRig | None = None,
    ) -> None:
        if image_encoding not in IMAGE_ENCODINGS:
            raise LogFormatError(
                f"unknown image encoding {image_encoding!r}; valid choices: "
                f"{', '.join(IMAGE_ENCODINGS)}"
            )
        self.joint_names = list(joint_names)
        self.encoding = image_encoding
        self.s_goal = np.asarray(s_goal, float).reshape(-1)
        self.setup = setup
        self.rig = rig if rig is not None or setup is None else setup.rig
        self.urdf_text = None if setup is None else Path(setup.urdf_path).read_text()
        self._frames = None if setup is None else _Frames(setup, self.urdf_text or "")
        # /joint_states holds one angle per joint, as ROS does (a continuous joint's angle,
        # not Pinocchio's (cos, sin)); replay turns them back into configurations
        self._angles = (lambda q: q) if setup is None else setup.angles
        # the one mapping of the run's monotonic clock onto the wall clock
        self.wall_minus_monotonic_ns = time.time_ns() - time.monotonic_ns()
        self._msgs = Messages(typestore())

    def realtime(self, priority: int | None) -> str:
        """Put this recorder's thread (the bag writer, the live view's publisher) on
        SCHED_FIFO ``priority``, or back on the normal scheduler at
        :data:`WRITER_NICENESS` (None); what it runs on. The runner does it while its control
        thread is on SCHED_FIFO (:data:`~constrained_servo.runtime.runner.RECORDER_FIFO_PRIORITY`):
        a thread that shares the control thread's interpreter lock must not be preempted by
        other processes while it holds it."""
        thread = getattr(self, "_thread", None)
        tid = getattr(thread, "native_id", None)
        if tid is None or not hasattr(os, "sched_setscheduler"):
            return "normal (no thread, or SCHED_FIFO not available on this platform)"
        try:
            if priority is None:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                with contextlib.suppress(OSError):
                    os.setpriority(os.PRIO_PROCESS, tid, WRITER_NICENESS)
                return "normal"
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
        except (OSError, ValueError) as e:
            return f"normal (SCHED_FIFO {priority} refused: {e})"
        return f"SCHED_FIFO {priority}"

    def wall(self, t: float) -> int:
        """A monotonic time [s] on the wall clock [ns] (0 for a non-finite time)."""
        return _ns(t) + self.wall_minus_monotonic_ns if math.isfinite(t) else 0

    def latched_messages(self, t: int) -> list[tuple[str, int, Any]]:
        """(topic, stamp [ns], message) of the topics sent once: the goal, the robot
        description and ``/tf_static`` (not ``/servo/config``)."""
        M = self._msgs
        out: list[tuple[str, int, Any]] = [
            ("/servo/goal", t, M.f64(self.s_goal, "goal features [px]"))
        ]
        if self.urdf_text is not None:
            out.append(("/robot_description", t, M.String(data=self.urdf_text)))
        if self._frames is not None and self.setup is not None and self.rig is not None:
            fr = self._frames
            q0 = self.setup.q_start
            static = [M.transform(t, p, c, T) for p, c, T in fr.poses(q0, fr.static)]
            for side in SIDES:
                cam = getattr(self.rig, side)
                static.append(M.transform(t, fr.base, optical_frame(side), cam.world_T_camera))
            out.append(("/tf_static", t, M.tf(static)))
        return out

    def frame_messages(
        self, frame: StampedStereoFrame, features: Features | None
    ) -> list[tuple[str, int, Any]]:
        """(topic, stamp [ns], message) of one stereo pair: per camera its image,
        CameraInfo and annotations (the goals, and the detections when ``features``), and
        ``/servo/frame``."""
        M = self._msgs
        out: list[tuple[str, int, Any]] = []
        m = self.s_goal.size // 4
        goal = self.s_goal.reshape(m, 4)
        if features is not None and features.goal is not None:  # a target's: this frame's
            goal = np.asarray(features.goal.s_goal, float).reshape(m, 4)
        seen = None if features is None else np.asarray(features.s, float).reshape(m, 4)
        for k, (side, img, t) in enumerate(
            (("left", frame.left, frame.t_left), ("right", frame.right, frame.t_right))
        ):
            ns = self.wall(t)
            fid = optical_frame(side)
            out.append((f"/camera/{side}/image_raw", ns, M.image(img, ns, fid, self.encoding)))
            if self.rig is not None:
                cam = getattr(self.rig, side)
                out.append((f"/camera/{side}/camera_info", ns, M.camera_info(cam, ns, fid)))
                out.append(
                    (
                        f"/camera/{side}/annotations",
                        ns,
                        M.annotations(
                            ns,
                            cam,
                            goal[:, 2 * k : 2 * k + 2],
                            None if seen is None else seen[:, 2 * k : 2 * k + 2],
                        ),
                    )
                )
        out.append(
            (
                "/servo/frame",
                self.wall(frame.stamp),
                M.f64(
                    [frame.seq, frame.t_left, frame.t_right, 0.0 if features is None else 1.0],
                    "seq, t_left [s], t_right [s], used (monotonic clock)",
                ),
            )
        )
        return out

    def cycle_messages(self, r: CycleRecord) -> list[tuple[str, int, Any]]:
        """(topic, stamp [ns], message) of one control cycle: the joint states, the
        command, ``/servo/cycle``, the features, their mask, the status and ``/tf``."""
        M = self._msgs
        ns = self.wall(r.now)
        # stamped at the cycle, as ros2_control's joint_state_broadcaster stamps its update
        # (a reading may repeat between cycles; its own time is in /servo/cycle)
        out: list[tuple[str, int, Any]] = [
            (
                "/joint_states",
                ns,
                M.joints(ns, self.joint_names, position=self._angles(np.asarray(r.q, float))),
            ),
            ("/servo/command", ns, M.joints(ns, self.joint_names, velocity=r.qdot)),
            (
                "/servo/cycle",
                ns,
                M.f64(
                    [r.now, r.q_time, r.stamp, r.seq],
                    "now [s], q time [s], features capture time [s], seq (monotonic clock)",
                ),
            ),
            ("/servo/features", ns, M.f64(r.s, "(u_l, v_l, u_r, v_r) per point [px]")),
            ("/servo/mask", ns, M.u8(r.valid, "point seen in both images")),
            ("/servo/status", ns, M.String(data=r.status)),
        ]
        taken = r.goal_taken()
        if r.goal is not None and taken is not None:  # a target's goal: for the replay
            g, t = r.goal, r.goal_time
            s_goal, rate = taken
            out.append(
                (
                    "/servo/target_goal",
                    ns,
                    M.f64(
                        np.concatenate(
                            (
                                [r.now, float(g.seen), g.last_seen, float(g.feedforward), t],
                                np.asarray(s_goal, float).reshape(-1),
                                np.asarray(rate, float).reshape(-1),
                            )
                        ),
                        TARGET_GOAL_LAYOUT,
                    ),
                )
            )
        if self._frames is not None and np.all(np.isfinite(r.q)):
            fr = self._frames
            out.append(
                (
                    "/tf",
                    ns,
                    M.tf([M.transform(ns, p, c, T) for p, c, T in fr.poses(r.q, fr.dynamic)]),
                )
            )
        return out


class BagRecorder(RunTopics):
    """A :class:`~constrained_servo.runtime.runner.RunRecorder` writing a ROS 2 bag (MCAP).

    The runner's threads only hand over; by default the writer runs in a child process
    (:mod:`~constrained_servo.runtime.log_process`: the runner's threads copy a pair into
    shared memory and write a cycle on a pipe), where one writer thread serialises and
    writes, so that neither a slow disk nor the serialisation delays the control loop.
    :meth:`close` writes what is queued, then a ``metadata.yaml`` of rosbag2 version 5
    (Humble's; :func:`write_humble_metadata`).

    A write that fails (``OSError``, e.g. ENOSPC on a full disk, or any error of the
    writer) ends the writing: :attr:`failure` holds the error (the runner stops the arm
    with status 'stopped-log-failed' at its next cycle), later messages are not written,
    and :meth:`close` keeps what was written readable: the bag is cut back to its last
    complete MCAP chunk (a chunk the failure left half written is dropped) and closed with
    its index and ``metadata.yaml``. When even they cannot be written (the disk is still
    full), the MCAP file ends at that last complete chunk, which an MCAP reader reads
    without an index (``mcap recover`` writes one).

    With ``setup``, the bag has what the ROS tools show: per camera ``CameraInfo`` and the
    detections and goals as ``foxglove_msgs/ImageAnnotations`` beside the images (frame:
    the camera's optical frame), ``/tf_static`` (the cameras in the robot's base frame, the
    links behind fixed joints), ``/tf`` per cycle (the links moved by the measured q and
    the tool frame) and ``/robot_description``. The MCAP chunks are zstd-compressed
    (docs/ros.md: measured against PNG and lz4).

    Args:
        path: The bag folder to create (must not exist).
        joint_names: Names of the joints (JointState ``name``).
        s_goal: The goal features [px] (``/servo/goal``).
        config: The run's settings (``/servo/config``, JSON); :func:`replay` needs ``robot``,
            ``law``, ``gain``, ``dt``, ``camera_rate_hz``, ``latency_s``, ``max_feature_age``,
            ``max_skew_s``, ``predict`` and ``detector`` from it, and ``embedded``
            (:func:`embedded_files`) to run where the files are not. The recorder adds
            ``clock`` (the wall-clock mapping).
        image_encoding: 'mono8' (the grey image the tracker sees; a third of the size) or
            'rgb8'.
        setup: The robot (its URDF, model, tool frame; its rig unless ``rig``).
        rig: The rig the controller believes (CameraInfo, camera frames, annotations).
        in_process: Write in a thread of this process (what the child process runs, and
            the writer's own tests); False (default): ``BagRecorder(...)`` is a
            :class:`~constrained_servo.runtime.log_process.BagRecorderProcess`, this writer
            in a child process, so that serialising and writing never hold the control
            loop's interpreter lock.

    Raises:
        OutputPathError: When ``path`` exists or cannot be created.
        LogFormatError: An unknown image encoding.
    """

    def __new__(cls, *args: Any, in_process: bool = False, **kwargs: Any) -> BagRecorder:
        """Without ``in_process``: a
        :class:`~constrained_servo.runtime.log_process.BagRecorderProcess` (this writer in
        a child process)."""
        if cls is BagRecorder and not in_process:
            return super().__new__(BagRecorderProcess)
        return super().__new__(cls)

    def __init__(
        self,
        path: str | Path,
        joint_names: list[str],
        s_goal: Any,
        config: dict[str, Any],
        image_encoding: str = "mono8",
        *,
        setup: RobotSetup | None = None,
        rig: StereoRig | None = None,
        in_process: bool = False,
    ) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        super().__init__(joint_names, s_goal, image_encoding, setup=setup, rig=rig)
        self.path = Path(path)
        if self.path.exists():
            raise OutputPathError(f"--log: {self.path} exists; a bag is written to a new folder")
        if not self.path.parent.is_dir():
            raise OutputPathError(f"--log: the folder {self.path.parent} does not exist")
        # version 8: the channels' QoS in the integer form Humble parses (9 writes names)
        self._writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
        self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._conns = {
            t: self._writer.add_connection(
                t, ty, typestore=self._msgs.store, offered_qos_profiles=qos_profiles(t)
            )
            for t, ty in TOPICS.items()
        }
        self.counts: dict[str, int] = {t: 0 for t in TOPICS}
        """Messages written per topic."""
        self.restamped: dict[str, int] = {t: 0 for t in TOPICS}
        """Messages whose stamp was moved 1 ns past the topic's previous one."""
        self._last: dict[str, int] = {t: -1 for t in TOPICS}
        self._chunks_done = 0
        self._good: dict[str, Any] = {}
        self._mark_good()  # the header alone: nothing else has reached the file yet
        self._queue: queue.Queue[tuple[str, Any] | None] = queue.Queue(MAX_QUEUED)
        self.dropped = 0
        """Frames and cycles not logged: the writer had fallen ``MAX_QUEUED`` behind."""
        config = dict(config)
        config["clock"] = {
            "wall_minus_monotonic_ns": self.wall_minus_monotonic_ns,
            "stamps": "wall clock: time.time_ns() = monotonic [ns] + wall_minus_monotonic_ns",
        }
        t = self.wall(time.monotonic())
        self._write("/servo/config", t, self._msgs.String(data=json.dumps(config, default=float)))
        for topic, ns, msg in self.latched_messages(t):
            self._write(topic, ns, msg)
        self._error: Exception | None = None
        self.close_error: Exception | None = None
        """Why the bag's index or ``metadata.yaml`` could not be written at :meth:`close`
        after a failure (None: the bag was closed)."""
        self._thread = threading.Thread(target=self._drain, name="bag-writer", daemon=True)
        self._thread.start()

    # -- the recorder protocol (any thread) ---------------------------------------------
    def frame(self, frame: StampedStereoFrame, features: Features | None) -> None:
        self._put(("frame", (frame, features)))

    def cycle(self, record: CycleRecord) -> None:
        self._put(("cycle", record))

    def _put(self, item: tuple[str, Any]) -> None:
        try:
            self._queue.put_nowait(item)  # never block the caller's thread
        except queue.Full:
            self.dropped += 1

    # -- the writer thread ------------------------------------------------------------------
    def _write(self, topic: str, ns: int, msg: Any) -> None:
        if ns <= self._last[topic]:  # strictly increasing per topic
            ns = self._last[topic] + 1
            self.restamped[topic] += 1
            if hasattr(msg, "header"):
                msg.header.stamp = self._msgs.time(ns)
        self._last[topic] = ns
        data = self._msgs.store.serialize_cdr(msg, TOPICS[topic])
        self._writer.write(self._conns[topic], ns, data)
        self.counts[topic] += 1
        storage = getattr(self._writer, "storage", None)
        chunks = getattr(storage, "chunks", None)
        if chunks is not None and len(chunks) != self._chunks_done:  # a chunk reached the file
            self._chunks_done = len(chunks)
            self._mark_good()

    def _mark_good(self) -> None:
        """Remember the file's end and the counts at a complete chunk (the point a failed
        write is cut back to)."""
        storage = getattr(self._writer, "storage", None)
        if storage is None or not hasattr(storage, "bio"):
            return
        w = self._writer
        self._good = {
            "end": storage.bio.tell(),
            "counts": dict(self.counts),
            "writer_counts": dict(w.counts),
            "channel_stats": dict(storage.channel_stats),
            "times": (w.min_timestamp, w.max_timestamp),
            "storage_times": (storage.message_start_time, storage.message_end_time),
        }

    @property
    def failure(self) -> Exception | None:
        """The error that ended the writing (None while it works): what the runner checks
        each cycle (:class:`~constrained_servo.runtime.runner.RunRecorder`)."""
        return self._error

    @property
    def written(self) -> int:
        """Messages written to the bag so far (every topic)."""
        return sum(self.counts.values())

    def _write_frame(self, frame: StampedStereoFrame, features: Features | None) -> None:
        for topic, ns, msg in self.frame_messages(frame, features):
            self._write(topic, ns, msg)

    def _write_cycle(self, r: CycleRecord) -> None:
        for topic, ns, msg in self.cycle_messages(r):
            self._write(topic, ns, msg)

    def _drain(self) -> None:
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
                    self._write_frame(*payload)
                else:
                    self._write_cycle(payload)
            except Exception as e:  # noqa: BLE001 -- self.failure: the runner stops the arm
                self._error = e

    def failure_message(self) -> str | None:
        """One line: why the writing failed and what the bag holds; None without a failure."""
        if self._error is None:
            return None
        e = self._error
        pairs, cycles = self.counts["/camera/left/image_raw"], self.counts["/servo/cycle"]
        kept = (
            f"the bag keeps the {cycles} cycles and {pairs} stereo pairs written before it"
            if self.close_error is None
            else f"the MCAP file ends at its last complete chunk (its index could not be "
            f"written: {type(self.close_error).__name__}: {self.close_error}; "
            "'mcap recover' restores it)"
        )
        return " ".join(
            f"--log {self.path}: writing failed ({type(e).__name__}: {e}); {kept}".split()
        )

    def _intact(self) -> bool:
        """Whether the file ends where the last complete chunk left it (a failure outside
        the file, e.g. in serialising: the chunk being built is whole and can be written)."""
        storage = getattr(self._writer, "storage", None)
        try:
            storage.bio.flush()  # type: ignore[union-attr]
            return bool(storage.bio.tell() == self._good.get("end"))  # type: ignore[union-attr]
        except Exception:  # noqa: BLE001 -- a buffer the full disk refused
            return False

    def _cut_back(self) -> None:
        """After a failed write into the file: drop the chunk being built (and any half
        written) so that the MCAP file ends at its last complete chunk, with the counts
        of what it holds."""
        from rosbags.rosbag2.storage_mcap import PendingChunk

        storage = getattr(self._writer, "storage", None)
        if storage is None or not hasattr(storage, "bio") or not self._good:
            return
        good = self._good
        with contextlib.suppress(Exception):  # a buffer the full disk refused: let it go
            storage.bio.close()
        bio = storage.path.open("r+b")
        bio.truncate(good["end"])
        bio.seek(good["end"])
        storage.bio = bio
        storage.chunk = PendingChunk(2**63 - 1, 0, io.BytesIO(), defaultdict(list))
        storage.chunks = storage.chunks[: self._chunks_done]
        storage.channel_stats = dict(good["channel_stats"])
        storage.message_start_time, storage.message_end_time = good["storage_times"]
        w = self._writer
        w.counts = dict(good["writer_counts"])
        w.min_timestamp, w.max_timestamp = good["times"]
        self.counts = dict(good["counts"])

    # -- in a log writer process (constrained_servo.runtime.log_process) -------------------
    def _child_info(self) -> dict[str, Any]:
        """What the parent learns at the start: nothing."""
        return {}

    def _child_close(self) -> None:
        """Write what is queued and close (a failure: reported, not raised)."""
        self.close(check=False)

    def _child_report(self) -> dict[str, Any]:
        """What the parent learns at the end (JSON-ready)."""
        from .log_process import _error_text

        return {
            "counts": dict(self.counts),
            "restamped": dict(self.restamped),
            "dropped": int(self.dropped),
            "failure": None if self._error is None else _error_text(self._error),
            "failure_message": self.failure_message(),
            "close_error": None if self.close_error is None else _error_text(self.close_error),
        }

    def close(self, check: bool = True) -> None:
        """Write what is queued, close the bag and write its Humble ``metadata.yaml``.

        After a failed write (:attr:`failure`) the bag is cut back to its last complete
        chunk first, so that what was written stays readable.

        Args:
            check: Raise when the writing failed; False: the caller reports
                :meth:`failure_message` (as ``serve`` does).

        Raises:
            LogFormatError: If a message could not be written (``check``).
        """
        if self._thread.is_alive():
            self._queue.put(None)  # blocks until there is room: the end of the queue
            self._thread.join()
        if self._error is None:
            self._writer.close()
            write_humble_metadata(self.path)
        else:
            try:
                if not self._intact():
                    self._cut_back()
                self._writer.close()
                write_humble_metadata(self.path)
            except Exception as e:  # noqa: BLE001 -- the disk is still full: said in the message
                self.close_error = e
                storage = getattr(self._writer, "storage", None)
                if storage is not None and self._good:
                    with contextlib.suppress(Exception):
                        storage.bio.close()
                    with contextlib.suppress(Exception):
                        os.truncate(storage.path, self._good["end"])
            if check:
                raise LogFormatError(self.failure_message() or "")
        if self.dropped:
            warnings.warn(
                f"--log {self.path}: {self.dropped} frames or cycles were not logged "
                "(the writer fell behind); a replay of this log is not complete",
                RuntimeWarning,
                stacklevel=2,
            )


class BagRecorderProcess(RecorderProcess, BagRecorder):
    """What ``BagRecorder(...)`` builds (without ``in_process=True``): the bag written by a
    :class:`~constrained_servo.runtime.log.BagRecorder` in a child process, with the same
    arguments, protocol and attributes (:attr:`counts`, :attr:`restamped`, :attr:`dropped`,
    :attr:`close_error` and :meth:`failure_message`, complete after :meth:`close`).

    Raises:
        OutputPathError: When ``path`` exists or cannot be created.
        LogFormatError: An unknown image encoding.
    """

    def __init__(
        self,
        path: str | Path,
        joint_names: list[str],
        s_goal: Any,
        config: dict[str, Any],
        image_encoding: str = "mono8",
        *,
        setup: RobotSetup | None = None,
        rig: StereoRig | None = None,
        in_process: bool = False,
    ) -> None:
        self.path = Path(path)
        self.counts: dict[str, int] = {t: 0 for t in TOPICS}
        """Messages written per topic (after :meth:`close`)."""
        self.restamped: dict[str, int] = {t: 0 for t in TOPICS}
        """Messages whose stamp was moved 1 ns past the topic's previous one (after
        :meth:`close`)."""
        self.close_error: Exception | None = None
        """Why the bag's index or ``metadata.yaml`` could not be written at :meth:`close`."""
        self._child_dropped = 0
        factory = functools.partial(
            BagRecorder,
            str(path),
            list(joint_names),
            np.asarray(s_goal, float),
            dict(config),
            image_encoding,
            setup=setup,
            rig=rig,
            in_process=True,
        )
        self._start(
            "bag", factory, RING_SLOTS, rig if rig is not None or setup is None else setup.rig
        )

    @property
    def dropped(self) -> int:  # type: ignore[override]
        """Frames and cycles not logged: the pipe or the ring was full here, or the child's
        writer had fallen behind."""
        return self._dropped_here + max(self._child_dropped, self._child_counter(0))

    @property
    def written(self) -> int:
        """Messages written to the bag so far (every topic; during the run as the child last
        counted them, every 10 ms; exact after :meth:`close`)."""
        return max(sum(self.counts.values()), self._child_counter(2))

    def failure_message(self) -> str | None:
        """One line: why the writing failed and what the bag holds; None without a failure."""
        e = self.failure
        if e is None:
            return None
        if self._report and self._report.get("failure_message"):
            return str(self._report["failure_message"])
        return " ".join(
            f"--log {self.path}: writing failed ({type(e).__name__}: {e}); the MCAP file "
            "ends at its last complete chunk ('mcap recover' restores its index)".split()
        )

    def close(self, check: bool = True) -> None:  # type: ignore[override]
        """Send the end and wait for the child to write what is queued, close the bag and
        write its Humble ``metadata.yaml`` (after a failure: cut back to its last complete
        chunk, as :meth:`~constrained_servo.runtime.log.BagRecorder.close` does).

        Args:
            check: Raise when the writing failed; False: the caller reports
                :meth:`failure_message`.

        Raises:
            LogFormatError: If a message could not be written (``check``).
        """
        report = self._finish()
        if report:
            self.counts.update(report["counts"])
            self.restamped.update(report["restamped"])
            self._child_dropped = int(report["dropped"])
            if report["failure"] is not None:
                self._failure = _error_from(report["failure"])
            if report["close_error"] is not None:
                self.close_error = _error_from(report["close_error"])
        elif self._failure is not None:
            self.close_error = self._failure  # the child ended: no index was written
        if check and self.failure is not None:
            raise LogFormatError(self.failure_message() or "")
        if self.dropped:
            warnings.warn(
                f"--log {self.path}: {self.dropped} frames or cycles were not logged "
                "(the writer fell behind); a replay of this log is not complete",
                RuntimeWarning,
                stacklevel=2,
            )


def _qos_humble(profiles: Any) -> str:
    """QoS profiles as the YAML text Humble's ``Rosbag2QoS`` parses (integer enums)."""
    from io import StringIO

    from ruamel.yaml import YAML

    if isinstance(profiles, str):  # already the text form (version < 9)
        return profiles
    names = {
        "history": {"system_default": 0, "keep_last": 1, "keep_all": 2},
        "reliability": {"system_default": 0, "reliable": 1, "best_effort": 2},
        "durability": {"system_default": 0, "transient_local": 1, "volatile": 2},
        "liveliness": {"system_default": 0, "automatic": 1, "manual_by_topic": 3},
    }
    out = []
    for p in profiles or []:
        d = dict(p)
        for k, m in names.items():
            if isinstance(d.get(k), str):
                d[k] = m[d[k]]
        out.append(d)
    if not out:
        return ""
    s = StringIO()
    YAML(typ="safe").dump(out, s)
    return s.getvalue().strip()


def write_humble_metadata(bag: str | Path) -> Path:
    """Rewrite a bag's ``metadata.yaml`` as rosbag2 version 5, the version ROS 2 Humble
    writes and reads (every later distribution reads it too).

    Only the fields Humble's ``rosbag2_storage`` decoder reads: ``version``,
    ``storage_identifier``, ``duration``, ``starting_time``, ``message_count``,
    ``topics_with_message_count`` (name, type, serialization_format and
    ``offered_qos_profiles`` as YAML text with integer enums), ``compression_format``,
    ``compression_mode``, ``relative_file_paths`` and ``files``.
    """
    from ruamel.yaml import YAML

    path = Path(bag) / "metadata.yaml"
    yaml = YAML(typ="safe")
    info = yaml.load(path.read_text())["rosbag2_bagfile_information"]
    v5 = {
        "version": METADATA_VERSION,
        "storage_identifier": info["storage_identifier"],
        "duration": {"nanoseconds": int(info["duration"]["nanoseconds"])},
        "starting_time": {
            "nanoseconds_since_epoch": int(info["starting_time"]["nanoseconds_since_epoch"])
        },
        "message_count": int(info["message_count"]),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t["topic_metadata"]["name"],
                    "type": t["topic_metadata"]["type"],
                    "serialization_format": t["topic_metadata"]["serialization_format"],
                    "offered_qos_profiles": _qos_humble(
                        t["topic_metadata"].get("offered_qos_profiles", "")
                    ),
                },
                "message_count": int(t["message_count"]),
            }
            for t in info["topics_with_message_count"]
        ],
        "compression_format": info.get("compression_format", "") or "",
        "compression_mode": info.get("compression_mode", "") or "",
        "relative_file_paths": list(info["relative_file_paths"]),
        "files": [
            {
                "path": f["path"],
                "starting_time": {
                    "nanoseconds_since_epoch": int(f["starting_time"]["nanoseconds_since_epoch"])
                },
                "duration": {"nanoseconds": int(f["duration"]["nanoseconds"])},
                "message_count": int(f["message_count"]),
            }
            for f in info.get("files", [])
        ],
    }
    out = YAML()
    out.default_flow_style = False
    with path.open("w") as fh:
        out.dump({"rosbag2_bagfile_information": v5}, fh)
    return path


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
    """(n, nv) measured joint angles [rad] (/joint_states: one per joint; a continuous
    joint's angle, not its (cos, sin))."""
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
    urdf_text: str | None = None
    """The URDF on ``/robot_description`` (None: an older log)."""
    target_goal: FloatArray | None = None
    """(k, 5 + 8m) ``/servo/target_goal`` of a run servoing to a target (None: a fixed goal,
    or an older log): per cycle with features, ``now`` [s], seen once (1/0), last seen [s],
    feed-forward (1/0), goal time [s], then s* [px] and its rate [px/s]
    (:data:`TARGET_GOAL_LAYOUT`)."""

    @property
    def embedded(self) -> dict[str, Any] | None:
        """The embedded robot and rig files (:func:`embedded_files`); None: an older log."""
        e = self.config.get("embedded")
        return e if isinstance(e, dict) else None


#: The topics :func:`read_log` decodes (the others are counted, not decoded: a replay needs
#: neither the camera info, the annotations nor tf, and decoding them took half its time).
READ_TOPICS = (
    "/camera/left/image_raw",
    "/camera/right/image_raw",
    "/servo/frame",
    "/servo/cycle",
    "/joint_states",
    "/servo/command",
    "/servo/features",
    "/servo/mask",
    "/servo/status",
    "/servo/goal",
    "/servo/config",
    "/servo/target_goal",
    "/robot_description",
)


def _messages(
    path: Path, topics: tuple[str, ...] | None = None, counts: dict[str, int] | None = None
) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time [ns], message) of the bag's messages on ``topics`` (None: all);
    ``counts`` receives the messages per topic of every topic (from the bag's index)."""
    from rosbags.rosbag2 import Reader

    store = typestore()
    try:
        with Reader(path) as reader:
            if counts is not None:
                for c in reader.connections:
                    counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            for conn, t, raw in reader.messages(connections=conns):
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
    by_topic: dict[str, list[Any]] = {t: [] for t in READ_TOPICS}
    counts: dict[str, int] = {}
    for topic, _, msg in _messages(p, READ_TOPICS, counts):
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
        urdf_text=by_topic["/robot_description"][0].data
        if by_topic["/robot_description"]
        else None,
        target_goal=np.array([m.data for m in by_topic["/servo/target_goal"]], float).reshape(
            len(by_topic["/servo/target_goal"]), -1
        )
        if by_topic["/servo/target_goal"]
        else None,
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
    files: dict[str, str] = field(default_factory=dict)
    """What the replay ran against: 'robot', 'rig', 'urdf' -> 'embedded' or a path."""
    warnings: list[str] = field(default_factory=list)
    """One line each: files on disk that differ from the embedded copies, an older log."""

    @property
    def rms_diff(self) -> float:
        """RMS of recomputed - recorded over every cycle and joint [rad/s]."""
        d = self.recomputed - self.recorded
        return float(np.sqrt(np.mean(d**2))) if d.size else 0.0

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


class _LoggedGoalSource:
    """The goal source of a target run's replay: its goals are the logged ones."""

    def reset(self) -> None:
        """Nothing to forget."""


def _logged_goals(run: RunLog) -> dict[float, GoalState] | None:
    """A target run's goals per cycle time (``/servo/target_goal``), as the goal states the
    cycles took (``at()`` of any time gives the logged s* and rate); None: a fixed goal."""
    from ..servo import GoalState

    rows = run.target_goal
    if rows is None:
        return None
    n4 = (rows.shape[1] - 5) // 2
    out: dict[float, GoalState] = {}
    for r in rows:
        s_goal, rate = r[5 : 5 + n4].copy(), r[5 + n4 : 5 + 2 * n4].copy()
        # its valid is math.isfinite(last_seen): -inf while the target was never seen
        out[float(r[0])] = GoalState(
            s_goal, rate, bool(r[1]), float(r[4]), float(r[2]), None, None, bool(r[3])
        )
    return out


def _differs(label: str, path: str, sha: str) -> str | None:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError:
        return None  # not on this machine: nothing to compare
    if _sha256(text) == sha:
        return None
    return (
        f"{label} {p} differs from the copy embedded in the log (sha256 {sha[:12]}...); "
        "replaying the embedded copy"
    )


def _replay_files(
    run: RunLog, robot: str | Path | None, rig: str | Path | None, tmp: Path
) -> tuple[Any, Any, dict[str, str], list[str]]:
    """The setup and the believed rig a replay runs against, what they came from, warnings.

    Raises:
        LogFormatError: An older log whose robot file cannot be loaded here (one line).
    """
    import tomlkit

    from ..loops.world_run import with_rig
    from ..robot.setup import load_rig, load_robot

    cfg, emb = run.config, run.embedded
    notes: list[str] = []
    files: dict[str, str] = {}
    if robot is not None:
        setup = load_robot(robot)
        files["robot"] = files["urdf"] = str(robot)
    elif emb is not None:
        if run.urdf_text is None:
            raise LogFormatError(f"LOG {run.path}: the embedded configuration has no URDF")
        (tmp / "robot.urdf").write_text(run.urdf_text)
        doc = tomlkit.parse(emb["robot"]["text"])
        doc["urdf"] = {"path": "robot.urdf"}  # the embedded URDF, not the file it came from
        (tmp / "robot.toml").write_text(tomlkit.dumps(doc))
        setup = load_robot(tmp / "robot.toml")
        files["robot"] = files["urdf"] = "embedded"
        for label, e in (("robot file", emb["robot"]), ("URDF", emb["urdf"])):
            note = _differs(label, e["path"], e["sha256"])
            if note is not None:
                notes.append(note + (" (--robot FILE replays against it)"))
    else:
        try:
            setup = load_robot(cfg["robot"])
        except RobotConfigError as e:
            raise LogFormatError(
                f"LOG {run.path}: written by an older version without the embedded robot "
                f"file, and its robot file cannot be loaded here ({e}); give --robot FILE"
            ) from e
        files["robot"] = files["urdf"] = str(cfg["robot"])
        notes.append(
            f"LOG {run.path}: written by an older version without the embedded robot file; "
            f"replaying against {cfg['robot']} as it is on disk now"
        )
    if rig is not None:
        rig_obj = load_rig(rig)
        files["rig"] = str(rig)
    elif emb is not None and emb.get("rig") is not None:
        (tmp / "rig.toml").write_text(emb["rig"]["text"])
        rig_obj = load_rig(tmp / "rig.toml")
        files["rig"] = "embedded"
        note = _differs("rig file", emb["rig"]["path"], emb["rig"]["sha256"])
        if note is not None:
            notes.append(note + " (--rig FILE replays against it)")
    elif emb is None and cfg.get("rig_file"):
        try:
            rig_obj = load_rig(cfg["rig_file"])
        except RobotConfigError as e:
            raise LogFormatError(
                f"LOG {run.path}: written by an older version without the embedded rig "
                f"file, and its rig file cannot be loaded here ({e}); give --rig FILE"
            ) from e
        files["rig"] = str(cfg["rig_file"])
    else:
        rig_obj = setup.rig
        files["rig"] = "the robot file's"
    return setup, with_rig(setup, rig_obj), files, notes


def replay(
    log: RunLog | str | Path,
    law: str | None = None,
    accelerate: str | None = None,
    robot: str | Path | None = None,
    rig: str | Path | None = None,
) -> ReplayResult:
    """Rerun the tracker and the controller on a log; compare with the recorded commands.

    The controller is rebuilt from ``/servo/config`` (``law`` replaces the recorded law;
    other settings are the recorded ones) and from the robot file, rig file and URDF the
    log embeds (``robot`` / ``rig``: other files instead, e.g. a new calibration on an old
    log). The tracker runs on the logged pairs in order (the pairs the run used; a pair
    whose tracking raised in the run is skipped, though the tracker had seen it), and each
    cycle gets the recorded encoders, clock, pair and stop condition. With the recorded
    settings and files the commands are identical.

    Raises:
        LogFormatError: ``/servo/config`` lacks a setting, or an older log's robot file
            cannot be loaded (one line saying why).
    """
    from ..loops.image_loop import Measurement
    from ..loops.simulation import make_controller

    run = log if isinstance(log, RunLog) else read_log(log)
    cfg = run.config
    with tempfile.TemporaryDirectory(prefix="replay-") as tmp:
        setup, believed, files, notes = _replay_files(run, robot, rig, Path(tmp))
        try:
            use_law = cfg["law"] if law is None else law
            controller = make_controller(
                believed,
                use_law,
                cfg["gain"],
                cfg["dt"],
                accelerate=accelerate or cfg.get("accelerate", "auto"),
                max_feature_age=cfg["max_feature_age"],
            )
            measure = Measurement(
                setup,
                cfg.get("detector", "opencv"),
                target_ids=tuple(int(i) for i in cfg.get("target_ids", ())),
                target_family=cfg.get("target_family"),
            )
            goals = _logged_goals(run)
            runner = ServoRunner(
                controller,
                _Nothing(),
                _Nothing(),
                None if goals is not None else run.s_goal,
                measure=measure,  # type: ignore[arg-type]
                camera_rate_hz=cfg["camera_rate_hz"],
                latency_s=cfg["latency_s"],
                max_skew_s=cfg["max_skew_s"],
                predict=cfg["predict"],
                # a target's goals: the logged ones (the cycle only asks whether there is a
                # source; the goals come with the features below)
                goal_source=None if goals is None else cast(Any, _LoggedGoalSource()),
            )
        except KeyError as e:
            raise LogFormatError(f"LOG {run.path}: /servo/config lacks {e}") from e
    run_q = run.q
    if setup.model.nq != setup.model.nv and run_q.shape[1:] == (setup.model.nv,):
        run_q = np.array([setup.configuration(a) for a in run_q])  # angles -> (cos, sin)
    if run_q.shape[1:] != (setup.model.nq,):
        raise LogFormatError(
            f"LOG {run.path}: its joint states have {run.q.shape[1]} joints, the robot "
            f"{setup.name} has {setup.model.nv}"
        )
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
            if goals is not None:  # and the goal the cycle took, as logged
                f = f._replace(goal=goals.get(float(run.now[k])))
            d = np.abs(f.s - run.features[k])
            if np.any(np.isfinite(d)):
                fdiff = max(fdiff, float(np.nanmax(d)))
        res = runner.cycle_output(
            run_q[k],
            f,
            float(run.now[k]),
            status == ControlStatus.STOPPED_CAMERA_FAULT,
            status == ControlStatus.STOPPED_DESYNC,
            # the reading and response stops, as recorded (their inputs are not replayed)
            Stop(ControlStatus(status), "recorded") if status in WATCH_STOPS else None,
        )
        out[k] = res.qdot
        statuses_equal += res.status.value == status
    return ReplayResult(
        run.now, run.qdot, out, fdiff, statuses_equal, use_law, cfg["law"], files, notes
    )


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
