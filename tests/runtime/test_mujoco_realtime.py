"""The simulated world in wall-clock time: one 5 s ``serve --world mujoco-realtime`` run
(module-scoped, so its log's checks and its replays stay here, with the run they read).
"""

from __future__ import annotations

import json
import time

import pytest
from conftest import no_gl

from constrained_servo.runtime import MujocoRealtime


@pytest.fixture(scope="module")
def served(tmp_path_factory, panda):
    """One 5 s run of ``serve --world mujoco-realtime`` with a log and a JSON summary."""
    from constrained_servo.cli.main import main
    from constrained_servo.exceptions import RenderError

    out = tmp_path_factory.mktemp("serve")
    try:  # main() reports a missing OpenGL as rc 2: find out first
        MujocoRealtime(panda).close()
    except RenderError as e:
        no_gl(e)
    # light rates: the test must converge on a machine shared with other work
    rc = main(
        [
            "serve",
            "--world",
            "mujoco-realtime",
            "--seconds",
            "5",
            "--rate",
            "100",
            "--camera-rate",
            "10",
            "--gain",
            "2.5",
            "--log",
            str(out / "bag"),
            "--json",
            str(out / "summary.json"),
        ]
    )
    return rc, out


def test_serve_mujoco_realtime_converges_in_5_s(served):
    rc, out = served
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_error_3d_m"] < 3e-3
    # counts with wide margins: the machine may be loaded
    assert summary["cycles"] > 0.1 * 5 * 100 and summary["frames"] > 0.1 * 5 * 10
    assert summary["stops"].get("stopped-desync", 0) == 0


def test_log_has_the_topics_and_counts(served):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader

    from constrained_servo.runtime.log import TOPICS

    _, out = served
    summary = json.loads((out / "summary.json").read_text())
    with Reader(out / "bag") as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types == TOPICS
    n = summary["cycles"]
    for topic in (
        "/joint_states",
        "/servo/command",
        "/servo/features",
        "/servo/mask",
        "/servo/status",
        "/servo/cycle",
    ):
        assert counts[topic] == n
    assert (
        counts["/camera/left/image_raw"] == counts["/camera/right/image_raw"] == summary["frames"]
    )
    assert counts["/servo/config"] == counts["/servo/goal"] == 1
    # the mcap library decodes it independently
    mcap_file = next((out / "bag").glob("*.mcap"))
    seen: dict[str, int] = {}
    with open(mcap_file, "rb") as f:
        for _, channel, _, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == "/camera/left/image_raw" and seen[channel.topic] == 1:
                assert (msg.width, msg.height, msg.encoding) == (640, 480, "mono8")
    assert seen == {t: n for t, n in counts.items() if n}  # /servo/target_goal: 0


def test_replay_is_identical_and_another_law_differs(served, capsys):
    from constrained_servo.cli.main import main
    from constrained_servo.runtime.log import read_log, replay

    _, out = served
    bag = out / "bag"
    assert main(["replay", str(bag), "--plot", str(out / "replay.png")]) == 0
    assert "| commands identical | yes |" in capsys.readouterr().out
    assert (out / "replay.png").stat().st_size > 1000
    other = replay(read_log(bag), law="left")
    assert not other.identical and other.max_abs_diff > 1e-6


def test_log_camera_replays_at_the_recorded_times(served):
    from constrained_servo.runtime.log import LogCamera

    _, out = served
    cam = LogCamera(out / "bag")
    assert cam.latest() is None
    frames = cam.log.frames
    cam.start()
    first = cam.latest()
    assert first.seq == frames[0].seq
    time.sleep(frames[3].stamp - frames[0].stamp + 0.05)
    later = cam.latest()
    cam.stop()
    # the recorded spacing, on this run's clock
    assert later.seq >= frames[3].seq
    k = next(i for i, f in enumerate(frames) if f.seq == later.seq)
    assert later.stamp - first.stamp == pytest.approx(frames[k].stamp - frames[0].stamp, abs=1e-9)
    assert abs(first.stamp - time.monotonic()) < 5.0
