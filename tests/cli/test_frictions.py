"""Issue 28, deliverables 5 and 7: one rule for unreachable goals; the smaller frictions."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from constrained_servo.cli import main
from constrained_servo.exceptions import UnreachableGoalError
from constrained_servo.robot.setup import load_robot
from constrained_servo.setup.reachable import check_goal_reachable, goal_problems

ROOT = Path(__file__).resolve().parents[2]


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


# -- the smaller frictions -----------------------------------------------------------------
def _subparsers() -> dict[str, argparse.ArgumentParser]:
    from constrained_servo.cli.parser import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


#: Options whose values are a fixed set, wherever they appear.
ENUMERATED = {
    "law",
    "detector",
    "world",
    "jacobian",
    "accelerate",
    "detection",
    "objective",
    "priority",
    "fundamental",
}


def test_every_option_with_a_fixed_set_of_values_shows_its_choices_in_the_usage():
    subs = _subparsers()
    with_choices: set[str] = set()
    for parser in subs.values():
        with_choices |= {a.dest for a in parser._actions if a.choices is not None}
    assert ENUMERATED <= with_choices
    checked = 0
    for name, parser in subs.items():
        usage = parser.format_usage()
        for a in parser._actions:
            if not a.option_strings:
                continue
            if a.dest in ENUMERATED or a.dest in with_choices:
                assert a.choices is not None, f"{name} {a.option_strings[0]} has no choices"
                assert "{" + ",".join(map(str, a.choices)) + "}" in usage.replace("\n", "")
                checked += 1
            # a help text that enumerates values "a|b" belongs to an option with choices
            # (QP backends are specs with a solver suffix, checked by their type)
            if a.choices is None and a.dest != "backend" and a.help:
                assert " | " not in a.help and "valid choices" not in a.help, (name, a.dest)
    assert checked >= 19
    assert subs["serve"]._option_string_actions["--world"].choices == ("mujoco-realtime",)


def test_run_and_serve_share_their_defaults():
    subs = _subparsers()
    run, serve = subs["run"], subs["serve"]
    for dest in ("detector", "gain"):
        assert run.get_default(dest) == serve.get_default(dest), dest
    assert run.get_default("detector") == "apriltag" and run.get_default("gain") is None
    help_text = serve.format_help()
    assert "task gain [1/s] (default: the robot file's)" in " ".join(help_text.split())


def test_no_help_text_carries_rest_markup(capsys):
    import re

    from constrained_servo._text import strip_roles

    assert strip_roles("see :mod:`~constrained_servo.studies.verdicts` and ``x``") == (
        "see verdicts and x"
    )
    assert strip_roles(":func:`a.b <c>` :class:`pkg.Cls`") == "a.b pkg.Cls"
    markup = re.compile(r":[a-z]+:`|``")
    from constrained_servo.studies import STUDIES

    for name in [*_subparsers(), *(f"study {n}" for n in [*STUDIES, "all"])]:
        assert main([*name.split(), "--help"]) == 0
        out = capsys.readouterr().out
        assert not markup.search(out), (name, markup.search(out))
    assert main(["study", "all", "--help"]) == 0
    assert "one of VERDICTS: reproduced" in " ".join(capsys.readouterr().out.split())


def test_screenshot_takes_out_and_the_positional_png_with_a_warning(tmp_path, capsys):
    html = str(tmp_path / "missing.html")
    assert main(["screenshot", html, "--out", str(tmp_path / "a.png")]) == 2
    assert _one_error(capsys).endswith(f"HTML: no such file: {html}")
    assert main(["screenshot", html, str(tmp_path / "a.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "deprecated: use screenshot HTML --out PNG" in err[0]
    assert "no such file" in err[1]
    assert main(["screenshot", html]) == 2
    assert "--out PNG" in _one_error(capsys)
    assert main(["screenshot", html, "b.png", "--out", "c.png"]) == 2
    assert "give the output PNG once" in _one_error(capsys)


def test_the_readme_names_the_study_folder_that_is_the_default():
    from constrained_servo.studies.suite import build_parser

    default = build_parser().get_default("out")
    readme = (ROOT / "README.md").read_text()
    assert f"study all --out {default}" in readme and "studies_output" not in readme


def test_rendered_frames_carry_a_legend():
    from constrained_servo.vision.overlay import LEGEND, annotate_frame

    setup = load_robot("panda")
    from constrained_servo.robot.kinematics import KinematicState

    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    img = np.full((480, 640, 3), 90, np.uint8)
    quad = {0: np.array([[300.0, 300.0], [340, 300], [340, 340], [300, 340]])}
    plain = annotate_frame(img, "left", setup.rig.F, s, quad, s)
    legend = annotate_frame(img, "left", setup.rig.F, s, quad, s, legend=True)
    corner = legend[:60, :200].astype(int)
    assert (corner.mean(axis=2) > 150).mean() > 0.5  # the light box
    for _, colour, _ in LEGEND:  # each marker's colour is in the box
        assert np.any(np.all(np.abs(corner - np.array(colour)) < 30, axis=2)), colour
    assert np.array_equal(plain[100:], legend[100:])  # nothing else moved


def test_calibrate_says_which_views_it_held_out(tmp_path, capsys):
    pytest.importorskip("mujoco")
    from conftest import no_gl

    from constrained_servo.exceptions import RenderError

    views = tmp_path / "views"
    argv = ["calibrate", "--views", "12", "--out", str(tmp_path / "rig.toml")]
    try:
        rc = main([*argv, "--save-images", str(views), "--fix-distortion"])
    except RenderError as e:  # pragma: no cover - machines without offscreen GL
        no_gl(e)
    out = capsys.readouterr()
    if rc == 2 and "OpenGL" in out.err:
        no_gl(RuntimeError(out.err))
    assert rc == 0, out.err
    saved = len(list(views.glob("left_*.png")))
    line = next(ln for ln in out.out.splitlines() if "calibration views written" in ln)
    held = int(line.split("(the ")[1].split(" held-out")[0])
    assert line.startswith(f"{saved} calibration views written to {views}")
    assert held >= 1 and f"views: {saved} for calibration, {held} held out" in out.out
    header = (tmp_path / "rig.toml").read_text().splitlines()[0]
    assert f"({saved} calibrated, {held} held out)" in header
