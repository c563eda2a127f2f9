"""A meshcat server bound to the loopback interface only (run as a subprocess).

meshcat 0.3's own server binds its ZMQ socket to 127.0.0.1 but its HTTP/websocket
listener to every interface; this one binds both to 127.0.0.1. Started by
:func:`start_loopback_server`; prints ``zmq_url=...`` and ``web_url=...`` like meshcat's.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from typing import Any

from ..exceptions import ViewerError

LOOPBACK = "127.0.0.1"


def _bridge_class() -> Any:
    from meshcat.servers.zmqserver import ZMQWebSocketBridge

    class LoopbackBridge(ZMQWebSocketBridge):  # type: ignore[misc]
        """meshcat's bridge with its HTTP listener on 127.0.0.1."""

        def make_app(self) -> Any:
            app = super().make_app()
            listen = app.listen

            def listen_loopback(port: int, **kwargs: Any) -> Any:
                kwargs.pop("address", None)
                return listen(port, address=LOOPBACK, **kwargs)

            app.listen = listen_loopback
            return app

    return LoopbackBridge


def main() -> None:
    """Serve until killed."""
    bridge = _bridge_class()(host=LOOPBACK)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    try:
        bridge.run()
    except KeyboardInterrupt:
        pass


def start_loopback_server(timeout_s: float = 30.0) -> tuple[subprocess.Popen[bytes], str, str]:
    """Start the server in its own session.

    Returns:
        (process, zmq_url, web_url).

    Raises:
        ViewerError: the server exited or did not report its addresses within ``timeout_s`` [s].
    """
    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "constrained_servo.viz._server"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    if proc.stdout is None:  # cannot happen with stdout=PIPE; keeps type checkers honest
        _kill(proc)
        raise ViewerError("the meshcat server process has no stdout pipe")
    urls: dict[str, str] = {}
    deadline = time.monotonic() + timeout_s
    fd = proc.stdout.fileno()
    buf = b""
    while len(urls) < 2:
        left = deadline - time.monotonic()
        if left <= 0 or proc.poll() is not None:
            _kill(proc)
            raise ViewerError(
                f"the meshcat server did not start (exit code {proc.returncode}, "
                f"got {sorted(urls)} after {timeout_s} s)"
            )
        ready, _, _ = select.select([fd], [], [], min(left, 0.5))
        if not ready:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            continue
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            key, _, value = line.decode("utf-8", "replace").strip().partition("=")
            if key in ("zmq_url", "web_url"):
                urls[key] = value
    return proc, urls["zmq_url"], urls["web_url"]


def _kill(proc: subprocess.Popen[bytes]) -> None:
    import signal

    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()


if __name__ == "__main__":
    main()
