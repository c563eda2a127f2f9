"""``constrained-servo run --target``: bad input refused in one line (rc 2) before any motion,
the closed loop to a displaced target on both worlds, a target that runs away, --rig-error."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import umsgpack
from target_files import POSE, TAGS

from constrained_servo import load_robot
from constrained_servo.cli import main
from constrained_servo.exceptions import InvalidInputError
from constrained_servo.loops.simulation import Trace
from constrained_servo.viz.plots import plot_target_tracks
from constrained_servo.viz.replay import build_replay
from constrained_servo.viz.scene import TARGET_NODE

#: 5 cm from the default along the world's y.
MOVED = "0.575,-0.225,0.35,0,0,0.4"


def _target_file(tmp_path: Path, **changes: Any) -> Path:
    setup = load_robot("panda")
    table: dict[str, Any] = {
        "family": '"tag36h11"',
        "ids": [10, 11, 12, 13, 14, 15],
        "size": 0.045,
        "tags": TAGS,
        "pose": POSE,
        "tool_in_target": np.round(
            np.concatenate(
                [
                    setup.target.tool_in_target[:3, 3],
                    __import__("pinocchio").log3(setup.target.tool_in_target[:3, :3]),
                ]
            ),
            9,
        ).tolist(),
    }
    table.update(changes)
    lines = ["[target]"] + [f"{k} = {v}" for k, v in table.items()]
    path = tmp_path / "target.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(argv: list[str], capsys: Any) -> tuple[int, str, str]:
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


BAD_FILES = {
    "overlap": ({"ids": [0, 11, 12, 13, 14, 15]}, "ids: ids [0] are the tool's"),
    "two tags": ({"ids": [10, 11], "tags": TAGS[:2]}, "at least three tags"),
    "collinear": (
        {"tags": [[0.03 * k, 0.0, 0.0, 0.0, 0.0, 0.0] for k in range(6)]},
        "collinear",
    ),
    "not rigid": (
        {"tool_in_target": [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
        "tool_in_target: not a rigid transform",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_target_file_one_line_rc2_no_motion(tmp_path: Path, capsys: Any, case: str) -> None:
    changes, expected = BAD_FILES[case]
    path = _target_file(tmp_path, **changes)
    trace = tmp_path / "t.json"
    rc, out, err = _run(
        ["run", "--target", str(path), "--steps", "5", "--json", str(trace)], capsys
    )
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0] and str(path) in lines[0]
    assert not trace.exists() and "trace written" not in out


BAD_OPTIONS = {
    "motion": (["--target", "--target-motion", "spiral:1,2"], "--target-motion"),
    "motion numbers": (["--target", "--target-motion", "line:1,2"], "--target-motion"),
    "circle radius": (["--target", "--target-motion", "circle:-1,2"], "--target-motion"),
    "pose": (["--target", "--target-pose", "1,2,3"], "--target-pose"),
    "pose nan": (["--target", "--target-pose", "1,2,3,nan,0,0"], "--target-pose"),
    "rig error range": (["--target", "--rig-error", "20,5"], "--rig-error"),
    "rig error form": (["--rig-error", "1"], "--rig-error"),
    "rig error seed": (["--rig-error", "1,2,0.5"], "--rig-error"),
    "pose without target": (["--target-pose", MOVED], "needs --target"),
    "unseen at start": (["--target", "--target-pose", "3,3,0.35,0,0,0"], "do not see the target"),
}


@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_bad_target_options_one_line_rc2(tmp_path: Path, capsys: Any, case: str) -> None:
    flags, expected = BAD_OPTIONS[case]
    trace = tmp_path / "t.json"
    rc, out, err = _run(["run", *flags, "--steps", "5", "--json", str(trace)], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], err
    assert not trace.exists()


def test_missing_target_file(tmp_path: Path, capsys: Any) -> None:
    rc, _, err = _run(["run", "--target", str(tmp_path / "none.toml"), "--steps", "5"], capsys)
    assert rc == 2 and "none.toml" in err and "does not exist" in err


def _trace(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())  # type: ignore[no-any-return]


def test_kinematic_run_reaches_a_displaced_target(tmp_path: Path, capsys: Any) -> None:
    trace = tmp_path / "t.json"
    path = _target_file(tmp_path)
    argv = ["run", "--target", str(path), "--target-pose", MOVED, "--gain", "3"]
    rc, out, _ = _run([*argv, "--steps", "150", "--noise", "0.1", "--json", str(trace)], capsys)
    assert rc == 0, out
    d = _trace(trace)
    assert d["target_pose"] == pytest.approx([0.575, -0.225, 0.35, 0, 0, 0.4], abs=1e-12)
    assert d["final_target_error_3d_m"] < 5e-3
    assert d["final_target_error_3d_m"] == d["target_error_3d_m"][-1]
    assert len(d["target_error_3d_m"]) == len(d["q"])
    # final_error_3d_m keeps its meaning: the robot file's goal, 5 cm from where the tool is
    assert d["final_error_3d_m"] == pytest.approx(0.05, abs=5e-3)
    assert "final target error" in out


def test_mujoco_run_reaches_a_displaced_target(tmp_path: Path, capsys: Any) -> None:
    trace = tmp_path / "t.json"
    argv = ["run", "--world", "mujoco", "--target", "--target-pose", MOVED, "--gain", "3"]
    rc, out, _ = _run([*argv, "--steps", "1000", "--json", str(trace)], capsys)
    assert rc == 0, out
    d = _trace(trace)
    assert d["final_target_error_3d_m"] < 5e-3
    assert d["target_pose"][:3] == pytest.approx([0.575, -0.225, 0.35], abs=1e-12)
    assert d["final_error_3d_m"] == pytest.approx(0.05, abs=5e-3)


def test_once_goal_and_no_feedforward_recorded(tmp_path: Path, capsys: Any) -> None:
    trace = tmp_path / "t.json"
    argv = ["run", "--target", "--target-goal", "once", "--steps", "20", "--json", str(trace)]
    rc, _, err = _run([*argv, "--no-feedforward"], capsys)
    assert rc == 0
    assert "--no-feedforward: ignored with --target-goal once" in err
    d = _trace(trace)
    assert d["target_goal"] == "once" and d["target_feedforward"] is False
    goals = [g for g in d["target_goal_features"] if g is not None]
    assert goals and all(g == goals[0] for g in goals)


def test_a_target_running_away_stops_the_arm_safely(tmp_path: Path, capsys: Any) -> None:
    """0.5 m/s sideways: the target leaves the images within a second."""
    trace = tmp_path / "t.json"
    argv = ["run", "--target", "--target-motion", "line:0,0.5,0", "--gain", "3"]
    rc, _, _ = _run([*argv, "--steps", "100", "--json", str(trace)], capsys)
    assert rc == 0
    d = _trace(trace)
    qdot, q = np.asarray(d["qdot"]), np.asarray(d["q"])
    assert np.isfinite(qdot).all() and np.isfinite(q).all()
    lo, hi = np.asarray(d["joint_limits"]["lower"]), np.asarray(d["joint_limits"]["upper"])
    assert (q >= lo).all() and (q <= hi).all()
    assert d["status"][-1] == "stopped-target-lost"
    assert not qdot[-1].any()
    assert all(
        g is None
        for g, s in zip(d["target_goal_features"], d["status"], strict=True)
        if s == "stopped-target-lost"
    )


def test_rig_error_perturbs_the_believed_rig_only(tmp_path: Path, capsys: Any) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["run", "--steps", "150", "--gain", "3", "--json", str(a)]) == 0
    assert (
        main(["run", "--steps", "150", "--gain", "3", "--rig-error", "2,20,1", "--json", str(b)])
        == 0
    )
    capsys.readouterr()
    da, db = _trace(a), _trace(b)
    assert db["rig_error"] == [2.0, 20.0, 1]
    # the goal images are the true rig's (taught by showing): the fixed goal is still reached,
    # by another path (the controller's model is wrong)
    assert db["final_error_3d_m"] < 5e-3
    assert not np.allclose(da["q"][10], db["q"][10], atol=1e-6)
    rc, _, _ = _run(
        ["run", "--target", "--rig-error", "1,10", "--steps", "60", "--json", str(b)], capsys
    )
    assert rc == 0 and _trace(b)["rig_error"] == [1.0, 10.0, 0]


def test_serve_refuses_a_bad_target_before_any_device(tmp_path: Path, capsys: Any) -> None:
    path = _target_file(tmp_path, ids=[0, 11, 12, 13, 14, 15])
    rc, _, err = _run(["serve", "--world", "mujoco-realtime", "--target", str(path)], capsys)
    assert rc == 2 and "ids [0] are the tool's" in err and len(err.strip().splitlines()) == 1
    rc, _, err = _run(
        ["serve", "--world", "mujoco-realtime", "--target", "--target-pose", "1,2"], capsys
    )
    assert rc == 2 and "--target-pose" in err
    rc, _, err = _run(["serve", "--world", "mujoco-realtime", "--rig-error", "11,0"], capsys)
    assert rc == 2 and "--rig-error" in err


def test_target_plot_and_replay_show_the_target(tmp_path: Path, capsys: Any) -> None:
    png, html, trace = tmp_path / "t.png", tmp_path / "r.html", tmp_path / "t.json"
    argv = ["run", "--target", "--target-motion", "circle:0.04,6", "--steps", "40"]
    rc, out, _ = _run(
        [*argv, "--target-plot", str(png), "--html", str(html), "--json", str(trace)], capsys
    )
    assert rc == 0 and png.stat().st_size > 10_000 and html.is_file()
    d = _trace(trace)
    track = np.asarray(d["target_track"])
    assert track.shape == (41, 6)
    np.testing.assert_allclose(track[0], d["target_pose"])
    assert np.linalg.norm(track[-1, :3] - track[0, :3]) > 0.01  # it moved on its circle
    # the replay's scene has the part, moved frame by frame
    setup = load_robot("panda")
    fields = {k: d[k] for k in ("robot", "law", "dt", "gain")}
    arrays = {
        k: np.asarray(d[k])
        for k in (
            "q",
            "qdot",
            "screw",
            "features",
            "goal_features",
            "tool_position",
            "goal_tool_position",
        )
    }
    m = len(setup.points_tool)
    tr = Trace(
        **fields,
        **arrays,
        points_world=np.zeros((41, m, 3)),
        goal_points_world=np.zeros((m, 3)),
        joint_lower=setup.model.lowerPositionLimit,
        joint_upper=setup.model.upperPositionLimit,
        extra={"target_track": d["target_track"], "target_box": d["target_box"]},
    )
    replay = build_replay(setup, {"constrained": tr}, meshes=None)
    assert f"/meshcat/{TARGET_NODE}/part" in set(replay.window.paths())
    anim = umsgpack.unpackb(replay.window.animation)
    clip = next(a["clip"] for a in anim["animations"] if a["path"] == f"/meshcat/{TARGET_NODE}")
    pos = next(k for k in clip["tracks"] if k["name"] == ".position")
    np.testing.assert_allclose(pos["keys"][0]["value"], track[0, :3], atol=1e-6)
    np.testing.assert_allclose(pos["keys"][-1]["value"], track[-1, :3], atol=1e-6)
    with pytest.raises(InvalidInputError, match="no target"):
        plot_target_tracks(Trace(**{**tr.__dict__, "extra": {}}), setup.rig, png)
