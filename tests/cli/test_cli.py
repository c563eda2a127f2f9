import json
import re

import numpy as np
import pytest

from constrained_servo.cli import main

TRACE_KEYS = {
    "robot",
    "law",
    "dt",
    "gain",
    "q",
    "qdot",
    "screw",
    "features",
    "goal_features",
    "tool_position",
    "goal_tool_position",
    "final_error_3d_m",
    "final_error_px",
    "converged",
    "joint_limits",
}


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_run_writes_the_json_trace(tmp_path, robot):
    out = tmp_path / "t.json"
    steps = 120
    assert (
        main(
            [
                "run",
                "--robot",
                robot,
                "--law",
                "constrained",
                "--steps",
                str(steps),
                "--gain",
                "3",
                "--json",
                str(out),
            ]
        )
        == 0
    )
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
    assert (
        main(
            [
                "run",
                "--law",
                "left",
                "--steps",
                "5",
                "--dt",
                "0.01",
                "--gain",
                "0.5",
                "--start",
                start,
                "--goal-noise",
                "1",
                "--noise",
                "0.5",
                "--seed",
                "7",
                "--jacobian",
                "desired",
                "--json",
                str(out),
            ]
        )
        == 0
    )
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
    for name in (
        "image_trajectories",
        "tool_paths",
        "screws",
        "errors",
        "epipolar_residual",
        "joints",
    ):
        assert (out / f"{name}.png").stat().st_size > 10_000
    listed = text.split("output folder:")[1]
    written = sorted(p.name for p in out.iterdir())
    assert {"comparison.md", "trace_left.json", "trace_constrained.json"} <= set(written)
    for name in written:  # the demo lists everything it wrote
        assert f"  {name}\n" in listed, name
    assert "reached" in (out / "comparison.md").read_text()


# -- help, version, studies -------------------------------------------------------------
def _exit_code(argv, capsys):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_version(capsys):
    import constrained_servo

    rc, out, _ = _exit_code(["--version"], capsys)
    assert rc == 0 and constrained_servo.__version__ in out


@pytest.mark.parametrize("module", ["constrained_servo", "constrained_servo.cli"])
def test_python_dash_m_runs_the_command(module):
    import subprocess
    import sys

    import constrained_servo

    r = subprocess.run(
        [sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and constrained_servo.__version__ in r.stdout, r.stderr


def test_help_of_every_subcommand_exits_0(capsys):
    for argv in (
        ["--help"],
        ["run", "--help"],
        ["demo", "--help"],
        ["screenshot", "--help"],
        ["study", "--help"],
    ):
        rc, out, _ = _exit_code(argv, capsys)
        assert rc == 0 and "usage:" in out, argv


def test_run_help_shows_defaults_choices_and_backends(capsys):
    _, out, _ = _exit_code(["run", "--help"], capsys)
    text = " ".join(re.sub(r"-\n\s+", "-", out).split())  # undo argparse's line wrapping
    # 400 steps, kinematic world
    assert "(default: 400;" in text and "(default: constrained)" in text
    for law in ("left", "right", "stereo", "constrained", "qp"):
        assert f"  {law} " in out, law
    for backend in ("daqp", "proxsuite", "osqp", "qpsolvers[:SOLVER]", "casadi[:PLUGIN]"):
        assert backend in text, backend
    for task in ("posture", "joint-limits", "image-centre", "orientation"):
        assert task in text
    assert "reached" in text and "iterations" in text  # the column legend


def test_study_help_lists_the_studies_and_forwards(capsys):
    from constrained_servo.studies import STUDIES

    _, out, _ = _exit_code(["study", "--help"], capsys)
    for name in STUDIES:
        assert name in out
    assert "section 5.2.4" in out  # one-line descriptions
    rc, out, _ = _exit_code(["study", "smoothness", "--help"], capsys)
    assert rc == 0 and "--jump-fraction" in out


def test_study_without_name_is_a_usage_error(capsys):
    rc, _, err = _exit_code(["study"], capsys)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "mono-vs-stereo" in err


# -- errors: one line, rc 2, the flag named, before any work -----------------------------
@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if anything is simulated."""
    import constrained_servo.cli.commands as cli

    def boom(*a, **k):
        raise AssertionError("simulate was called before the output path was checked")

    monkeypatch.setattr(cli, "simulate", boom)


def _one_line_error(capsys, flag):
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and flag in lines[0], err
    return lines[0]


@pytest.mark.parametrize("sub", ["run", "demo"])
def test_path_checks_fail_before_any_work(tmp_path, capsys, no_work, sub):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = {
        "run": [
            ("--json", folder),
            ("--html", folder),
            ("--json", a_file / "sub" / "t.json"),
            ("--html", a_file / "r.html"),
        ],
        "demo": [("--out", a_file), ("--out", a_file / "sub")],
    }[sub]
    for flag, path in cases:
        assert main([sub, flag, str(path), "--steps", "2"]) == 2, (flag, path)
        _one_line_error(capsys, flag)


def test_unwritable_location_fails_before_any_work(tmp_path, capsys, no_work, monkeypatch):
    import os

    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    monkeypatch.setattr(
        os, "access", lambda p, mode: False if str(p) == str(locked) else real(p, mode)
    )
    assert main(["run", "--json", str(locked / "t.json")]) == 2
    assert "permission" in _one_line_error(capsys, "--json")
    assert main(["demo", "--out", str(locked / "out")]) == 2
    _one_line_error(capsys, "--out")


def test_screenshot_checks_its_paths_first(tmp_path, capsys):
    html = str(tmp_path / "missing.html")
    assert main(["screenshot", html, "--out", str(tmp_path / "x.png")]) == 2
    _one_line_error(capsys, "missing.html")
    assert main(["screenshot", html, "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "--out")


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["run", "--noise", "-1"], "--noise"),
        (["run", "--goal-noise", "nan"], "--goal-noise"),
        (["run", "--steps", "0"], "--steps"),
        (["run", "--dt", "-0.1"], "--dt"),
        (["run", "--law", "qp", "--backend", "nope"], "--backend"),
        (["run", "--law", "nope"], "--law"),
    ],
)
def test_bad_options_are_one_line_usage_errors(capsys, no_work, argv, flag):
    rc, _, err = _exit_code(argv, capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0] and "Traceback" not in err, err


def test_wrong_joint_count_names_the_flag(capsys, no_work):
    assert main(["run", "--goal", "0,0,0"]) == 2
    assert "expected 7" in _one_line_error(capsys, "--goal")


def test_robot_file_errors_name_file_and_key(tmp_path, capsys, no_work):
    from constrained_servo.robot.setup import robot_file

    text = robot_file("panda").read_text()
    bad = tmp_path / "x.toml"
    bad.write_text(text.replace("gain = 1.0", 'gain = "abc"'))
    assert main(["run", "--robot", str(bad)]) == 2
    at = text.splitlines().index("gain = 1.0      # [1/s]") + 1
    line = _one_line_error(
        capsys, f'x.toml, line {at}: control.gain: expected a number in (0, 100] [1/s], got "abc"'
    )
    assert line.count("x.toml") == 1
    bad.write_text(text.replace('tool_frame = "panda_hand_tcp"', 'tool_frame = "panda_hnd"'))
    assert main(["run", "--robot", str(bad)]) == 2
    line = _one_line_error(capsys, "model.tool_frame")
    assert "'panda_hand'" in line and len(line) - len(str(bad)) < 200
    bad.write_text(text.replace('tool_frame = "panda_hand_tcp"', 'tool_frame = "zzz"'))
    assert main(["run", "--robot", str(bad)]) == 2
    line = _one_line_error(capsys, "model.tool_frame")
    assert line.split("last ones: ")[1].count(", ") <= 9 and len(line) - len(str(bad)) < 400
    bad.write_text(text.replace("start = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]", "start = [0.0]"))
    assert main(["run", "--robot", str(bad)]) == 2
    assert _one_line_error(capsys, "configurations.start").count("x.toml") == 1
    bad.write_text(text.replace("eye = [1.20, -0.35, 1.10]", "eye = [0.50, 0.0, 0.35]"))
    assert main(["run", "--robot", str(bad)]) == 2
    _one_line_error(capsys, "cameras.right")


def test_options_of_another_law_are_warned_about(capsys):
    assert (
        main(
            ["run", "--law", "left", "--backend", "daqp", "--secondary", "posture", "--steps", "2"]
        )
        == 0
    )
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "warning" in ln]
    assert len(warnings) == 1
    assert "--backend" in warnings[0] and "--secondary" in warnings[0] and "--law qp" in warnings[0]
    assert (
        main(["run", "--law", "qp", "--backend", "daqp", "--posture-gain", "1", "--steps", "2"])
        == 0
    )
    assert "--posture-gain" in capsys.readouterr().err


def test_run_prints_a_header(capsys):
    assert main(["run", "--law", "stereo", "--steps", "3", "--noise", "0.5"]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    for word in (
        "robot panda;",
        "law stereo;",
        "rig",
        "baseline",
        "measurement noise 0.5 px",
        "3 steps of 0.02 s",
    ):
        assert word in head, (word, head)


@pytest.mark.parametrize("law", ["left", "right", "stereo", "constrained", "qp"])
def test_start_outside_the_limits_is_one_warning_line(capsys, law):
    from constrained_servo import load_robot

    setup = load_robot("panda")
    q = setup.q_start.copy()
    q[0] = setup.model.upperPositionLimit[0] + 7.0
    argv = ["run", "--law", law, "--steps", "3", "--start", ",".join(map(str, q))]
    if law == "qp":
        argv += ["--backend", "daqp"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "panda_joint1" in lines[0] and f"{q[0]:.4g}" in lines[0] and "limits" in lines[0]
    assert ("relaxes" if law == "qp" else "clips") in lines[0]


# -- words: settled, reached, iterations ------------------------------------------------
def test_settled_is_not_reached(tmp_path, capsys):
    from constrained_servo.loops.simulation import REACHED_3D_M, REACHED_PX

    out = tmp_path / "left.json"
    assert (
        main(["run", "--law", "left", "--steps", "300", "--goal-noise", "1", "--json", str(out)])
        == 0
    )
    d = json.loads(out.read_text())
    assert d["settled"] and d["converged"] == d["settled"]
    assert d["final_error_3d_m"] > REACHED_3D_M and not d["reached"]
    assert d["reached_tolerance"] == {"error_3d_m": REACHED_3D_M, "error_px": REACHED_PX}
    text = capsys.readouterr().out
    assert "| left | " in text and "| True | False |" in text
    for column in ("iterations", "settled", "reached"):
        assert f"\n{column} " in text  # the legend under the table
    out2 = tmp_path / "stereo.json"
    assert (
        main(["run", "--law", "stereo", "--steps", "300", "--goal-noise", "1", "--json", str(out2)])
        == 0
    )
    d2 = json.loads(out2.read_text())
    assert d2["settled"] and d2["reached"] and d2["final_error_3d_m"] <= REACHED_3D_M


# -- live viewer: table first, then the prompt; --no-wait ---------------------------------
class _FakeViewer:
    events: list[str] = []

    def __init__(self, *a, **k):
        self.url = "http://127.0.0.1:0/static/"

    def on_step(self, *a):
        pass

    def finish(self):
        _FakeViewer.events.append("finish")

    def hold(self):
        _FakeViewer.events.append("hold")

    def close(self):
        _FakeViewer.events.append("close")


@pytest.mark.parametrize("no_wait", [False, True])
def test_live_viewer_table_before_prompt_and_no_wait(monkeypatch, capsys, no_wait):
    import constrained_servo.viz as viz

    _FakeViewer.events = []
    printed = []
    monkeypatch.setattr(viz, "LiveViewer", _FakeViewer)
    real_hold = _FakeViewer.hold
    monkeypatch.setattr(
        _FakeViewer, "hold", lambda self: (printed.append(capsys.readouterr().out), real_hold(self))
    )
    argv = ["run", "--steps", "3", "--meshcat"] + (["--no-wait"] if no_wait else [])
    assert main(argv) == 0
    if no_wait:
        assert _FakeViewer.events == ["finish", "close"]
    else:
        assert _FakeViewer.events == ["finish", "hold", "close"]
        assert "| constrained |" in printed[0]  # the table was out before the prompt


def test_live_viewer_prompt_ends_with_a_newline():
    import inspect

    from constrained_servo.viz import LiveViewer

    assert inspect.signature(LiveViewer.hold).parameters["prompt"].default.endswith("\n")


# -- study output folders --------------------------------------------------------------
def test_study_default_folders_are_shared_by_script_and_cli():
    import importlib
    from pathlib import Path

    from constrained_servo.studies import STUDIES

    for name, module in STUDIES.items():
        parser = importlib.import_module(f"constrained_servo.studies.{module}").build_parser()
        assert parser.get_default("out") == Path("study_output") / module, name


def test_study_refuses_a_non_empty_folder_without_force(tmp_path, capsys, monkeypatch):
    import constrained_servo.studies.smoothness as smoothness

    def boom(*a, **k):
        raise AssertionError("the study started before checking --out")

    monkeypatch.setattr(smoothness, "generate_rigs", boom)
    out = tmp_path / "previous"
    out.mkdir()
    (out / "report.md").write_text("an earlier run")
    assert main(["study", "smoothness", "--out", str(out)]) == 2
    assert "--force" in _one_line_error(capsys, "--out")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main(["study", "smoothness", "--out", str(a_file)]) == 2
    _one_line_error(capsys, "--out")
    with pytest.raises(AssertionError, match="before checking"):  # --force lets it start
        main(["study", "smoothness", "--out", str(out), "--force"])


def test_study_script_form_errors_are_one_line(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "previous"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    r = subprocess.run(
        [sys.executable, str(root / "studies" / "smoothness.py"), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**__import__("os").environ, "PYTHONPATH": str(root)},
    )
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "--force" in r.stderr, r.stderr


@pytest.mark.parametrize("law", ["constrained", "qp"])
def test_goal_outside_the_limits_is_an_error_unless_allowed(capsys, law):
    from constrained_servo import load_robot

    setup = load_robot("panda")
    q = setup.q_goal.copy()
    q[3] = setup.model.lowerPositionLimit[3] - 0.05  # panda_joint4, the points still in view
    argv = ["run", "--law", law, "--steps", "3", "--goal", ",".join(map(str, q))]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "constrained-servo: error: --goal: joint panda_joint4"
    )
    assert main([*argv, "--allow-unreachable"]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("constrained-servo: warning: --goal: joint panda_joint4 = ")
    assert f"{q[3]:.4g} rad is outside its limits" in lines[0] and "0.05 rad below" in lines[0]
    start = setup.q_start.copy()
    start[3] = q[3]
    assert main(["run", "--law", law, "--steps", "3", "--start", ",".join(map(str, start))]) == 0
    start_line = next(ln for ln in capsys.readouterr().err.splitlines() if ln.strip())
    # the same words up to the bounds
    assert start_line.split(" rad;")[0].replace("--start", "--goal") == lines[0].split(" rad,")[0]


@pytest.mark.skipif(not __import__("os").path.isdir("/proc/self"), reason="needs Linux /proc")
@pytest.mark.parametrize(
    "argv, flag",
    [
        (["run", "--json", "/proc/nope/t.json"], "--json"),
        (["run", "--html", "/proc/nope/r.html"], "--html"),
        (["demo", "--out", "/proc/nope"], "--out"),
        (["check-setup", "ur5", "--out", "/proc/nope"], "--out"),
    ],
)
def test_a_location_that_refuses_files_fails_before_any_work(capsys, no_work, argv, flag):
    # permission bits allow it (as root they always do): the check tries to write
    assert main(argv) == 2
    assert "/proc" in _one_line_error(capsys, flag)


def test_study_help_lists_all_and_study_all_help_has_no_rst(capsys):
    _, out, _ = _exit_code(["study", "--help"], capsys)
    assert re.search(r"^  all\s+every study", out, re.MULTILINE)
    rc, out, _ = _exit_code(["study", "all", "--help"], capsys)
    assert rc == 0 and "--quick" in out and "``" not in out


def test_a_quick_suite_index_marks_its_verdicts_quick_and_says_so(tmp_path):
    from constrained_servo.studies.framework import Claim
    from constrained_servo.studies.suite import write_html, write_index

    folder = tmp_path / "smoothness"
    folder.mkdir()
    (folder / "report.md").write_text("# smoothness\n")
    laws = {
        law: {"mean_peaks": 3.0, "mean_peaks_ci95": [2.0, 4.0]}
        for law in ("left", "right", "stereo")
    }
    summaries = {"smoothness": {"study": "smoothness", "laws": laws}}
    claims = [
        ("smoothness", Claim("monocular screws show sharp peaks", "reproduced", "3 peaks", 30)),
        ("smoothness", Claim("stereo paths are straight", "reproduced", "few", 3)),
    ]
    for quick in (False, True):
        text = write_index(
            tmp_path, summaries, claims, {"smoothness": 1.0}, 1.0, quick=quick
        ).read_text()
        page = write_html(tmp_path, summaries, claims, {"smoothness": 1.0}, quick=quick).read_text()
        peaks = next(ln for ln in text.splitlines() if "sharp peaks" in ln)
        few = next(ln for ln in text.splitlines() if "are straight" in ln)
        if quick:
            assert "quick run" in text.splitlines()[0].lower() and "n too small" in text
            assert "| reproduced (quick) | 30 |" in peaks
            assert "| not testable (quick) | 3 |" in few and "n too small" in few
            assert "reproduced (quick)" in page and "Quick run" in page
        else:
            assert "| reproduced | 30 |" in peaks and "| reproduced | 3 |" in few
            assert "quick" not in text.lower()
