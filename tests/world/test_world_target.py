"""The target in the worlds: rendered and detected in MuJoCo (its pose recovered), moved by its
motion, and projected with noise in the kinematic world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import no_gl

from constrained_servo import load_robot
from constrained_servo.exceptions import InvalidInputError, RenderError, WorldError
from constrained_servo.robot.target import load_target, parse_motion
from constrained_servo.vision import detect_tags
from constrained_servo.vision.target import TargetEstimator
from constrained_servo.world.kinematic import KinematicWorld

ROBOTS_DIR = Path(__file__).resolve().parents[2] / "robots"


def _errors(T, W):
    dp = 1e3 * np.linalg.norm(T[:3, 3] - W[:3, 3])
    dr = np.degrees(np.linalg.norm(pin.log3(T[:3, :3] @ W[:3, :3].T)))
    return dp, dr


def _world(setup, spec, motion=None):
    try:
        from constrained_servo.world import MujocoWorld

        return MujocoWorld(setup, target=spec, motion=motion)
    except RenderError as e:
        no_gl(e)


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_rendered_target_is_detected_with_the_tool_and_its_pose_recovered(robot, capsys):
    setup = load_robot(robot)
    spec = load_target(ROBOTS_DIR / f"{robot}.toml", setup.tags.ids)
    world = _world(setup, spec)
    try:
        est = TargetEstimator(spec, setup.rig)
        for q in (setup.q_start, setup.q_goal):
            world.reset(q)
            frame = world.render()
            left, right = detect_tags(frame.left), detect_tags(frame.right)
            # One detector call per image finds the tool's tags and the target's.
            for tags in (left, right):
                assert set(setup.tags.ids) | set(spec.ids) <= tags.keys()
            out = est(left, right)
            assert out.seen and out.tags_used == len(spec.ids)
            p, r = _errors(out.world_T_target, world.target_pose())
            with capsys.disabled():
                print(f"\n{robot}: rendered target pose error {p:.3f} mm, {r:.3f} deg")
            assert p < 2.0 and r < 0.5
    finally:
        world.close()


def test_the_target_moves_with_its_motion_during_a_run(panda):
    spec = load_target(ROBOTS_DIR / "panda.toml", panda.tags.ids)
    motion = parse_motion("line:0.0,0.1,0.0", spec.world_T_target)
    world = _world(panda, spec, motion)
    try:
        est = TargetEstimator(spec, panda.rig)
        world.advance(0.5)
        frame = world.render()
        T_true = world.target_pose()
        np.testing.assert_allclose(T_true, motion.pose_at(world.time), atol=1e-12)
        assert np.linalg.norm(T_true[:3, 3] - spec.world_T_target[:3, 3]) == pytest.approx(
            0.05, abs=1e-3
        )
        out = est(detect_tags(frame.left), detect_tags(frame.right))
        assert out.seen
        p, r = _errors(out.world_T_target, T_true)
        assert p < 2.0 and r < 0.5
        world.reset(panda.q_start)  # back to time 0: the target at its start
        np.testing.assert_allclose(world.target_pose(), spec.world_T_target, atol=1e-12)
        mj = world.data.xpos[world.model.body("cs_target").id]
        np.testing.assert_allclose(mj, spec.world_T_target[:3, 3], atol=1e-9)
    finally:
        world.close()
    plain = _world(panda, None)
    try:
        with pytest.raises(WorldError, match="no target"):
            plain.target_pose()
    finally:
        plain.close()


def test_kinematic_world_frames_carry_the_target_tags(panda):
    spec = load_target(ROBOTS_DIR / "panda.toml", panda.tags.ids)
    motion = parse_motion("circle:0.05,2.0", spec.world_T_target)
    world = KinematicWorld(panda, noise_px=0.2, seed=3, target=spec, motion=motion)
    plain = KinematicWorld(panda, noise_px=0.2, seed=3)
    est = TargetEstimator(spec, panda.rig)
    world.advance(0.4)
    plain.advance(0.4)
    frame = world.render()
    # The tool's features draw from their own noise stream: unchanged by the target.
    np.testing.assert_array_equal(frame.features, plain.render().features)
    assert plain.render().target_tags is None
    left, right = frame.target_tags
    assert set(left) == set(right) == set(spec.ids)
    out = est(left, right)
    p, r = _errors(out.world_T_target, world.target_pose())
    assert out.seen and p < 1.0 and r < 0.5
    np.testing.assert_allclose(world.target_pose(), motion.pose_at(0.4))
    # A target moved out of both images: no tags, "not seen".
    away = KinematicWorld(panda, target=spec.at([3.0, 3.0, 0.3, 0.0, 0.0, 0.0]))
    tl, tr = away.render().target_tags
    assert tl == {} and tr == {} and not est(tl, tr).seen
    # Noise-free: the exact projection.
    exact = KinematicWorld(panda, target=spec).render().target_tags
    W = spec.world_T_target
    P = spec.corner_points() @ W[:3, :3].T + W[:3, 3]
    np.testing.assert_allclose(
        exact[0][spec.ids[0]], panda.rig.left.project(P[:4]).pixels, atol=1e-9
    )
    with pytest.raises(InvalidInputError, match="no target"):
        plain.target_pose()


def test_motion_blur_renders_the_moving_target_over_the_exposure(panda):
    """With an exposure, each sub-frame shows the target where its motion had it; after the
    render the target is back at its pose of now."""
    from constrained_servo.world import MujocoWorld, WorldOptions

    spec = load_target(ROBOTS_DIR / "panda.toml", panda.tags.ids)
    motion = parse_motion("line:0.0,0.2,0.0", spec.world_T_target)
    try:
        world = MujocoWorld(
            panda, options=WorldOptions(exposure_s=0.02, blur_samples=2), target=spec, motion=motion
        )
    except RenderError as e:
        no_gl(e)
    try:
        world.advance(0.1)
        frame = world.render()
        assert frame.time_s == pytest.approx(world.time - 0.01)
        body = world.model.body("cs_target").id
        np.testing.assert_allclose(world.data.xpos[body], world.target_pose()[:3, 3], atol=1e-9)
        out = TargetEstimator(spec, panda.rig)(detect_tags(frame.left), detect_tags(frame.right))
        assert out.seen
        # The blurred image shows the target at the middle of the exposure, 2 mm behind now.
        p, _ = _errors(out.world_T_target, world.target_pose(frame.time_s))
        assert p < 0.5 < _errors(out.world_T_target, world.target_pose())[0]
    finally:
        world.close()
