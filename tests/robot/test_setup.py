import os

import numpy as np
import pytest

from constrained_servo import RobotConfigError, RobotDataNotFoundError, available_robots, load_robot
from constrained_servo.robot.setup import find_distribution_file, load_rig, robot_file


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
    assert np.allclose(sorted(d)[1], sorted(d)[2]) and np.isclose(
        sorted(d)[3], np.sqrt(2) * sorted(d)[1]
    )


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
    (tmp_path / "a.toml").write_text(
        text.replace('tool_frame = "panda_hand_tcp"', 'tool_frame = "nope"')
    )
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


# -- errors that point at the line ---------------------------------------------------------
def _write(tmp_path, text, name="x.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "old, new, table, wanted",
    [
        ('tool_frame = "panda_hand_tcp"', 'tol_frame = "panda_hand_tcp"', "[model]", "tool_frame"),
        ("fov_deg = 45.0\neye = [1.20", "fov_dg = 45.0\neye = [1.20", "[cameras.right]", "fov_deg"),
        ('name = "panda"', 'nmae = "panda"', "the top level", "name"),
        ("physics_dt = 0.001", "physic_dt = 0.001", "[world]", "physics_dt"),
    ],
)
def test_unknown_key_names_the_closest_valid_key_and_line(tmp_path, old, new, table, wanted):
    text = robot_file("panda").read_text()
    assert old in text
    bad = text.replace(old, new)
    line = next(i for i, ln in enumerate(bad.splitlines(), 1) if new.split("\n")[0] in ln)
    with pytest.raises(RobotConfigError) as err:
        load_robot(_write(tmp_path, bad))
    msg = str(err.value)
    assert f"line {line}:" in msg and table in msg and f"did you mean `{wanted}`?" in msg, msg


def test_camera_keys_include_distortion():
    from constrained_servo.robot.setup import CAMERA_KEYS, FILE_KEYS

    assert "distortion" in CAMERA_KEYS and FILE_KEYS["cameras.left"] == CAMERA_KEYS


def test_unknown_key_in_a_rig_file(tmp_path):
    rig = (
        "[cameras.left]\nfov_deg = 45.0\neye = [1, 0, 1]\ntarget = [0, 0, 0]\n"
        "[cameras.right]\nfov_deg = 45.0\neye = [1, 0.3, 1]\ntraget = [0, 0, 0]\n"
    )
    with pytest.raises(RobotConfigError, match=r"line 8: cameras.right.traget.*`target`"):
        load_rig(_write(tmp_path, rig, "rig.toml"))


def test_missing_urdf_names_the_file_and_the_key(tmp_path):
    text = robot_file("panda").read_text()
    local = text.replace('distribution = "example-robot-data"\n', "").replace(
        'path = "example-robot-data/robots/panda_description/urdf/panda.urdf"', 'path = "arm.urdf"'
    )
    with pytest.raises(RobotDataNotFoundError) as err:
        load_robot(_write(tmp_path, local))
    msg = str(err.value)
    line = local.splitlines().index('path = "arm.urdf"') + 1
    assert (
        "urdf.path" in msg and str(tmp_path / "arm.urdf") in msg and f"x.toml, line {line}:" in msg
    )
    typo = text.replace("panda.urdf", "pnda.urdf")
    with pytest.raises(RobotDataNotFoundError, match=r"urdf.path.*did you mean .*/panda.urdf'"):
        load_robot(_write(tmp_path, typo))
    (tmp_path / "arm.urdf").write_text("<robot name='x'><link")
    with pytest.raises(RobotConfigError, match=r"urdf.path: .*arm.urdf is not a valid URDF"):
        load_robot(_write(tmp_path, local))


@pytest.mark.parametrize(
    "old, new, pattern",
    [
        (
            "[0.085,  0.04375, -0.02625],",
            "[0.085,  0.04375],",
            r"points.tool: row 2 \(\[0.085, 0.04375\]\) has 2 numbers, expected 3",
        ),
        (
            "fov_deg = 45.0\neye = [1.20",
            "K = [[500, 0, 320], [0, 500], [0, 0, 1]]\neye = [1.20",
            r"cameras.right.K: row 2 \(\[0, 500\]\) has 2 numbers, expected 3",
        ),
        (
            "fov_deg = 45.0\neye = [1.20",
            "K = [[500, 0, 320], [0, 0, 1]]\neye = [1.20",
            r"cameras.right.K: expected 3 rows of 3 numbers.*got 2",
        ),
    ],
)
def test_malformed_row_names_key_row_and_length(tmp_path, old, new, pattern):
    text = robot_file("panda").read_text()
    assert old in text
    with pytest.raises(RobotConfigError, match=pattern):
        load_robot(_write(tmp_path, text.replace(old, new)))


_ARM = """<robot name="arm">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="2"/></joint>
  <joint name="{j2}" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="2"/></joint>
  <joint name="j3" type="fixed"><parent link="l2"/><child link="{tip}"/>
    <origin xyz="0.2 0 0"/></joint>
</robot>"""


def _arm_file(tmp_path, j2, tip):
    (tmp_path / "arm.urdf").write_text(_ARM.format(j2=j2, tip=tip))
    text = robot_file("panda").read_text()
    start = text.index("[urdf]")
    end = text.index("[points]")
    own = f'[urdf]\npath = "arm.urdf"\n\n[model]\ntool_frame = "{tip}"\n\n'
    text = text[:start] + own + text[end:]
    text = text.replace("start = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]", "start = [0.1, 0.2]")
    text = text.replace("goal  = [0.35, 0.05, -0.2, -1.85, 0.15, 1.95, 0.55]", "goal = [0.2, 0.3]")
    text = text.replace("rest  = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]", "rest = [0.0, 0.0]")
    return _write(tmp_path, text)


def test_a_tool_name_shared_by_a_joint_and_a_link_is_the_link(tmp_path):
    from constrained_servo import KinematicState

    # joint 'tip' 0.2 m before link 'tip'
    setup = load_robot(_arm_file(tmp_path, j2="tip", tip="tip"))
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(np.zeros(2))
    # the link, not the joint
    np.testing.assert_allclose(kin.tool_position, [0.5, 0.0, 0.3], atol=1e-12)


def test_a_tool_name_of_two_joints_is_explained(tmp_path):
    import pinocchio as pin

    from constrained_servo.robot.setup import resolve_frame

    model = pin.buildModelFromUrdf(_arm_urdf(tmp_path))
    frame = model.frames[model.getFrameId("j3")]
    model.addFrame(
        pin.Frame(
            "j3",
            frame.parentJoint,
            frame.parentFrame,
            pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1])),
            pin.FrameType.OP_FRAME,
        )
    )
    with pytest.raises(
        RobotConfigError, match=r"'j3' names 2 frames of different poses.*not one link"
    ):
        resolve_frame(model, "j3", "x.toml: model.tool_frame")


def _arm_urdf(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(_ARM.format(j2="j2", tip="tip"))
    return str(path)
