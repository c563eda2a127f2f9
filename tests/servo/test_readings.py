"""The robot's readings watched as the frames are: stale, jumping, and images that do not move.

The response check is shown both ways through :func:`simulate_images` with the kinematic
world: cameras that show a still scene while the encoders move stop the arm with
'stopped-no-response'; the same run with cameras that see the arm converges and never fires.
"""

from __future__ import annotations

import numpy as np
import pytest

from constrained_servo import ControlStatus, load_robot, make_controller
from constrained_servo.exceptions import InvalidInputError
from constrained_servo.loops.image_loop import CameraTiming, simulate_images
from constrained_servo.servo import ServoPolicy
from constrained_servo.servo.readings import ReadingMonitor, ResponseMonitor
from constrained_servo.world.kinematic import FeatureFrame, KinematicWorld

DT = 0.004


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


def test_a_reading_too_old_or_going_back_is_stale_until_a_fresh_one():
    mon = ReadingMonitor(np.full(2, 1.0), max_age_s=0.2, jump_margin_rad=0.05)
    q = np.zeros(2)
    assert mon.check(q, 10.0, 10.001) is None
    # the robot's time stops advancing: obeyed while young, then stale
    assert mon.check(q, 10.0, 10.15) is None
    stop = mon.check(q, 10.0, 10.25)
    assert stop is not None and stop.status is ControlStatus.STOPPED_ROBOT_STALE
    assert "0.250 s old" in stop.reason
    assert mon.check(q, 10.3, 10.301) is None  # fresh again: obeyed
    stop = mon.check(q, 10.29, 10.302)  # its time went back
    assert stop is not None and stop.status is ControlStatus.STOPPED_ROBOT_STALE
    assert "went back" in stop.reason
    nan = mon.check(q, float("nan"), 10.303)
    assert nan is not None and nan.status is ControlStatus.STOPPED_ROBOT_STALE
    assert mon.stale == 3


def test_a_joint_faster_than_its_limit_is_a_jump_for_the_rest_of_the_run():
    mon = ReadingMonitor(np.array([1.0, 2.0]), max_age_s=0.2, jump_margin_rad=0.05)
    assert mon.check([0.0, 0.0], 1.0, 1.0) is None
    # 0.1 s at the limits plus the margin: 0.15 and 0.25 rad allowed
    assert mon.check([0.149, -0.249], 1.1, 1.1) is None
    stop = mon.check([0.149, 0.3], 1.104, 1.104)  # joint 2: 0.549 rad in 4 ms
    assert stop is not None and stop.status is ControlStatus.STOPPED_ROBOT_JUMP
    assert stop.reason.startswith("joint 2 moved 0.5490 rad in 0.0040 s")
    # latched: a plausible reading afterwards does not clear it
    assert mon.check([0.149, 0.3], 1.108, 1.108) == stop


def test_the_policy_checks_the_reading_limits():
    for kw in (
        {"max_reading_age_s": 0.0},
        {"jump_margin_rad": -1.0},
        {"response_window_s": float("inf")},
        {"response_ratio": 1.5},
        {"max_reading_age_s": None},
    ):
        name = next(iter(kw))
        with pytest.raises(InvalidInputError, match=name):
            ServoPolicy(**kw)  # type: ignore[arg-type]
    assert ServoPolicy(response_window_s=None).response_window_s is None


class StillCameras(KinematicWorld):
    """The kinematic arm, but cameras that show the scene of the last reset whatever the arm
    does (a camera watching the wrong thing): the frames are new (their noise), the
    features do not move."""

    def reset(self, q):
        super().reset(q)
        self._still = super().render().features

    def render(self):
        noise = self._rng.normal(0.0, self.noise_px, self._still.shape)
        return FeatureFrame(self._still + noise, self.time)


def _run(panda, world, steps, **policy):
    ctrl = make_controller(panda, "constrained", 2.0, DT, accelerate="numpy")
    return simulate_images(
        panda, ctrl, world, steps, timing=CameraTiming(30.0, 0.03, True, **policy)
    )


def test_still_images_while_the_encoders_move_stop_with_no_response(panda):
    tr = _run(panda, StillCameras(panda, noise_px=0.2, seed=1), 400)
    status = list(tr.extra["status"])
    assert "stopped-no-response" in status
    first = status.index("stopped-no-response")
    # commanded motion from the first features (a latency in), a window (0.5 s) of it,
    # then the stop for good
    assert set(status[:first]) == {"stopped-no-points", "ok"}
    assert status[:first].count("stopped-no-points") <= 0.04 / DT
    assert 0.5 / DT <= first <= 0.75 / DT
    assert set(status[first:]) == {"stopped-no-response"}
    assert not np.asarray(tr.qdot)[first:].any()
    # the check off: the same run is commanded at full speed to the end
    tr = _run(panda, StillCameras(panda, noise_px=0.2, seed=1), 400, response_window_s=None)
    assert "stopped-no-response" not in list(tr.extra["status"])
    assert np.abs(np.asarray(tr.qdot)[-1]).max() > 0.05


def test_a_converging_run_never_fires_the_response_check(panda, monkeypatch):
    import constrained_servo.servo.cycle as cycle_module

    seen: list[tuple[float, float]] = []

    class Watched(ResponseMonitor):  # the cycle's own check, its windows kept
        def observe(self, feats, controller):
            checks = self.checks
            stop = super().observe(feats, controller)
            if self.checks > checks and self.last is not None:
                seen.append(self.last)
            return stop

    monkeypatch.setattr(cycle_module, "ResponseMonitor", Watched)
    world = KinematicWorld(panda, noise_px=0.2, seed=1)
    tr = _run(panda, world, 1500)  # 6 s: from the start into the goal's neighbourhood
    status = tr.extra["status"]
    assert set(status) == {"stopped-no-points", "ok"}
    assert status.count("stopped-no-points") <= 0.04 / DT  # the first latency only
    # the check compared windows of large predicted motion, and the images followed them
    assert len(seen) > 10
    pred, meas = np.array(seen).T
    assert pred.max() > 20.0 and np.all(meas >= 0.5 * pred)
    err = np.asarray(tr.features)[-1] - np.asarray(tr.goal_features)
    assert np.sqrt(np.mean(err**2)) < 1.0  # it did converge: the check saw the whole approach


def test_the_response_check_compares_the_predicted_and_the_measured_motion(panda):
    """Directly: a window of commands that should move the features, images that follow
    or not."""
    from constrained_servo.robot.kinematics import KinematicState
    from constrained_servo.servo.cycle import Features
    from constrained_servo.servo.prediction import image_motion

    ctrl = make_controller(panda, "constrained", 2.0, DT, accelerate="numpy")
    kin = KinematicState(panda.model, panda.tool_frame)
    kin.update(panda.q_start)
    s0 = panda.rig.features(kin.points_world(panda.points_tool))
    ctrl.compute(panda.q_start, s0, s0)  # the controller's kinematics at q_start
    qdot = np.zeros(panda.model.nv)
    qdot[0] = 0.3
    rate = image_motion(ctrl, qdot)
    valid = np.ones(len(s0) // 4, bool)
    for follows, fires in ((True, False), (False, True)):
        mon = ResponseMonitor(0.5, 8.0, 0.25, 2.0)
        for k in range(11):  # a frame every 0.1 s, the command in force throughout
            t = 0.1 * k
            mon.commanded(t, qdot)
            s = s0 + (rate * t if follows else 0.0)
            stop = mon.observe(Features(s, valid, t, k, t), ctrl)
        assert mon.checks > 0 and mon.last is not None
        pred, meas = mon.last
        assert pred == pytest.approx(np.sqrt(np.mean((rate * 0.5) ** 2)), rel=1e-6)
        assert pred > 8.0
        assert (stop is not None) is fires
        if fires:
            assert stop.status is ControlStatus.STOPPED_NO_RESPONSE and meas < 1e-9
        else:
            assert meas == pytest.approx(pred, rel=1e-6)
