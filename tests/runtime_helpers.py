"""Helpers shared by the runtime's test files, imported by name (tests/ is on the pythonpath):
a runner on fakes, the simulator opened or skipped, and the ``videos`` fixture (imported by
tests/runtime/conftest.py and tests/cli/conftest.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import goal_features, no_gl

from constrained_servo import make_controller
from constrained_servo.exceptions import RenderError
from constrained_servo.runtime import MujocoRealtime, ServoRunner


def measure_of(s):
    """A measurement that always gives ``s``, every point valid."""
    valid = np.ones(len(s) // 4, bool)
    return lambda frame: (s.copy(), valid)


def fake_runner(panda, start_features, clock, camera, robot, sleep=None, **kw):
    """A ServoRunner of the constrained law on a fake camera and robot, measuring
    ``start_features`` for every pair."""
    ctrl = make_controller(panda, "constrained", 2.0, 0.004, accelerate="numpy")
    kw.setdefault("max_feature_age", 0.1)
    return ServoRunner(
        ctrl,
        camera,
        robot,
        goal_features(panda),
        measure=measure_of(start_features),
        camera_rate_hz=50.0,
        clock=clock,
        sleep=sleep or clock.sleep,
        **kw,
    )


def segment_exists(name: str) -> bool:
    """Whether a shared-memory segment of this name exists."""
    return (Path("/dev/shm") / name.lstrip("/")).exists()


def frame_sizes(setup):
    """The rig's image sizes (width, height), left then right."""
    return (
        (setup.rig.left.width, setup.rig.left.height),
        (setup.rig.right.width, setup.rig.right.height),
    )


def open_sim(setup, **kw) -> MujocoRealtime:
    """A MujocoRealtime of ``setup``, or the test skipped (failed under CI) without OpenGL."""
    try:
        return MujocoRealtime(setup, **kw)
    except RenderError as e:
        no_gl(e)
        raise


@pytest.fixture(scope="module")
def videos(tmp_path_factory, panda):
    """Two MJPG files of the world's start images, 6 frames at 20 fps, and the goal images
    as PNG files."""
    import cv2

    from constrained_servo.exceptions import RenderError
    from constrained_servo.world import MujocoWorld

    out = tmp_path_factory.mktemp("videos")
    try:
        with MujocoWorld(panda) as w:
            frame = w.render()
            w.reset(panda.q_goal)
            goal = w.render()
    except RenderError as e:
        no_gl(e)
    paths = []
    for name, img in (("left", goal.left), ("right", goal.right)):
        cv2.imwrite(str(out / f"goal_{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    for name, img in (("left", frame.left), ("right", frame.right)):
        path = out / f"{name}.avi"
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (640, 480))
        for _ in range(6):
            vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        vw.release()
        paths.append(str(path))
    return paths


def count_bag_rosbags(bag: Path) -> dict[str, int]:
    """Messages per topic of a bag read with rosbags, every one decoded."""
    from rosbags.rosbag2 import Reader

    from constrained_servo.runtime.bag_messages import typestore

    store = typestore()
    counts: dict[str, int] = {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)  # every message decodes
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def count_bag_mcap(bag: Path) -> dict[str, int]:
    """Messages per topic of a bag's MCAP file read with the mcap library, every one decoded."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (path,) = bag.glob("*.mcap")
    counts: dict[str, int] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, _ in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts
