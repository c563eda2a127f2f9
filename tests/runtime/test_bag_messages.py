"""The bag's message builders: distorted image pixels, the Foxglove definitions' types."""

from __future__ import annotations

import numpy as np

from constrained_servo.runtime.bag_messages import (
    DISTRIBUTIONS,
    FOXGLOVE_MSGS,
    image_pixels,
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
