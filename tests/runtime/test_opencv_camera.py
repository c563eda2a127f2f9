"""The OpenCV camera on video files (the ``videos`` fixture: tests/runtime_helpers.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from constrained_servo.exceptions import DeviceError
from constrained_servo.runtime import (
    OpenCVStereoCamera,
    StampedStereoFrame,
)


def test_opencv_camera_plays_a_file_at_its_rate_then_stops(videos):
    cam = OpenCVStereoCamera(*videos)
    assert cam.fps == pytest.approx(20.0)
    cam.start()
    t0 = time.monotonic()
    frames: dict[int, StampedStereoFrame] = {}
    while not cam.ended and time.monotonic() - t0 < 10.0:
        f = cam.latest()
        if f is not None:
            frames[f.seq] = f
        time.sleep(0.005)
    elapsed = time.monotonic() - t0
    time.sleep(0.1)  # the right side's last frame
    last = cam.latest()
    cam.stop()
    assert last is not None and last.seq == 6 and last.left.shape == (480, 640, 3)
    frames[last.seq] = last
    # paced at 20 fps: frame k stamped at start + k / 20, released no earlier
    stamps = sorted((s, f.t_left) for s, f in frames.items())
    np.testing.assert_allclose(
        np.diff([t for _, t in stamps]), np.diff([s for s, _ in stamps]) / 20.0, atol=1e-9
    )
    assert elapsed >= 0.8 * 5 / 20.0  # played in wall-clock time, not read at once
    assert last.t_left == last.t_right


class _SlowCapture:
    """A capture whose reads take longer than a frame period (a loaded machine's decoder)."""

    def __init__(self, cap, delay: float) -> None:
        self.cap, self.delay = cap, delay

    def read(self):
        time.sleep(self.delay)
        return self.cap.read()

    def __getattr__(self, name):
        return getattr(self.cap, name)


def test_opencv_camera_pairs_two_files_without_skew_when_one_decodes_slowly(videos):
    cam = OpenCVStereoCamera(*videos)
    cam._sides[1].cap = _SlowCapture(cam._sides[1].cap, 2.0 / cam.fps)
    cam.start()
    t0 = time.monotonic()
    seen: list[StampedStereoFrame] = []
    while not cam.ended and time.monotonic() - t0 < 10.0:
        f = cam.latest()
        if f is not None and (not seen or f.seq != seen[-1].seq):
            seen.append(f)
        time.sleep(0.002)
    cam.stop()
    assert len(seen) >= 3
    assert all(f.t_left == f.t_right for f in seen)  # frame k of both, never k with k - 1


def test_opencv_camera_that_cannot_open_fails_before_motion(tmp_path):
    with pytest.raises(DeviceError, match="cannot open the left camera"):
        OpenCVStereoCamera(str(tmp_path / "missing.avi"), str(tmp_path / "missing.avi"))
