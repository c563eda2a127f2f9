"""The runtime's processes: the simulator (MujocoRealtime) and the detection worker.

Wall-clock runs use light rates (100 Hz control, 10 Hz cameras) and assert on what the loop
decided (statuses, commands, errors), never on how fast the machine was.
"""

from __future__ import annotations

import functools
import multiprocessing
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import no_gl
from runtime_fakes import CycleRecorder

from constrained_servo import make_controller
from constrained_servo.exceptions import DeviceError, RenderError, ShapeError, WorldError
from constrained_servo.loops.image_loop import Measurement
from constrained_servo.runtime import MujocoRealtime, ServoRunner
from constrained_servo.runtime.detection_process import ProcessMeasure


def _segment_exists(name: str) -> bool:
    return (Path("/dev/shm") / name.lstrip("/")).exists()


def _sizes(setup):
    return (
        (setup.rig.left.width, setup.rig.left.height),
        (setup.rig.right.width, setup.rig.right.height),
    )


def _sim(setup, **kw) -> MujocoRealtime:
    try:
        return MujocoRealtime(setup, **kw)
    except RenderError as e:
        no_gl(e)
        raise


@pytest.fixture(scope="module")
def frames(panda):
    """Rendered pairs along a short motion, and the goal features."""
    with _sim(panda) as sim:
        goal = Measurement(panda)(sim.render_at(panda.q_goal))[0]
        out = [sim.render_at(panda.q_start + 0.02 * k) for k in range(4)]
    return out, goal


def test_stop_leaves_no_child_and_no_shared_memory(panda):
    sim = _sim(panda, camera_rate_hz=20.0)
    name, proc = sim._shm.name, sim._proc
    assert proc.is_alive() and _segment_exists(name)
    sim.camera.start()
    t0 = time.monotonic()
    while sim.camera.latest() is None and time.monotonic() - t0 < 30.0:
        time.sleep(0.01)
    frame = sim.camera.latest()
    assert frame is not None and frame.left.shape == (480, 640, 3)
    assert frame.t_left <= time.monotonic()  # stamped on this process's clock
    q0 = sim.robot.read().q
    sim.robot.command(np.full(sim.nv, 0.2))
    time.sleep(0.3)
    assert np.all(sim.robot.read().q > q0)  # the child applied the command
    sim.robot.stop()
    assert not sim.commanded().any()
    with pytest.raises(ShapeError):
        sim.robot.command(np.zeros(3))
    sim.camera.stop()
    sim.stop()
    assert not proc.is_alive() and proc not in multiprocessing.active_children()
    assert not _segment_exists(name)
    sim.close()  # idempotent
    assert not sim.commanded().any()


def test_a_failing_physics_thread_is_a_world_error(panda):
    with _sim(panda) as sim:
        sim.robot.read()
        sim._call("crash", "raise")
        t0 = time.monotonic()
        with pytest.raises(WorldError, match="injected failure"):  # noqa: PT012
            while time.monotonic() - t0 < 10.0:
                sim.robot.read()
                time.sleep(0.01)
        with pytest.raises(WorldError, match="injected failure"):
            sim.camera.latest()
        sim.robot.stop()  # never raises: the arm is held
        assert not sim.commanded().any()


def _runner(panda, sim, measure, goal, **kw):
    ctrl = make_controller(panda, "constrained", 2.5, 0.01, accelerate="numpy")
    return ServoRunner(
        ctrl,
        sim.camera,
        sim.robot,
        goal,
        measure=measure,
        camera_rate_hz=10.0,
        latency_s=0.005 + 0.2,
        **kw,
    )


def test_a_crash_of_the_simulator_ends_the_run_with_the_projects_error(panda, frames):
    _, goal = frames
    with _sim(panda, camera_rate_hz=10.0) as sim:
        sim.reset(panda.q_start)
        runner = _runner(panda, sim, Measurement(panda), goal, fault_after=3)

        def crash():
            with pytest.raises(WorldError):  # the child ends without answering
                sim._call("crash", "exit")

        timer = threading.Timer(1.5, crash)
        timer.start()
        with pytest.raises(DeviceError, match="3 times in a row") as info:
            runner.run(30.0)
        timer.join()
        assert isinstance(info.value.__cause__, WorldError)
        assert "ended" in str(info.value.__cause__)
        assert not sim.alive
        assert not sim.commanded().any()  # the last command written is zero
        assert runner.statuses.get("ok", 0) > 0  # it did servo before the crash
    assert not _segment_exists(sim._shm.name)


def test_a_frozen_simulated_camera_stops_the_arm(panda, frames):
    _, goal = frames
    rec = CycleRecorder()
    records = rec.records

    with (
        _sim(panda, camera_rate_hz=10.0) as sim,
        ProcessMeasure(functools.partial(Measurement, panda), _sizes(panda)) as worker,
    ):
        sim.reset(panda.q_start)
        runner = _runner(panda, sim, worker, goal, recorder=rec)
        timer = threading.Timer(2.0, sim.stop_camera)  # no new frame from then on
        timer.start()
        summary = runner.run(3.5)
        timer.join()
    assert summary.stops.get("stopped-stale", 0) > 0 and summary.frames > 0
    moving = [r for r in records if r.qdot.any()]
    assert moving, "the arm never moved before the freeze"
    last_stamp = max(r.stamp for r in records if r.seq >= 0)
    assert all(not r.qdot.any() for r in records if r.now - last_stamp > runner.max_feature_age)
    assert not records[-1].qdot.any() and not sim.commanded().any()


def test_the_detection_process_gives_the_in_process_features(panda, frames):
    pairs, _ = frames
    local = Measurement(panda)
    with ProcessMeasure(functools.partial(Measurement, panda), _sizes(panda)) as worker:
        name, proc = worker._shm.name, worker._proc
        for f in pairs:  # the same trackers' states, the same order: identical results
            s_local, v_local = local(f)
            s, v = worker(f)
            np.testing.assert_array_equal(s, s_local)
            np.testing.assert_array_equal(v, v_local)
        grey = type(pairs[0])(pairs[0].left[..., 1].copy(), pairs[0].right[..., 1].copy(), 0.0)
        local.reset()
        worker.reset()
        np.testing.assert_array_equal(worker(grey)[0], local(grey)[0])
        with pytest.raises(ShapeError):
            worker(type(grey)(np.zeros((2000, 2000, 3), np.uint8), grey.right, 0.0))
        proc.kill()
        proc.join()
        with pytest.raises(DeviceError, match="detection process ended"):
            worker(pairs[0])
        with pytest.raises(DeviceError):  # and every later pair, without waiting
            worker(pairs[0])
    assert not proc.is_alive() and not _segment_exists(name)


def test_a_worker_whose_factory_fails_raises_the_projects_error(panda):
    from constrained_servo.exceptions import InvalidInputError

    with pytest.raises(InvalidInputError, match="unknown detector"):
        ProcessMeasure(functools.partial(Measurement, panda, "nonsense"), _sizes(panda))


def test_a_writer_stopped_mid_write_leaves_the_previous_values_readable():
    from constrained_servo.runtime.shm import SeqBlock

    buf = memoryview(bytearray(SeqBlock.nbytes(3)))
    block = SeqBlock(buf, 0, 3)
    assert block.version == 0 and not block.read().any()
    block.write(np.array([1.0, 2.0, 3.0]))
    block.write(np.array([4.0, 5.0, 6.0]))
    assert block.version == 2
    # the writer starts the next write and stops there (preempted, or dead)
    k = 1 - int(block._latest[0])
    block._copies[k][0][0] += 1
    block._copies[k][1][:] = np.nan
    np.testing.assert_array_equal(block.read(), [4.0, 5.0, 6.0])
    assert block.version == 2  # the unfinished write does not count


_ORPHAN = """
import functools, os, signal, sys, time
from constrained_servo import load_robot
from constrained_servo.loops.image_loop import Measurement
from constrained_servo.runtime import MujocoRealtime
from constrained_servo.runtime.detection_process import ProcessMeasure

if __name__ == "__main__":
    setup = load_robot("panda")
    sim = MujocoRealtime(setup)
    worker = ProcessMeasure(functools.partial(Measurement, setup), ((640, 480), (640, 480)))
    sim.camera.start()
    print(sim._proc.pid, worker._proc.pid, sim._shm.name, worker._shm.name, flush=True)
    if sys.argv[1] == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    # else: the interpreter exits with both still open
"""


@pytest.mark.parametrize("how", ["exit", "kill"])
def test_the_children_end_with_their_parent(tmp_path, how, panda):
    import os
    import subprocess
    import sys

    _sim(panda).close()  # skips without OpenGL
    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run(
        [sys.executable, str(script), how], capture_output=True, text=True, env=env, timeout=300
    ).stdout.split()
    assert len(out) == 4, out
    pids, names = [int(p) for p in out[:2]], out[2:]

    def gone() -> bool:
        alive = []
        for pid in pids:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                continue
            alive.append(pid)
        return not alive and not any(_segment_exists(n) for n in names)

    t0 = time.monotonic()
    while not gone() and time.monotonic() - t0 < 30.0:  # the resource tracker cleans up too
        time.sleep(0.1)
    assert gone()
