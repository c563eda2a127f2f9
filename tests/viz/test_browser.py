"""The replay HTML rendered by a real browser (headless Chromium), checked from the image.

Skipped when Chromium is missing, unless CONSTRAINED_SERVO_REQUIRE_BROWSER is set (CI),
in which case a missing browser fails the test.
"""

from __future__ import annotations

import os
import re
import time

import numpy as np
import pytest
from PIL import Image

from constrained_servo.loops.simulation import Scenario, make_controller, simulate
from constrained_servo.robot.kinematics import KinematicState
from constrained_servo.robot.setup import load_robot
from constrained_servo.viz import find_chromium, screenshot_html, write_replay_html
from constrained_servo.viz.browser import page_dom
from constrained_servo.viz.geometry import view_pixels
from constrained_servo.viz.replay import build_replay
from constrained_servo.viz.scene import LAW_COLORS, VIEW_FOV_DEG

W, H = 960, 600


@pytest.fixture(scope="module")
def chromium() -> str:
    exe = find_chromium()
    if exe is None:
        msg = (
            "headless Chromium not found: install it with 'sudo apt-get install -y chromium' "
            "(Debian/Ubuntu) or set CONSTRAINED_SERVO_CHROMIUM to a Chromium executable"
        )
        if os.environ.get("CONSTRAINED_SERVO_REQUIRE_BROWSER"):
            pytest.fail(msg + " (required: CONSTRAINED_SERVO_REQUIRE_BROWSER is set)")
        pytest.skip(msg)
    return exe


def _background_per_row(img: np.ndarray) -> np.ndarray:
    """Background colour of each row, from the right edge (the scene does not reach it)."""
    return np.median(img[:, -6:, :].astype(float), axis=1)  # (H, 3)


def test_replay_renders_in_headless_chromium(chromium, tmp_path):
    setup = load_robot("panda")
    sc = Scenario.from_setup(setup, goal_noise_px=1.0, noise_px=0.1)
    traces = {
        law: simulate(sc, make_controller(setup, law), 300) for law in ("left", "constrained")
    }
    html = write_replay_html(setup, traces, tmp_path / "replay.html")
    t0 = time.monotonic()
    png = screenshot_html(html, tmp_path / "replay.png", width=W, height=H)
    elapsed = time.monotonic() - t0
    print(f"\nreplay {html.stat().st_size / 1e6:.2f} MB, rendered in {elapsed:.1f} s")
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape == (H, W, 3)

    # Not blank: a shaded robot and coloured drawings give thousands of distinct colours.
    colours = len(np.unique(img.reshape(-1, 3), axis=0))
    assert colours > 1000, f"only {colours} distinct colours: the scene did not render"

    # Where the view camera looks at the robot (final pose of the primary law), the pixels
    # differ from the background of their row.
    replay = build_replay(setup, traces, meshes=None)  # same view, no meshes needed
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(traces[replay.robot_law].q[-1])
    joints = np.array([kin.data.oMi[j].translation for j in range(2, setup.model.njoints)])
    px = view_pixels(replay.eye, replay.target, joints, W, H, VIEW_FOV_DEG)
    assert np.all(np.isfinite(px)) and np.all((px > 0) & (px < [W, H]))
    bg = _background_per_row(img)
    differs = np.abs(img.astype(float) - bg[:, None, :]).max(axis=2) > 25
    hits = [differs[int(v) - 6 : int(v) + 7, int(u) - 6 : int(u) + 7].mean() for u, v in px]
    assert np.mean(hits) > 0.6, f"robot pixels missing at its joints: {np.round(hits, 2)}"
    lo, hi = px.min(axis=0) - 40, px.max(axis=0) + 40
    outside = differs.copy()
    outside[int(max(lo[1], 0)) : int(hi[1]), int(max(lo[0], 0)) : int(hi[0])] = False
    assert differs.mean() > outside.mean()  # the scene is concentrated around the robot

    # The law colours appear around the control points (spheres, paths).
    pts = view_pixels(
        replay.eye, replay.target, traces["left"].points_world[-1], W, H, VIEW_FOV_DEG
    )
    (u0, v0), (u1, v1) = pts.min(axis=0) - 30, pts.max(axis=0) + 30
    region = img[int(v0) : int(v1), int(u0) : int(u1)].astype(float)
    for law in traces:
        c = LAW_COLORS[law]
        rgb = np.array([(c >> 16) & 255, (c >> 8) & 255, c & 255], float)
        near = np.linalg.norm(region - rgb, axis=2) < 60
        assert near.sum() >= 5, f"no {law} pixels around the control points"


def test_time_readout_follows_the_animation_clock(chromium, tmp_path):
    """The overlay shows the instant asked for in the URL, and changes between two instants."""
    setup = load_robot("panda")
    sc = Scenario.from_setup(setup)
    steps = 150
    traces = {"constrained": simulate(sc, make_controller(setup, "constrained"), steps)}
    html = write_replay_html(setup, traces, tmp_path / "replay.html")
    duration = steps * traces["constrained"].dt

    def readout(at):
        m = re.search(r'<div id="cs-time"[^>]*>([^<]*)</div>', page_dom(html, at=at))
        assert m, "no time readout in the page"
        return m.group(1)

    early, late = readout(0.5), readout("end")
    assert early != late
    assert early == f"t = 0.50 s / {duration:.2f} s"
    assert late == f"t = {duration:.2f} s / {duration:.2f} s"
