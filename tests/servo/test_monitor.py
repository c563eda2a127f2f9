"""FrameMonitor: new pairs, gaps, skew, desync and camera faults."""

from __future__ import annotations

from constrained_servo.servo.monitor import FrameMonitor


def test_frame_monitor_gaps_skew_desync_and_fault():
    mon = FrameMonitor(max_skew_s=0.005, desync_after=3, fault_after=2)
    assert mon.is_new(1) and not mon.is_new(1) and mon.is_new(4)  # 2 and 3 never seen
    assert mon.gaps == 2 and mon.frames == 2
    for _ in range(2):
        assert not mon.usable(0.0, 0.006)
    assert not mon.desync
    assert not mon.usable(0.0, 0.006) and mon.desync
    assert mon.usable(0.0, 0.004) and mon.desync  # usable, but not yet published
    mon.good()
    assert not mon.desync and mon.skewed == 3
    mon.error()
    assert not mon.camera_fault
    mon.refuse()
    assert mon.camera_fault and mon.drops == 2 + 3 + 1 + 1
    mon.good()
    assert not mon.camera_fault
    assert not mon.usable(0.0, float("nan"))
