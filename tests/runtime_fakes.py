"""Fake cameras and robots for the runtime tests (also loaded as ``--robot-driver`` classes)."""

from __future__ import annotations

import threading
import time
from typing import ClassVar

import numpy as np

from constrained_servo.runtime import JointReading, StampedStereoFrame


class FakeClock:
    """A clock that only moves when told to (or when slept on)."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += max(dt, 0.0)


class FakeRobot:
    """A kinematic arm (q += qdot dt at each read) recording every command with its time.

    Constructed with the robot setup, as a ``--robot-driver`` class is.
    """

    instances: ClassVar[list[FakeRobot]] = []

    def __init__(
        self, setup, clock=time.monotonic, raise_every: int = 0, interrupt_after: int = 0
    ) -> None:
        self.q = np.array(setup.q_start, float)
        self.nv = setup.model.nv
        self.clock = clock
        self.raise_every, self.interrupt_after = raise_every, interrupt_after
        self.qdot = np.zeros(self.nv)
        self.t_last = None
        self.commands: list[tuple[float, np.ndarray]] = []
        self.stopped = 0
        self.calls = 0
        self.lock = threading.Lock()
        FakeRobot.instances.append(self)

    def read(self) -> JointReading:
        now = self.clock()
        if self.t_last is not None:
            self.q = self.q + self.qdot * (now - self.t_last)
        self.t_last = now
        return JointReading(self.q.copy(), now)

    def command(self, qdot) -> None:
        self.calls += 1
        if self.interrupt_after and self.calls == self.interrupt_after:
            raise KeyboardInterrupt
        if self.raise_every and self.calls % self.raise_every == 0:
            raise RuntimeError("bus error (fake)")
        self.qdot = np.array(qdot, float)
        self.commands.append((self.clock(), self.qdot.copy()))

    def stop(self) -> None:
        self.stopped += 1
        self.qdot = np.zeros(self.nv)
        self.commands.append((self.clock(), self.qdot.copy()))


class InterruptingRobot(FakeRobot):
    """A FakeRobot whose 40th command raises KeyboardInterrupt (what SIGINT raises)."""

    def __init__(self, setup) -> None:
        super().__init__(setup, interrupt_after=40)


class TupleRobot(FakeRobot):
    """A FakeRobot whose ``read()`` returns a plain ``(q, time)`` tuple, as users write it."""

    def read(self):
        q, t = super().read()
        return (q.tolist(), t)


class WrongShapeRobot(FakeRobot):
    """A robot whose ``read()`` returns three joints."""

    def read(self):
        return (np.zeros(3), time.monotonic())


class WallClockRobot(FakeRobot):
    """A robot whose ``read()`` stamps on ``time.time()`` (not the monotonic clock)."""

    def read(self):
        return JointReading(self.q.copy(), time.time())


class NaNRobot(FakeRobot):
    """A robot whose ``read()`` returns a NaN joint."""

    def read(self):
        q = self.q.copy()
        q[2] = np.nan
        return JointReading(q, time.monotonic())


class NoMethods:
    """A class that is not a robot."""

    def __init__(self, setup) -> None:
        pass

    def read(self):
        return None


class FakeCamera:
    """Stereo pairs of blank images at ``rate_hz``, stamped on ``clock``; ``freeze()`` stops
    new pairs; ``raise_every`` makes ``latest()`` raise; ``skew_s`` offsets the right stamp;
    ``repeat_images`` hands out the same bytes with new stamps (a frozen driver)."""

    def __init__(
        self,
        setup=None,
        rate_hz: float = 50.0,
        clock=time.monotonic,
        width: int = 640,
        height: int = 480,
        raise_every: int = 0,
        skew_s: float = 0.0,
        repeat_images: bool = False,
    ) -> None:
        self.rate_hz, self.clock = rate_hz, clock
        self.image = np.zeros((height, width, 3), np.uint8)
        self.raise_every, self.skew_s = raise_every, skew_s
        self.repeat_images = repeat_images
        self.t_start = None
        self.frozen_at = None
        self.calls = 0
        self.stopped = False

    def start(self) -> None:
        self.t_start = self.clock()

    def freeze(self) -> None:
        self.frozen_at = self.clock()

    def latest(self):
        self.calls += 1
        if self.raise_every and self.calls % self.raise_every == 0:
            raise OSError("camera timeout (fake)")
        if self.t_start is None:
            return None
        now = self.clock() if self.frozen_at is None else self.frozen_at
        k = int((now - self.t_start) * self.rate_hz + 1e-6)  # not lost to rounding
        t = self.t_start + k / self.rate_hz
        img = self.image
        if not self.repeat_images:  # each pair's own bytes, as a real sensor's noise gives
            img = img.copy()
            img[0, 0, :2] = (k % 256, k // 256 % 256)
        return StampedStereoFrame(img, img, t, t + self.skew_s, k)

    def stop(self) -> None:
        self.stopped = True


class CycleRecorder:
    """A run recorder that keeps the control cycles' records (and ignores the frames)."""

    def __init__(self) -> None:
        self.records: list = []

    def frame(self, frame, features) -> None:
        pass

    def cycle(self, record) -> None:
        self.records.append(record)


def fill_disk_after(n: int) -> None:
    """Make every ``rosbags`` writer of this process raise ENOSPC from its ``n``-th message
    on (a full disk): the hook a log writer process runs at its start in tests
    (:attr:`~constrained_servo.runtime.log_process.RecorderProcess.child_init`)."""
    import errno

    from rosbags.rosbag2 import Writer

    real = Writer.write
    count = [0]

    def write(self, connection, timestamp, data):
        count[0] += 1
        if count[0] >= n:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, connection, timestamp, data)

    Writer.write = write  # type: ignore[method-assign]
