"""Live meshcat viewer: loopback only, animates a run, never leaves a server behind."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from constrained_servo.cli import main
from constrained_servo.exceptions import InvalidInputError
from constrained_servo.loops.simulation import Scenario, make_controller, simulate
from constrained_servo.robot.setup import load_robot
from constrained_servo.viz import LiveViewer
from constrained_servo.viz.live import LIVE_LAW, check_loopback
from constrained_servo.viz.scene import law_path

PROC = Path("/proc")
needs_proc = pytest.mark.skipif(not (PROC / "net" / "tcp").exists(), reason="needs Linux /proc")


@pytest.fixture(scope="module")
def setup():
    return load_robot("panda")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = (PROC / str(pid) / "stat").read_text() if (PROC / str(pid)).exists() else ""
    return bool(stat) and stat.split(")")[-1].split()[0] != "Z"


def _meshcat_children() -> list[int]:
    """Processes started by this one that run meshcat's server."""
    out = []
    for d in PROC.glob("[0-9]*"):
        try:
            ppid = int((d / "stat").read_text().split(")")[-1].split()[1])
            cmd = (d / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        server = b"constrained_servo.viz._server" in cmd or b"meshcat.servers.zmqserver" in cmd
        if ppid == os.getpid() and server and _alive(int(d.name)):
            out.append(int(d.name))
    return out


def _listening_addresses(pid: int) -> list[str]:
    """Local hex addresses of the TCP sockets the process listens on (/proc/net/tcp*)."""
    inodes = set()
    for fd in (PROC / str(pid) / "fd").iterdir():
        try:
            link = os.readlink(fd)
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    addrs = []
    for table in ("tcp", "tcp6"):
        f = PROC / "net" / table
        if not f.exists():
            continue
        for line in f.read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in inodes:  # LISTEN
                addrs.append(cols[1].split(":")[0])
    return addrs


def test_check_loopback():
    assert check_loopback("tcp://127.0.0.1:6000", "x") == "tcp://127.0.0.1:6000"
    for bad in ("tcp://0.0.0.0:6000", "tcp://192.168.1.2:6000", "http://example.com/"):
        with pytest.raises(InvalidInputError):
            check_loopback(bad, "x")


def test_non_loopback_server_is_refused_before_connecting(setup):
    with pytest.raises(InvalidInputError):
        LiveViewer(setup, Scenario.from_setup(setup), zmq_url="tcp://0.0.0.0:6000")
    assert _meshcat_children() == []


@needs_proc
def test_live_viewer_animates_binds_loopback_and_cleans_up(setup):
    sc = Scenario.from_setup(setup)
    viewer = LiveViewer(setup, sc, realtime=False, trail_every=5)
    try:
        pid = viewer.server_pid
        assert pid is not None and _alive(pid)
        assert viewer.url.startswith("http://127.0.0.1:")
        addrs = _listening_addresses(pid)
        assert addrs, "the meshcat server listens on nothing"
        assert set(addrs) <= {"0100007F", "00000000000000000000000001000000"}, addrs
        # A second viewer connects to the same server and leaves it running.
        other = LiveViewer(setup, sc, zmq_url=viewer.zmq_url, realtime=False)
        assert not other.owns_server and other.server_pid is None
        other.close()
        assert _alive(pid)
        steps = 12
        trace = simulate(sc, make_controller(setup, "constrained"), steps, on_step=viewer.on_step)
        assert len(viewer.q) == steps + 1
        np.testing.assert_allclose(viewer.q[-1], trace.q[-1])
        np.testing.assert_allclose(viewer.features[-1], trace.features[-1], atol=1e-9)
        expected = viewer.scene.law_transforms(LIVE_LAW, trace.points_world[-1], trace.features[-1])
        assert f"{law_path(LIVE_LAW)}/points/0" in expected
        viewer.finish()
        viewer.hold()  # not a terminal under pytest: returns at once
    finally:
        viewer.close()
    assert not _alive(pid)
    assert _meshcat_children() == []
    viewer.close()  # idempotent


@needs_proc
def test_cli_run_meshcat_and_html(tmp_path, capsys):
    html = tmp_path / "run.html"
    assert main(["run", "--steps", "5", "--dt", "0.002", "--meshcat", "--html", str(html)]) == 0
    out = capsys.readouterr().out
    assert "meshcat: http://127.0.0.1:" in out
    assert html.is_file() and html.stat().st_size > 100_000
    assert _meshcat_children() == []
