"""The command line of image-in-the-loop runs: run, demo and calibrate with --world mujoco."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import no_gl

from constrained_servo.cli import main
from constrained_servo.vision.overlay import _line_ends


@pytest.fixture(scope="module")
def gl():
    from constrained_servo import load_robot
    from constrained_servo.exceptions import RenderError
    from constrained_servo.world import MujocoWorld

    try:
        MujocoWorld(load_robot("panda")).close()
    except RenderError as e:
        no_gl(e)


def test_run_in_the_world_writes_the_prescribed_keys(gl, tmp_path, capsys):
    path = tmp_path / "trace.json"
    assert (
        main(
            [
                "run",
                "--world",
                "mujoco",
                "--law",
                "stereo",
                "--steps",
                "300",
                "--camera-rate",
                "50",
                "--latency",
                "0.04",
                "--gain",
                "3",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    assert "world mujoco: camera 50 Hz, latency 0.04 s" in capsys.readouterr().out
    d = json.loads(path.read_text())
    assert d["world"] == "mujoco" and d["camera_rate_hz"] == 50 and d["latency_s"] == 0.04
    assert len(d["detected"]) == len(d["frame_time_s"]) == 31  # t = 0, 0.02, ..., 0.6 s
    assert d["detected_fraction"] == 1.0 and len(d["q"]) == 301 and d["dt"] == 0.002
    # the watchdogs of the image loop: gate on by default, nothing gated, nothing dropped
    assert d["gate_on"] is True and not any(d.get("gate", []))
    assert d["frames_dropped"] == 0 and d["end_reason"] is None
    assert d["max_feature_age_s"] == pytest.approx(3 * 0.02 + 0.04)
    for key in (
        "final_error_3d_m",
        "final_error_px",
        "converged",
        "iterations_to_converge",
        "path_straightness",
        "joint_limits",
        "at_limit",
        "goal_features",
    ):
        assert key in d
    start = np.linalg.norm(np.subtract(d["tool_position"][0], d["goal_tool_position"]))
    end = np.linalg.norm(np.subtract(d["tool_position"][-1], d["goal_tool_position"]))
    assert end < 0.5 * start  # 0.6 s at 3/s: the error shrinks by e^-1.6 (late, so less)


def test_calibrated_rig_and_estimated_f_drive_the_loop(gl, tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    assert (
        main(["calibrate", "--robot", "panda", "--out", str(rig), "--views", "8", "--seed", "2"])
        == 0
    )
    out = capsys.readouterr().out
    assert "focal length error [%]" in out and rig.is_file()
    path = tmp_path / "t.json"
    assert (
        main(
            [
                "run",
                "--world",
                "mujoco",
                "--rig",
                str(rig),
                "--fundamental",
                "estimated",
                "--steps",
                "600",
                "--gain",
                "3",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    d = json.loads(path.read_text())
    assert d["fundamental"] == "estimated" and d["rig_file"] == str(rig)
    assert d["final_error_3d_m"] < 0.01
    # the rig file's F from correspondences is the one used (no world needed to get it)
    from constrained_servo import load_robot
    from constrained_servo.loops.world_run import WorldRun, _estimated_fundamental
    from constrained_servo.setup.calibration import read_fundamental

    F = _estimated_fundamental(
        None, load_robot("panda"), WorldRun(rig_file=rig, fundamental="estimated")
    )
    np.testing.assert_array_equal(F, read_fundamental(rig, "F_estimated"))


def test_world_options_without_the_world_are_warned_about(capsys):
    assert main(["run", "--law", "left", "--camera-rate", "60", "--steps", "2"]) == 0
    err = capsys.readouterr().err
    assert "--camera-rate: image-loop options, ignored unless --world mujoco" in err


def test_no_gate_switches_the_gate_off(gl, tmp_path, capsys):
    path = tmp_path / "trace.json"
    assert (
        main(["run", "--world", "mujoco", "--no-gate", "--steps", "40", "--json", str(path)]) == 0
    )
    assert "gate off" in capsys.readouterr().out
    assert json.loads(path.read_text())["gate_on"] is False
    assert main(["run", "--law", "left", "--no-gate", "--steps", "2"]) == 0
    assert "--no-gate: image-loop options, ignored unless --world mujoco" in capsys.readouterr().err


def test_missing_rig_file_is_one_line_before_work(tmp_path, capsys):
    assert main(["run", "--world", "mujoco", "--rig", str(tmp_path / "no.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rig" in err[0]


def test_demo_in_the_world_writes_frames_and_a_movie(gl, tmp_path, capsys):
    out = tmp_path / "demo"
    assert (
        main(["demo", "--world", "mujoco", "--steps", "150", "--no-html", "--out", str(out)]) == 0
    )
    listed = capsys.readouterr().out
    for name in (
        "frame_start_left.png",
        "frame_end_right.png",
        "left_camera.gif",
        "comparison.md",
        "trace_constrained.json",
    ):
        assert (out / name).is_file() and name in listed
    import imageio.v2 as imageio

    frames = imageio.mimread(out / "left_camera.gif")
    assert len(frames) >= 3 and frames[0].shape[:2] == (480, 640)


def test_epipolar_line_ends_lie_on_the_line():
    rng = np.random.default_rng(4)
    for _ in range(50):
        line = rng.normal(size=3)
        line[2] = -(line[0] * rng.uniform(0, 640) + line[1] * rng.uniform(0, 480))  # crosses
        ends = _line_ends(line, 640, 480)
        assert ends is not None
        for x, y in ends:
            assert abs(line[0] * x + line[1] * y + line[2]) / np.hypot(*line[:2]) < 1.0
            assert -1 <= x <= 640 and -1 <= y <= 480


def test_apriltag_library_detector_drives_the_loop(gl, tmp_path):
    pytest.importorskip("pupil_apriltags")
    path = tmp_path / "t.json"
    assert (
        main(
            [
                "run",
                "--world",
                "mujoco",
                "--detector",
                "apriltag",
                "--steps",
                "400",
                "--gain",
                "3",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    d = json.loads(path.read_text())
    assert d["detector"] == "apriltag" and d["detected_fraction"] == 1.0
