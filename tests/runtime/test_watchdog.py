"""FixedRate: the loop's clock, on an injected clock."""

from __future__ import annotations

import numpy as np
import pytest
from runtime_fakes import FakeClock

from constrained_servo.exceptions import InvalidInputError
from constrained_servo.runtime import FixedRate


def test_fixed_rate_counts_missed_deadlines_and_never_bursts():
    clock = FakeClock(10.0)
    rate = FixedRate(0.01, clock, clock.sleep, spin_s=0.0)
    rate.start()
    work = [0.002, 0.002, 0.025, 0.002, 0.002]  # the third cycle overruns two deadlines
    wakes = []
    for w in work:
        tick = rate.wait()
        wakes.append(tick.now)
        clock.t += w
        rate.finish()
    assert rate.cycles == 5 and rate.misses == 2
    np.testing.assert_allclose(np.diff(wakes), [0.01, 0.01, 0.03, 0.01], atol=1e-9)
    with pytest.raises(InvalidInputError, match="period"):
        FixedRate(0.0)
