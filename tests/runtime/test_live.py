"""The live view: a WebSocket client on localhost gets the channel list and the run's messages.

The client speaks the Foxglove WebSocket protocol with the ``websockets`` package (as the
Foxglove app does): ``serverInfo``, ``advertise`` (the log's topics with their ``ros2msg``
definitions), ``subscribe``, then binary message frames whose payloads are the CDR the bag
holds, decoded here with the bag's typestore.
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import time

import numpy as np
import pytest
from conftest import goal_features

from constrained_servo.exceptions import ViewerError
from constrained_servo.runtime import StampedStereoFrame
from constrained_servo.runtime.bag_messages import TOPICS, typestore
from constrained_servo.runtime.live import LIVE_TOPICS, LiveView, simulated_cycle
from constrained_servo.servo import Features

websockets = pytest.importorskip("websockets")

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 (the Foxglove app offers it)


def _frame(k: int) -> StampedStereoFrame:
    img = np.zeros((480, 640), np.uint8)
    img[10, 10] = k
    t = time.monotonic()
    return StampedStereoFrame(img, img.copy(), t, t, k)


async def _session(view: LiveView, topics: list[str], feed, want: int) -> tuple[list, dict]:
    """Connect, read the advertisement, subscribe to ``topics``, call ``feed()``, and
    collect ``want`` messages: (advertised channels, {topic: [payload, ...]})."""
    got: dict[str, list[bytes]] = {}
    async with websockets.connect(view.url, subprotocols=[SUBPROTOCOL]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info = json.loads(await asyncio.wait_for(ws.recv(), 5))
        assert info["op"] == "serverInfo" and info["name"] == "constrained-servo"
        channels: list[dict] = []
        while len(channels) < len(LIVE_TOPICS):
            msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
            if msg["op"] == "advertise":
                channels += msg["channels"]
        by_topic = {c["topic"]: c for c in channels}
        subs = {i + 1: t for i, t in enumerate(topics)}
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": i, "channelId": by_topic[t]["id"]} for i, t in subs.items()
                    ],
                }
            )
        )
        await asyncio.sleep(0.3)  # the subscription is in before the run's messages
        feed()
        n = 0
        while n < want:
            data = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(data, str):
                continue
            op, sub, _log_time = struct.unpack_from("<BIQ", data)
            assert op == 1  # message data
            got.setdefault(subs[sub], []).append(data[13:])
            n += 1
    return channels, got


def test_a_client_gets_the_channel_list_and_the_runs_messages(panda):
    s_goal = goal_features(panda)
    view = LiveView(panda.joint_names, s_goal, setup=panda, port=0)
    try:
        assert view.url == f"ws://127.0.0.1:{view.port}" and view.port > 0
        m = s_goal.size // 4

        def feed() -> None:
            feats = Features(s_goal + 3.0, np.ones(m, bool), time.monotonic(), 1, 0.0)
            view.frame(_frame(1), feats)
            now = time.monotonic()
            view.cycle(simulated_cycle(now, panda.q_start, np.full(7, 0.1), "ok", s_goal))

        topics = [
            "/camera/left/image_raw",
            "/camera/left/annotations",
            "/servo/status",
            "/joint_states",
            "/tf",
            "/tf_static",
        ]
        channels, got = asyncio.run(_session(view, topics, feed, len(topics)))
    finally:
        view.close()
    # the channel list: the log's topics and types, ROS 2 CDR with the ros2msg definitions
    assert {c["topic"]: c["schemaName"] for c in channels} == {t: TOPICS[t] for t in LIVE_TOPICS}
    assert {c["encoding"] for c in channels} == {"cdr"}
    assert {c["schemaEncoding"] for c in channels} == {"ros2msg"}
    image_schema = next(c for c in channels if c["topic"] == "/camera/left/image_raw")["schema"]
    assert "uint32 height" in image_schema and "MSG: std_msgs/Header" in image_schema
    # the messages decode with the bag's own types
    store = typestore()

    def one(topic: str):
        assert topic in got, sorted(got)
        return store.deserialize_cdr(got[topic][0], TOPICS[topic])

    img = one("/camera/left/image_raw")
    assert (img.height, img.width, img.encoding) == (480, 640, "mono8")
    assert img.header.frame_id == "left_camera_optical_frame" and img.data[10 * 640 + 10] == 1
    ann = one("/camera/left/annotations")
    assert len(ann.circles) + len(ann.points) > 0
    assert one("/servo/status").data == "ok"
    js = one("/joint_states")
    assert list(js.name) == list(panda.joint_names)
    np.testing.assert_allclose(js.position, panda.q_start)
    assert len(one("/tf").transforms) > 0
    static = one("/tf_static")
    assert {"left_camera_optical_frame", "right_camera_optical_frame"} <= {
        t.child_frame_id for t in static.transforms
    }


def test_publishing_never_blocks_and_counts_what_it_drops(panda):
    s_goal = goal_features(panda)
    view = LiveView(panda.joint_names, s_goal, setup=panda, port=0, max_queued=4)
    n = 200
    took: list[float] = []
    try:

        def feed() -> None:
            for k in range(n):
                t0 = time.perf_counter()
                view.frame(_frame(k + 1), None)
                took.append(time.perf_counter() - t0)

        asyncio.run(_session(view, ["/camera/left/image_raw"], feed, 1))
    finally:
        view.close()
    # every pair was either sent or dropped (the queue was full), none waited for room
    assert view.dropped > 0 and view.sent["/camera/left/image_raw"] >= 1
    assert view.taken + view.dropped == n
    assert view.error is None
    assert float(np.median(took)) < 1e-3  # a queue put, not a serialisation


def _busy_port() -> tuple[socket.socket, int]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    return sock, sock.getsockname()[1]


def test_a_port_in_use_is_one_line_rc_2_before_motion(panda, capsys):
    from constrained_servo.cli.main import main

    sock, port = _busy_port()
    try:
        with pytest.raises(ViewerError, match=f"--live-port {port}: cannot serve"):
            LiveView(panda.joint_names, goal_features(panda), port=port)
        for argv in (
            ["serve", "--world", "mujoco-realtime", "--seconds", "1", "--live"],
            ["run", "--steps", "5", "--live"],
        ):
            assert main([*argv, "--live-port", str(port)]) == 2
            err = capsys.readouterr().err
            assert f"--live-port {port}: cannot serve" in err, err
            assert len(err.strip().splitlines()) == 1
    finally:
        sock.close()


def test_run_live_streams_a_simulated_run(capsys):
    """``run --live`` (no meshcat): the run's cycles reach a client."""
    import threading

    from constrained_servo.cli.main import main

    sock, port = _busy_port()
    sock.close()  # a port that was free a moment ago
    result: dict[str, int] = {}
    thread = threading.Thread(
        target=lambda: result.update(
            rc=main(["run", "--steps", "300", "--live", "--live-port", str(port)])
        )
    )

    async def watch() -> list[bytes]:
        for _ in range(100):  # the server comes up after the robot is loaded
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL])
                break
            except OSError:
                await asyncio.sleep(0.05)
        else:
            raise AssertionError("the live view never came up")
        async with ws:
            channels: list[dict] = []
            while not any(c["topic"] == "/joint_states" for c in channels):
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                channels += msg.get("channels", [])
            cid = next(c["id"] for c in channels if c["topic"] == "/joint_states")
            await ws.send(
                json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": cid}]})
            )
            data = await asyncio.wait_for(ws.recv(), 20)
            while isinstance(data, str):
                data = await asyncio.wait_for(ws.recv(), 20)
            return [data]

    thread.start()
    try:
        (data,) = asyncio.run(watch())
    finally:
        thread.join(timeout=120)
    assert result.get("rc") == 0
    js = typestore().deserialize_cdr(data[13:], "sensor_msgs/msg/JointState")
    assert len(js.position) == 7 and np.all(np.isfinite(js.position))
    out = capsys.readouterr().out
    assert f"live view: ws://127.0.0.1:{port}" in out
