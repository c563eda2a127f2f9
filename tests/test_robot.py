import os

import numpy as np
import pytest

from constrained_servo import RobotConfigError, RobotDataNotFoundError, available_robots, load_robot
from constrained_servo.robot.setup import find_distribution_file, robot_file


def test_shipped_robots():
    assert {"panda", "ur5"} <= set(available_robots())


def test_panda_is_a_7dof_arm_with_tcp():
    s = load_robot("panda")
    assert s.model.nq == 7
    assert s.tool_frame == "panda_hand_tcp"
    assert all("finger" not in n for n in s.joint_names)
    assert s.points_tool.shape == (4, 3)
    # the four default points are coplanar corners of a square
    d = np.linalg.norm(s.points_tool - s.points_tool[0], axis=1)
    assert np.allclose(sorted(d)[1], sorted(d)[2]) and np.isclose(sorted(d)[3], np.sqrt(2) * sorted(d)[1])


def test_ur5_has_no_redundancy():
    assert load_robot("ur5").model.nq == 6


def test_visual_model_meshes_resolve(panda):
    visual = panda.load_visual_model()
    assert len(visual.geometryObjects) > 5
    for g in visual.geometryObjects:
        path = getattr(g, "meshPath", "")
        if path:
            assert not path.startswith("package://")
            assert os.path.isfile(path), path


def test_start_and_goal_visible(setup):
    from constrained_servo import KinematicState

    kin = KinematicState(setup.model, setup.tool_frame)
    for q in (setup.q_start, setup.q_goal):
        kin.update(q)
        setup.rig.check_visible(kin.points_world(setup.points_tool), margin=10.0)


def test_unknown_robot_lists_choices():
    with pytest.raises(RobotConfigError, match="valid choices: .*panda"):
        load_robot("no-such-robot")


def test_unknown_frame_and_joint(tmp_path):
    text = robot_file("panda").read_text()
    (tmp_path / "a.toml").write_text(text.replace('tool_frame = "panda_hand_tcp"', 'tool_frame = "nope"'))
    with pytest.raises(RobotConfigError, match="unknown tool frame 'nope'"):
        load_robot(tmp_path / "a.toml")
    (tmp_path / "b.toml").write_text(text.replace('"panda_finger_joint1"', '"finger_x"'))
    with pytest.raises(RobotConfigError, match="unknown joint 'finger_x'"):
        load_robot(tmp_path / "b.toml")
    (tmp_path / "c.toml").write_text(text.replace("start = [0.0, -0.3,", "start = [-0.3,"))
    with pytest.raises(RobotConfigError, match="start"):
        load_robot(tmp_path / "c.toml")


def test_missing_distribution_says_what_to_install():
    with pytest.raises(RobotDataNotFoundError, match="pip install no-such-dist"):
        find_distribution_file("no-such-dist", "x.urdf")
    with pytest.raises(RobotDataNotFoundError, match="not found"):
        find_distribution_file("example-robot-data", "robots/none/nothing.urdf")
