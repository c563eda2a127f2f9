"""The replay page's clock: a finished replay reads its end, not t = 0 (headless Chromium)."""

from __future__ import annotations

import re

import pytest

from constrained_servo import load_robot
from constrained_servo.loops.simulation import Scenario, make_controller, simulate
from constrained_servo.viz import find_chromium
from constrained_servo.viz._meshcat import scene_html
from constrained_servo.viz.replay import build_replay


@pytest.mark.skipif(find_chromium() is None, reason="needs Chromium")
def test_a_replay_that_played_to_the_end_reads_its_end(tmp_path):
    from constrained_servo.viz.browser import page_dom

    setup = load_robot("panda")
    tr = simulate(Scenario.from_setup(setup), make_controller(setup, "constrained"), 20)
    replay = build_replay(setup, {"constrained": tr}, meshes=None)
    page = tmp_path / "replay.html"
    page.write_text(scene_html(replay.window, "t", replay.legend,
                               progressive=[p._asdict() for p in replay.progressive],
                               duration=replay.duration))
    # played (no #t=), for much longer than its 0.4 s: meshcat rewinds its actions at the end
    dom = page_dom(page, at=None, settle_ms=3000)
    readout = re.search(r'<div id="cs-time"[^>]*>([^<]*)</div>', dom).group(1)
    assert readout == f"t = {replay.duration:.2f} s / {replay.duration:.2f} s", readout
