"""The simulator process of :class:`~constrained_servo.runtime.MujocoRealtime`.

:func:`child_main` runs in a process started with the ``spawn`` method (a fresh interpreter:
MuJoCo and an EGL context do not survive a ``fork``). It builds the
:class:`~constrained_servo.world.MujocoWorld`, then serves the parent's requests on a pipe
(reset, render a goal, start the physics, start and stop the cameras, statistics, close)
while two threads of its own run the physics (kept on ``time.monotonic``, the same clock in
every process of the machine) and the rendering. Everything the control loop needs at run
time goes through shared memory (:mod:`.shm`), never through the pipe: the measured state,
the commanded velocities, the newest stereo pair.

Nothing here shares the control process's interpreter lock: the physics' Python loop at
1 kHz, the scene updates and the copies of rendered images run on this interpreter's GIL.

A failure of the physics or render thread is written to the shared error area and ends the
physics; the parent raises it as a :class:`~constrained_servo.exceptions.WorldError`. When the
parent goes away (its end of the pipe closes), this process ends too.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
import traceback
from collections import deque
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import TYPE_CHECKING, Any

import numpy as np

from .shm import Layout

if TYPE_CHECKING:
    from ..world.world import MujocoWorld

#: Physics steps run at most per wake-up: a longer stall is reported as lag, not caught up.
MAX_CATCH_UP_STEPS = 200


def describe(error: BaseException) -> tuple[str, str]:
    """(class name, message) of an exception, for the parent to raise again."""
    return type(error).__name__, str(error) or repr(error)


class SimCore:
    """The world, its physics and render threads, and the shared blocks they write."""

    def __init__(
        self,
        world: MujocoWorld,
        layout: Layout,
        buf: memoryview,
        camera_rate_hz: float,
        latency_s: float,
    ) -> None:
        from ..world.model import CAMERA_NAMES

        self.world = world
        self.state, self.command, self.stats, self.error, self.frames = layout.blocks(buf)
        self.camera_rate_hz, self.latency_s = camera_rate_hz, latency_s
        self._cam_ids = [world.model.camera(n).id for n in CAMERA_NAMES]
        self._lock = threading.Lock()  # guards the world's MjData
        self._running = threading.Event()
        self._camera_on = threading.Event()
        self._physics: threading.Thread | None = None
        self._render: threading.Thread | None = None
        self._t0 = 0.0  # clock time of simulated time 0
        self._seq = 0
        self._command_version = 0
        self.max_lag_s = 0.0
        self.missed_captures = 0
        self.render_s: deque[float] = deque(maxlen=100_000)
        self.cpu_s = {"physics": 0.0, "render": 0.0}
        self._cpu_at_start: float | None = None
        self._publish_state()

    # -- requests of the parent (its pipe) -------------------------------------------------
    def reset(self, q: Any) -> None:
        """Joint positions [rad] at rest (before start)."""
        self.world.reset(q)
        self._publish_state()

    def render_at(self, q: Any) -> tuple[Any, Any, float]:
        """Reset to ``q`` [rad] and render: (left, right, time [s])."""
        self.world.reset(q)
        self._publish_state()
        frame = self.world.render()
        return frame.left, frame.right, frame.time_s

    def start(self) -> None:
        """Start the physics in wall-clock time (idempotent)."""
        if self._running.is_set():
            return
        self._t0 = time.monotonic() - self.world.time
        self._cpu_at_start = time.process_time()
        self._running.set()
        self._physics = threading.Thread(
            target=self._guarded, args=(self._physics_loop,), name="mujoco-physics", daemon=True
        )
        self._physics.start()

    def start_camera(self) -> None:
        """Start the physics (if needed) and the render thread (idempotent)."""
        self.start()
        if self._camera_on.is_set():
            return
        self._camera_on.set()
        self._render = threading.Thread(
            target=self._guarded, args=(self._render_loop,), name="mujoco-render", daemon=True
        )
        self._render.start()

    def stop_camera(self) -> None:
        """Stop rendering (the physics runs on)."""
        self._camera_on.clear()
        if self._render is not None:
            self._render.join(timeout=5.0)
            self._render = None

    def statistics(self) -> dict[str, Any]:
        """Render times [s], CPU per thread [s], missed captures, max lag [s]."""
        cpu = dict(self.cpu_s)
        if self._cpu_at_start is not None:  # every thread of the process, Mesa's included
            cpu["sim process"] = time.process_time() - self._cpu_at_start
        return {
            "render_s": list(self.render_s),
            "cpu_s": cpu,
            "missed_captures": self.missed_captures,
            "max_lag_s": self.max_lag_s,
        }

    def crash(self, how: str) -> None:
        """Test hook: fail the physics thread ('raise') or end the process ('exit')."""
        if how == "exit":
            os._exit(3)
        self._crash = how

    def close(self) -> dict[str, Any]:
        """Stop both threads, free the world; the last statistics."""
        self.stop_camera()
        self._running.clear()
        if self._physics is not None:
            self._physics.join(timeout=5.0)
            self._physics = None
        self.world.close()
        return self.statistics()

    # -- threads ---------------------------------------------------------------------------
    _crash = ""

    def _guarded(self, loop: Any) -> None:
        try:
            loop()
        except BaseException as e:  # noqa: BLE001 -- reported to the parent through shm
            name, msg = describe(e)
            self.error.write(f"{name}: {msg}\n{traceback.format_exc(limit=4)}")
            self._running.clear()  # the state stops advancing: the parent sees the error
            self._camera_on.clear()

    def _publish_state(self) -> None:
        w = self.world
        self.state.write(
            np.concatenate(([self._t0 + w.time, w.time], w.q, w.points_world().ravel()))
        )

    def _physics_loop(self) -> None:
        world, dt = self.world, self.world.physics_dt
        cpu0 = time.thread_time()
        try:
            while self._running.is_set():
                if self._crash:
                    raise RuntimeError(f"injected failure ({self._crash})")
                version = self.command.version
                if version != self._command_version:  # a new command from the parent
                    self._command_version = version
                    qdot = self.command.read()
                    with self._lock:
                        world.command(qdot)
                lag = time.monotonic() - self._t0 - world.time
                n = min(int(lag / dt), MAX_CATCH_UP_STEPS)
                if n > 0:
                    with self._lock:
                        world.advance(n * dt)
                        self._publish_state()
                self.max_lag_s = max(self.max_lag_s, lag - n * dt)
                self.cpu_s["physics"] = time.thread_time() - cpu0
                self.stats.write(
                    np.array(
                        [
                            self.max_lag_s,
                            self.missed_captures,
                            self.cpu_s["physics"],
                            self.cpu_s["render"],
                        ]
                    )
                )
                time.sleep(dt)
        finally:
            self.cpu_s["physics"] = time.thread_time() - cpu0

    def _render_loop(self) -> None:
        from ..world._gl import make_renderer

        cpu0 = time.thread_time()
        rig = self.world.rig
        # renderers of this thread: an OpenGL context is current in one thread
        renderers = [
            make_renderer(self.world.model, c.height, c.width) for c in (rig.left, rig.right)
        ]
        period = 1.0 / self.camera_rate_hz
        start = time.monotonic()
        k = 0
        try:
            while self._camera_on.is_set():
                _sleep_until(start + k * period)
                if not self._camera_on.is_set():
                    break
                w0 = time.monotonic()
                with self._lock:  # the scene snapshot; rendering itself runs without the lock
                    for r, cam_id in zip(renderers, self._cam_ids):
                        r.update_scene(self.world.data, camera=cam_id)
                    t_capture = self._t0 + self.world.time
                images = [r.render() for r in renderers]
                for img in images:
                    # the frame number in pixel (0, 0)'s low bits: a still, noise-free scene
                    # would repeat byte for byte, which the runtime takes for a frozen driver
                    img[0, 0, 0] = (img[0, 0, 0] & 0xF0) | (self._seq + 1) % 16
                self.render_s.append(time.monotonic() - w0)
                _sleep_until(t_capture + self.latency_s)
                self._seq += 1
                self.frames.publish(self._seq, t_capture, t_capture, images[0], images[1])
                due = math.floor((time.monotonic() - start) / period) + 1
                self.missed_captures += max(due - (k + 1), 0)
                k = max(k + 1, due)
                self.cpu_s["render"] = time.thread_time() - cpu0
        finally:
            for r in renderers:
                r.close()
            self.cpu_s["render"] = time.thread_time() - cpu0


def _sleep_until(t: float) -> None:
    remaining = t - time.monotonic()
    if remaining > 0:
        time.sleep(remaining)


def child_main(
    conn: Connection,
    shm_name: str,
    layout: Layout,
    setup: Any,
    rig: Any,
    camera_rate_hz: float,
    latency_s: float,
    nice: int,
    render_threads: int | None,
    target: Any = None,
) -> None:
    """The simulator process: build the world, then serve the parent's requests.

    Args:
        conn: This end of the request pipe: ``(name, args)`` in, ``("ok", result)`` or
            ``("error", (class name, message))`` out.
        shm_name: Name of the shared segment the parent created (:class:`.shm.Layout`).
        layout: Its layout.
        setup, rig: The robot setup and the true rig, as :class:`MujocoWorld` takes them.
        camera_rate_hz: Frame rate [Hz]; latency_s: transport latency [s].
        nice: Niceness added to this process (the control process keeps the priority).
        render_threads: Threads of Mesa's software rasteriser (``LP_NUM_THREADS``), None:
            Mesa's default (one per core).
        target: A tagged target the world places (a
            :class:`~constrained_servo.robot.target.TargetSpec`), or None.
    """
    # Ctrl-C reaches the whole process group: the parent decides when this process ends
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if render_threads is not None:  # read when the first GL context is made
        os.environ["LP_NUM_THREADS"] = str(int(render_threads))
    if nice and hasattr(os, "nice"):
        try:
            os.nice(nice)
        except OSError:  # not allowed: run at the parent's priority
            pass
    shm = SharedMemory(name=shm_name)
    core: SimCore | None = None
    try:
        try:
            from ..world import MujocoWorld

            buf = shm.buf
            assert buf is not None  # an open segment
            core = SimCore(
                MujocoWorld(setup, rig, target=target), layout, buf, camera_rate_hz, latency_s
            )
        except BaseException as e:  # noqa: BLE001 -- sent to the parent, raised there
            conn.send(("error", describe(e)))
            return
        conn.send(("ok", {"physics_dt": core.world.physics_dt}))
        while True:
            try:
                name, args = conn.recv()
            except (EOFError, OSError):  # the parent is gone: nothing to serve any more
                break
            try:
                result = getattr(core, name)(*args)
            except BaseException as e:  # noqa: BLE001
                conn.send(("error", describe(e)))
            else:
                conn.send(("ok", result))
            if name == "close":
                core = None
                break
    finally:
        if core is not None:
            try:
                core.close()
            except BaseException:  # noqa: BLE001 -- leaving anyway
                pass
        del core
        try:
            shm.close()
        except BufferError:  # views still held by a thread: the mapping ends with the process
            pass
