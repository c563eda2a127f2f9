"""teach: a taught goal file, used by a target's ``taught``; another robot or rig refused."""

from __future__ import annotations

import numpy as np
import pytest
from target_files import PART

from constrained_servo import load_robot
from constrained_servo.cli.main import main as cli_main
from constrained_servo.exceptions import RobotConfigError
from constrained_servo.geometry.perturb import RigError, apply_rig_error
from constrained_servo.robot.taught import load_taught_goal, rig_digest, write_taught_goal


@pytest.fixture()
def taught(tmp_path, capsys):
    goal = tmp_path / "goal.toml"
    assert cli_main(["teach", "--robot", "panda", "--out", str(goal), "--noise", "0.2"]) == 0
    assert "taught goal written" in capsys.readouterr().out
    (tmp_path / "part.toml").write_text(PART)
    return tmp_path


def test_teach_records_the_goal_placement_as_the_rig_sees_it(taught):
    setup = load_robot("panda")
    T = load_taught_goal(taught / "goal.toml", "panda", setup.rig, setup.target.ids)
    ref = setup.target.tool_in_target
    assert np.linalg.norm(T[:3, 3] - ref[:3, 3]) < 1e-3  # [m], 0.2 px noise, 10 frames
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ ref[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.2
    # noiseless: the placement itself
    assert cli_main(["teach", "--out", str(taught / "exact.toml")]) == 0
    T0 = load_taught_goal(taught / "exact.toml", "panda", setup.rig, setup.target.ids)
    np.testing.assert_allclose(T0, ref, atol=1e-5)


def test_a_target_with_a_taught_goal_runs(taught, capsys):
    rc = cli_main(["run", "--target", str(taught / "part.toml"), "--steps", "400"])
    out = capsys.readouterr().out
    assert rc == 0
    err_mm = float(out.split("final target error ")[1].split(" mm")[0])
    assert err_mm < 1.0


def test_a_taught_goal_from_another_robot_is_refused(taught, capsys):
    rc = cli_main(["run", "--robot", "ur5", "--target", str(taught / "part.toml"), "--steps", "2"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "goal.toml" in err and "ur5" in err


def test_a_taught_goal_from_another_rig_or_target_is_refused(tmp_path):
    setup = load_robot("panda")
    other = apply_rig_error(setup.rig, RigError(0.5, 5.0, 1))
    assert rig_digest(other) != rig_digest(setup.rig)
    p = write_taught_goal(tmp_path / "g.toml", "panda", other, setup.target.ids, np.eye(4), "x")
    with pytest.raises(RobotConfigError, match="g.toml.*rig"):
        load_taught_goal(p, "panda", setup.rig, setup.target.ids)
    with pytest.raises(RobotConfigError, match="g.toml.*target ids"):
        load_taught_goal(p, "panda", other, [10, 11, 12])
    bad = np.eye(4)
    bad[0, 0] = 2.0
    q = write_taught_goal(tmp_path / "b.toml", "panda", setup.rig, setup.target.ids, bad, "x")
    with pytest.raises(RobotConfigError, match="b.toml.*rigid"):
        load_taught_goal(q, "panda", setup.rig, setup.target.ids)


def test_teach_bad_input_is_one_line_rc_2(tmp_path, capsys):
    rc = cli_main(["teach", "--out", str(tmp_path / "g.toml"), "--noise", "-1"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--noise" in err
