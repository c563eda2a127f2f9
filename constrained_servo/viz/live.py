"""Live view: animate a closed-loop run in a meshcat server on the loopback interface.

Without ``zmq_url`` the viewer starts its own meshcat server (a subprocess whose ZMQ and
HTTP/websocket sockets both listen on 127.0.0.1 only, see :mod:`._server`) and kills it in
:meth:`LiveViewer.close`; with ``zmq_url`` it connects to a
running ``meshcat-server`` (also loopback only) and leaves it running.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import time
from types import TracebackType
from typing import Any
from urllib.parse import urlparse

import numpy as np

from .._types import FloatArray
from ..exceptions import InvalidInputError, ViewerError
from ..loops.simulation import Scenario
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
from ._meshcat import meshcat
from ._server import start_loopback_server
from .replay import frame_indices, sample_animation
from .scene import ROOT, SceneBuilder, law_colors

#: Host names accepted for the meshcat server: the loopback interface only.
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
#: Node name of the live run's drawings (``constrained_servo/laws/live``).
LIVE_LAW = "live"


def check_loopback(url: str, what: str) -> str:
    """``url`` unchanged if its host is a loopback address, else :class:`InvalidInputError`."""
    host = urlparse(url).hostname
    if host not in LOOPBACK_HOSTS:
        raise InvalidInputError(
            f"the meshcat {what} must be on the loopback interface ({', '.join(LOOPBACK_HOSTS)}), "
            f"got {url!r}"
        )
    return url


class LiveViewer:
    """Shows the robot, the rig and the run so far, updated after each control cycle.

    Args:
        setup: The robot setup.
        scenario: The scenario being simulated (start and goal).
        zmq_url: A running meshcat server's ZMQ address (``tcp://127.0.0.1:6000``); None
            starts a private server.
        dt: Control period [s] used to pace the animation (default ``setup.dt``).
        realtime: Sleep so that the animation runs at the control rate.
        trail_every: Redraw the paths every this many cycles.
        image_depth: Distance of the drawn image planes from the optical centres [m].
        meshes: Robot mesh embedding, see :meth:`SceneBuilder.add_robot`.
    """

    def __init__(
        self,
        setup: RobotSetup,
        scenario: Scenario,
        zmq_url: str | None = None,
        dt: float | None = None,
        realtime: bool = True,
        trail_every: int = 10,
        image_depth: float = 0.3,
        meshes: str = "compact",
    ) -> None:
        self.setup = setup
        self.scenario = scenario
        self.dt = float(setup.dt if dt is None else dt)
        if not self.dt > 0:
            raise InvalidInputError(f"dt [s] must be > 0, got {dt}")
        if int(trail_every) < 1:
            raise InvalidInputError(f"trail_every must be >= 1, got {trail_every}")
        self.realtime = bool(realtime)
        self.trail_every = int(trail_every)
        self._proc: subprocess.Popen[bytes] | None = None
        self._closed = False
        if zmq_url is not None:
            check_loopback(zmq_url, "ZMQ address")
        self.vis = self._connect(zmq_url)
        try:
            self.url: str = check_loopback(self.vis.url(), "web URL")
            self._build_scene(image_depth, meshes)
        except BaseException:
            self.close()
            raise
        self._t0: float | None = None

    # -- server -----------------------------------------------------------------------
    def _connect(self, zmq_url: str | None) -> meshcat.Visualizer:
        quiet = io.StringIO()
        try:
            with contextlib.redirect_stdout(quiet):
                if zmq_url is None:
                    # Our server binds both ZMQ and HTTP/websocket to 127.0.0.1.
                    proc, zmq_url, _ = start_loopback_server()
                    self._proc = proc
                    check_loopback(zmq_url, "ZMQ address")
                self.zmq_url: str = zmq_url
                window = meshcat.visualizer.ViewerWindow(
                    zmq_url=zmq_url, start_server=False, server_args=[]
                )
        except (InvalidInputError, ViewerError):
            self.close()
            raise
        except Exception as e:
            self.close()
            raise ViewerError(f"could not start or reach the meshcat server: {e}") from e
        return meshcat.Visualizer(window=window)

    @property
    def owns_server(self) -> bool:
        """Whether this viewer started the meshcat server (and will stop it)."""
        return self._proc is not None

    @property
    def server_pid(self) -> int | None:
        """Process id of the private meshcat server, or None."""
        return None if self._proc is None else self._proc.pid

    # -- scene ------------------------------------------------------------------------
    def _build_scene(self, image_depth: float, meshes: str) -> None:
        setup = self.setup
        self.vis[ROOT].delete()
        self.scene = SceneBuilder(self.vis, setup, image_depth=image_depth)
        self.kin = KinematicState(setup.model, setup.tool_frame)
        self.scene.add_robot(meshes)
        self.scene.add_cameras()
        self.scene.add_floor()
        self.kin.update(self.scenario.q_start)
        start = self.kin.points_world(setup.points_tool)
        self.kin.update(self.scenario.q_goal)
        goal = self.kin.points_world(setup.points_tool)
        self.scene.add_goal(goal, setup.rig.features(goal, check=False))
        self.color = law_colors([LIVE_LAW])[LIVE_LAW]
        self.scene.add_law_markers(LIVE_LAW, self.color, len(setup.points_tool))
        self.scene.set_view(workspace=np.vstack([start, goal]))
        self.scene.set_background()
        self.scene.hide_grid()
        self.q: list[FloatArray] = []
        self.points: list[FloatArray] = []
        self.tools: list[FloatArray] = []
        self.features: list[FloatArray] = []
        self._record(self.scenario.q_start)
        self._show(redraw=False)

    def _record(self, q: FloatArray) -> None:
        self.kin.update(q)
        pts = self.kin.points_world(self.setup.points_tool)
        self.q.append(np.array(q, dtype=np.float64))
        self.points.append(pts)
        self.tools.append(self.kin.tool_position.copy())
        self.features.append(self.setup.rig.features(pts, check=False))

    def _transforms(self, k: int) -> dict[str, FloatArray]:
        T = self.scene.robot_transforms(self.q[k])
        T.update(self.scene.law_transforms(LIVE_LAW, self.points[k], self.features[k]))
        return T

    def _show(self, redraw: bool) -> None:
        self.scene.set_transforms(self._transforms(len(self.q) - 1))
        if redraw:
            self.scene.draw_law_paths(
                LIVE_LAW,
                self.color,
                np.array(self.points),
                np.array(self.tools),
                np.array(self.features),
            )

    # -- the loop ---------------------------------------------------------------------
    def on_step(self, k: int, q_next: FloatArray, output: Any) -> None:
        """Show the state after control cycle ``k`` (the ``simulate`` on_step callback).

        Args:
            k: Cycle index (0-based).
            q_next: Configuration after the cycle [rad].
            output: The cycle's ``ControlOutput`` (unused: the view shows the state).
        """
        if self._closed:
            raise ViewerError("the live viewer is closed")
        if self._t0 is None:
            self._t0 = time.monotonic()
        self._record(q_next)
        self._show(redraw=(k + 1) % self.trail_every == 0)
        if self.realtime:
            delay = self._t0 + (k + 1) * self.dt - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def finish(self) -> None:
        """Draw the complete paths and load the run as a meshcat animation (replayable)."""
        if self._closed:
            return
        self._show(redraw=True)
        anim = sample_animation(self.dt)
        for k in frame_indices(len(self.q), self.dt):
            with anim.at_frame(self.vis, int(k)) as fv:
                for path, T in self._transforms(int(k)).items():
                    fv[path].set_transform(T)
        self.vis.set_animation(anim, play=False, repetitions=1)
        self.scene.set_transforms(self._transforms(len(self.q) - 1))

    def hold(self, prompt: str = "meshcat: press Enter to stop the viewer\n") -> None:
        """Keep a private server up until Enter is pressed (interactive terminals only).

        The command line prints its results before calling this, and skips it with
        ``--no-wait``."""
        if self.owns_server and not self._closed and sys.stdin is not None and sys.stdin.isatty():
            with contextlib.suppress(EOFError, KeyboardInterrupt):
                input(prompt)

    def close(self) -> None:
        """Disconnect; stop the private server (kill its process group) if there is one."""
        if self._closed:
            return
        self._closed = True
        window = getattr(getattr(self, "vis", None), "window", None)
        sock = getattr(window, "zmq_socket", None)
        if sock is not None:
            sock.close(linger=0)
        proc, self._proc = self._proc, None
        if proc is not None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, sig)
                try:
                    proc.wait(timeout=5.0)
                    break
                except subprocess.TimeoutExpired:
                    continue
            for stream in (proc.stdout, proc.stderr):
                if stream is not None:
                    stream.close()

    def __enter__(self) -> LiveViewer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()
