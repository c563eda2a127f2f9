"""The simulator's process (MujocoRealtime): its child, its shared memory, its failures.

Wall-clock runs use light rates (100 Hz control, 10 Hz cameras) and assert on what the loop
decided (statuses, commands, errors), never on how fast the machine was.
"""

from __future__ import annotations

import functools
import multiprocessing
import threading
import time

import numpy as np
import pytest
from runtime_fakes import CycleRecorder
from runtime_helpers import frame_sizes, open_sim, segment_exists

from constrained_servo import make_controller
from constrained_servo.exceptions import DeviceError, ShapeError, WorldError
from constrained_servo.loops.image_loop import Measurement
from constrained_servo.runtime import ServoRunner
from constrained_servo.runtime.detection_process import ProcessMeasure


def test_stop_leaves_no_child_and_no_shared_memory(panda):
    sim = open_sim(panda, camera_rate_hz=20.0)
    name, proc = sim._shm.name, sim._proc
    assert proc.is_alive() and segment_exists(name)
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
    assert not segment_exists(name)
    sim.close()  # idempotent
    assert not sim.commanded().any()


def test_a_failing_physics_thread_is_a_world_error(panda):
    with open_sim(panda) as sim:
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
    with open_sim(panda, camera_rate_hz=10.0) as sim:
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
    assert not segment_exists(sim._shm.name)


def test_a_frozen_simulated_camera_stops_the_arm(panda, frames):
    _, goal = frames
    rec = CycleRecorder()
    records = rec.records

    with (
        open_sim(panda, camera_rate_hz=10.0) as sim,
        ProcessMeasure(functools.partial(Measurement, panda), frame_sizes(panda)) as worker,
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
