"""``serve --target --log``: the goals a target gave each cycle are in the bag
(``/servo/target_goal``), and ``replay`` reproduces the commands with them."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def served_target(tmp_path_factory):
    """A 3 s ``serve --world mujoco-realtime --target`` run (the Panda's [target]) logged."""
    from constrained_servo.cli.main import main
    from constrained_servo.exceptions import RenderError
    from constrained_servo.robot.setup import load_robot
    from constrained_servo.runtime import MujocoRealtime

    try:
        MujocoRealtime(load_robot("panda")).close()
    except RenderError as e:
        pytest.skip(f"no OpenGL for the MuJoCo renderer here: {e}")
    out = tmp_path_factory.mktemp("served_target")
    argv = [
        "serve",
        "--world",
        "mujoco-realtime",
        "--target",
        "--seconds",
        "3",
        "--log",
        str(out / "bag"),
        "--json",
        str(out / "summary.json"),
    ]
    assert main(argv) == 0
    return {"bag": out / "bag", "summary": json.loads((out / "summary.json").read_text())}


def test_the_bag_has_the_goal_of_every_cycle_with_features(served_target):
    from constrained_servo.robot.setup import load_robot
    from constrained_servo.runtime.log import read_log

    run = read_log(served_target["bag"])
    assert run.config["goal"] == "target (live)"
    assert run.config["target_ids"] == list(load_robot("panda").target.ids)
    goals = run.target_goal
    m4 = run.features.shape[1]
    assert goals is not None and goals.shape == (int(np.sum(run.seq >= 0)), 5 + 2 * m4)
    # one row per cycle that held features, at that cycle's time
    np.testing.assert_array_equal(goals[:, 0], run.now[run.seq >= 0])
    seen = goals[:, 2] > -np.inf
    assert seen.any()
    s_goal = goals[seen, 5 : 5 + m4]
    assert np.all(np.isfinite(s_goal)) and np.all((s_goal > 0) & (s_goal < 640))
    # the fixed /servo/goal of a target run says nothing (zeros): the goals are per cycle
    assert not run.s_goal.any()


def test_replay_of_a_target_run_reproduces_the_commands(served_target, capsys):
    from constrained_servo.cli.main import main
    from constrained_servo.runtime.log import read_log, replay

    run = read_log(served_target["bag"])
    assert run.status.count("ok") + run.status.count("reduced") > 0  # the law ran on the goals
    assert main(["replay", str(served_target["bag"])]) == 0
    out = capsys.readouterr().out
    assert "| commands identical | yes |" in out
    assert f"| statuses equal | {len(run.now)} of {len(run.now)} |" in out
    # without the logged goals (what a replay had before) the commands differ
    run.target_goal = None
    assert not replay(run).identical
