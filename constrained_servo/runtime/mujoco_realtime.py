"""The MuJoCo world in wall-clock time: the hardware-in-the-loop stand-in of the runtime.

:class:`MujocoRealtime` runs a :class:`~constrained_servo.world.MujocoWorld` in a process of
its own (:mod:`.sim_process`, started with ``spawn``): its physics (the robot file's step,
1 kHz for the shipped robots) kept on ``time.monotonic``, and both cameras rendered at the
camera rate. A frame shows the state at its capture time and becomes available
``latency_s`` after it (or when rendering ends, if later), like a real camera's transfer.
:attr:`MujocoRealtime.camera` is a
:class:`~constrained_servo.runtime.interfaces.StereoCamera`, :attr:`MujocoRealtime.robot` a
:class:`~constrained_servo.runtime.interfaces.Robot`; :meth:`MujocoRealtime.points_world`
gives the truth, for metrics only.

Why a process: the physics loop (Python at 1 kHz), the scene updates and the image copies
would otherwise share the control loop's interpreter lock, and on two cores that alone made
a 500 Hz loop miss a third of its deadlines. The control process only reads and writes
shared memory (:mod:`.shm`, seqlocks: neither side waits for the other): ``read()`` the
state, ``command()`` the velocities, ``latest()`` the newest stereo pair (copied once per new
pair). Requests that are not time-critical (reset, goal images, start, stop, statistics) go
through a pipe.

The simulator process is started with ``spawn``, which imports the main module again in the
child: a script that builds a :class:`MujocoRealtime` at top level needs the usual
``if __name__ == "__main__":`` guard (the ``constrained-servo`` command and pytest have it).

Rendering has no sensor noise, so a still arm would give byte-identical frames, which the
runtime refuses as a frozen driver's
(:class:`~constrained_servo.vision.frames.FrameAge`); each frame carries its number in the low
four bits of its first pixel's red channel instead, a change no tag detector sees.
"""

from __future__ import annotations

import math
import multiprocessing
import threading
import time
import weakref
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import exceptions
from ..exceptions import (
    ConstrainedServoError,
    InvalidInputError,
    NonFiniteError,
    ShapeError,
    WorldError,
)
from ..robot.setup import RobotSetup
from ..robot.target import TargetSpec
from .interfaces import JointReading, StampedStereoFrame
from .shm import Layout, end_child
from .sim_process import MAX_CATCH_UP_STEPS, child_main
from .watchdog import Clock, Sleep

FloatArray = NDArray[np.float64]

__all__ = ["DEFAULT_LATENCY_S", "DEFAULT_NICE", "MAX_CATCH_UP_STEPS", "MujocoRealtime"]

#: Default transport latency of the simulated cameras [s] (on top of the rendering time).
DEFAULT_LATENCY_S = 0.005
#: Niceness added to the simulator process: the control process wins a contended core.
DEFAULT_NICE = 5
#: Longest wait for the simulator process to build its world [s] (imports included).
START_TIMEOUT_S = 120.0
#: Longest wait for any other request [s].
REQUEST_TIMEOUT_S = 30.0


def _raise_from_child(name: str, message: str) -> ConstrainedServoError:
    """The project's exception the child reported (by class name), else a WorldError."""
    cls = getattr(exceptions, name, None)
    if isinstance(cls, type) and issubclass(cls, ConstrainedServoError):
        return cls(message)
    return WorldError(f"the simulator process failed: {name}: {message}")


class MujocoRealtime:
    """A simulated arm and stereo rig running in wall-clock time, in a process of its own.

    Args:
        setup: The robot setup (its rig is the rendering rig unless ``rig`` is given).
        camera_rate_hz: Frame rate of both cameras [Hz].
        latency_s: Transport latency from capture to availability [s].
        rig: The true rig to render with (default ``setup.rig``).
        clock: Must be ``time.monotonic``: the simulator process stamps on it (the same
            clock in every process of the machine).
        sleep: Unused (kept for compatibility): the simulator process sleeps on its own.
        nice: Niceness added to the simulator process (0: none).
        render_threads: Threads of Mesa's software rasteriser in the simulator process
            (``LP_NUM_THREADS``); None: Mesa's default, one per core.
        target: A tagged target placed in the world at its ``world_T_target`` (built in the
            simulator process with the world), or None.

    Raises:
        WorldError, RenderError: As :class:`~constrained_servo.world.MujocoWorld`, raised
            here when the simulator process cannot build its world.
    """

    def __init__(
        self,
        setup: RobotSetup,
        camera_rate_hz: float = 30.0,
        latency_s: float = DEFAULT_LATENCY_S,
        rig: Any = None,
        clock: Clock = time.monotonic,
        sleep: Sleep = time.sleep,
        *,
        nice: int = DEFAULT_NICE,
        render_threads: int | None = None,
        target: TargetSpec | None = None,
    ) -> None:
        if not (math.isfinite(camera_rate_hz) and camera_rate_hz > 0):
            raise InvalidInputError(
                f"camera rate [Hz] must be finite and > 0, got {camera_rate_hz}"
            )
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise InvalidInputError(f"latency [s] must be finite and >= 0, got {latency_s}")
        if clock is not time.monotonic:
            raise InvalidInputError(
                "MujocoRealtime stamps on time.monotonic (its simulator "
                "process cannot share another clock)"
            )
        if render_threads is not None and int(render_threads) < 1:
            raise InvalidInputError(f"render_threads must be >= 1, got {render_threads}")
        self.setup = setup
        self.target = target
        """The target in the world (None: none)."""
        self.rig = setup.rig if rig is None else rig
        self.camera_rate_hz, self.latency_s = float(camera_rate_hz), float(latency_s)
        self.clock, self.sleep = clock, sleep
        self.nq, self.nv = setup.model.nq, setup.model.nv
        self.layout = Layout(
            self.nq,
            self.nv,
            len(setup.points_tool),
            (
                (self.rig.left.width, self.rig.left.height),
                (self.rig.right.width, self.rig.right.height),
            ),
        )
        self._shm = SharedMemory(create=True, size=self.layout.nbytes)
        buf = self._shm.buf
        assert buf is not None  # an open segment
        self._state, self._command, self._stats, self._error, self._frames = self.layout.blocks(buf)
        ctx = multiprocessing.get_context("spawn")  # MuJoCo/EGL do not survive a fork
        self._conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(
            target=child_main,
            name="mujoco-realtime",
            daemon=True,
            args=(
                child_conn,
                self._shm.name,
                self.layout,
                setup,
                rig,
                self.camera_rate_hz,
                self.latency_s,
                int(nice),
                render_threads,
                target,
            ),
        )
        # from here on the child and the segment are released however this object ends
        self._finalizer = weakref.finalize(self, end_child, self._proc, self._shm, self._conn)
        self._rpc_lock = threading.Lock()
        self._started = self._closed = False
        self._last_frame: StampedStereoFrame | None = None
        self._last_points: FloatArray = np.zeros((len(setup.points_tool), 3))
        self._last_command: FloatArray = np.zeros(self.nv)  # kept for after close()
        self._last_stats: dict[str, Any] = {
            "render_s": [],
            "cpu_s": {},
            "missed_captures": 0,
            "max_lag_s": 0.0,
        }
        try:
            self._proc.start()
            child_conn.close()
            self.physics_dt = float(
                self._call("__init__", timeout=START_TIMEOUT_S, send=False)["physics_dt"]
            )
        except BaseException:
            self.close()
            raise
        self.camera = _RealtimeCamera(self)
        self.robot = _RealtimeRobot(self)

    # -- the pipe ------------------------------------------------------------------------
    def _call(
        self, name: str, *args: Any, timeout: float = REQUEST_TIMEOUT_S, send: bool = True
    ) -> Any:
        """Send request ``name(*args)`` to the child and return its result."""
        with self._rpc_lock:
            try:
                if send:
                    self._conn.send((name, args))
                if not self._conn.poll(timeout):
                    raise WorldError(
                        f"the simulator process did not answer {name!r} within {timeout:g} s"
                    )
                kind, payload = self._conn.recv()
            except (EOFError, OSError) as e:  # the child is gone (a broken pipe included)
                self._proc.join(timeout=1.0)
                raise WorldError(
                    f"the simulator process ended (exit code "
                    f"{self._proc.exitcode}) during {name!r}" + self._child_message()
                ) from e
        if kind == "error":
            raise _raise_from_child(*payload)
        return payload

    def _child_message(self) -> str:
        msg = self._error.read() if not self._closed else None
        return "" if msg is None else f": {msg}"

    def check(self) -> None:
        """Raise if the simulator process failed or ended.

        Raises:
            WorldError: The child's physics or render thread failed (its message), or the
                process is gone (its exit code).
        """
        msg = self._error.read() if not self._closed else None
        if msg is not None:
            raise WorldError(f"the simulator process failed: {msg}")
        if self._closed:
            raise WorldError("the simulator was closed")
        if not self._proc.is_alive():
            raise WorldError(f"the simulator process ended (exit code {self._proc.exitcode})")

    # -- before the start ----------------------------------------------------------------
    def render_at(self, q: ArrayLike) -> Any:
        """Reset the world to ``q`` [rad] and render a frame (the goal images); before start."""
        from ..world import StereoFrame

        if self._started:
            raise WorldError("render_at() needs a stopped world: call it before start()")
        left, right, t = self._call("render_at", np.asarray(q, float))
        return StereoFrame(left, right, t)

    def reset(self, q: ArrayLike) -> None:
        """Joint positions ``q`` [rad], at rest; before start."""
        if self._started:
            raise WorldError("reset() needs a stopped world: call it before start()")
        self._call("reset", np.asarray(q, float))

    # -- running -------------------------------------------------------------------------
    def start(self) -> None:
        """Start the physics in wall-clock time (idempotent)."""
        if not self._started:
            self._call("start")
            self._started = True

    def start_camera(self) -> None:
        """Start the world (if needed) and the cameras (idempotent)."""
        self._call("start_camera")
        self._started = True

    def stop_camera(self) -> None:
        """Stop rendering (the physics runs on); nothing to do once the child is gone."""
        if not self._closed and self._proc.is_alive():
            self._call("stop_camera")

    def latest(self) -> StampedStereoFrame | None:
        """The newest available frame (None before the first); copied once per new pair.

        Raises:
            WorldError: The simulator process failed or ended.
        """
        self.check()
        if self._frames.newest_seq() == (0 if self._last_frame is None else self._last_frame.seq):
            return self._last_frame
        got = self._frames.read()
        if got is None:
            return None
        seq, t_left, t_right, left, right = got
        self._last_frame = StampedStereoFrame(left, right, t_left, t_right, seq)
        return self._last_frame

    def read(self) -> JointReading:
        """Encoder readings [rad] and the time of the state they show [s].

        Raises:
            WorldError: The simulator process failed or ended.
        """
        self.check()
        v = self._state.read()
        return JointReading(v[2 : 2 + self.nq], float(v[0]))

    def command(self, qdot: ArrayLike) -> None:
        """Joint velocities [rad/s], applied from the simulator's next physics wake-up.

        Raises:
            ShapeError, NonFiniteError: A wrong velocity vector (nothing is sent).
            WorldError: The simulator process failed or ended (the command was written).
        """
        v = np.asarray(qdot, dtype=float)
        if v.shape != (self.nv,):
            raise ShapeError(f"qdot must have shape ({self.nv},), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise NonFiniteError(f"qdot must be finite, got {v.tolist()}")
        if not self._closed:
            self._command.write(v)
        self.check()

    def hold(self) -> None:
        """Command zero velocity; never raises (a failed simulator's arm is not moving)."""
        if not self._closed:
            self._command.write(np.zeros(self.nv))

    def commanded(self) -> FloatArray:
        """The velocities last written for the simulator [rad/s] (zero before any)."""
        if self._closed:
            return self._last_command
        return self._command.read()

    def points_world(self) -> FloatArray:
        """The true control points (m, 3) [m] at the last state (metrics only)."""
        if self._closed:
            return self._last_points
        return self._state.read()[2 + self.nq :].reshape(-1, 3)

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return float(self._state.read()[1]) if not self._closed else math.nan

    # -- what the simulator measured ---------------------------------------------------------
    def _live_stat(self, i: int, key: str) -> Any:
        return self._stats.read()[i] if not self._closed else self._last_stats[key]

    @property
    def max_lag_s(self) -> float:
        """Largest lag of the physics behind the wall clock at a wake-up [s]."""
        return float(self._live_stat(0, "max_lag_s"))

    @property
    def missed_captures(self) -> int:
        """Capture slots skipped because rendering took longer than a camera period."""
        return int(self._live_stat(1, "missed_captures"))

    def statistics(self) -> dict[str, Any]:
        """The child's render times, CPU per thread and process [s], counters (kept after
        :meth:`close`)."""
        if not self._closed and self._proc.is_alive():
            self._last_stats = self._call("statistics")
        return self._last_stats

    @property
    def render_s(self) -> list[float]:
        """Wall-clock time of the stereo renders [s]."""
        return list(self.statistics()["render_s"])

    @property
    def thread_cpu_s(self) -> dict[str, float]:
        """CPU time [s] of the simulator: 'physics' and 'render' threads, 'sim process'."""
        return dict(self.statistics()["cpu_s"])

    # -- the end -------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the threads, end the simulator process and free the shared memory
        (idempotent; also run when this object is collected or the interpreter exits)."""
        if self._closed:
            return
        try:
            self._last_points = self.points_world()
            self._last_command = self._command.read()
            if self._proc.is_alive():
                self._last_stats = self._call("close", timeout=10.0)
        except (ConstrainedServoError, ValueError):  # a failed child: ended below anyway
            pass
        finally:
            self._closed = True
            # the views into the segment go first: a mapping with live views cannot close
            del self._state, self._command, self._stats, self._error, self._frames
            self._finalizer()

    def stop(self) -> None:
        """The same as :meth:`close`."""
        self.close()

    @property
    def alive(self) -> bool:
        """Whether the simulator process is running."""
        return self._proc.is_alive()

    def __enter__(self) -> MujocoRealtime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _RealtimeCamera:
    """The :class:`StereoCamera` of a :class:`MujocoRealtime`."""

    def __init__(self, sim: MujocoRealtime) -> None:
        self._sim = sim

    def start(self) -> None:
        self._sim.start_camera()

    def latest(self) -> StampedStereoFrame | None:
        return self._sim.latest()

    def stop(self) -> None:
        self._sim.stop_camera()


class _RealtimeRobot:
    """The :class:`Robot` of a :class:`MujocoRealtime` (starts the physics on first use)."""

    def __init__(self, sim: MujocoRealtime) -> None:
        self._sim = sim

    def read(self) -> JointReading:
        self._sim.start()
        return self._sim.read()

    def command(self, qdot: ArrayLike) -> None:
        self._sim.command(qdot)

    def stop(self) -> None:
        self._sim.hold()
