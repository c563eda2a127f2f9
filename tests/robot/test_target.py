"""The target as data: the [target] table, its errors, poses, motions, the rig error, and the
shipped default targets (seen by both cameras, goal = the robot file's goal)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo import KinematicState, load_robot
from constrained_servo.exceptions import InvalidInputError, RobotConfigError
from constrained_servo.geometry.perturb import apply_rig_error, parse_rig_error
from constrained_servo.geometry.target_goal import goal_features
from constrained_servo.robot.target import (
    TargetSpec,
    load_target,
    parse_motion,
    parse_pose,
    parse_target,
    pose_matrix,
    pose_vector,
)

ROBOTS_DIR = Path(__file__).resolve().parents[2] / "robots"
TOOL_IDS = (0, 1, 2, 3)


def _raw(**over: object) -> dict:
    raw = {
        "family": "tag36h11",
        "ids": [10, 11, 12, 13],
        "size": 0.04,
        "tags": [
            [-0.05, 0.05, 0.0, 0.0, 0.0, 0.0],
            [0.05, 0.05, 0.0, 0.0, 0.0, 0.0],
            [0.05, -0.05, 0.0, 0.0, 0.0, 0.0],
            [-0.05, -0.05, 0.0, 0.0, 0.0, 0.0],
        ],
        "pose": [0.5, -0.2, 0.2, 0.0, 0.0, 0.3],
        "tool_in_target": [0.0, 0.1, 0.2, math.pi, 0.0, 0.0],
    }
    raw.update(over)
    return raw


def test_parse_target_fields_and_corner_order():
    spec = parse_target(_raw(), "f: target", TOOL_IDS)
    assert isinstance(spec, TargetSpec)
    assert spec.ids == (10, 11, 12, 13) and spec.size_m == 0.04
    np.testing.assert_allclose(spec.world_T_target, pose_matrix([0.5, -0.2, 0.2, 0, 0, 0.3]))
    np.testing.assert_allclose(spec.tool_in_target[:3, 3], [0.0, 0.1, 0.2])
    c = spec.tag_corners()[10]
    # OpenCV order, tag image upright seen from +z: top-left, top-right, bottom-right, bottom-left.
    np.testing.assert_allclose(
        c, [[-0.07, 0.07, 0], [-0.03, 0.07, 0], [-0.03, 0.03, 0], [-0.07, 0.03, 0]], atol=1e-12
    )
    assert spec.corner_points().shape == (16, 3)
    moved = spec.at([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(moved.world_T_target[:3, 3], [0.1, 0.2, 0.3])
    assert moved.ids == spec.ids


def test_a_tag_pose_as_a_matrix_and_a_rotated_tag():
    R = pin.exp3(np.array([0.0, 0.5, 0.0]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.1, 0.0, 0.0]
    raw = _raw()
    raw["tags"] = [T.tolist(), *raw["tags"][1:]]
    spec = parse_target(raw, "f: target")
    # The tag's top-left corner: (-h, +h, 0) in the tag frame, mapped by its pose.
    h = 0.02
    np.testing.assert_allclose(spec.tag_corners()[10][0], R @ [-h, h, 0] + [0.1, 0, 0])


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"ids": [0, 11, 12, 13]}, "ids"),  # the tool's id 0
        ({"ids": [10, 11]}, "ids"),  # too few tags
        ({"ids": [10, 10, 12, 13]}, "ids"),
        ({"ids": [10, 11, -1, 13]}, "ids"),
        ({"size": 0.0}, "size"),
        ({"size": float("nan")}, "size"),
        ({"tags": [[0, 0, 0, 0, 0, 0], [0.1, 0, 0, 0, 0, 0], [0.2, 0, 0, 0, 0, 0]]}, "tags"),
        (
            {"tags": [[x, 2 * x, 0.0, 0, 0, 0] for x in (0.0, 0.05, 0.1, 0.15)]},
            "tags",  # collinear centres
        ),
        ({"pose": [0.5, 0.0, 0.2, 0.0, 0.0]}, "pose"),  # wrong length
        ({"pose": [0.5, 0.0, float("inf"), 0.0, 0.0, 0.0]}, "pose"),
        ({"tool_in_target": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "tool_in"),
        ({"tool_in_target": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]}, "tool_in"),
        ({"taught": "goal.toml"}, "exactly one"),  # both encodings
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_target_tables_raise_one_line_naming_the_field(over, field):
    with pytest.raises(RobotConfigError) as e:
        parse_target(_raw(**over), "robots/x.toml: target", TOOL_IDS)
    msg = str(e.value)
    assert "\n" not in msg and "robots/x.toml: target" in msg and field in msg


def test_the_goal_can_be_taught_instead(tmp_path):
    raw = _raw()
    del raw["tool_in_target"]
    raw["taught"] = "goal.toml"
    f = tmp_path / "t.toml"
    f.write_text(
        "[target]\n"
        + "\n".join(
            f"{k} = {v!r}".replace("'", '"').replace("(", "[").replace(")", "]")
            for k, v in raw.items()
        )
    )
    spec = load_target(f, TOOL_IDS)
    assert spec.tool_in_target is None and spec.taught == (tmp_path / "goal.toml").resolve()
    raw.pop("taught")
    with pytest.raises(RobotConfigError, match="neither"):
        parse_target(raw, "x: target")


def test_load_target_errors_name_the_file(tmp_path):
    with pytest.raises(RobotConfigError, match="does not exist"):
        load_target(tmp_path / "none.toml")
    f = tmp_path / "t.toml"
    f.write_text("[other]\n")
    with pytest.raises(RobotConfigError, match=r"t\.toml: no \[target\]"):
        load_target(f)
    f.write_text("[target\n")
    with pytest.raises(RobotConfigError, match="invalid TOML"):
        load_target(f)
    g = ROBOTS_DIR / "panda.toml"
    with pytest.raises(RobotConfigError, match=r"panda\.toml: target\.ids"):
        load_target(g, tool_ids=(10,))


def test_parse_pose_and_its_errors():
    T = parse_pose("0.1,0.2,0.3,0,0,1.5")
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(pose_vector(T), [0.1, 0.2, 0.3, 0, 0, 1.5], atol=1e-12)
    for bad in ("0.1,0.2", "a,b,c,d,e,f", "0,0,0,0,0,nan", ""):
        with pytest.raises(InvalidInputError, match="X,Y,Z,RX,RY,RZ") as e:
            parse_pose(bad)
        assert repr(bad) in str(e.value)


def test_line_and_circle_motions_and_their_velocities():
    T0 = pose_matrix([0.5, -0.2, 0.3, 0.0, 0.0, 0.4])
    line = parse_motion("line:0.03,-0.01,0.0", T0)
    np.testing.assert_allclose(line.pose_at(2.0)[:3, 3], [0.56, -0.22, 0.3])
    np.testing.assert_allclose(line.pose_at(2.0)[:3, :3], T0[:3, :3])
    circle = parse_motion("circle:0.05,4").starting_at(T0)
    np.testing.assert_allclose(circle.pose_at(0.0), T0, atol=1e-15)
    np.testing.assert_allclose(circle.pose_at(4.0), T0, atol=1e-12)  # one period
    # Half a period later: the opposite side of the circle, 2 r away along -x.
    np.testing.assert_allclose(circle.pose_at(2.0)[:3, 3] - T0[:3, 3], [-0.1, 0, 0], atol=1e-12)
    for m in (line, circle):
        for t in (0.3, 1.7):
            h = 1e-6
            fd = (m.pose_at(t + h)[:3, 3] - m.pose_at(t - h)[:3, 3]) / (2 * h)
            np.testing.assert_allclose(m.twist_at(t)[:3], fd, atol=1e-8)
            np.testing.assert_allclose(m.twist_at(t)[3:], 0.0)
    assert np.linalg.norm(circle.twist_at(1.0)[:3]) == pytest.approx(2 * math.pi * 0.05 / 4)


@pytest.mark.parametrize(
    "bad",
    ["line:1,2", "circle:0.1", "circle:-0.1,2", "circle:0.1,0", "spiral:1,2", "line", "1,2,3"],
)
def test_bad_motion_specs_name_the_spec_and_the_valid_forms(bad):
    with pytest.raises(InvalidInputError) as e:
        parse_motion(bad)
    assert repr(bad) in str(e.value) and "line:VX,VY,VZ" in str(e.value)
    assert "circle:RADIUS,PERIOD" in str(e.value)


def test_rig_error_rotates_and_shifts_each_camera_by_the_amounts_seeded(panda):
    err = parse_rig_error("2,20,7")
    assert err == (2.0, 20.0, 7)
    assert parse_rig_error("1.5,0") == (1.5, 0.0, 0)
    rig = panda.rig
    bad = apply_rig_error(rig, err)
    for true, off in ((rig.left, bad.left), (rig.right, bad.right)):
        np.testing.assert_array_equal(true.K, off.K)
        angle = np.degrees(np.linalg.norm(pin.log3(off.rotation @ true.rotation.T)))
        assert angle == pytest.approx(2.0, abs=1e-9)
        assert np.linalg.norm(off.center - true.center) == pytest.approx(0.020, abs=1e-12)
    again = apply_rig_error(rig, err)
    np.testing.assert_array_equal(again.left.world_T_camera, bad.left.world_T_camera)
    other = apply_rig_error(rig, parse_rig_error("2,20,8"))
    assert not np.allclose(other.left.world_T_camera, bad.left.world_T_camera)
    assert not np.allclose(bad.F, rig.F)  # the believed F follows the believed cameras
    assert apply_rig_error(rig, parse_rig_error("0,0")) is rig


@pytest.mark.parametrize(
    "bad", ["11,0", "-1,0", "1,101", "1,-0.5", "1", "a,b", "1,2,3.5", "1,2,3,4"]
)
def test_rig_error_out_of_range_or_malformed(bad):
    with pytest.raises(InvalidInputError) as e:
        parse_rig_error(bad)
    msg = str(e.value)
    assert repr(bad) in msg and ("ROT_DEG" in msg or "out of range" in msg)


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_default_target_is_seen_by_both_cameras_and_its_goal_is_the_robot_files(robot):
    setup = load_robot(robot)
    spec = load_target(ROBOTS_DIR / f"{robot}.toml", setup.tags.ids)
    assert not set(spec.ids) & set(setup.tags.ids)
    W = spec.world_T_target
    corners = spec.corner_points() @ W[:3, :3].T + W[:3, 3]
    assert setup.rig.in_view(corners, margin=20.0).all()
    # The tool's goal: the robot file's q_goal puts the tool frame at target * tool_in_target.
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    goal = kin.tool_pose().homogeneous
    np.testing.assert_allclose(W @ spec.tool_in_target, goal, atol=2e-6)
    s_goal = goal_features(setup.rig, W, spec.tool_in_target, setup.points_tool)
    s_true = setup.rig.features(kin.points_world(setup.points_tool))
    np.testing.assert_allclose(s_goal, s_true, atol=5e-3)
    # The target's tags never overlap the tool's plate in the images at the start or the goal.
    s_tags = setup.rig.features(corners).reshape(-1, 2, 2)
    for q in (setup.q_start, setup.q_goal):
        kin.update(q)
        tool = setup.rig.features(kin.points_world(setup.points_tool)).reshape(-1, 2, 2)
        for c in range(2):
            lo, hi = tool[:, c].min(axis=0) - 20, tool[:, c].max(axis=0) + 20
            inside = np.all((s_tags[:, c] > lo) & (s_tags[:, c] < hi), axis=1)
            assert not inside.any()
