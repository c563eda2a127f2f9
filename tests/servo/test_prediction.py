"""The prediction of the image motion since a pair's capture."""

from __future__ import annotations

import numpy as np


def test_prediction_integrates_the_commands_since_capture():
    from constrained_servo.runtime.runner import MotionIntegral

    motion = MotionIntegral(horizon=10.0)
    assert motion.since(0.0, 1.0) is None
    a, b = np.full(16, 1.0), np.full(16, 10.0)
    motion.add(0.0, a)
    motion.add(1.0, b)
    # capture at 0.5: half of a's interval, then b until now = 2
    np.testing.assert_allclose(motion.since(0.5, 2.0), 0.5 * a + 1.0 * b)
    # a capture after both commands started: b from the capture on only
    np.testing.assert_allclose(motion.since(1.5, 2.0), 0.5 * b)
    # a capture before the first command: nothing moved before it
    np.testing.assert_allclose(motion.since(-1.0, 2.0), 1.0 * a + 1.0 * b)
    # commands older than the horizon are forgotten, the one in force at its start kept
    short = MotionIntegral(horizon=0.1)
    for k in range(1000):
        short.add(0.01 * k, a)
    assert len(short) <= 12
    np.testing.assert_allclose(short.since(9.95, 10.0), 0.05 * a)
