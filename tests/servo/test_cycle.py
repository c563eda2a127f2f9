"""The servo cycle, once: both drivers, one scripted stream, the same commands and statuses.

One script of camera events (good frames, a freeze of repeated bytes while the arm moves, a
frame of the wrong size, desynchronised pairs, dropped frames: a None frame and a raising
camera) drives two independent plants: a kinematic arm whose frames encode its control
points' features in the images' bytes. One plant is the world of
:func:`~constrained_servo.loops.image_loop.simulate_images` (simulated clock, one thread);
the other is the camera and robot of :class:`~constrained_servo.runtime.ServoRunner`,
stepped deterministically (``detect_once`` at each capture, then ``control_once``) on an
injected clock. Both must command the same velocities with the same statuses, cycle for
cycle, because both drive the same :class:`~constrained_servo.servo.ServoCycle`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from runtime_fakes import FakeClock

from constrained_servo import ControlStatus, KinematicState, load_robot, make_controller
from constrained_servo.exceptions import InvalidInputError
from constrained_servo.loops.image_loop import CameraTiming, simulate_images
from constrained_servo.runtime import JointReading, ServoRunner, StampedStereoFrame
from constrained_servo.servo import (
    FrameStatus,
    MotionLog,
    ServoCycle,
    ServoPolicy,
)

DT = 0.004
RATE = 50.0  # a frame every 5 cycles; age limit 3 periods + 0 latency = 60 ms = 15 cycles
SKEW = 0.015  # > the default skew limit, half a period (10 ms)

#: Camera event per frame index (default 'ok'): the one script both drivers get.
SCRIPT: dict[int, str] = {
    5: "repeat",  # the last bytes again, a new stamp, while the arm moves: not new
    8: "small",  # 320x240 left image: refused
    11: "skew",  # one desynchronised pair: not used
    13: "raise",  # the camera raises: dropped
    15: "none",  # the camera delivers nothing: dropped (the runtime's camera raises instead)
    **{i: "skew" for i in (20, 21, 22)},  # three in a row: 'stopped-desync'
    **{i: "repeat" for i in range(27, 32)},  # a frozen driver: 'stopped-stale'
    **{i: "raise" for i in range(38, 43)},  # five failures in a row: 'stopped-camera-fault'
}


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


class Frame(NamedTuple):
    left: np.ndarray
    right: np.ndarray
    t_left: float
    t_right: float


class Plant:
    """A kinematic arm (q += qdot dt per cycle) and its two byte-encoding cameras, faulted by
    :data:`SCRIPT`: each image's first bytes hold its camera's features (left: left ones),
    its last byte the frame's number, so that only a repeat repeats its bytes."""

    def __init__(self, setup) -> None:
        self.setup = setup
        self.rig = setup.rig
        self.kin = KinematicState(setup.model, setup.tool_frame)
        self.q = setup.q_start.copy()
        self.qdot = np.zeros(setup.model.nv)
        self.frames = 0  # frames captured since the start (the goal frame is not counted)
        self.renders = 0
        self.last: tuple[np.ndarray, np.ndarray] | None = None
        self.commands: list[np.ndarray] = []

    def images(self) -> tuple[np.ndarray, np.ndarray]:
        self.kin.update(self.q)
        s = self.rig.features(self.kin.points_world(self.setup.points_tool)).reshape(-1, 4)
        out = []
        for cam, cols in ((self.rig.left, s[:, :2]), (self.rig.right, s[:, 2:])):
            img = np.zeros((cam.height, cam.width, 3), np.uint8)
            raw = np.ascontiguousarray(cols).view(np.uint8).ravel()
            img.reshape(-1)[: raw.size] = raw
            img[-1, -1, :] = (self.renders % 256, self.renders // 256 % 256, 7)
            out.append(img)
        self.renders += 1
        return out[0], out[1]

    def capture(self, t: float, goal: bool = False) -> Frame | None:
        """The frame captured at ``t`` [s]; raises for a 'raise' event."""
        kind = "ok" if goal else SCRIPT.get(self.frames, "ok")
        if not goal:
            self.frames += 1
        if kind == "raise":
            raise OSError("USB transfer failed (errno 71)")
        if kind == "none":
            return None
        if kind == "repeat" and self.last is not None:
            left, right = self.last
        else:
            left, right = self.images()
            self.last = (left, right)
        if kind == "small":
            left = left[::2, ::2].copy()
        return Frame(left, right, t, t + (SKEW if kind == "skew" else 0.0))

    def measure(self, frame):
        m = len(self.setup.points_tool)
        cols = [
            np.frombuffer(img.reshape(-1)[: 16 * m].tobytes(), np.float64).reshape(m, 2)
            for img in (frame.left, frame.right)
        ]
        s = np.hstack(cols).ravel()
        return s, ~np.isnan(s).reshape(-1, 4).any(axis=1)


class ScriptedWorld:
    """The plant as the image loop's world."""

    name = "scripted"

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.rig = plant.rig
        self.time = 0.0
        self._goal = False

    def reset(self, q) -> None:
        self.plant.q = np.array(q, float)
        self.plant.qdot[:] = 0.0
        self.time = 0.0
        self._goal = np.array_equal(self.plant.q, self.plant.setup.q_goal)

    def command(self, qdot) -> None:
        self.plant.qdot = np.array(qdot, float)
        self.plant.commands.append(self.plant.qdot.copy())

    def advance(self, duration: float) -> None:
        self.plant.q = self.plant.q + self.plant.qdot * duration
        self.time += duration

    def render(self):
        goal, self._goal = self._goal, False
        return self.plant.capture(self.time, goal=goal)

    @property
    def q(self):
        return self.plant.q.copy()

    def points_world(self):
        self.plant.kin.update(self.plant.q)
        return self.plant.kin.points_world(self.plant.setup.points_tool)

    def tool_pose(self):
        self.plant.kin.update(self.plant.q)
        return self.plant.kin.tool_pose()

    def measure(self, frame):
        return self.plant.measure(frame)


class ScriptedCamera:
    """The plant's cameras for the runtime: the newest captured pair, numbered; a capture
    that failed raises on the next ``latest()``."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.pair: StampedStereoFrame | None = None
        self.seq = 0
        self.error: Exception | None = None

    def capture(self, t: float) -> None:
        try:
            frame = self.plant.capture(t)
        except OSError as e:
            self.error = e
            return
        if frame is None:  # a runtime camera has no None frame: it raises
            self.error = OSError("no frame (timeout)")
            return
        self.seq += 1
        self.pair = StampedStereoFrame(frame.left, frame.right, t, frame.t_right, self.seq)

    def start(self) -> None:
        pass

    def latest(self):
        if self.error is not None:
            error, self.error = self.error, None
            raise error
        return self.pair

    def stop(self) -> None:
        pass


class ScriptedRobot:
    """The plant's encoders and velocity command for the runtime."""

    def __init__(self, plant: Plant, clock) -> None:
        self.plant, self.clock = plant, clock

    def read(self) -> JointReading:
        return JointReading(self.plant.q.copy(), self.clock())

    def command(self, qdot) -> None:
        self.plant.qdot = np.array(qdot, float)
        self.plant.commands.append(self.plant.qdot.copy())

    def stop(self) -> None:
        self.plant.qdot[:] = 0.0


def _controller(setup):
    return make_controller(setup, "constrained", gain=3.0, dt=DT, accelerate="numpy")


def _goal(setup) -> np.ndarray:
    plant = Plant(setup)
    plant.q = setup.q_goal.copy()
    frame = plant.capture(0.0, goal=True)
    return plant.measure(frame)[0]


def _run_runtime(setup, steps: int, predict: bool):
    clock = FakeClock(0.0)
    plant = Plant(setup)
    camera = ScriptedCamera(plant)
    runner = ServoRunner(
        _controller(setup),
        camera,
        ScriptedRobot(plant, clock),
        _goal(setup),
        measure=plant.measure,
        camera_rate_hz=RATE,
        latency_s=0.0,
        predict=predict,
        clock=clock,
        sleep=clock.sleep,
    )
    period = 1.0 / RATE
    next_frame = 0.0  # the simulated camera's schedule: a frame at each cycle it is due
    outputs = []
    for k in range(steps):
        t = k * DT
        clock.t = t
        while next_frame <= t + 1e-12:
            next_frame += period
            camera.capture(t)
            runner.detect_once()
        outputs.append(runner.control_once(t))
        plant.q = plant.q + plant.qdot * DT
    return runner, outputs


@pytest.mark.parametrize("predict", [False, True])
def test_both_drivers_command_the_same_cycle_for_cycle(panda, predict):
    steps = 250
    plant = Plant(panda)
    tr = simulate_images(
        panda,
        _controller(panda),
        ScriptedWorld(plant),
        steps,
        timing=CameraTiming(RATE, 0.0, predict),
    )
    n = len(tr.qdot)
    runner, outputs = _run_runtime(panda, n, predict)
    statuses = tr.extra["status"]
    assert [str(o.status) for o in outputs] == statuses
    np.testing.assert_array_equal(np.array([o.qdot for o in outputs]), tr.qdot)
    # the script exercised every watchdog, in this order, and ended on the camera fault
    seen = list(dict.fromkeys(statuses))
    assert seen == ["ok", "stopped-desync", "stopped-stale", "stopped-camera-fault"]
    assert statuses[-1] == ControlStatus.STOPPED_CAMERA_FAULT.value and n < steps
    assert "5 frames dropped in a row" in tr.extra["end_reason"]
    assert "OSError: USB transfer failed" in tr.extra["end_reason"]
    # the frames were judged alike: the image loop's log, the runtime's counters
    status = tr.extra["frame_status"]
    assert status[5] == "repeated" and status[8] == "dropped" and status[11] == "skewed"
    assert status[13] == status[15] == "dropped" and status[27:32] == ["repeated"] * 5
    mon = runner.monitor
    assert (mon.repeated, mon.skewed) == (tr.extra["frames_repeated"], status.count("skewed"))
    assert mon.refused + mon.errors == tr.extra["frames_dropped"] == 1 + 2 + 5
    assert "got 320x240 px" in dict(tr.extra["frame_faults"])[8]
    assert "got None" in dict(tr.extra["frame_faults"])[15]
    # moving when the camera froze; the stale stop within the age limit plus a cycle
    k_freeze = 27 * 5
    assert np.linalg.norm(tr.qdot[k_freeze]) > 1e-3
    k_stale = statuses.index("stopped-stale")
    last_new = 26 * 5 * DT
    assert (
        last_new + runner.max_feature_age < k_stale * DT <= last_new + runner.max_feature_age + DT
    )
    # the stops command zero, and the image loop's last act is a zero command
    for st in ("stopped-desync", "stopped-stale", "stopped-camera-fault"):
        assert not tr.qdot[np.array(statuses) == st].any()
    np.testing.assert_array_equal(plant.commands[-1], 0.0)


def test_the_policy_names_the_field_it_refuses():
    for kw, field in [
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"latency_s": -1.0}, "latency_s"),
        ({"max_feature_age_s": float("nan")}, "max_feature_age_s"),
        ({"max_skew_s": 0.0}, "max_skew_s"),
        ({"max_dropped_frames": 0}, "max_dropped_frames"),
        ({"desync_after": 2.5}, "desync_after"),
        ({"predict": "yes"}, "predict"),
    ]:
        with pytest.raises(InvalidInputError, match=field):
            ServoPolicy(**kw)
    p = ServoPolicy()
    assert p.feature_age_limit == pytest.approx(4 / 30) and p.skew_limit == pytest.approx(1 / 60)
    assert CameraTiming is ServoPolicy  # the image loop's timing is the cycle's policy


def test_the_cycle_sets_and_gives_back_the_age_limit(panda):
    c = _controller(panda)
    s_goal = _goal(panda)
    cycle = ServoCycle(c, s_goal, Plant(panda).measure, ServoPolicy(RATE, 0.0))
    assert c.max_feature_age == pytest.approx(3 / RATE)
    cycle.release()
    assert c.max_feature_age is None
    c.max_feature_age = 0.5  # the controller's own is kept, unless the policy names one
    assert ServoCycle(c, s_goal, lambda f: None, ServoPolicy()).max_feature_age == 0.5
    assert (
        ServoCycle(c, s_goal, lambda f: None, ServoPolicy(max_feature_age_s=0.2)).max_feature_age
        == 0.2
    )


def test_a_tracker_that_raises_drops_the_frame_and_a_polled_pair_is_not_new(panda):
    plant = Plant(panda)
    calls = {"n": 0}

    def measure(frame):
        calls["n"] += 1
        raise RuntimeError("decoder crashed")

    cycle = ServoCycle(_controller(panda), _goal(panda), measure, ServoPolicy(RATE, 0.0))
    f = plant.capture(0.0)
    pair = StampedStereoFrame(f.left, f.right, 0.0, 0.0, 1)
    got = cycle.take(pair, 0.0)
    assert got.status is FrameStatus.DROPPED and "RuntimeError: decoder crashed" in got.why
    assert cycle.take(pair, 0.001).status is FrameStatus.NOT_NEW and calls["n"] == 1
    assert cycle.monitor.failed_run == 1 and cycle.features is None


def test_the_motion_log_answers_moved_over_an_interval():
    log = MotionLog(horizon=1.0)
    assert not log.moved(-np.inf, 5.0)  # never commanded
    log.record(0.0, False)
    log.record(1.0, True)  # in force over [1, 2)
    log.record(2.0, False)
    assert not log.moved(0.0, 1.0) and log.moved(0.5, 1.5) and log.moved(1.9, 3.0)
    assert not log.moved(2.0, 3.0)
    log.record(4.0, False)  # [1, 2) ended more than the horizon ago: forgotten, so "moved"
    assert log.moved(1.5, 4.0) and not log.moved(2.5, 4.0)


def test_step_is_take_then_command(panda):
    """One-thread use: step(frame, q, now) commands what take() then command() command."""
    outs = {}
    for way in ("step", "take+command"):
        plant = Plant(panda)
        cycle = ServoCycle(_controller(panda), _goal(panda), plant.measure, ServoPolicy(RATE, 0.0))
        got = []
        for k in range(40):
            t = k * DT
            frame = plant.capture(t) if k % 5 == 0 else None
            if way == "step":
                out = cycle.step(frame, plant.q, t)
            else:
                if frame is not None:
                    cycle.take(frame, t)
                out = cycle.command(plant.q, t)
            plant.q = plant.q + out.qdot * DT
            got.append(out)
        outs[way] = got
    assert [o.status for o in outs["step"]] == [o.status for o in outs["take+command"]]
    np.testing.assert_array_equal(
        [o.qdot for o in outs["step"]], [o.qdot for o in outs["take+command"]]
    )
    assert outs["step"][-1].status == ControlStatus.OK and outs["step"][-1].qdot.any()


def test_an_arm_that_ignores_commands_sees_a_still_scene_not_a_frozen_camera(panda):
    """A dry run's arm never moves: the same image again is then a still scene (the cycle
    keeps commanding), where for an arm that obeys it is a frozen camera ('stopped-stale')."""
    statuses = {}
    for ignores in (False, True):
        plant = Plant(panda)  # q never updated: the arm ignores its commands
        left, right = plant.images()  # so its cameras see the same bytes every frame
        cycle = ServoCycle(
            _controller(panda),
            _goal(panda),
            plant.measure,
            ServoPolicy(RATE, 0.0),
            arm_ignores_commands=ignores,
        )
        assert cycle.arm_ignores_commands is ignores
        got = []
        for k in range(60):
            t = k * DT
            frame = Frame(left, right, t, t) if k % 5 == 0 else None
            out = cycle.step(frame, plant.q, t)
            got.append(out.status)
        statuses[ignores] = got
    assert ControlStatus.STOPPED_STALE in statuses[False]
    assert ControlStatus.STOPPED_STALE not in statuses[True]
    assert statuses[True][-1] is ControlStatus.OK
