"""Fault injection into the image loop: frozen, failing and malformed cameras, abnormal ends.

The fake camera wraps :class:`KinematicWorld`: its frames are 640x480 uint8 images of the
rig's size whose first bytes hold the camera's projected features (left image: left
features, right image: right ones), so a repeated frame repeats its features and a refused
frame would have been tracked. Every command the loop sends is recorded.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from conftest import panda_world

from constrained_servo import ControlStatus, load_robot, make_controller
from constrained_servo.exceptions import (
    ConstrainedServoError,
    LoopAbortedError,
    NonFiniteError,
    WorldError,
)
from constrained_servo.loops.image_loop import (
    DEFAULT_MAX_DROPPED_FRAMES,
    STALE_PERIODS,
    CameraTiming,
    simulate_images,
)
from constrained_servo.world.kinematic import KinematicWorld

DT = 0.002


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


class Frame(NamedTuple):
    left: np.ndarray
    right: np.ndarray
    time_s: float


class FakeCamera:
    """A kinematic world seen through two byte-encoding cameras, with injectable faults.

    Args:
        fault: (time [s]) -> None or a fault: 'freeze' (the last frame again, its old stamp),
            'repeat' (the last images, a new stamp), 'freeze-left' (the left camera only),
            'raise', 'none', 'small' (320x240), 'float32', 'rgba'.
    """

    def __init__(self, setup, fault=lambda t: None) -> None:
        self.world = KinematicWorld(setup)
        self.rig = self.world.rig
        self.fault = fault
        self.commands: list[np.ndarray] = []
        self.last: Frame | None = None

    def __getattr__(self, name):
        return getattr(self.world, name)

    def command(self, qdot) -> None:
        self.commands.append(np.array(qdot, float))
        self.world.command(qdot)

    def reset(self, q) -> None:
        self.last = None
        self.world.reset(q)

    def _images(self) -> Frame:
        s = self.world.render().features.reshape(-1, 4)
        left = np.zeros((self.rig.left.height, self.rig.left.width, 3), np.uint8)
        right = np.zeros((self.rig.right.height, self.rig.right.width, 3), np.uint8)
        for img, cols in ((left, s[:, :2]), (right, s[:, 2:])):
            raw = np.ascontiguousarray(cols).view(np.uint8).ravel()
            img.reshape(-1)[: raw.size] = raw
        return Frame(left, right, self.world.time)

    def render(self):
        kind = self.fault(self.world.time)
        if kind is None or self.last is None:
            self.last = self._images()
            return self.last
        if kind == "freeze":
            return self.last
        if kind == "repeat":
            return self.last._replace(time_s=self.world.time)
        if kind == "freeze-left":
            return self._images()._replace(left=self.last.left)
        if kind == "raise":
            raise OSError("USB transfer failed (errno 71)")
        if kind == "none":
            return None
        fresh = self._images()
        if kind == "small":
            return fresh._replace(left=fresh.left[::2, ::2].copy())
        if kind == "float32":
            return fresh._replace(right=fresh.right.astype(np.float32) / 255)
        if kind == "rgba":
            alpha = np.full(fresh.left.shape[:2] + (1,), 255, np.uint8)
            rgba = np.concatenate([fresh.left, alpha], axis=2)
            return fresh._replace(left=rgba)
        raise AssertionError(kind)

    def measure(self, frame: Frame):
        m = len(self.world.setup.points_tool)
        cols = [
            np.frombuffer(img.reshape(-1)[: 16 * m].tobytes(), np.float64).reshape(m, 2)
            for img in (frame.left, frame.right)
        ]
        s = np.hstack(cols).ravel()
        return s, ~np.isnan(s).reshape(-1, 4).any(axis=1)


def _controller(setup, law="constrained", **kw):
    return make_controller(setup, law, gain=3.0, dt=DT, **kw)


def _after(t0: float):
    return lambda kind: lambda t: kind if t >= t0 - 1e-9 else None


def test_the_fake_camera_servoes_like_the_kinematic_world(panda):
    """Without faults the byte-encoded images give the kinematic world's run exactly."""
    cam = FakeCamera(panda)
    tr = simulate_images(panda, _controller(panda), cam, 300)
    ref = simulate_images(panda, _controller(panda), KinematicWorld(panda), 300)
    np.testing.assert_array_equal(tr.qdot, ref.qdot)
    assert tr.extra["frames_dropped"] == 0 and tr.extra["frames_repeated"] == 0
    assert set(tr.extra["frame_status"]) == {"new"}
    assert tr.extra["max_feature_age_s"] == pytest.approx(STALE_PERIODS / 30 + 1 / 30)


@pytest.mark.parametrize("kind", ["freeze", "repeat", "freeze-left"])
@pytest.mark.parametrize("law", ["constrained", "qp"])
def test_a_frozen_camera_stops_the_arm_within_the_age_limit(panda, kind, law):
    t_freeze = 0.3
    cam = FakeCamera(panda, _after(t_freeze)(kind))
    c = _controller(panda, law)
    tr = simulate_images(panda, c, cam, 400)
    limit = tr.extra["max_feature_age_s"]
    assert c.max_feature_age is None  # the loop's limit was for the run only
    status = np.array(tr.extra["status"])
    speed = np.linalg.norm(tr.qdot, axis=1)
    k_freeze = round(t_freeze / DT)
    assert speed[k_freeze - 1] > 0.05  # the arm was moving when the camera froze
    assert set(status[:k_freeze]) <= {"ok", "stopped-no-points"}
    k_stop = int(np.ceil((t_freeze + limit + DT) / DT))  # the age limit plus one control period
    assert np.all(status[k_stop:] == ControlStatus.STOPPED_STALE.value)
    np.testing.assert_array_equal(tr.qdot[k_stop:], 0.0)
    ages = [a for a in tr.extra["feature_age_s"][k_stop:]]
    assert all(a > limit for a in ages)
    assert tr.extra["frames_repeated"] >= (400 - k_freeze) * DT * 30 - 1
    np.testing.assert_array_equal(cam.commands[-1], 0.0)


@pytest.mark.parametrize(
    "kind, words",
    [
        ("raise", "the camera raised OSError: USB transfer failed"),
        ("none", "got None"),
        (
            "small",
            ("expected a 640x480 uint8 image of shape (480, 640) or (480, 640, 3), got 320x240 px"),
        ),
        ("float32", "right frame: expected a 640x480 uint8 image"),
        ("rgba", "(4 channels)"),
    ],
)
def test_a_failing_camera_ends_the_run_with_a_camera_fault(panda, kind, words):
    t_fail = 0.3
    cam = FakeCamera(panda, _after(t_fail)(kind))
    tr = simulate_images(panda, _controller(panda), cam, 400)
    n = DEFAULT_MAX_DROPPED_FRAMES
    assert tr.extra["frames_dropped"] == n
    faults = tr.extra["frame_faults"]
    assert all(words in why for _, why in faults), faults[0]
    assert tr.extra["frame_status"][-n:] == ["dropped"] * n
    first = faults[0][0]
    assert tr.extra["frame_time_s"][first] >= t_fail - 1e-9
    # the loop ended at the capture of the n-th dropped frame, commanding zero
    assert tr.extra["status"][-1] == ControlStatus.STOPPED_CAMERA_FAULT.value
    assert len(tr.qdot) == round(tr.extra["frame_time_s"][-1] / DT) + 1 < 400
    np.testing.assert_array_equal(tr.qdot[-1], 0.0)
    assert words in tr.extra["end_reason"]
    assert f"{n} frames dropped in a row" in tr.extra["end_reason"]
    np.testing.assert_array_equal(cam.commands[-1], 0.0)
    assert np.linalg.norm(cam.commands[round(t_fail / DT)]) > 0.05  # moving when it failed
    # before the camera fault, the age limit had already stopped the arm on the last features
    t_last = tr.extra["frame_time_s"][first - 1]  # the last good frame's capture
    k_stale = int(np.ceil((t_last + tr.extra["max_feature_age_s"] + DT) / DT))
    assert k_stale < len(tr.qdot) - 5
    assert set(tr.extra["status"][k_stale:-1]) == {ControlStatus.STOPPED_STALE.value}


def test_isolated_dropped_frames_are_counted_and_ridden_out(panda):
    every_third = {"n": 0}

    def fault(t):
        every_third["n"] += 1
        return "none" if every_third["n"] % 3 == 0 else None

    cam = FakeCamera(panda, fault)
    tr = simulate_images(panda, _controller(panda), cam, 1500)
    frames = len(tr.extra["frame_time_s"])
    assert tr.extra["frames_dropped"] == frames // 3
    assert tr.extra["end_reason"] is None and len(tr.qdot) == 1500
    assert ControlStatus.STOPPED_STALE.value not in tr.extra["status"]  # 67 ms gaps < 133 ms
    assert tr.final_error_3d_m < 1e-3


def test_a_frame_of_the_wrong_size_is_refused_before_the_goal(panda):
    cam = FakeCamera(panda, lambda t: "small")
    cam.last = cam._images()  # even the goal frame comes at half size
    with pytest.raises(ConstrainedServoError, match="expected a 640x480 .* got 320x240 px"):
        simulate_images(panda, _controller(panda), _NoReset(cam), 10)


class _NoReset:
    """Keeps the fake camera's last frame over the loop's resets (a fault from frame one)."""

    def __init__(self, cam):
        self.cam = cam

    def __getattr__(self, name):
        return getattr(self.cam, name)

    def reset(self, q):
        self.cam.world.reset(q)


class _Boom(RuntimeError):
    pass


@pytest.mark.parametrize(
    "raised, expected",
    [
        (_Boom("viewer crashed"), LoopAbortedError),
        (KeyboardInterrupt(), KeyboardInterrupt),
        (NonFiniteError("a package error"), NonFiniteError),
    ],
)
def test_an_abnormal_end_commands_zero_last_and_raises(panda, raised, expected):
    cam = FakeCamera(panda)
    c = _controller(panda)

    def on_step(k, q, out):
        if k == 200:
            assert np.linalg.norm(out.qdot) > 0.05  # moving when it breaks
            raise raised

    with pytest.raises(expected) as info:
        simulate_images(panda, c, cam, 400, on_step=on_step)
    np.testing.assert_array_equal(cam.commands[-1], 0.0)
    assert len(cam.commands) == 202  # 201 cycles, then the stop
    assert c.max_feature_age is None
    if expected is LoopAbortedError:
        assert info.value.__cause__ is raised
        assert "_Boom: viewer crashed" in str(info.value)
        assert "commanded to zero velocity" in str(info.value)
        assert isinstance(info.value, ConstrainedServoError)


def test_a_world_that_fails_mid_run_is_stopped(panda):
    cam = FakeCamera(panda)
    calls = {"n": 0}
    advance = cam.world.advance

    def failing_advance(duration):
        calls["n"] += 1
        if calls["n"] == 150:
            raise WorldError("the simulation diverged (non-finite joint positions)")
        advance(duration)

    cam.world.advance = failing_advance
    with pytest.raises(WorldError, match="diverged") as info:
        simulate_images(panda, _controller(panda), cam, 400)
    assert any("commanded zero velocity" in n for n in info.value.__notes__)
    np.testing.assert_array_equal(cam.commands[-1], 0.0)
    assert np.linalg.norm(cam.commands[-2]) > 0.05


def test_the_caller_s_age_limit_is_kept(panda):
    c = _controller(panda, max_feature_age=0.5)
    tr = simulate_images(panda, c, FakeCamera(panda, _after(0.2)("freeze")), 500)
    status = tr.extra["status"]
    assert tr.extra["max_feature_age_s"] == 0.5 and c.max_feature_age == 0.5
    first = status.index(ControlStatus.STOPPED_STALE.value)
    assert 0.2 + 0.5 - 1 / 30 <= first * DT <= 0.2 + 0.5 + DT
    # and the timing's own limit, when the controller has none
    tr = simulate_images(
        panda,
        _controller(panda),
        FakeCamera(panda, _after(0.2)("freeze")),
        500,
        timing=CameraTiming(max_feature_age_s=0.25),
    )
    first = tr.extra["status"].index(ControlStatus.STOPPED_STALE.value)
    assert 0.2 + 0.25 - 1 / 30 <= first * DT <= 0.2 + 0.25 + DT


@pytest.mark.parametrize(
    "law, predict", [("constrained", False), ("qp", False), ("constrained", True)]
)
def test_a_fault_free_run_with_the_gate_gates_nothing(panda, law, predict):
    """The jump allowance covers the whole frame interval: a new 30 Hz frame moves the
    features by more than one 2 ms cycle (plus the 5 px floor) explains, and passes."""
    c = _controller(panda, law, gate=True)
    tr = simulate_images(
        panda,
        c,
        KinematicWorld(panda, noise_px=0.1, seed=3),
        600,
        timing=CameraTiming(predict=predict),
    )
    assert not any(tr.extra.get("gate", []))
    assert ControlStatus.REDUCED.value not in tr.extra["status"]
    frames = np.round(np.array(tr.extra["frame_time_s"]) / DT).astype(int)
    moved = np.abs(np.diff(tr.features[frames], axis=0)).max()
    assert moved > 2 * c.gate.jump_floor  # what a one-cycle allowance flagged as jumps
    assert tr.final_error_3d_m < 0.01


def test_watchdog_limits_are_checked():
    with pytest.raises(ValueError, match="max_feature_age_s"):
        CameraTiming(max_feature_age_s=0.0)
    with pytest.raises(ValueError, match="max_dropped_frames must be an integer >= 1"):
        CameraTiming(max_dropped_frames=0)
    assert CameraTiming(30.0).feature_age_limit == pytest.approx(4 / 30)
    assert CameraTiming(25.0, 0.06).feature_age_limit == pytest.approx(0.18)


# -- the rendered world: a false tag ------------------------------------------------------
@pytest.fixture(scope="module")
def mujoco_world(panda):
    yield from panda_world(panda)


class _FalseTag:
    """The world with one tag of the left image cut out and pasted ``shift`` px away (white
    where it was) during [t0, t1): a tracker's wrong match, off the epipolar line."""

    def __init__(self, world, tag_id: int, t0: float, t1: float, shift=(0, -90)) -> None:
        self.world, self.tag_id, self.t0, self.t1, self.shift = world, tag_id, t0, t1, shift
        self.pasted = 0

    def __getattr__(self, name):
        return getattr(self.world, name)

    def render(self):
        from constrained_servo.vision import detect_tags

        frame = self.world.render()
        if not self.t0 - 1e-9 <= self.world.time < self.t1 - 1e-9:
            return frame
        corners = detect_tags(frame.left, self.world.setup.tags.family)[self.tag_id]
        (u0, v0) = np.floor(corners.min(axis=0)).astype(int) - 4
        (u1, v1) = np.ceil(corners.max(axis=0)).astype(int) + 4
        du, dv = self.shift
        left = frame.left.copy()
        patch = left[v0:v1, u0:u1].copy()
        left[v0:v1, u0:u1] = 255
        left[v0 + dv : v1 + dv, u0 + du : u1 + du] = patch
        self.pasted += 1
        return frame._replace(left=left)


def test_a_false_tag_in_one_image_is_gated_and_the_arm_does_not_jump(panda, mujoco_world):
    t0, t1, latency = 0.2, 0.4, 1 / 30
    runs = {}
    for gate in (True, False):
        world = _FalseTag(mujoco_world, panda.tags.ids[1], t0, t1)
        c = make_controller(panda, "constrained", gain=3.0, dt=DT, gate=gate)
        runs[gate] = simulate_images(panda, c, world, 300)
        assert world.pasted >= 5
    tr = runs[True]
    gated = [k for k, g in enumerate(tr.extra["gate"]) if g]
    k_on = int(np.ceil((t0 + latency) / DT))
    k_off = int(np.ceil((t1 + latency + 1 / 30) / DT))
    assert gated and k_on <= gated[0] and gated[-1] <= k_off  # none in the fault-free parts
    assert len(gated) >= 0.8 * (t1 - t0) / DT
    for k in gated:
        assert set(tr.extra["gate"][k]) == {1} and "epipolar outlier" in tr.extra["gate"][k][1]
        assert tr.extra["status"][k] == ControlStatus.REDUCED.value
    assert gated == list(range(gated[0], gated[-1] + 1))  # every cycle of the false tag
    # |qdot| never exceeds its value before the false tag arrived: held, then the law on
    # the three other points, then on all four again
    speed = np.linalg.norm(tr.qdot, axis=1)
    before = speed[gated[0] - 1]
    assert before > 0.5
    assert np.all(np.diff(speed[gated[0] - 1 : gated[-1] + 1]) <= 1e-12)
    assert speed[gated[0] :].max() <= before + 1e-12
    # without the gate the same images are obeyed: the arm jumps toward the false tag
    off = np.linalg.norm(runs[False].qdot, axis=1)
    assert off[gated[0] :].max() > 2.0 * before
