"""teach from images: the MuJoCo world, a stereo pair on disk, a camera pair (video files).

Each taught goal drives ``run --target`` to the target placement; bad images are one line,
exit status 2."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from target_files import PART

from constrained_servo import load_robot
from constrained_servo.cli.main import main as cli_main
from constrained_servo.robot.taught import load_taught_goal


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: Any) -> dict[str, Any]:
    """The MuJoCo world's pair at the Panda's goal (PNG files and 6-frame MJPG videos)."""
    from constrained_servo.world import MujocoWorld

    setup = load_robot("panda")
    world = MujocoWorld(setup, target=setup.target)
    world.reset(setup.q_goal)
    frame = world.render()
    world.close()
    d = tmp_path_factory.mktemp("pair")
    out: dict[str, Any] = {"left": frame.left, "right": frame.right, "dir": d}
    for side in ("left", "right"):
        bgr = cv2.cvtColor(frame.__getattribute__(side), cv2.COLOR_RGB2BGR)
        assert cv2.imwrite(str(d / f"{side}.png"), bgr)
        h, w = bgr.shape[:2]
        video = cv2.VideoWriter(str(d / f"{side}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (w, h))
        for _ in range(6):
            video.write(bgr)
        video.release()
    return out


def _placement_error(path: Path) -> tuple[float, float]:
    """Distance [mm] and angle [deg] of a taught placement from the robot file's."""
    setup = load_robot("panda")
    T = load_taught_goal(path, "panda", setup.rig, setup.target.ids)
    ref = setup.target.tool_in_target
    cos = (np.trace(T[:3, :3].T @ ref[:3, :3]) - 1) / 2
    return 1e3 * float(np.linalg.norm(T[:3, 3] - ref[:3, 3])), float(
        np.degrees(np.arccos(np.clip(cos, -1, 1)))
    )


def _teach_and_run(
    tmp_path: Path, capsys: Any, source: list[str], run: tuple[str, ...] = ("--steps", "400")
) -> tuple[float, float, float, float]:
    """Teach from ``source``, run to the taught goal: the placement's distance [mm] and angle
    [deg] from the robot file's, the run's final error to the taught placement relative to the
    true target [mm] and to the robot file's goal [mm]."""
    goal = tmp_path / "goal.toml"
    assert cli_main(["teach", "--robot", "panda", "--out", str(goal), *source]) == 0
    assert "taught goal written" in capsys.readouterr().out
    (tmp_path / "part.toml").write_text(PART)
    dist_mm, angle_deg = _placement_error(goal)
    trace = tmp_path / "t.json"
    rc = cli_main(["run", "--target", str(tmp_path / "part.toml"), *run, "--json", str(trace)])
    out = capsys.readouterr().out
    assert rc == 0, out
    d = json.loads(trace.read_text())
    return dist_mm, angle_deg, 1e3 * d["final_target_error_3d_m"], 1e3 * d["final_error_3d_m"]


def test_teach_in_the_mujoco_world_drives_a_run_to_the_taught_placement(tmp_path, capsys):
    mujoco = ("--world", "mujoco", "--gain", "3")
    dist_mm, angle_deg, run_mm, goal_mm = _teach_and_run(
        tmp_path, capsys, ["--world", "mujoco"], mujoco
    )
    # the placement as the rig sees it in rendered images, against the file's truth
    assert dist_mm < 0.2 and angle_deg < 0.1
    # the run (MuJoCo world, detected tags) reaches what was taught, so the robot file's goal
    assert run_mm < 0.3
    assert goal_mm < 0.5


def test_teach_from_a_stereo_pair_on_disk(tmp_path, capsys, rendered):
    d = rendered["dir"]
    images = ["--images", f"{d / 'left.png'},{d / 'right.png'}"]
    dist_mm, angle_deg, run_mm, goal_mm = _teach_and_run(tmp_path, capsys, images)
    assert dist_mm < 0.2 and angle_deg < 0.1
    assert run_mm < 0.1 and goal_mm < 0.3
    # the same images as the MuJoCo world's render (PNG is lossless): the same placement
    assert cli_main(["teach", "--world", "mujoco", "--out", str(tmp_path / "w.toml")]) == 0
    setup = load_robot("panda")
    a = load_taught_goal(tmp_path / "goal.toml", "panda", setup.rig, setup.target.ids)
    b = load_taught_goal(tmp_path / "w.toml", "panda", setup.rig, setup.target.ids)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_teach_from_a_camera_pair_of_video_files(tmp_path, capsys, rendered):
    d = rendered["dir"]
    camera = ["--camera", f"opencv:{d / 'left.avi'},{d / 'right.avi'}", "--frames", "4"]
    dist_mm, angle_deg, run_mm, goal_mm = _teach_and_run(tmp_path, capsys, camera)
    # MJPG compression moves the corners: a little further from the truth
    assert dist_mm < 0.5 and angle_deg < 0.2
    assert run_mm < 0.1 and goal_mm < 0.6
    text = (tmp_path / "goal.toml").read_text()
    assert "camera opencv:" in text and "4 pairs" in text


def _one_line_rc2(capsys: Any, argv: list[str], *needles: str) -> str:
    rc = cli_main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err


def test_teach_bad_images_are_one_line_rc_2(tmp_path, capsys, rendered):
    d = rendered["dir"]
    out = ["teach", "--out", str(tmp_path / "g.toml")]
    left, right = str(d / "left.png"), str(d / "right.png")
    # a missing file
    _one_line_rc2(capsys, [*out, "--images", f"{left},{tmp_path / 'no.png'}"], "no.png")
    # not two files
    _one_line_rc2(capsys, [*out, "--images", left], "--images")
    # an image of the wrong size
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.imread(right)[:240, :320])
    _one_line_rc2(capsys, [*out, "--images", f"{left},{small}"], "small.png", "320x240", "640x480")
    # the target's tags painted over in the right image (the tool's still seen)
    setup = load_robot("panda")
    corners = setup.target.tag_corners()
    img = cv2.imread(right)
    W = setup.target.world_T_target
    for i in setup.target.ids:
        px = setup.rig.right.project(corners[i] @ W[:3, :3].T + W[:3, 3]).pixels
        grown = px.mean(axis=0) + 1.3 * (px - px.mean(axis=0))
        cv2.fillConvexPoly(img, np.round(grown).astype(np.int32), (128, 128, 128))
    hidden = tmp_path / "hidden.png"
    cv2.imwrite(str(hidden), img)
    err = _one_line_rc2(capsys, [*out, "--images", f"{left},{hidden}"], "hidden.png", "target")
    assert "0 of its tags" in err
    # a camera source that does not open
    _one_line_rc2(capsys, [*out, "--camera", f"opencv:{tmp_path / 'a.avi'},{left}"], "a.avi")
    # noise and a target pose are the worlds' options
    _one_line_rc2(capsys, [*out, "--images", f"{left},{right}", "--noise", "0.2"], "--noise")
    assert not (tmp_path / "g.toml").exists()
