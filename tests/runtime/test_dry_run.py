"""Issue 28, deliverable 2: cameras without an arm (``serve --dry-run``, ``check-setup
--images`` / ``--camera``) on frames rendered from the simulated world, as PNG files and as
video files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import no_gl

from constrained_servo.cli import main
from constrained_servo.robot.setup import load_robot, robot_file


@pytest.fixture(scope="module")
def ur5():
    return load_robot("ur5")


@pytest.fixture(scope="module")
def frames(tmp_path_factory, ur5):
    """The UR5 world's start pair as PNG files and as two MJPG videos (40 frames, 20 fps),
    with the true tool pose at the start."""
    import cv2

    pytest.importorskip("mujoco")
    from constrained_servo.exceptions import RenderError
    from constrained_servo.robot.kinematics import KinematicState
    from constrained_servo.world import MujocoWorld

    out = tmp_path_factory.mktemp("frames")
    try:
        with MujocoWorld(ur5) as w:
            w.reset(ur5.q_start)
            frame = w.render()
    except RenderError as e:
        no_gl(e)
    files = {}
    for name, img in (("left", frame.left), ("right", frame.right)):
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(out / f"{name}.png"), bgr)
        vw = cv2.VideoWriter(
            str(out / f"{name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (640, 480)
        )
        for _ in range(40):
            vw.write(bgr)
        vw.release()
        files[name] = out / f"{name}.png"
        files[f"{name}_avi"] = out / f"{name}.avi"
    kin = KinematicState(ur5.model, ur5.tool_frame)
    kin.update(ur5.q_start)
    files["pose"] = kin.tool_pose()
    files["images"] = (frame.left, frame.right)
    return files


def _moved_left(tmp_path: Path, dy: float) -> Path:
    text = robot_file("ur5").read_text()
    old = "eye = [1.15, 0.55, 1.10]\ntarget = [0.36, 0.18, 0.42]"
    assert old in text
    path = tmp_path / "ur5_moved.toml"
    path.write_text(
        text.replace(old, f"eye = [1.15, 0.55, 1.10]\ntarget = [0.36, {0.18 + dy}, 0.42]")
    )
    return path


def test_the_plate_pose_is_recovered_from_the_frames_alone(ur5, frames):
    from constrained_servo.setup.frames_check import check_frames

    report = check_frames(ur5, *frames["images"])
    assert report.ok, report.problems
    assert [v.detected for v in report.views] == [(0, 1, 2, 3)] * 2
    pose = frames["pose"]
    assert np.linalg.norm(report.plate_pose[:3, 3] - pose.translation) < 1e-3  # [m]
    assert np.linalg.norm(report.plate_pose[:3, :3] - pose.rotation) < 1e-2
    assert all(v.reprojection_rms_px < 0.5 for v in report.views)
    assert report.epipolar_rms_px < 0.3


def test_check_setup_on_image_files_and_on_video_files(ur5, frames, tmp_path, capsys):
    for src in (
        ["--images", f"{frames['left']},{frames['right']}"],
        ["--camera", f"opencv:{frames['left_avi']},{frames['right_avi']}"],
    ):
        out = tmp_path / src[0][2:]
        assert main(["check-setup", "ur5", *src, "--out", str(out)]) == 0
        text = capsys.readouterr().out
        assert "| left | 4/4 |" in text and "| right | 4/4 |" in text
        assert "no problem found" in text
        assert sorted(p.name for p in out.iterdir()) == ["frames_left.png", "frames_right.png"]


def test_a_rig_that_does_not_fit_the_cameras_is_named(frames, tmp_path, capsys):
    robot = _moved_left(tmp_path, 0.03)  # believed left camera turned by about 1.6 deg
    argv = ["check-setup", str(robot), "--images", f"{frames['left']},{frames['right']}"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert any("left camera: the tags' corners reproject" in ln for ln in err), err
    assert any("off its epipolar lines" in ln for ln in err), err
    # (the right camera's corners reproject off too: the plate's pose is triangulated
    # through both cameras, the wrong one included)


def test_a_camera_that_does_not_open_is_one_line_before_any_work(tmp_path, capsys):
    for argv in (
        ["check-setup", "ur5", "--camera", "opencv:/nonexistent/l.avi,/nonexistent/r.avi"],
        ["check-setup", "ur5", "--images", "/nonexistent/l.png,/nonexistent/r.png"],
        ["serve", "--camera", "opencv:/nonexistent/l.avi,/nonexistent/r.avi", "--dry-run"],
    ):
        assert main([*argv, *(["--out", str(tmp_path / "o")] if argv[0] != "serve" else [])]) == 2
        out = capsys.readouterr()
        assert out.out == "" and len(out.err.strip().splitlines()) == 1, out.err
        assert "/nonexistent/l." in out.err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--robot-driver", "runtime_fakes:FakeRobot"], "--dry-run commands nothing"),
        (["--world", "mujoco-realtime"], "--dry-run: not with --world"),
        ([], "--dry-run needs one of --camera"),
    ],
)
def test_dry_run_refuses_what_it_cannot_do(extra, words, capsys):
    cam = ["--camera", "opencv:0,1"] if extra != ["--world", "mujoco-realtime"] and extra else []
    assert main(["serve", "--dry-run", *cam, *extra]) == 2
    out = capsys.readouterr()
    assert words in out.err and len(out.err.strip().splitlines()) == 1


def test_dry_run_on_video_files_shows_and_logs_what_it_would_command(frames, tmp_path, capsys):
    from constrained_servo.runtime.log import read_log

    log = tmp_path / "bag"
    argv = ["serve", "--camera", f"opencv:{frames['left_avi']},{frames['right_avi']}"]
    argv += ["--robot", "ur5", "--no-robot", "--seconds", "1.6", "--detection", "thread"]
    argv += ["--json", str(tmp_path / "s.json"), "--log", str(log)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("dry run ")]
    assert 2 <= len(lines) <= 6  # about 2 Hz over 1.6 s (and the warm-up)
    seen = [ln for ln in lines if "tags left 4/4, right 4/4" in ln]
    assert seen and all("commanded: nothing" in ln for ln in lines)
    assert all("gate passes all 4 points" in ln and "would command |qdot|" in ln for ln in seen)
    assert "dry run: nothing was commanded" in out
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["dry_run"] is True and summary["statuses"].get("ok", 0) > 0
    run = read_log(log)
    assert len(run.frames) >= 3
    # every logged encoder reading is the held start: nothing moved it
    assert len(run.q) > 50 and np.allclose(run.q, load_robot("ur5").q_start)
    assert np.abs(run.qdot).max() > 0  # computed, not sent
    assert "ok" in run.status


def test_held_robot_and_the_gate_verdict():
    from constrained_servo.controller.gating import MeasurementGate
    from constrained_servo.robot.kinematics import KinematicState
    from constrained_servo.runtime.dry_run import HeldRobot, gate_verdict

    setup = load_robot("panda")
    robot = HeldRobot(setup.q_start)
    robot.command(np.ones(setup.model.nv))
    assert np.array_equal(robot.read().q, setup.q_start) and robot.commands == 1
    assert robot.largest_speed == pytest.approx(np.sqrt(setup.model.nv))
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_start)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    gate = MeasurementGate(setup.rig)
    assert gate_verdict(gate, s) == "passes all 4 points"
    s2 = s.copy()
    s2[4 * 2 + 3] += 20.0  # point 2's right v off its epipolar line
    verdict = gate_verdict(gate, s2)
    assert verdict.startswith("drops point 2 (") and "epipolar" in verdict
    s3 = np.full_like(s, np.nan)
    assert gate_verdict(gate, s3) == "no point to test"


def test_dry_run_with_a_camera_driver_and_no_tags_in_view(tmp_path, capsys):
    argv = ["serve", "--camera-driver", "runtime_fakes:FakeCamera", "--dry-run"]
    argv += ["--seconds", "1.2", "--detection", "thread", "--json", str(tmp_path / "s.json")]
    start = load_robot("panda").q_start + 0.05
    assert main([*argv, "--start", ",".join(map(str, start))]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("dry run ")]
    assert lines and all("commanded: nothing" in ln for ln in lines)
    blank = "tags left 0/4 (missing 0, 1, 2, 3), right 0/4 (missing 0, 1, 2, 3)"
    assert any(blank in ln and "gate no point to test" in ln for ln in lines), lines
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["dry_run"] is True and "ok" not in summary["statuses"]
    assert main([*argv, "--start", "0,0"]) == 2
    assert "--start: expected 7" in capsys.readouterr().err
    assert main(["serve", "--world", "mujoco-realtime", "--start", "0,0,0,0,0,0,0"]) == 2
    assert "--start goes with --dry-run" in capsys.readouterr().err
