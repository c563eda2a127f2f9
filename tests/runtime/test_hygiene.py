"""Loop hygiene: the garbage collector and the scheduler, and the realtime priority's check."""

from __future__ import annotations

import pytest
from runtime_fakes import FakeCamera, FakeClock, FakeRobot
from runtime_helpers import fake_runner

from constrained_servo.exceptions import InvalidInputError


def test_loop_hygiene_restores_the_collector_and_the_scheduler():
    import gc
    import os

    from constrained_servo.runtime.hygiene import GC_EVERY, LoopHygiene

    enabled = gc.isenabled()
    policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    with LoopHygiene(priority=10) as h:
        assert not gc.isenabled()
        # granted (root, CAP_SYS_NICE) or refused with the reason: never an exception
        assert h.scheduling == "SCHED_FIFO 10" or h.scheduling.startswith("normal (")
        h.collect(GC_EVERY, slack_s=0.0)  # no room: no collection
        h.collect(GC_EVERY - 1, slack_s=1.0)  # not its turn
        assert h.collections == 0
        h.collect(GC_EVERY, slack_s=1.0)
        assert h.collections == 1
    assert gc.isenabled() == enabled
    if policy is not None:
        assert os.sched_getscheduler(0) == policy


def test_realtime_priority_is_checked(panda, start_features):
    clock = FakeClock()
    for bad in (0, 100):
        with pytest.raises(InvalidInputError, match="realtime_priority"):
            fake_runner(
                panda,
                start_features,
                clock,
                FakeCamera(clock=clock),
                FakeRobot(panda, clock=clock),
                realtime_priority=bad,
            )
