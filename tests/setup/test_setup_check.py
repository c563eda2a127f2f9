"""Bring your own robot: the kinematic world's cameras, check-setup, new-robot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from constrained_servo import Camera, KinematicState, StereoRig, load_robot
from constrained_servo.exceptions import VisibilityError
from constrained_servo.loops.simulation import Scenario, make_controller, out_of_view, simulate


def _shifted_left(setup, dcx):
    """The setup with its left camera's principal point moved by dcx [px]."""
    cam = setup.rig.left
    K = cam.K.copy()
    K[0, 2] += dcx
    rig = StereoRig(Camera(K, cam.world_T_camera, cam.width, cam.height), setup.rig.right)
    return dataclasses.replace(setup, rig=rig)


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


def test_a_point_outside_an_image_is_lost_in_the_kinematic_run(panda):
    setup = _shifted_left(panda, -260.0)  # point 2 leaves the left image at the start only
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_start)
    assert out_of_view(setup.rig, kin.points_world(setup.points_tool)) == {"left": [2]}
    ctrl = make_controller(setup, "constrained", gain=3.0)
    tr = simulate(Scenario.from_setup(setup), ctrl, 200, record_measured=True)
    measured = np.asarray(tr.extra["measured"])
    assert np.isnan(measured[0, 8:12]).all() and np.isfinite(measured[0, :8]).all()
    assert tr.extra["status"][0] == "reduced"
    assert tr.extra["status"][-1] == "ok" and np.isfinite(measured[-1]).all()
    assert tr.reached  # the point comes back into view on the way


def test_every_point_in_view_changes_nothing(panda):
    ctrl = make_controller(panda, "stereo", gain=3.0)
    tr = simulate(Scenario.from_setup(panda, noise_px=0.3, seed=4), ctrl, 60, record_measured=True)
    assert set(tr.extra["status"]) == {"ok"} and np.isfinite(np.asarray(tr.extra["measured"])).all()
    wide = _shifted_left(panda, 0.0)  # the same rig, rebuilt: the same run to the bit
    tr2 = simulate(
        Scenario.from_setup(wide, noise_px=0.3, seed=4),
        make_controller(wide, "stereo", gain=3.0),
        60,
    )
    np.testing.assert_array_equal(tr.q, tr2.q)


def test_every_point_lost_stops_the_kinematic_run(panda):
    start = panda.q_start.copy()
    start[0] += 1.5  # the arm turned away: neither camera sees the plate
    ctrl = make_controller(panda, "constrained")
    tr = simulate(Scenario.from_setup(panda, q_start=start), ctrl, 3)
    assert tr.extra["status"] == ["stopped-no-points"] * 3
    np.testing.assert_array_equal(tr.q[-1], start)


def test_a_goal_out_of_view_is_an_error_naming_camera_points_and_tags(panda):
    setup = _shifted_left(panda, -700.0)  # the left camera sees nothing of the goal
    with pytest.raises(
        VisibilityError,
        match=r"at the goal configuration the left camera misses "
        r"points \[0, 1, 2, 3\] \(tags 0, 1, 2, 3\)",
    ):
        simulate(
            Scenario.from_setup(setup), make_controller(setup, "constrained"), 2, goal_in_view=True
        )
    # a virtual goal outside the images is accepted without goal_in_view (visibility studies)
    tr = simulate(Scenario.from_setup(setup), make_controller(setup, "constrained"), 2)
    assert tr.extra["status"] == ["stopped-no-points"] * 2


def test_kinematic_world_frames_lose_what_a_camera_cannot_see(panda):
    from constrained_servo.world.kinematic import KinematicWorld

    setup = _shifted_left(panda, -260.0)
    world = KinematicWorld(setup)
    s, valid = world.measure(world.render())
    assert valid.tolist() == [True, True, False, True] and np.isnan(s[8:12]).all()
    world.reset(setup.q_goal)
    assert world.measure(world.render())[1].all()


# -- check-setup --------------------------------------------------------------------------------
def _gl_or_skip():
    pytest.importorskip("mujoco")
    from conftest import no_gl

    from constrained_servo.world._gl import RenderError

    return RenderError, no_gl


def _moved_left_camera(tmp_path, name, dx):
    """ur5's robot file with the left camera's target moved by dx [m] along y."""
    from constrained_servo.robot.setup import robot_file

    text = robot_file("ur5").read_text()
    old = "eye = [1.15, 0.55, 1.10]\ntarget = [0.36, 0.18, 0.42]"
    assert old in text
    text = text.replace(old, f"eye = [1.15, 0.55, 1.10]\ntarget = [0.36, {0.18 + dx:.3f}, 0.42]")
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_check_setup_reports_views_conditioning_and_margins(tmp_path, capsys):
    from constrained_servo.cli import main

    RenderError, no_gl = _gl_or_skip()
    try:
        rc = main(["check-setup", "ur5", "--out", str(tmp_path / "frames")])
    except RenderError as e:
        no_gl(e)
    out = capsys.readouterr()
    assert rc == 0, out.err
    for row in (
        "| start | left | 4/4 |",
        "| start | right | 4/4 |",
        "| goal | left | 4/4 |",
        "| goal | right | 4/4 |",
        "cond(J) stereo",
        "joint-limit margin [rad]",
    ):
        assert row in out.out, row
    assert "a run can work" in out.out and out.err == ""
    names = sorted(p.name for p in (tmp_path / "frames").iterdir())
    assert names == [
        "check_goal_left.png",
        "check_goal_right.png",
        "check_start_left.png",
        "check_start_right.png",
    ]


def test_check_setup_names_camera_configuration_and_tags(tmp_path, capsys):
    from constrained_servo import load_robot
    from constrained_servo.cli import main
    from constrained_servo.setup.setup_check import check_setup

    RenderError, no_gl = _gl_or_skip()
    path = _moved_left_camera(tmp_path, "aside", 0.45)  # the plate leaves the left image
    setup = load_robot(path)
    try:
        report = check_setup(setup)
    except RenderError as e:
        no_gl(e)
    left = [v for v in report.views if v.camera == "left"]
    right = [v for v in report.views if v.camera == "right"]
    assert all(v.missing for v in left) and not any(v.missing for v in right)
    assert all(v.border_margin_px < 0 for v in left) and not report.ok
    # the goal out of the left camera's view: the goal rule, an error before any rendering
    assert main(["check-setup", str(path), "--out", str(tmp_path / "f")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "goal of ur5: the left camera cannot see control points" in line
    assert not (tmp_path / "f").exists()
    argv = ["check-setup", str(path), "--out", str(tmp_path / "f"), "--allow-unreachable"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "kept as asked (--allow-unreachable)" in err[0]
    err = err[1:]
    missing = [ln for ln in err if "not detected" in ln]
    assert {("start" in ln, "goal" in ln) for ln in missing} == {(True, False), (False, True)}
    for ln, v in zip(missing, left):
        assert ln.startswith("constrained-servo: problem: left camera at the ")
        assert f"tags {', '.join(map(str, v.missing))} not detected" in ln
    assert all("left camera" in ln for ln in err)


def test_check_setup_bad_robot_is_one_line(tmp_path, capsys):
    from constrained_servo.cli import main

    assert main(["check-setup", "nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "valid choices" in err[0]


def test_world_goal_error_names_camera_tags_configuration_and_frames(tmp_path):
    from constrained_servo.loops.world_run import run_in_world

    RenderError, no_gl = _gl_or_skip()
    setup = load_robot(_moved_left_camera(tmp_path, "aside", 0.45))
    with pytest.raises(VisibilityError) as err:
        try:
            run_in_world(setup, "constrained", 5)
        except RenderError as e:
            no_gl(e)
    msg = str(err.value)
    assert "at the goal configuration [0.3, -1.7, 1.55" in msg
    assert "the left camera misses tags" in msg and "right camera" not in msg
    folder = msg.split("are in ")[1].split(";")[0]
    from pathlib import Path

    assert sorted(p.name for p in Path(folder).iterdir()) == [
        "check_goal_left.png",
        "check_goal_right.png",
    ]


def test_kinematic_run_with_the_goal_out_of_view_is_one_line(tmp_path, capsys):
    from constrained_servo.cli import main

    path = _moved_left_camera(tmp_path, "aside", 0.45)
    assert main(["run", "--robot", str(path), "--steps", "3"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "the left camera cannot see control points" in err[0], err
    assert "right camera" not in err[0] and "the goal is unreachable" in err[0]
    assert captured.out == ""  # refused before the run's header


# -- new-robot ----------------------------------------------------------------------------------
UR10_START = "0.3322,-0.3843,-0.9581,0.5090,1.5393,1.5699"


def _one_line(capsys):
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


@pytest.mark.parametrize(
    "extra, words",
    [
        (
            ["--tool", "tool1"],
            ["--tool: no frame 'tool1'", "links, joints and frames: tool0,", "frames URDF"],
        ),
        (["--tool", "tool0", "--start", "0,0"], ["--start: expected 6", "shoulder_pan_joint"]),
        (
            ["--tool", "tool0", "--goal", "0,0,4,0,0,0"],
            ["--goal: joint elbow_joint = 4 rad is outside its limits"],
        ),
        (
            ["--tool", "tool0", "--locked", "elbo_joint"],
            ["--locked: unknown joint 'elbo_joint'", "did you mean 'elbow_joint'?"],
        ),
        (
            ["--tool", "tool0", "--start", UR10_START, "--goal", "3.4" + UR10_START[6:]],
            ["no camera placement sees the plate", "start and the goal"],
        ),
    ],
)
def test_new_robot_bad_input_is_one_line(tmp_path, capsys, extra, words):
    from constrained_servo.cli import main

    out = tmp_path / "r.toml"
    assert main(["new-robot", "--erd", "ur10", "--out", str(out), *extra]) == 2
    line = _one_line(capsys)
    for w in words:
        assert w in line, line
    assert not out.exists()


def test_new_robot_unparsable_urdf_and_unknown_name(tmp_path, capfd):
    from constrained_servo.cli import main

    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link")
    assert (
        main(["new-robot", "--urdf", str(bad), "--tool", "x", "--out", str(tmp_path / "r.toml")])
        == 2
    )
    assert "is not a valid URDF: invalid XML" in _one_line(capfd)
    bad.write_text(
        '<robot name="x"><link name="a"/><link name="b"/><joint name="j" '
        'type="revolute"><parent link="a"/><child link="b"/></joint></robot>'
    )
    assert (
        main(["new-robot", "--urdf", str(bad), "--tool", "b", "--out", str(tmp_path / "r.toml")])
        == 2
    )
    err = capfd.readouterr().err.strip().splitlines()  # the C++ parser's own lines too
    assert len(err) == 1 and "is not a valid URDF" in err[0] and "does not specify limits" in err[0]
    assert (
        main(["new-robot", "--erd", "ur11", "--tool", "tool0", "--out", str(tmp_path / "r.toml")])
        == 2
    )
    assert "did you mean ur10" in _one_line(capfd)
    bad.write_text(  # continuous joints are an arm's (tests/test_continuous_joints.py), a
        # floating one is not
        '<robot name="x"><link name="a"/><link name="b"/><joint name="j" '
        'type="floating"><parent link="a"/><child link="b"/></joint></robot>'
    )
    assert (
        main(["new-robot", "--urdf", str(bad), "--tool", "b", "--out", str(tmp_path / "r.toml")])
        == 2
    )
    assert "joints j are free, planar or spherical" in _one_line(capfd)


def test_new_robot_ur10_passes_check_setup_and_reaches_the_goal(tmp_path, capsys):
    import json

    from constrained_servo.cli import main
    from constrained_servo.toml_io import loads

    RenderError, no_gl = _gl_or_skip()
    out = tmp_path / "ur10.toml"
    try:
        rc = main(["new-robot", "--erd", "ur10", "--tool", "tool0", "--out", str(out)])
    except RenderError as e:
        no_gl(e)
    assert rc == 0, capsys.readouterr().err
    text = out.read_text()
    raw = loads(text)
    assert raw["urdf"] == {
        "distribution": "example-robot-data",
        "path": "example-robot-data/robots/ur_description/urdf/ur10_robot.urdf",
    }
    for section in (
        "[urdf]",
        "[model]",
        "[points]",
        "[tags]",
        "[configurations]",
        "[control]",
        "[world]",
        "[cameras.left]",
        "[cameras.right]",
    ):
        head = text.split(section)[0].rstrip().splitlines()
        body = text.split(section)[1].split("[")[0]
        assert head[-1].startswith("#") or "#" in body, section  # every section is commented
    setup = load_robot(out)
    lo, hi = setup.model.lowerPositionLimit, setup.model.upperPositionLimit
    assert np.all((setup.q_start > lo) & (setup.q_start < hi))
    assert np.all((setup.q_goal > lo) & (setup.q_goal < hi))
    assert not np.allclose(setup.q_start, setup.q_goal)
    capsys.readouterr()
    assert main(["check-setup", str(out), "--out", str(tmp_path / "frames")]) == 0
    trace = tmp_path / "t.json"
    assert (
        main(
            [
                "run",
                "--robot",
                str(out),
                "--world",
                "mujoco",
                "--steps",
                "800",
                "--gain",
                "5",
                "--json",
                str(trace),
            ]
        )
        == 0
    )
    d = json.loads(trace.read_text())
    assert d["reached"], (d["final_error_3d_m"], d["final_error_px"])


def test_help_of_the_own_robot_commands(capsys):
    from constrained_servo.cli import main

    assert main(["new-robot", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    for flag in (
        "--urdf PATH",
        "--erd NAME",
        "--tool FRAME",
        "--out FILE",
        "--start Q",
        "--goal Q",
        "--locked J,...",
    ):
        assert flag in out, flag
    assert main(["check-setup", "--help"]) == 0
    out = capsys.readouterr().out
    usage = " ".join(out.split())
    assert (
        "check-setup [-h] [--out DIR] [--images LEFT,RIGHT | --camera opencv:LEFT,RIGHT]" in usage
    )
    assert "[--allow-unreachable] ROBOT" in usage
    assert "Exit status 0" in " ".join(out.split())
    assert main(["--help"]) == 0
    listing = capsys.readouterr().out
    assert "new-robot" in listing and "check-setup" in listing
