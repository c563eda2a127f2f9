import json

import numpy as np
import pytest

from constrained_servo.cli import main

TRACE_KEYS = {
    "robot", "law", "dt", "gain", "q", "qdot", "screw", "features", "goal_features",
    "tool_position", "goal_tool_position", "final_error_3d_m", "final_error_px", "converged",
    "joint_limits",
}


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_run_writes_the_json_trace(tmp_path, robot):
    out = tmp_path / "t.json"
    steps = 120
    assert main(["run", "--robot", robot, "--law", "constrained", "--steps", str(steps),
                 "--gain", "3", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert TRACE_KEYS <= set(d)
    n = 7 if robot == "panda" else 6
    assert np.shape(d["q"]) == (steps + 1, n)
    assert np.shape(d["qdot"]) == (steps, n)
    assert np.shape(d["screw"]) == (steps, 6)
    assert np.shape(d["features"]) == (steps + 1, 16)
    assert np.shape(d["tool_position"]) == (steps + 1, 3)
    assert len(d["joint_limits"]["lower"]) == n
    assert d["converged"] and d["final_error_3d_m"] < 1e-3


def test_run_options_reach_the_simulation(tmp_path):
    out = tmp_path / "t.json"
    start = "0.1,-0.3,0.0,-2.2,0.0,2.0,0.785"
    assert main(["run", "--law", "left", "--steps", "5", "--dt", "0.01", "--gain", "0.5",
                 "--start", start, "--goal-noise", "1", "--noise", "0.5", "--seed", "7",
                 "--jacobian", "desired", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["law"] == "left" and d["dt"] == 0.01 and d["gain"] == 0.5
    np.testing.assert_allclose(d["q"][0], [float(x) for x in start.split(",")])


def test_bad_input_is_a_clean_error(capsys):
    assert main(["run", "--robot", "nope", "--steps", "2"]) == 2
    assert "valid choices" in capsys.readouterr().err
    assert main(["run", "--start", "0,0", "--steps", "2"]) == 2
    assert "start" in capsys.readouterr().err


def test_demo_prints_table_and_writes_plots(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--steps", "150", "--gain", "3", "--out", str(out), "--no-html"]) == 0
    text = capsys.readouterr().out
    for law in ("left", "right", "stereo", "constrained"):
        assert f"| {law} |" in text
    for name in ("image_trajectories", "tool_paths", "screws", "errors"):
        assert (out / f"{name}.png").stat().st_size > 10_000
