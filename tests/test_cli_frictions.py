"""Issue 28, deliverables 5 and 7: one rule for unreachable goals; the smaller frictions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo.cli import main
from constrained_servo.exceptions import UnreachableGoalError
from constrained_servo.robot.setup import load_robot
from constrained_servo.setup.reachable import check_goal_reachable, goal_problems

ROOT = Path(__file__).resolve().parent.parent


# -- one rule for unreachable goals -----------------------------------------------------
def _ur5_goal_7(tmp_path: Path) -> Path:
    text = (ROOT / "robots" / "ur5.toml").read_text()
    assert "goal  = [0.3," in text
    path = tmp_path / "ur5_far.toml"
    path.write_text(text.replace("goal  = [0.3,", "goal  = [7.0,"))
    return path


def test_a_revolute_goal_a_turn_beyond_its_limit_is_named_with_its_excess_and_its_twin():
    setup = load_robot("ur5")
    q = setup.q_goal.copy()
    q[0] = 7.0  # shoulder_pan_joint, limits +-2 pi: 0.717 rad beyond, 7 - 2 pi inside
    with pytest.raises(UnreachableGoalError) as e:
        check_goal_reachable(setup, q)
    msg = str(e.value)
    assert "\n" not in msg
    assert "joint shoulder_pan_joint = 7 rad is outside its limits" in msg
    assert f"{7 - 2 * math.pi:.4g} rad above the upper" in msg
    assert f"1 turn down, {7 - 2 * math.pi:.4g} rad, is inside them" in msg
    assert "--allow-unreachable" in msg
    warnings = check_goal_reachable(setup, q, allow=True, where="--goal")
    assert len(warnings) == 1 and warnings[0].startswith("--goal: joint shoulder_pan_joint")
    assert check_goal_reachable(setup, setup.q_goal) == []


def test_goal_out_of_view_is_named_by_camera_and_tag():
    setup = load_robot("panda")
    q = setup.q_goal.copy()
    q[0] = 2.8  # inside the limits, the plate turned away from the cameras
    problems = goal_problems(setup, q)
    assert problems and all("camera cannot see control points" in p for p in problems)
    assert not any("outside its limits" in p for p in problems)


def test_a_continuous_joint_has_no_limits_to_leave():
    model = pin.Model()
    j1 = model.addJoint(0, pin.JointModelRUBZ(), pin.SE3.Identity(), "spin")
    model.addJoint(j1, pin.JointModelRY(), pin.SE3.Identity(), "lift")
    model.lowerPositionLimit = np.array([-1.0, -1.0, -1.0])
    model.upperPositionLimit = np.array([1.0, 1.0, 1.0])
    c, s = math.cos(7.0), math.sin(7.0)
    assert goal_problems(model, [c, s, 0.5]) == []
    (p,) = goal_problems(model, [c, s, 1.5])
    assert p.startswith("joint lift = 1.5 rad") and "0.5 rad above the upper" in p


def _one_error(capsys) -> str:
    out = capsys.readouterr()
    assert out.out == "", out.out  # the error comes before any output
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.err, out.err
    return lines[0]


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--robot", "{robot}", "--steps", "3"],
        ["run", "--robot", "{robot}", "--world", "mujoco", "--steps", "3"],
        ["demo", "--robot", "{robot}", "--steps", "3", "--out", "{tmp}/demo"],
        ["check-setup", "{robot}", "--out", "{tmp}/cs"],
        ["serve", "--robot", "{robot}", "--world", "mujoco-realtime", "--seconds", "1"],
    ],
    ids=["run", "run-mujoco", "demo", "check-setup", "serve"],
)
def test_every_command_refuses_an_unreachable_goal_alike(tmp_path, capsys, argv):
    robot = _ur5_goal_7(tmp_path)
    argv = [a.format(robot=robot, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    line = _one_error(capsys)
    assert line.startswith("constrained-servo: error: goal of ur5: joint shoulder_pan_joint = 7")
    assert "0.7168 rad above the upper" in line
    assert not (tmp_path / "demo").exists() and not (tmp_path / "cs").exists()


def test_run_and_new_robot_refuse_a_goal_option_outside_the_limits(tmp_path, capsys):
    setup = load_robot("panda")
    q = setup.q_goal.copy()
    q[0] = 9.0
    assert main(["run", "--goal", ",".join(map(str, q))]) == 2
    line = _one_error(capsys)
    assert line.startswith("constrained-servo: error: --goal: joint panda_joint1 = 9 rad")
    assert f"{9 - setup.model.upperPositionLimit[0]:.4g} rad above the upper" in line
    out = tmp_path / "ur10.toml"
    argv = ["new-robot", "--erd", "ur10", "--tool", "tool0", "--out", str(out)]
    assert main([*argv, "--goal", "7,-1.7,1.55,-1.45,-1.4,0.25"]) == 2
    assert "--goal: joint shoulder_pan_joint = 7 rad" in _one_error(capsys)
    assert not out.exists()


def test_allow_unreachable_keeps_todays_behaviour_with_a_warning(tmp_path, capsys):
    robot = _ur5_goal_7(tmp_path)
    assert main(["run", "--robot", str(robot), "--steps", "300", "--allow-unreachable"]) == 0
    out = capsys.readouterr()
    (warning,) = [ln for ln in out.err.splitlines() if ln.strip()]
    assert warning.startswith("constrained-servo: warning: goal of ur5: joint shoulder_pan")
    assert "kept as asked (--allow-unreachable)" in warning
    assert "| constrained |" in out.out  # it ran: the same pose a turn down is reached
