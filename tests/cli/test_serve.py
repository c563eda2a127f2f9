"""``serve`` on the real-rig path (video files, driver classes) and ``replay``'s refusals:
one-line errors with rc 2 before any motion.
"""

from __future__ import annotations

import json

import pytest
from runtime_fakes import FakeRobot


@pytest.mark.parametrize("goal_images", [False, True])
def test_serve_with_video_files_and_a_robot_driver(videos, goal_images, tmp_path, capsys):
    from pathlib import Path

    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    folder = Path(videos[0]).parent
    goal = ["--goal-images", f"{folder / 'goal_left.png'},{folder / 'goal_right.png'}"]
    rc = main(
        [
            "serve",
            "--camera",
            f"opencv:{videos[0]},{videos[1]}",
            "--robot-driver",
            "runtime_fakes:FakeRobot",
            "--seconds",
            "0.6",
            "--json",
            str(tmp_path / "s.json"),
        ]
        + (goal if goal_images else [])
    )
    assert rc == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["frames"] >= 3 and summary["final_error_3d_m"] is None
    # the tags were found and the law ran toward the goal (rendered, or the rig's projection)
    assert summary["statuses"].get("ok", 0) > 0 and summary["final_error_px"] > 5.0
    # the files end after 0.25 s: no new frame, and the age limit (0.2 s) stops the arm
    assert summary["stops"].get("stopped-stale", 0) > 0
    robot = FakeRobot.instances[-1]
    assert robot.stopped == 1 and not robot.commands[-1][1].any()
    assert "cycles" in capsys.readouterr().out


def test_serve_with_a_camera_driver_and_ctrl_c_exits_0(tmp_path, capsys):
    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    rc = main(
        [
            "serve",
            "--camera-driver",
            "runtime_fakes:FakeCamera",
            "--robot-driver",
            "runtime_fakes:InterruptingRobot",
            "--seconds",
            "20",
            "--json",
            str(tmp_path / "s.json"),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "interrupted (Ctrl-C)" in out and "stopped-no-points" in out  # blank images
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["interrupted"] and summary["cycles"] < 60
    robot = FakeRobot.instances[-1]
    assert robot.stopped == 1 and not robot.commands[-1][1].any()


def test_a_failure_after_the_robot_connected_holds_it(videos, tmp_path, capsys):
    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    rc = main(
        [
            "serve",
            "--camera",
            f"opencv:{videos[0]},{videos[1]}",
            "--robot-driver",
            "runtime_fakes:FakeRobot",
            "--seconds",
            "1",
            "--log",
            str(tmp_path / "missing" / "bag"),
        ]
    )
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    robot = FakeRobot.instances[-1]
    assert robot.calls == 0 and robot.stopped == 1


@pytest.mark.parametrize(
    "argv, message",
    [
        (["serve", "--world", "gazebo", "--seconds", "1"], "invalid choice: 'gazebo'"),
        (
            ["serve", "--camera", "usb:0,1", "--robot-driver", "runtime_fakes:FakeRobot"],
            "valid choices: opencv:LEFT,RIGHT",
        ),
        (
            [
                "serve",
                "--camera",
                "opencv:/nonexistent/l.avi,/nonexistent/r.avi",
                "--robot-driver",
                "runtime_fakes:FakeRobot",
            ],
            "cannot open the left camera",
        ),
        (
            ["serve", "--camera", "opencv:0,1", "--robot-driver", "no_such_module_xyz:Arm"],
            "cannot import module",
        ),
        (
            ["serve", "--camera", "opencv:0,1", "--robot-driver", "runtime_fakes:NoMethods"],
            "lacks the robot protocol's method(s) command, stop",
        ),
        (
            [
                "serve",
                "--camera-driver",
                "runtime_fakes:Missing",
                "--robot-driver",
                "runtime_fakes:FakeRobot",
            ],
            "has no class 'Missing'",
        ),
        (["serve", "--robot-driver", "runtime_fakes:FakeRobot"], "serve needs --world"),
        *[
            (
                [
                    "serve",
                    "--camera-driver",
                    "runtime_fakes:FakeCamera",
                    "--robot-driver",
                    f"runtime_fakes:{cls}",
                ],
                message,
            )
            for cls, message in (
                ("WrongShapeRobot", "WrongShapeRobot: read() returned q of shape (3,)"),
                ("NaNRobot", "NaNRobot: read() returned a non-finite q"),
                ("WallClockRobot", "on time.monotonic()"),
            )
        ],
        (["serve", "--world", "mujoco-realtime", "--camera", "opencv:0,1"], "not with --world"),
        (["serve", "--world", "mujoco-realtime", "--log", "."], "exists; a bag is written"),
    ],
)
def test_bad_specs_are_one_line_rc_2_before_motion(argv, message, capsys):
    from constrained_servo.cli.main import main

    FakeRobot.instances.clear()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert all(r.calls == 0 for r in FakeRobot.instances)  # no command reached a robot


def test_help_of_serve_and_replay(capsys):
    from constrained_servo.cli.main import main

    assert main(["serve", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in (
        "--world",
        "--seconds",
        "--log",
        "--json",
        "--rate",
        "--camera-rate",
        "--camera",
        "--robot-driver",
        "--camera-driver",
        "--goal-images",
        "--law",
        "--rig",
    ):
        assert flag in out, flag
    assert main(["replay", "--help"]) == 0
    assert "LOG" in capsys.readouterr().out


def test_replay_of_something_that_is_not_a_bag_is_rc_2(tmp_path, capsys):
    from constrained_servo.cli.main import main

    junk = tmp_path / "run.mcap"
    junk.write_text("not a bag")
    for target in (junk, tmp_path / "missing", tmp_path):
        assert main(["replay", str(target)]) == 2
        err = capsys.readouterr().err
        assert (
            err.startswith("constrained-servo: error: LOG") and len(err.strip().splitlines()) == 1
        )
