"""Goals from a target in the servo cycle: live and once goals, the goal predicted like the
features, the target lost and found again, never a NaN command; the one detector call."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest

from constrained_servo import ControlStatus, load_robot, make_controller
from constrained_servo.geometry.target_goal import goal_features
from constrained_servo.loops.image_loop import CameraTiming, simulate_images
from constrained_servo.robot.target import parse_motion
from constrained_servo.servo import ServoCycle, ServoPolicy, TargetGoalSource
from constrained_servo.world.kinematic import FeatureFrame, KinematicWorld

DT = 0.02


@pytest.fixture(scope="module")
def panda():  # type: ignore[no-untyped-def]
    return load_robot("panda")


def _cycle(setup, source, rate=1 / DT, predict=False):  # type: ignore[no-untyped-def]
    ctrl = make_controller(setup, "constrained", gain=2.0, dt=DT)
    world = KinematicWorld(setup, target=setup.target, motion=None)
    policy = ServoPolicy(rate_hz=rate, latency_s=0.0, predict=predict)
    return ServoCycle(ctrl, None, world.measure, policy, goal_source=source), world


def test_live_goal_follows_every_frame_and_once_stays(panda) -> None:  # type: ignore[no-untyped-def]
    target = panda.target
    motion = parse_motion("line:0.03,0,0", target.world_T_target)
    for mode in ("live", "once"):
        world = KinematicWorld(panda, target=target, motion=motion)
        source = TargetGoalSource(target, panda.rig, panda.points_tool, mode=mode)
        ctrl = make_controller(panda, "constrained", gain=2.0, dt=DT)
        cycle = ServoCycle(
            ctrl,
            None,
            world.measure,
            ServoPolicy(rate_hz=1 / DT, latency_s=0.0),
            goal_source=source,
        )
        world.reset(panda.q_goal)
        goals = []
        for k in range(10):
            cycle.take(world.render(), k * DT)
            out = cycle.command(world.q, k * DT)
            assert np.isfinite(out.qdot).all()
            goals.append(cycle.goal_used.copy())
            world.command(out.qdot)
            world.advance(DT)
        first = goal_features(
            panda.rig, motion.pose_at(0.0), target.tool_in_target, panda.points_tool
        )
        last = goal_features(
            panda.rig, motion.pose_at(9 * DT), target.tool_in_target, panda.points_tool
        )
        if mode == "once":
            assert all(np.array_equal(g, goals[0]) for g in goals)
            np.testing.assert_allclose(goals[0], first, atol=1e-6)
        else:  # the goal moves with the target: 5.4 mm in 0.18 s, several px
            assert np.abs(goals[-1] - goals[0]).max() > 2.0
            np.testing.assert_allclose(goals[-1], last, atol=0.05)


def test_never_seen_stops_with_target_lost_not_nan(panda) -> None:  # type: ignore[no-untyped-def]
    source = TargetGoalSource(panda.target, panda.rig, panda.points_tool)
    cycle, world = _cycle(panda, source)
    world.reset(panda.q_start)
    frame = world.render()
    blind = frame._replace(target_tags=({}, {}))  # the target's tags nowhere
    for k in range(5):
        cycle.take(blind._replace(time_s=k * DT), k * DT)
        out = cycle.command(world.q, k * DT)
        assert out.status is ControlStatus.STOPPED_TARGET_LOST
        assert not out.qdot.any() and np.isfinite(out.qdot).all()
        assert cycle.goal_used is None
        assert "not been seen" in out.info.stop_reason


def test_target_lost_after_the_age_limit_and_resumes(panda) -> None:  # type: ignore[no-untyped-def]
    source = TargetGoalSource(panda.target, panda.rig, panda.points_tool)
    cycle, world = _cycle(panda, source)
    limit = cycle.max_feature_age  # 3 periods + 0 latency = 60 ms
    assert limit == pytest.approx(3 * DT)
    world.reset(panda.q_start)
    hidden = range(5, 15)  # 10 frames (0.2 s) without the target
    statuses = []
    for k in range(25):
        frame: FeatureFrame = world.render()
        if k in hidden:
            left, right = frame.target_tags
            few = sorted(left)[:2]  # two tags: too few for a pose
            frame = frame._replace(
                target_tags=({i: left[i] for i in few}, {i: right[i] for i in few})
            )
        cycle.take(frame, k * DT)
        out = cycle.command(world.q, k * DT)
        assert np.isfinite(out.qdot).all()
        statuses.append(out.status)
        world.command(out.qdot)
        world.advance(DT)
    # last seen at frame 4 (t = 0.08 s): obeyed while the age is <= 60 ms (frame 7 is at the
    # limit itself, on either side of it by rounding), stopped after
    assert all(s is ControlStatus.OK for s in statuses[:7])
    assert all(s is ControlStatus.STOPPED_TARGET_LOST for s in statuses[8:15])
    assert all(s is ControlStatus.OK for s in statuses[15:])  # seen again: resumes


def test_predicted_goal_is_the_filters_goal_at_the_command_time(panda) -> None:  # type: ignore[no-untyped-def]
    target = panda.target
    motion = parse_motion("line:0.03,0.0,0.0", target.world_T_target)
    world = KinematicWorld(panda, target=target, motion=motion)
    source = TargetGoalSource(target, panda.rig, panda.points_tool)
    ctrl = make_controller(panda, "constrained", gain=2.0, dt=0.004)
    policy = ServoPolicy(rate_hz=25.0, latency_s=0.0, predict=True)
    cycle = ServoCycle(ctrl, None, world.measure, policy, goal_source=source)
    world.reset(panda.q_goal)
    for k in range(60):
        t = k * 0.004
        if k % 10 == 0:
            cycle.take(world.render(), t)
        world.command(cycle.command(world.q, t).qdot)
        world.advance(0.004)
    t = 59 * 0.004  # 36 ms after the frame of 0.2 s
    expected = source.goal.goal_at(t).s_goal
    np.testing.assert_allclose(cycle.goal_used, expected, atol=1e-9)
    truth = goal_features(panda.rig, motion.pose_at(t), target.tool_in_target, panda.points_tool)
    at_frame = goal_features(
        panda.rig, motion.pose_at(0.2), target.tool_in_target, panda.points_tool
    )
    # predicted to the command time: closer to the truth of now than the frame's goal
    assert np.abs(cycle.goal_used - truth).max() < 0.3 * np.abs(at_frame - truth).max()


def test_image_loop_reaches_a_displaced_target(panda) -> None:  # type: ignore[no-untyped-def]
    T = panda.target.world_T_target.copy()
    T[1, 3] += 0.05  # 5 cm along y
    target = panda.target.at(T)
    world = KinematicWorld(panda, noise_px=0.1, seed=3, target=target)
    source = TargetGoalSource(target, panda.rig, panda.points_tool)
    ctrl = make_controller(panda, "constrained", gain=3.0)
    trace = simulate_images(
        panda,
        ctrl,
        world,
        150,
        timing=CameraTiming(rate_hz=1 / ctrl.dt, latency_s=0.0),
        goal_source=source,
    )
    assert trace.extra["final_target_error_3d_m"] < 1e-3
    assert trace.final_error_3d_m > 0.04  # the robot file's goal is 5 cm off: not it
    assert len(trace.extra["target_error_3d_m"]) == len(trace.points_world)
    np.testing.assert_allclose(trace.extra["target_pose"][:3], T[:3, 3])


def test_measurement_finds_the_target_in_the_same_detector_call(panda, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from constrained_servo.servo import Measurement
    from constrained_servo.vision import tracker
    from constrained_servo.world import MujocoWorld

    world = MujocoWorld(panda, target=panda.target)
    try:
        world.reset(panda.q_start)
        frame = world.render()
    finally:
        world.close()
    calls = []
    real = tracker.detect_all

    def counting(*a, **k):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(tracker, "detect_all", counting)
    measure = Measurement(panda, target_ids=panda.target.ids)
    calls.clear()  # each tracker warms its detector up once when it is built
    s, valid = measure(frame)
    assert valid.all() and np.isfinite(s).all()
    assert len(calls) == 2  # one call per image, for the tool's tags and the target's
    left, right = measure.last_tags
    assert set(panda.target.ids) <= set(left) and set(panda.target.ids) <= set(right)
    source = TargetGoalSource(panda.target, panda.rig, panda.points_tool)
    state = source.observe_frame(frame, measure, 0.0)
    assert state.seen and state.pose is not None
    err = np.linalg.norm(state.pose.world_T_target[:3, 3] - panda.target.world_T_target[:3, 3])
    assert err < 1e-3
    assert math.isfinite(state.last_seen)


class _Pair(NamedTuple):
    features: np.ndarray
    time_s: float
    target_tags: tuple
    t_left: float
    t_right: float
    seq: int


class _Camera:
    def __init__(self, world: KinematicWorld) -> None:
        self.world, self.pair, self.seq = world, None, 0

    def capture(self, t: float) -> None:
        f = self.world.render()
        self.seq += 1
        self.pair = _Pair(f.features, t, f.target_tags, t, t, self.seq)

    def start(self) -> None:
        pass

    def latest(self):  # type: ignore[no-untyped-def]
        return self.pair

    def stop(self) -> None:
        pass


class _Robot:
    def __init__(self, world: KinematicWorld, clock) -> None:  # type: ignore[no-untyped-def]
        self.world, self.clock = world, clock

    def read(self):  # type: ignore[no-untyped-def]
        from constrained_servo.runtime import JointReading

        return JointReading(self.world.q, self.clock())

    def command(self, qdot) -> None:  # type: ignore[no-untyped-def]
        self.world.command(qdot)

    def stop(self) -> None:
        self.world.command(np.zeros(self.world.setup.model.nv))


def test_runtime_and_image_loop_servo_to_a_moving_target_alike(panda) -> None:  # type: ignore[no-untyped-def]
    """ServoRunner (stepped on a fake clock) and simulate_images drive the same cycle with the
    same goal source: the same commands, cycle for cycle, from the same frames."""
    from runtime_fakes import FakeClock

    from constrained_servo.runtime import ServoRunner

    dt, rate, steps = 0.01, 25.0, 150
    target = panda.target
    motion = parse_motion("circle:0.03,4", target.world_T_target)

    def controller():  # type: ignore[no-untyped-def]
        return make_controller(panda, "constrained", gain=3.0, dt=dt, accelerate="numpy")

    def source():  # type: ignore[no-untyped-def]
        return TargetGoalSource(target, panda.rig, panda.points_tool)

    world = KinematicWorld(panda, target=target, motion=motion)
    trace = simulate_images(
        panda, controller(), world, steps, timing=CameraTiming(rate, 0.0), goal_source=source()
    )
    plant = KinematicWorld(panda, target=target, motion=motion)
    plant.reset(panda.q_start)
    clock = FakeClock(0.0)
    camera = _Camera(plant)
    runner = ServoRunner(
        controller(),
        camera,
        _Robot(plant, clock),
        None,
        measure=plant.measure,
        camera_rate_hz=rate,
        latency_s=0.0,
        predict=False,
        clock=clock,
        sleep=clock.sleep,
        goal_source=source(),
    )
    next_frame, outputs = 0.0, []
    for k in range(steps):
        t = k * dt
        clock.t = t
        while next_frame <= t + 1e-12:
            next_frame += 1.0 / rate
            camera.capture(t)
            runner.detect_once()
        outputs.append(runner.control_once(t))
        plant.advance(dt)
    assert [str(o.status) for o in outputs] == trace.extra["status"]
    np.testing.assert_allclose(np.array([o.qdot for o in outputs]), trace.qdot, atol=1e-12)
    assert trace.extra["status"][-1] == "ok"
    np.testing.assert_allclose(runner.cycle.s_goal, trace.goal_features, atol=1e-9)
