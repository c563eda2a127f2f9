"""What the control thread does to keep its period: the garbage collector in its slack, and
optionally the real-time scheduler.

* **Garbage collector.** A collection stops every thread of the interpreter for as long as
  it scans, and the thread that allocates the object that crosses the threshold (often the
  detection thread) decides when. :class:`LoopHygiene` freezes everything alive when the loop
  starts (``gc.freeze()``: never scanned again), switches automatic collection off, and the
  control loop collects the young generations itself, in the slack after a cycle that ended
  well before the next deadline (:meth:`LoopHygiene.collect`). The loop's own objects are
  small and acyclic (freed by reference counting); collection is restored after the run.
* **Real-time scheduling** (opt-in, ``priority``): ``SCHED_FIFO`` for the control thread
  only. The thread sleeps most of its period, so it takes little CPU from anyone, but it gets
  a core as soon as it wakes, whatever the other processes of the machine. It needs root or
  CAP_SYS_NICE; refused, the loop runs on the normal scheduler and :attr:`scheduling` says
  why. The kernel's real-time throttling is left as it is (a runaway thread cannot take a
  core for more than its share). The runner gives its detection thread SCHED_FIFO one
  priority below (:func:`set_fifo`): the control thread needs the interpreter lock too, and
  a normal thread preempted by another process while it holds the lock would keep the
  real-time thread waiting for that process's whole time slice (priority inversion).
"""

from __future__ import annotations

import gc
import os

#: Collect the young generations at most every this many cycles.
GC_EVERY = 50
#: Collect every generation (but the frozen objects) every this many cycles.
GC_FULL_EVERY = 5000
#: Collect only when at least this long remains before the next deadline [s].
GC_SLACK_S = 1e-3


def set_fifo(priority: int) -> tuple[str, tuple[int, int] | None]:
    """SCHED_FIFO at ``priority`` for the calling thread: (what it runs on, the previous
    (policy, priority) to restore, or None when refused)."""
    if not hasattr(os, "sched_setscheduler"):
        return "normal (SCHED_FIFO not available on this platform)", None
    try:
        # pid 0: the calling thread only (Linux schedules threads one by one)
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as e:
        return f"normal (SCHED_FIFO {priority} refused: {e})", None
    return f"SCHED_FIFO {priority}", old


class LoopHygiene:
    """Context manager of a control loop: collector off (collected in the slack), optional
    SCHED_FIFO for the calling thread.

    Args:
        priority: SCHED_FIFO priority (1-99) of the calling thread; None: normal scheduler.
        manage_gc: Freeze and disable the collector for the loop.
    """

    def __init__(self, priority: int | None = None, manage_gc: bool = True) -> None:
        self.priority = priority
        self.manage_gc = manage_gc
        self.scheduling = "normal"
        """The control thread's scheduler during the run (or why SCHED_FIFO was refused)."""
        self.collections = 0
        """Collections the loop ran in its slack."""
        self._gc_was_enabled = True
        self._old_sched: tuple[int, int] | None = None

    def __enter__(self) -> LoopHygiene:
        if self.manage_gc:
            self._gc_was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
        if self.priority is not None:
            self._set_fifo(int(self.priority))
        return self

    def _set_fifo(self, priority: int) -> None:
        self.scheduling, self._old_sched = set_fifo(priority)

    def collect(self, cycle: int, slack_s: float) -> None:
        """In the loop, after cycle number ``cycle``, ``slack_s`` [s] before the next deadline:
        collect now if it is time and there is room."""
        if not self.manage_gc or cycle % GC_EVERY or slack_s < GC_SLACK_S:
            return
        gc.collect(2 if cycle % GC_FULL_EVERY == 0 else 1)
        self.collections += 1

    def __exit__(self, *exc: object) -> None:
        if self._old_sched is not None:
            policy, priority = self._old_sched
            try:
                os.sched_setscheduler(0, policy, os.sched_param(priority))
            except OSError:  # lowering one's own priority is always allowed; keep going
                pass
            self._old_sched = None
        if self.manage_gc:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
