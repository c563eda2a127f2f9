"""The frame watchdogs on their own: malformed frames refused, repeated frames not new."""

import numpy as np
import pytest

from constrained_servo.exceptions import InvalidInputError, ShapeError
from constrained_servo.vision.frames import FrameAge, check_frame


def _image(rng, shape=(480, 640, 3)):
    return rng.integers(0, 256, shape, dtype=np.uint8)


def test_a_frame_of_the_camera_passes_unchanged(rng):
    rgb = _image(rng)
    assert check_frame(rgb, 640, 480) is rgb
    grey = _image(rng, (480, 640))
    assert check_frame(grey, 640, 480, "right") is grey
    single = _image(rng, (480, 640, 1))
    out = check_frame(single, 640, 480)
    assert out.shape == (480, 640) and np.shares_memory(out, single)


def test_a_frame_of_another_size_is_refused_naming_both_sizes(rng):
    with pytest.raises(ShapeError, match=r"left frame: expected a 640x480 .* got 320x240 px"):
        check_frame(_image(rng, (240, 320, 3)), 640, 480)
    with pytest.raises(ShapeError, match=r"right frame: .* got 480x640 px"):  # transposed
        check_frame(_image(rng, (640, 480, 3)), 640, 480, "right")


@pytest.mark.parametrize(
    "bad, error, words",
    [
        (None, InvalidInputError, "got None"),
        ([[0, 1], [2, 3]], InvalidInputError, "got list"),
        (np.zeros((480, 640, 3), np.float32), InvalidInputError, "got dtype float32"),
        (np.zeros((480, 640, 3), np.uint16), InvalidInputError, "got dtype uint16"),
        (np.zeros((480, 640, 4), np.uint8), ShapeError, r"shape \(480, 640, 4\) \(4 channels\)"),
        (np.zeros((2, 480, 640, 3), np.uint8), ShapeError, "4 dimensions"),
    ],
)
def test_malformed_frames_are_refused_with_what_was_expected(bad, error, words):
    with pytest.raises(error, match=words) as info:
        check_frame(bad, 640, 480)
    assert "expected a 640x480 uint8 image" in str(info.value)


def test_a_repeated_image_or_a_stuck_clock_is_not_new(rng):
    age = FrameAge()
    a, b = _image(rng), _image(rng)
    assert age.stamp() == -np.inf
    assert age.observe("left", a, 0.0) and age.observe("right", a, 0.0)
    assert age.observe("left", b, 0.1)
    assert not age.observe("right", a.copy(), 0.1)  # the same pixels again: a frozen driver
    assert age.stamp("left") == 0.1 and age.stamp("right") == 0.0
    assert age.stamp() == 0.0  # a stereo measurement is as old as its older image
    assert not age.observe("left", _image(rng), 0.1)  # new pixels, capture time not advanced
    assert not age.observe("left", _image(rng), float("nan"))
    assert age.repeats == {"left": 2, "right": 1}
    assert age.observe("right", b, 0.2) and age.stamp() == 0.1


def test_a_buffer_rewritten_in_place_is_compared_by_content(rng):
    """A driver that reuses its buffer: the detector keeps a copy, not a reference."""
    age = FrameAge(("cam",))
    buf = _image(rng, (48, 64))
    assert age.observe("cam", buf, 0.0)
    buf[0, 0] ^= 1
    assert age.observe("cam", buf, 0.1)
    assert not age.observe("cam", buf, 0.2)


def test_a_repeat_at_rest_is_new(rng):
    """A still, noise-free scene repeats its image: new when nothing was commanded."""
    age = FrameAge()
    a = _image(rng)
    assert age.observe("left", a, 0.0)
    assert age.observe("left", a, 0.1, at_rest=True) and age.stamp("left") == 0.1
    assert not age.observe("left", a, 0.1, at_rest=True)  # the clock must still advance


def test_frame_age_checks_names():
    with pytest.raises(InvalidInputError, match="distinct"):
        FrameAge(("left", "left"))
    with pytest.raises(InvalidInputError, match="valid choices: left, right"):
        FrameAge().observe("centre", np.zeros(3, np.uint8), 0.0)
