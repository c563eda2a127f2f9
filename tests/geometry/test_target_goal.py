"""Goals from the target: s* at the relative placement, its rate, the pose filter, the live and
once modes, and the filter's tuning on a moving target under noise."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo import load_robot
from constrained_servo.exceptions import InvalidInputError, UnknownNameError
from constrained_servo.geometry.target_goal import (
    DEFAULT_ALPHA,
    PoseFilter,
    TargetGoal,
    critical_beta,
    goal_features,
    goal_features_and_rate,
    taught_tool_in_target,
    velocity_noise_gain,
)
from constrained_servo.robot.target import load_target, parse_motion, pose_matrix
from constrained_servo.vision.target import TargetEstimator, TargetPose
from constrained_servo.world.kinematic import KinematicWorld

ROBOTS_DIR = Path(__file__).resolve().parents[2] / "robots"
DT = 0.02  # frame period [s] (50 Hz)


@pytest.fixture(scope="module")
def panda_target():
    setup = load_robot("panda")
    return setup, load_target(ROBOTS_DIR / "panda.toml", setup.tags.ids)


def _moving(W0):
    """A pose moving with a constant twist (translation and rotation)."""
    v, w = np.array([0.03, -0.02, 0.01]), np.array([0.1, -0.2, 0.3])

    def pose(t):
        T = W0.copy()
        T[:3, :3] = pin.exp3(w * t) @ W0[:3, :3]
        T[:3, 3] = W0[:3, 3] + v * t
        return T

    return pose, np.concatenate([v, w])


def test_goal_rate_is_the_derivative_of_the_goal(panda_target):
    setup, spec = panda_target
    pose, twist = _moving(spec.world_T_target)
    args = (spec.tool_in_target, setup.points_tool)
    s, rate = goal_features_and_rate(setup.rig, pose(0.5), *args, twist)
    np.testing.assert_allclose(s, goal_features(setup.rig, pose(0.5), *args))
    h = 1e-5
    fd = (
        goal_features(setup.rig, pose(0.5 + h), *args)
        - goal_features(setup.rig, pose(0.5 - h), *args)
    ) / (2 * h)
    np.testing.assert_allclose(rate, fd, atol=1e-4 * np.abs(fd).max())
    assert np.abs(rate).max() > 10.0  # a real motion, in px/s


def test_pose_filter_is_exact_on_a_constant_twist():
    pose, twist = _moving(pose_matrix([0.5, -0.2, 0.3, 0.2, 0.1, 0.4]))
    f = PoseFilter()
    for k in range(5):
        est = f.update(pose(k * DT), k * DT)
    np.testing.assert_allclose(est.world_T_target, pose(4 * DT), atol=1e-12)
    # The rotation part of a constant world-frame twist is recovered exactly; the linear part
    # is the origin's velocity.
    np.testing.assert_allclose(est.twist, twist, atol=1e-9)
    np.testing.assert_allclose(
        f.predict(4 * DT + 0.1).world_T_target, pose(4 * DT + 0.1), atol=1e-9
    )
    with pytest.raises(InvalidInputError, match="increase"):
        f.update(pose(0.0), 4 * DT)
    with pytest.raises(InvalidInputError):
        PoseFilter(alpha=0.0)
    with pytest.raises(InvalidInputError, match="no measurement"):
        PoseFilter().predict(0.0)


def test_live_once_and_not_seen(panda_target):
    setup, spec = panda_target
    pose, twist = _moving(spec.world_T_target)
    args = (setup.rig, setup.points_tool, spec.tool_in_target)
    live, once = TargetGoal(*args), TargetGoal(*args, mode="once")
    nothing = live.update(None, 0.0)
    assert not nothing.seen and np.isnan(nothing.s_goal).all() and nothing.age_s == math.inf
    assert not np.isnan(nothing.s_goal_rate).any()  # never a NaN rate
    for k in range(4):
        t = k * DT
        g = live.update(pose(t), t)
        o = once.update(pin.SE3(pose(t)), t)
    s_true, r_true = goal_features_and_rate(
        setup.rig, pose(t), spec.tool_in_target, setup.points_tool, twist
    )
    assert g.seen and g.age_s == 0.0
    np.testing.assert_allclose(g.s_goal, s_true, atol=1e-8)
    np.testing.assert_allclose(g.s_goal_rate, r_true, atol=1e-6)
    # once: the first frame's goal, fixed, rate zero.
    s0 = goal_features(setup.rig, pose(0.0), spec.tool_in_target, setup.points_tool)
    np.testing.assert_allclose(o.s_goal, s0)
    assert o.seen and not o.s_goal_rate.any()
    # Not seen: extrapolated at constant velocity, flagged, with its age.
    lost = live.update(TargetPose(False, np.full((4, 4), np.nan), 2, math.nan), t + 3 * DT)
    assert not lost.seen and lost.age_s == pytest.approx(3 * DT)
    s_later = goal_features(setup.rig, pose(t + 3 * DT), spec.tool_in_target, setup.points_tool)
    np.testing.assert_allclose(lost.s_goal, s_later, atol=1e-6)
    live.reset()
    assert np.isnan(live.update(None, 1.0).s_goal).all()
    with pytest.raises(UnknownNameError, match="live, once"):
        TargetGoal(*args, mode="sometimes")  # type: ignore[arg-type]


def test_filter_tuning_on_a_line_at_30_mm_s_under_noise(panda_target, capsys):
    """The rate estimate's error after 0.5 s is below the bound derived from the filter.

    Bound (see ``geometry/target_goal.py``): steady state, the rate noise is
    g = sqrt(2 beta^2 / (alpha (4 - 2 alpha - beta))) times the single-frame s* noise over T;
    the two-point start's error, ~sqrt(2) sigma_s / T, has decayed by rho^k = (1 - alpha)^(k/2)
    after k frames, and the RMS of that geometric tail over the N frames after 0.5 s is at most
    its first value / sqrt(N (1 - rho^2)). Asserted: RMS error over those frames < 1.5 g
    sigma_s / T + that tail; and below 5 % of the true rate.
    """
    setup, spec = panda_target
    motion = parse_motion("line:0.03,0,0", spec.world_T_target)
    est = TargetEstimator(spec, setup.rig)
    # The single-frame noise of s* (target still): sigma_s [px].
    still = KinematicWorld(setup, noise_px=0.2, seed=1, target=spec)
    s0 = goal_features(setup.rig, spec.world_T_target, spec.tool_in_target, setup.points_tool)
    raw = [
        goal_features(
            setup.rig,
            est(*still.render().target_tags).world_T_target,
            spec.tool_in_target,
            setup.points_tool,
        )
        - s0
        for _ in range(200)
    ]
    sigma_s = float(np.sqrt(np.mean(np.square(raw))))
    world = KinematicWorld(setup, noise_px=0.2, seed=2, target=spec, motion=motion)
    goal = TargetGoal(setup.rig, setup.points_tool, spec.tool_in_target)
    errs, true_rms, s_errs = [], [], []
    for _ in range(150):
        frame = world.render()
        g = goal.update(est(*frame.target_tags), frame.time_s)
        s_t, r_t = goal_features_and_rate(
            setup.rig,
            world.target_pose(),
            spec.tool_in_target,
            setup.points_tool,
            motion.twist_at(frame.time_s),
        )
        errs.append(np.sqrt(np.mean((g.s_goal_rate - r_t) ** 2)))
        s_errs.append(np.sqrt(np.mean((g.s_goal - s_t) ** 2)))
        true_rms.append(np.sqrt(np.mean(r_t**2)))
        world.advance(DT)
    after = int(round(0.5 / DT))
    rms = float(np.sqrt(np.mean(np.square(errs[after:]))))
    a = DEFAULT_ALPHA
    gain = velocity_noise_gain(a, critical_beta(a))
    n = len(errs) - after
    start = math.sqrt(2) * sigma_s / DT * (1 - a) ** (after / 2) / math.sqrt(n * a)
    bound = 1.5 * gain * sigma_s / DT + start
    s_rms = float(np.sqrt(np.mean(np.square(s_errs[after:]))))
    with capsys.disabled():
        print(
            f"\nalpha {a}: s* noise {sigma_s:.3f} px, rate error after 0.5 s {rms:.3f} px/s RMS "
            f"(bound {bound:.3f}, steady-state prediction {gain * sigma_s / DT:.3f}), true rate "
            f"{np.mean(true_rms):.2f} px/s, filtered s* error {s_rms:.3f} px"
        )
    assert rms < bound
    assert rms < 0.05 * np.mean(true_rms)
    # Filtering also smooths s*: below the single-frame noise.
    assert s_rms < sigma_s


def test_a_taught_placement_is_the_tool_relative_to_the_target(panda_target):
    """Teach by showing: the tool at the robot file's goal, the target at its pose, seen by
    the rig: the taught placement is the file's tool_in_target, and gives the same s*."""
    from constrained_servo import KinematicState

    setup, spec = panda_target
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_tool = setup.rig.features(kin.points_world(setup.points_tool))
    placement = taught_tool_in_target(setup.rig, s_tool, setup.points_tool, spec.world_T_target)
    np.testing.assert_allclose(placement, spec.tool_in_target, atol=2e-6)
    frame = KinematicWorld(setup, noise_px=0.2, seed=4, target=spec).render()
    seen = TargetEstimator(spec, setup.rig)(*frame.target_tags)
    taught = taught_tool_in_target(setup.rig, s_tool, setup.points_tool, seen.world_T_target)
    s_goal = goal_features(setup.rig, seen.world_T_target, taught, setup.points_tool)
    np.testing.assert_allclose(s_goal, s_tool, atol=1e-6)  # the placement is relative


def test_the_goals_hot_path_is_goal_features_and_rate(panda_target):
    """TargetGoal's precomputed projection gives goal_features_and_rate's numbers."""
    setup, spec = panda_target
    goal = TargetGoal(setup.rig, setup.points_tool, spec.tool_in_target)
    rng = np.random.default_rng(2)
    for _ in range(5):
        W = spec.world_T_target.copy()
        W[:3, :3] = pin.exp3(rng.normal(0, 0.2, 3)) @ W[:3, :3]
        W[:3, 3] += rng.normal(0, 0.03, 3)
        twist = rng.normal(0, 0.1, 6)
        s, rate = goal._features(W, twist)
        s_ref, rate_ref = goal_features_and_rate(
            setup.rig, W, spec.tool_in_target, setup.points_tool, twist
        )
        np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(rate, rate_ref, rtol=0, atol=1e-9)
