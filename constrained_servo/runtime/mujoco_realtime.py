"""The MuJoCo world in wall-clock time: the hardware-in-the-loop stand-in of the runtime.

:class:`MujocoRealtime` runs a :class:`~constrained_servo.world.MujocoWorld` in its own
thread, its physics (the robot file's step, 1 kHz for the shipped robots) kept on
``time.monotonic``, and renders both cameras in another thread at the camera rate. A frame
shows the state at its capture time and becomes available ``latency_s`` after it (or when
rendering ends, if later), like a real camera's transfer. :attr:`MujocoRealtime.camera` is a
:class:`~constrained_servo.runtime.interfaces.StereoCamera`, :attr:`MujocoRealtime.robot` a
:class:`~constrained_servo.runtime.interfaces.Robot`; :meth:`MujocoRealtime.points_world`
gives the truth, for metrics only.

Rendering has no sensor noise, so a still arm would give byte-identical frames, which the
runtime refuses as a frozen driver's
(:class:`~constrained_servo.vision.frames.FrameAge`); each frame carries its number in the low
four bits of its first pixel's red channel instead, a change no tag detector sees.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import InvalidInputError, WorldError
from ..robot.setup import RobotSetup
from .interfaces import JointReading, StampedStereoFrame
from .watchdog import Clock, Sleep

FloatArray = NDArray[np.float64]

#: Default transport latency of the simulated cameras [s] (on top of the rendering time).
DEFAULT_LATENCY_S = 0.005
#: Physics steps run at most per wake-up: a longer stall is reported as lag, not caught up.
MAX_CATCH_UP_STEPS = 200


class MujocoRealtime:
    """A simulated arm and stereo rig running in wall-clock time.

    Args:
        setup: The robot setup (its rig is the rendering rig unless ``rig`` is given).
        camera_rate_hz: Frame rate of both cameras [Hz].
        latency_s: Transport latency from capture to availability [s].
        rig: The true rig to render with (default ``setup.rig``).
        clock: Monotonic clock [s] of every stamp.
        sleep: Sleep function [s].

    Raises:
        WorldError, RenderError: As :class:`~constrained_servo.world.MujocoWorld`.
    """

    def __init__(self, setup: RobotSetup, camera_rate_hz: float = 30.0,
                 latency_s: float = DEFAULT_LATENCY_S, rig: Any = None,
                 clock: Clock = time.monotonic, sleep: Sleep = time.sleep) -> None:
        if not (math.isfinite(camera_rate_hz) and camera_rate_hz > 0):
            raise InvalidInputError(
                f"camera rate [Hz] must be finite and > 0, got {camera_rate_hz}"
            )
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise InvalidInputError(f"latency [s] must be finite and >= 0, got {latency_s}")
        from ..world import MujocoWorld
        from ..world.model import CAMERA_NAMES

        self.world = MujocoWorld(setup, rig)
        self.setup = setup
        self.camera_rate_hz, self.latency_s = float(camera_rate_hz), float(latency_s)
        self.clock, self.sleep = clock, sleep
        self._cam_ids = [self.world.model.camera(n).id for n in CAMERA_NAMES]
        self._lock = threading.Lock()  # guards the world's MjData
        self._running = threading.Event()
        self._camera_on = threading.Event()
        self._physics: threading.Thread | None = None
        self._render: threading.Thread | None = None
        self._t0 = 0.0  # clock time of simulated time 0
        self._latest: StampedStereoFrame | None = None
        self._seq = 0
        self._render_error: BaseException | None = None
        self.max_lag_s = 0.0
        """Largest lag of the physics behind the wall clock at a wake-up [s]."""
        self.render_s: deque[float] = deque(maxlen=100_000)
        """Wall-clock time of the last stereo renders [s]."""
        self.missed_captures = 0
        """Capture slots skipped because rendering took longer than a camera period."""
        self.thread_cpu_s: dict[str, float] = {}
        """CPU time per thread [s] ('physics', 'render')."""
        self.camera = _RealtimeCamera(self)
        self.robot = _RealtimeRobot(self)

    # -- before the start ----------------------------------------------------------------
    def render_at(self, q: ArrayLike) -> Any:
        """Reset the world to ``q`` [rad] and render a frame (the goal images); before start."""
        if self._running.is_set():
            raise WorldError("render_at() needs a stopped world: call it before start()")
        self.world.reset(q)
        return self.world.render()

    def reset(self, q: ArrayLike) -> None:
        """Joint positions ``q`` [rad], at rest; before start."""
        if self._running.is_set():
            raise WorldError("reset() needs a stopped world: call it before start()")
        self.world.reset(q)

    # -- running -------------------------------------------------------------------------
    def start(self) -> None:
        """Start the physics in wall-clock time (idempotent)."""
        if self._running.is_set():
            return
        self._t0 = self.clock() - self.world.time
        self._running.set()
        self._physics = threading.Thread(target=self._physics_loop, name="mujoco-physics",
                                         daemon=True)
        self._physics.start()

    def _physics_loop(self) -> None:
        world, dt = self.world, self.world.physics_dt
        cpu0 = time.thread_time()
        try:
            while self._running.is_set():
                lag = self.clock() - self._t0 - world.time
                n = min(int(lag / dt), MAX_CATCH_UP_STEPS)
                if n > 0:
                    with self._lock:
                        world.advance(n * dt)
                self.max_lag_s = max(self.max_lag_s, lag - n * dt)
                self.sleep(dt)
        finally:
            self.thread_cpu_s["physics"] = time.thread_time() - cpu0

    def start_camera(self) -> None:
        """Start the world (if needed) and the cameras (idempotent)."""
        self.start()
        if self._camera_on.is_set():
            return
        self._camera_on.set()
        self._render = threading.Thread(target=self._render_loop, name="mujoco-render",
                                        daemon=True)
        self._render.start()

    def stop_camera(self) -> None:
        """Stop rendering (the physics runs on)."""
        self._camera_on.clear()
        if self._render is not None:
            self._render.join(timeout=5.0)
            self._render = None

    def _render_loop(self) -> None:
        from ..world._gl import make_renderer

        cpu0 = time.thread_time()
        rig = self.world.rig
        # renderers of this thread: an OpenGL context is current in one thread
        renderers = [make_renderer(self.world.model, c.height, c.width)
                     for c in (rig.left, rig.right)]
        period = 1.0 / self.camera_rate_hz
        start = self.clock()
        k = 0
        try:
            while self._camera_on.is_set():
                self._sleep_until(start + k * period)
                if not self._camera_on.is_set():
                    break
                w0 = self.clock()
                with self._lock:  # the scene snapshot; rendering itself runs without the lock
                    for r, cam_id in zip(renderers, self._cam_ids):
                        r.update_scene(self.world.data, camera=cam_id)
                    t_capture = self._t0 + self.world.time
                images = [r.render() for r in renderers]
                for img in images:
                    # the frame number in pixel (0, 0)'s low bits: a still, noise-free scene
                    # would repeat byte for byte, which the runtime takes for a frozen driver
                    img[0, 0, 0] = (img[0, 0, 0] & 0xF0) | (self._seq + 1) % 16
                self.render_s.append(self.clock() - w0)
                self._sleep_until(t_capture + self.latency_s)
                self._seq += 1
                self._latest = StampedStereoFrame(images[0], images[1], t_capture, t_capture,
                                                  self._seq)
                due = math.floor((self.clock() - start) / period) + 1
                self.missed_captures += max(due - (k + 1), 0)
                k = max(k + 1, due)
        except BaseException as e:  # noqa: BLE001 -- reported through latest()
            self._render_error = e
        finally:
            for r in renderers:
                r.close()
            self.thread_cpu_s["render"] = time.thread_time() - cpu0

    def _sleep_until(self, t: float) -> None:
        remaining = t - self.clock()
        if remaining > 0:
            self.sleep(remaining)

    def latest(self) -> StampedStereoFrame | None:
        """The newest available frame (None before the first)."""
        if self._render_error is not None:
            raise WorldError(f"the render thread failed: {self._render_error}")
        return self._latest

    def read(self) -> JointReading:
        """Encoder readings [rad] and the time of the state they show [s]."""
        with self._lock:
            return JointReading(self.world.q, self._t0 + self.world.time)

    def command(self, qdot: ArrayLike) -> None:
        """Joint velocities [rad/s], applied from the next physics step."""
        with self._lock:
            self.world.command(qdot)

    def points_world(self) -> FloatArray:
        """The true control points (m, 3) [m] (metrics only)."""
        with self._lock:
            return self.world.points_world()

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self.world.time

    def close(self) -> None:
        """Stop the threads and free the world."""
        self.stop_camera()
        self._running.clear()
        if self._physics is not None:
            self._physics.join(timeout=5.0)
            self._physics = None
        self.world.close()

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
        self._sim.command(np.zeros(self._sim.world.nv))
