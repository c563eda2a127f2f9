"""Runtime logs as ROS 2 bags: what ROS tools read (Humble and Jazzy definitions, the mcap
library), wall-clock stamps, the tf tree, and a replay that runs anywhere."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from constrained_servo.runtime.bag_messages import (
    DISTRIBUTIONS,
    LATCHED,
    TOPICS,
    image_pixels,
    optical_frame,
    typestore,
)

RIG_TEXT = """\
# a calibration: the robot file's cameras, a lens on the left one
[cameras.left]
width = 640
height = 480
fov_deg = 45.0
eye = [1.25, 0.30, 1.05]
target = [0.50, 0.0, 0.35]
up = [0.0, 0.0, 1.0]
distortion = [-0.02, 0.004, 0.0005, -0.0003, 0.0]

[cameras.right]
width = 640
height = 480
fov_deg = 45.0
eye = [1.20, -0.35, 1.10]
target = [0.50, 0.0, 0.35]
up = [0.0, 0.0, 1.0]
"""


def no_gl(e: Exception) -> None:
    pytest.skip(f"no OpenGL for the MuJoCo renderer here: {e}")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """One 3 s ``serve --world mujoco-realtime`` run logged, with a robot file and a rig file
    that are copies in a folder of their own (deleted by the tests that need it gone)."""
    from constrained_servo.cli.main import main
    from constrained_servo.exceptions import RenderError
    from constrained_servo.robot.setup import load_robot, robot_file
    from constrained_servo.runtime import MujocoRealtime

    out = tmp_path_factory.mktemp("served")
    try:
        MujocoRealtime(load_robot("panda")).close()
    except RenderError as e:
        no_gl(e)
    files = out / "files"
    files.mkdir()
    # the robot file with a URDF of its own beside it (both gone in the replay-anywhere test)
    panda = load_robot("panda")
    urdf = files / "my_panda.urdf"
    urdf.write_text(Path(panda.urdf_path).read_text())
    text = robot_file("panda").read_text()
    old = text[text.index("[urdf]") : text.index("[model]")]
    robot = files / "my_panda.toml"
    robot.write_text(
        text.replace(
            old,
            f'[urdf]\npath = "my_panda.urdf"\npackage_dirs = ["{panda.package_dirs[0]}"]\n\n',
        )
    )
    rig = files / "calibration.toml"
    rig.write_text(RIG_TEXT)
    argv = [
        "serve",
        "--world",
        "mujoco-realtime",
        "--seconds",
        "3",
        "--rate",
        "100",
        "--camera-rate",
        "10",
        "--gain",
        "2.5",
        "--robot",
        str(robot),
        "--rig",
        str(rig),
        "--log",
        str(out / "bag"),
        "--json",
        str(out / "summary.json"),
    ]
    t0 = time.time_ns()
    rc = main(argv)
    t1 = time.time_ns()
    assert rc == 0
    return {
        "out": out,
        "bag": out / "bag",
        "robot": robot,
        "urdf": urdf,
        "rig": rig,
        "t0": t0,
        "t1": t1,
    }


def _messages_rosbags(bag: Path, distribution: str):
    from rosbags.rosbag2 import Reader

    store = typestore(distribution)
    with Reader(bag) as reader:
        for conn, t, raw in reader.messages():
            yield conn.topic, conn.msgtype, t, store.deserialize_cdr(raw, conn.msgtype)


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


# -- what a ROS user opens --------------------------------------------------------------------
@pytest.mark.parametrize("distribution", DISTRIBUTIONS)
def test_every_message_reads_back_with_the_distributions_definitions(served, distribution):
    from rosbags.rosbag2 import Reader

    with Reader(served["bag"]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert types == TOPICS
    seen: dict[str, int] = {}
    for topic, msgtype, _, msg in _messages_rosbags(served["bag"], distribution):
        seen[topic] = seen.get(topic, 0) + 1
        assert type(msg).__name__ == msgtype.replace("/", "__")
    assert seen == {t: n for t, n in counts.items() if n}
    summary = json.loads((served["out"] / "summary.json").read_text())
    for topic in ("/joint_states", "/servo/command", "/servo/cycle", "/servo/status", "/tf"):
        assert counts[topic] == summary["cycles"], topic
    for side in ("left", "right"):
        n = counts[f"/camera/{side}/image_raw"]
        assert n == summary["frames"] > 0
        assert counts[f"/camera/{side}/camera_info"] == counts[f"/camera/{side}/annotations"] == n
    for topic in ("/tf_static", "/robot_description", "/servo/config", "/servo/goal"):
        assert counts[topic] == 1, topic


def test_the_mcap_library_decodes_every_message_and_chunks_are_zstd(served):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader

    with Reader(served["bag"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections if c.msgcount}
    mcap_file = next(served["bag"].glob("*.mcap"))
    seen: dict[str, int] = {}
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        for _, channel, _, msg in reader.iter_decoded_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == "/camera/left/image_raw" and seen[channel.topic] == 1:
                assert (msg.width, msg.height, msg.encoding) == (640, 480, "mono8")
                assert msg.header.frame_id == "left_camera_optical_frame"
            if channel.topic == "/camera/left/annotations" and seen[channel.topic] == 1:
                assert len(msg.circles) >= 4  # the four goals at least
    assert seen == counts


def test_stamps_are_wall_clock_and_strictly_increase_per_topic(served):
    last_log: dict[str, int] = {}
    last_stamp: dict[str, int] = {}
    config = None
    cycles = []
    for topic, _, t, msg in _messages_rosbags(served["bag"], "ROS2_HUMBLE"):
        assert served["t0"] <= t <= served["t1"], topic
        assert t > last_log.get(topic, -1), topic
        last_log[topic] = t
        stamps = []
        if hasattr(msg, "header"):
            stamps.append(_stamp_ns(msg))
        if topic in ("/tf", "/tf_static"):
            stamps += [_stamp_ns(x) for x in msg.transforms]
        for s in stamps:
            assert s == t, topic  # header stamp = the bag's log time
        if stamps:
            assert stamps[0] > last_stamp.get(topic, -1), topic
            last_stamp[topic] = stamps[0]
        if topic == "/servo/config":
            config = json.loads(msg.data)
        if topic == "/servo/cycle":
            cycles.append((t, float(msg.data[0])))
    # the mapping is recorded, and it is the one the stamps follow
    offset = config["clock"]["wall_minus_monotonic_ns"]
    assert all(t == round(now * 1e9) + offset for t, now in cycles)


def _transforms(bag: Path):
    """Static transforms and the first /tf message: child -> (parent, 4x4)."""
    import pinocchio as pin

    static: dict[str, tuple[str, np.ndarray]] = {}
    first: dict[str, tuple[str, np.ndarray]] = {}
    q0 = None
    for topic, _, _, msg in _messages_rosbags(bag, "ROS2_JAZZY"):
        if topic == "/joint_states" and q0 is None:
            q0 = np.asarray(msg.position, float)
        if topic in ("/tf_static", "/tf") and (topic == "/tf_static" or not first):
            target = static if topic == "/tf_static" else first
            for x in msg.transforms:
                r, p = x.transform.rotation, x.transform.translation
                R = pin.Quaternion(r.w, r.x, r.y, r.z).toRotationMatrix()
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, (p.x, p.y, p.z)
                assert x.child_frame_id not in static and x.child_frame_id not in target
                target[x.child_frame_id] = (x.header.frame_id, T)
    return static, first, q0


def _in_base(tree, frame: str, base: str) -> np.ndarray:
    T = np.eye(4)
    seen = set()
    while frame != base:
        assert frame in tree and frame not in seen, f"{frame} is not reachable from {base}"
        seen.add(frame)
        parent, P = tree[frame]
        T = P @ T
        frame = parent
    return T


def test_tf_tree_reaches_every_frame_from_the_base_and_matches_the_kinematics(served):
    from constrained_servo.robot.kinematics import KinematicState
    from constrained_servo.robot.setup import load_rig, load_robot

    setup = load_robot(served["robot"])
    rig = load_rig(served["rig"])
    static, first, q0 = _transforms(served["bag"])
    tree = {**static, **first}
    base = "panda_link0"  # the URDF's root link
    for child in tree:
        _in_base(tree, child, base)
    # each camera's optical frame, where the believed rig has it
    for side in ("left", "right"):
        T = _in_base(tree, optical_frame(side), base)
        np.testing.assert_allclose(T, getattr(rig, side).world_T_camera, atol=1e-9)
    # the measured tool frame of the first cycle: the controller's kinematics at its q
    assert setup.tool_frame in first
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q0)
    np.testing.assert_allclose(
        _in_base(tree, setup.tool_frame, base), kin.tool_pose().homogeneous, atol=1e-9
    )


def test_camera_info_robot_description_and_annotations(served):
    from constrained_servo.robot.setup import load_rig, load_robot

    setup = load_robot(served["robot"])
    rig = load_rig(served["rig"])
    info, annotations, goal = {}, {}, None
    urdf = None
    for topic, _, _, msg in _messages_rosbags(served["bag"], "ROS2_HUMBLE"):
        side = topic.split("/")[2] if topic.startswith("/camera/") else None
        if topic.endswith("camera_info") and side not in info:
            info[side] = msg
        if topic.endswith("annotations") and side not in annotations and msg.points:
            annotations[side] = msg
        if topic == "/robot_description":
            urdf = msg.data
        if topic == "/servo/goal":
            goal = np.asarray(msg.data, float).reshape(-1, 4)
    assert urdf == Path(setup.urdf_path).read_text()
    for k, side in enumerate(("left", "right")):
        cam, msg = getattr(rig, side), info[side]
        assert (msg.width, msg.height) == (cam.width, cam.height)
        assert msg.header.frame_id == optical_frame(side)
        assert msg.distortion_model == "plumb_bob"
        np.testing.assert_array_equal(msg.d, cam.distortion)
        np.testing.assert_array_equal(np.reshape(msg.k, (3, 3)), cam.K)
        np.testing.assert_array_equal(np.reshape(msg.r, (3, 3)), np.eye(3))
        np.testing.assert_array_equal(np.reshape(msg.p, (3, 4))[:, :3], cam.K)
        # goals drawn where they appear in the (distorted) image
        ann = annotations[side]
        g = goal[:, 2 * k : 2 * k + 2]
        drawn = np.array([[c.position.x, c.position.y] for c in ann.circles[: len(g)]])
        np.testing.assert_allclose(drawn, image_pixels(cam, g), atol=1e-9)
        if side == "left":  # the lens moves them
            assert np.abs(drawn - g).max() > 0.05
        assert ann.points[0].type == 4 and len(ann.points[0].points) % 2 == 0


def test_latched_topics_are_transient_local_and_metadata_is_humbles_version_5(served):
    from ruamel.yaml import YAML

    meta = YAML(typ="safe").load((served["bag"] / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    # what Humble's rosbag2_storage decoder reads, nothing it cannot
    assert info["version"] == 5 and info["storage_identifier"] == "mcap"
    assert set(info) == {
        "version",
        "storage_identifier",
        "duration",
        "starting_time",
        "message_count",
        "topics_with_message_count",
        "compression_format",
        "compression_mode",
        "relative_file_paths",
        "files",
    }
    assert info["compression_mode"] == "" and info["relative_file_paths"] == ["bag.mcap"]
    assert info["files"][0]["path"] == "bag.mcap"
    assert info["message_count"] == sum(
        t["message_count"] for t in info["topics_with_message_count"]
    )
    for t in info["topics_with_message_count"]:
        md = t["topic_metadata"]
        assert set(md) == {"name", "type", "serialization_format", "offered_qos_profiles"}
        qos = YAML(typ="safe").load(md["offered_qos_profiles"])  # a YAML text, as in Humble
        assert isinstance(md["offered_qos_profiles"], str) and len(qos) == 1
        q = qos[0]
        assert all(isinstance(q[k], int) for k in ("history", "reliability", "durability"))
        latched = md["name"] in LATCHED
        assert q["durability"] == (1 if latched else 2)  # transient local / volatile
        assert q["depth"] == (1 if latched else 10) and q["reliability"] == 1


# -- replay anywhere ------------------------------------------------------------------------------
def test_config_embeds_the_files_the_version_and_the_command_line(served):
    import hashlib

    from constrained_servo import __version__
    from constrained_servo.runtime.log import read_log

    run = read_log(served["bag"])
    emb = run.embedded
    assert emb["robot"]["text"] == served["robot"].read_text()
    assert emb["rig"]["text"] == RIG_TEXT
    assert emb["urdf"]["sha256"] == hashlib.sha256(run.urdf_text.encode()).hexdigest()
    assert emb["package_version"] == __version__
    assert emb["command_line"]


def test_replay_runs_from_the_embedded_copies_elsewhere(served, tmp_path, capsys):
    from constrained_servo.cli.main import main

    bag = tmp_path / "moved" / "run"
    bag.parent.mkdir()
    shutil.copytree(served["bag"], bag)
    hidden = [
        (served[k], served[k].with_name(served[k].name + ".gone")) for k in ("robot", "urdf", "rig")
    ]
    for path, gone in hidden:
        path.rename(gone)
    try:
        assert main(["replay", str(bag)]) == 0
    finally:
        for path, gone in hidden:
            gone.rename(path)
    cap = capsys.readouterr()
    assert "| commands identical | yes |" in cap.out
    assert "robot embedded, rig embedded" in cap.out
    assert "warning" not in cap.err


def test_replay_against_a_new_calibration_reports_the_difference(served, tmp_path, capsys):
    from constrained_servo.cli.main import main

    new_rig = tmp_path / "new_calibration.toml"
    new_rig.write_text(RIG_TEXT.replace("eye = [1.25, 0.30, 1.05]", "eye = [1.26, 0.30, 1.05]"))
    assert (
        main(
            [
                "replay",
                str(served["bag"]),
                "--rig",
                str(new_rig),
                "--robot",
                str(served["robot"]),
                "--plot",
                str(tmp_path / "p.png"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "| commands identical | no |" in out and f"rig {new_rig}" in out
    mx = float(out.split("| max abs difference [rad/s] | ")[1].split(" ")[0])
    rms = float(out.split("| RMS difference [rad/s] | ")[1].split(" ")[0])
    assert 0.0 < rms <= mx


def test_a_file_on_disk_that_differs_from_the_embedded_copy_is_named(served, tmp_path, capsys):
    from constrained_servo.cli.main import main

    original = served["rig"].read_text()
    served["rig"].write_text(original.replace("1.25, 0.30", "1.24, 0.30"))
    try:
        assert main(["replay", str(served["bag"]), "--plot", str(tmp_path / "p.png")]) == 0
    finally:
        served["rig"].write_text(original)
    cap = capsys.readouterr()
    assert "| commands identical | yes |" in cap.out  # the embedded copy
    lines = [x for x in cap.err.splitlines() if "warning" in x]
    assert len(lines) == 1 and str(served["rig"]) in lines[0] and "differs" in lines[0]


def _old_bag(src: Path, dst: Path, config_change) -> Path:
    """A copy of a log written the old way: /servo/config without the new fields."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    store = typestore()
    with Reader(src) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            c.id: w.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections
        }
        for c, t, raw in reader.messages():
            if c.topic == "/servo/config":
                cfg = json.loads(store.deserialize_cdr(raw, c.msgtype).data)
                cfg.pop("embedded")
                cfg.pop("clock")
                config_change(cfg)
                msg = store.types["std_msgs/msg/String"](data=json.dumps(cfg))
                raw = store.serialize_cdr(msg, c.msgtype)
            w.write(conns[c.id], t, raw)
    return dst


def test_an_older_log_replays_from_its_files_or_is_refused_in_one_line(served, tmp_path, capsys):
    from constrained_servo.cli.main import main

    ok = _old_bag(served["bag"], tmp_path / "old", lambda cfg: None)
    assert main(["replay", str(ok), "--plot", str(tmp_path / "a.png")]) == 0
    cap = capsys.readouterr()
    assert "| commands identical | yes |" in cap.out
    assert "older version" in cap.err and str(served["robot"]) in cap.err

    def moved(cfg):
        cfg["robot"] = str(tmp_path / "elsewhere" / "my_panda.toml")

    bad = _old_bag(served["bag"], tmp_path / "old_moved", moved)
    assert main(["replay", str(bad), "--plot", str(tmp_path / "b.png")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert "older version" in err and "--robot FILE" in err
    # and --robot makes it replayable
    assert (
        main(
            [
                "replay",
                str(bad),
                "--robot",
                str(served["robot"]),
                "--rig",
                str(served["rig"]),
                "--plot",
                str(tmp_path / "c.png"),
            ]
        )
        == 0
    )
    assert "| commands identical | yes |" in capsys.readouterr().out


@pytest.mark.parametrize("what", ["junk", "missing", "folder", "bad-flag"])
def test_replay_of_something_that_is_not_a_bag_is_one_line_rc_2(what, tmp_path, capsys, served):
    from constrained_servo.cli.main import main

    junk = tmp_path / "run.mcap"
    junk.write_text("not a bag")
    argv = {
        "junk": [str(junk)],
        "missing": [str(tmp_path / "missing")],
        "folder": [str(tmp_path)],
        "bad-flag": [str(served["bag"]), "--rig", str(tmp_path / "no.toml")],
    }[what]
    assert main(["replay", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("constrained-servo: error: ") and len(err.strip().splitlines()) == 1


def test_repeated_readings_and_stamps_still_give_strictly_increasing_stamps(tmp_path):
    """A driver repeating its reading (same q, same time: 168 of 1159 joint states shared a
    stamp when they were stamped at the reading) and two pairs captured at the same instant."""
    from constrained_servo.robot.setup import load_robot
    from constrained_servo.runtime import CycleRecord, Features, StampedStereoFrame
    from constrained_servo.runtime.log import BagRecorder

    setup = load_robot("panda")
    m = len(setup.points_tool)
    rec = BagRecorder(tmp_path / "bag", setup.joint_names, np.zeros(4 * m), {}, setup=setup)
    s, valid = np.full(4 * m, 300.0), np.ones(m, bool)
    img = np.zeros((480, 640), np.uint8)
    t0 = time.monotonic()
    for k in range(6):  # the reading changes every third cycle only
        q_time = t0 + (k // 3) * 0.012
        rec.cycle(
            CycleRecord(t0 + 0.004 * k, setup.q_start, q_time, np.zeros(7), s, valid, 0, t0, "ok")
        )
    for seq in (1, 2):  # the same capture time twice
        rec.frame(StampedStereoFrame(img, img, t0, t0, seq), Features(s, valid, t0, seq, t0))
    rec.close()
    assert rec.restamped["/joint_states"] == 0 and rec.restamped["/camera/left/image_raw"] == 1
    stamps: dict[str, list[int]] = {}
    for topic, _, t, msg in _messages_rosbags(tmp_path / "bag", "ROS2_JAZZY"):
        stamps.setdefault(topic, []).append(t)
        if hasattr(msg, "header"):
            assert _stamp_ns(msg) == t
    assert len(stamps["/joint_states"]) == 6 and len(stamps["/camera/left/image_raw"]) == 2
    for topic, ts in stamps.items():
        assert all(b > a for a, b in zip(ts, ts[1:])), topic


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_tf_tree_of_each_shipped_robot_reaches_the_base(robot, tmp_path):
    import xml.etree.ElementTree as ET

    from constrained_servo.robot.kinematics import KinematicState
    from constrained_servo.robot.setup import load_robot
    from constrained_servo.runtime import CycleRecord
    from constrained_servo.runtime.log import BagRecorder

    setup = load_robot(robot)
    m = len(setup.points_tool)
    rec = BagRecorder(tmp_path / "bag", setup.joint_names, np.zeros(4 * m), {}, setup=setup)
    rng = np.random.default_rng(7)
    q = setup.q_goal + rng.normal(scale=0.1, size=setup.model.nq)
    t = time.monotonic()
    s, valid = np.full(4 * m, np.nan), np.zeros(m, bool)
    rec.cycle(CycleRecord(t, q, t, np.zeros(setup.model.nv), s, valid, -1, np.nan, "ok"))
    rec.close()
    static, first, q0 = _transforms(tmp_path / "bag")
    np.testing.assert_array_equal(q0, q)
    tree = {**static, **first}
    urdf = ET.fromstring(Path(setup.urdf_path).read_text())
    children = {j.find("child").get("link") for j in urdf.findall("joint")}
    (base,) = [x.get("name") for x in urdf.findall("link") if x.get("name") not in children]
    for child in tree:
        _in_base(tree, child, base)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    np.testing.assert_allclose(
        _in_base(tree, setup.tool_frame, base), kin.tool_pose().homogeneous, atol=1e-9
    )
    for side in ("left", "right"):
        np.testing.assert_allclose(
            _in_base(tree, optical_frame(side), base),
            getattr(setup.rig, side).world_T_camera,
            atol=1e-9,
        )


def test_a_urdf_on_disk_that_differs_is_named(served, tmp_path, capsys):
    from constrained_servo.cli.main import main

    original = served["urdf"].read_text()
    served["urdf"].write_text(original + "\n<!-- edited -->\n")
    try:
        assert main(["replay", str(served["bag"]), "--plot", str(tmp_path / "p.png")]) == 0
    finally:
        served["urdf"].write_text(original)
    cap = capsys.readouterr()
    assert "| commands identical | yes |" in cap.out
    lines = [x for x in cap.err.splitlines() if "warning" in x]
    assert len(lines) == 1 and f"URDF {served['urdf']} differs" in lines[0]
