"""The bag's message builders: distorted image pixels, the Foxglove definitions' types, camera
info, frame names and QoS."""

from __future__ import annotations

import numpy as np

from constrained_servo.runtime.bag_messages import (
    DISTRIBUTIONS,
    FOXGLOVE_MSGS,
    LATCHED,
    SIDES,
    image_pixels,
    optical_frame,
    qos_profiles,
    typestore,
)


def test_image_pixels_inverts_the_undistortion():
    from constrained_servo.geometry.camera import Camera
    from constrained_servo.vision import undistort_pixels

    K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, np.eye(4), 640, 480, [-0.2, 0.05, 0.001, -0.002, 0.01])
    rng = np.random.default_rng(3)
    px = rng.uniform([50, 50], [590, 430], size=(20, 2))
    # the vision layer's undistortion (what the laws get) takes them back
    np.testing.assert_allclose(undistort_pixels(image_pixels(cam, px), cam), px, atol=1e-2)
    assert np.abs(image_pixels(cam, px) - px).max() > 1.0
    pinhole = cam.pinhole()
    np.testing.assert_array_equal(image_pixels(pinhole, px), px)


def test_foxglove_definitions_register_in_both_typestores():
    for d in DISTRIBUTIONS:
        store = typestore(d)
        for name in FOXGLOVE_MSGS:
            assert name in store.types
        Ann = store.types["foxglove_msgs/msg/ImageAnnotations"]
        msg = Ann(circles=[], points=[], labels=[])
        raw = store.serialize_cdr(msg, "foxglove_msgs/msg/ImageAnnotations")
        assert store.deserialize_cdr(raw, "foxglove_msgs/msg/ImageAnnotations") == msg


def test_camera_info_of_a_camera_has_its_k_size_and_distortion_in_both_distributions():
    from constrained_servo.geometry.camera import Camera
    from constrained_servo.runtime.bag_messages import Messages

    K = np.array([[600.0, 0.5, 321.0], [0.0, 610.0, 239.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, np.eye(4), 800, 600, [-0.2, 0.05, 0.001, -0.002, 0.01])
    for d in DISTRIBUTIONS:
        store = typestore(d)
        msg = Messages(store).camera_info(cam, 1_700_000_000_123_456_789, optical_frame("left"))
        kind = "sensor_msgs/msg/CameraInfo"
        back = store.deserialize_cdr(store.serialize_cdr(msg, kind), kind)
        assert (back.width, back.height) == (800, 600) and back.distortion_model == "plumb_bob"
        np.testing.assert_array_equal(back.k.reshape(3, 3), K)
        np.testing.assert_array_equal(back.d, [-0.2, 0.05, 0.001, -0.002, 0.01])
        np.testing.assert_array_equal(back.p.reshape(3, 4), np.hstack([K, np.zeros((3, 1))]))
        assert back.header.frame_id == "left_camera_optical_frame"
        assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_700_000_000, 123_456_789)


def test_optical_frames_and_the_qos_of_latched_and_streamed_topics():
    from rosbags.interfaces import QosDurability

    assert [optical_frame(s) for s in SIDES] == [
        "left_camera_optical_frame",
        "right_camera_optical_frame",
    ]
    for topic in LATCHED:
        (q,) = qos_profiles(topic)
        assert q.durability == QosDurability.TRANSIENT_LOCAL and q.depth == 1
    (q,) = qos_profiles("/joint_states")
    assert q.durability == QosDurability.VOLATILE and q.depth == 10


def test_annotations_leave_out_a_goal_not_known_yet():
    """A target not seen yet gives NaN goals: no ring and no line for them, nothing NaN."""
    from constrained_servo.geometry.camera import Camera
    from constrained_servo.runtime.bag_messages import Messages

    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, np.eye(4), 640, 480)
    goal = np.array([[100.0, 120.0], [np.nan, np.nan], [300.0, 200.0]])
    seen = np.array([[110.0, 125.0], [200.0, 210.0], [np.nan, np.nan]])
    msg = Messages(typestore()).annotations(1_000, cam, goal, seen)
    rings = [c for c in msg.circles if c.diameter == 14.0]
    dots = [c for c in msg.circles if c.diameter == 8.0]
    assert [(c.position.x, c.position.y) for c in rings] == [(100.0, 120.0), (300.0, 200.0)]
    assert [(c.position.x, c.position.y) for c in dots] == [(110.0, 125.0), (200.0, 210.0)]
    (line,) = msg.points
    xy = [(p.x, p.y) for p in line.points]
    assert xy == [(110.0, 125.0), (100.0, 120.0)]  # only point 0 has both
    assert [t.text for t in msg.labels] == ["0", "1"]
