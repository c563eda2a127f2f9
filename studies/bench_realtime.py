"""Real-time soak: the full control step in a 1 kHz loop, deadline misses and worst cases.

Run: ``python studies/bench_realtime.py [--seconds 60] [--rate 1000] [--laws constrained qp]``.
Per law (Panda, 4 points, the controller's default ``accelerate='auto'``; ``qp+posture`` is
the QP law with a posture task in strict priority), a closed loop
at ``--rate`` Hz: each cycle measures the features at the current q (the stand-in for a
camera), runs ``controller.compute`` (timed) and integrates q. The loop sleeps until
``--spin`` before the next deadline and spins the rest (``time.perf_counter``). A cycle
that ends after its deadline is a miss; the next deadline stays on the fixed grid.

Garbage collector: after a warm-up, ``gc.freeze()`` moves every object alive into the
permanent generation (no collection ever scans them again) and ``gc.disable()`` keeps
the collector off during the loop (the step allocates only small, acyclic objects,
freed by reference counting); it is re-enabled after the run.

Scheduling: with ``--priority fifo`` (the default) the loop asks for the real-time
scheduler (``SCHED_FIFO``, priority 50) and pins itself to the last core, as a robot's
control thread would; it needs root or CAP_SYS_NICE and falls back to the normal scheduler
(and says so) without it. A dedicated control core busy-waits rather than sleeps: waking
from a sleep costs a virtual machine up to a millisecond now and then. So by default the
kernel's real-time throttling (``kernel.sched_rt_runtime_us``, which stops a SCHED_FIFO
thread for 50 ms every second it does not sleep) is turned off for the run and restored
after, and the loop spins its whole period on its core (the other cores stay free); where
that is refused (no root) it sleeps until 0.5 ms before each deadline.

Then a pure busy-wait loop on the same core (``--gap-seconds``) measures how often the machine
itself takes the core away (gaps between successive clock reads). Prints a Markdown table:
cycles, misses, misses per 10^4, how late the missed cycles ended (median), the steps over the
cycle's budget (0.8 of the period: misses the step itself causes), the CPU time the hypervisor
stole from the loop's core meanwhile (``steal`` in /proc/stat: on a virtual machine, the time
its vCPU did not run), and the step's median, p99, p99.9 and max.
"""

from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np

from constrained_servo import KinematicState, load_robot, make_controller

#: A step longer than this fraction of the period overruns the control cycle's budget.
BUDGET_FRACTION = 0.8


def soak(law: str, seconds: float, rate: float, spin: float) -> dict:
    """One soak run; returns the per-cycle step times [s] and the miss count.

    ``law="none"`` runs the same loop with no work in it: the misses the machine itself
    causes (a virtual machine's vCPU can be descheduled by its host), the floor of the
    others.
    """
    if law == "none":
        return _soak_loop(lambda q: (q, 0.0), None, seconds, rate, spin, law, "-")
    setup = load_robot("panda")
    qp = None
    if law.startswith("qp"):  # 'qp', or 'qp+posture': a posture task in strict priority
        qp = {"backend": "daqp", "secondary": ["posture"] if law == "qp+posture" else []}
    ctrl = make_controller(setup, "qp" if qp else law, qp=qp)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    period = 1.0 / rate
    q = setup.q_start.copy()
    clock = time.perf_counter

    def cycle(q: np.ndarray) -> tuple[np.ndarray, float]:
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool))
        t0 = clock()
        out = ctrl.compute(q, s, s_goal)
        t1 = clock()
        q = q + out.qdot * period
        if np.abs(s - s_goal).max() < 0.5:  # converged: restart, so every cycle does work
            q = setup.q_start.copy()
        return q, t1 - t0

    for _ in range(2000):  # warm-up
        q, _ = cycle(q)
    return _soak_loop(cycle, q, seconds, rate, spin, law, ctrl.implementation)


def steal_seconds(cpu: int) -> float:
    """CPU time the hypervisor took from ``cpu`` since boot [s] (``steal`` of /proc/stat; 0
    where it is not available)."""
    try:
        with open("/proc/stat") as f:
            for line in f:
                fields = line.split()
                if fields[0] == f"cpu{cpu}":
                    return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        pass
    return 0.0


def _soak_loop(
    cycle, q, seconds: float, rate: float, spin: float, law: str, implementation: str
) -> dict:
    clock, sleep = time.perf_counter, time.sleep
    period = 1.0 / rate
    n = int(seconds * rate)
    steps = np.empty(n)
    late = np.zeros(n, dtype=bool)
    lateness = np.zeros(n)
    gc.collect()
    gc.freeze()
    gc.disable()
    cpu = os.sched_getcpu() if hasattr(os, "sched_getcpu") else 0
    stolen = steal_seconds(cpu)
    try:
        deadline = clock() + period
        for k in range(n):
            q, steps[k] = cycle(q)
            now = clock()
            late[k] = now > deadline
            if late[k]:  # skip the missed slots, keep the grid
                lateness[k] = now - deadline
                deadline += period * np.ceil((now - deadline) / period)
            wake = deadline - spin
            if wake > now:
                sleep(wake - now)
            while clock() < deadline:
                pass
            deadline += period
    finally:
        gc.enable()
        gc.unfreeze()
    stolen = steal_seconds(cpu) - stolen
    return {
        "law": law,
        "implementation": implementation,
        "steps": steps,
        "misses": int(late.sum()),
        "cycles": n,
        "lateness": lateness[late],
        "over_budget": int((steps > BUDGET_FRACTION * period).sum()),
        "steal": stolen,
    }


def real_time_scheduling(priority: str, cpu: int | None = None) -> tuple[bool, str]:
    """Ask for SCHED_FIFO on one core (the last one by default); returns whether the loop got
    it, and what it got."""
    if priority != "fifo":
        return False, "normal scheduler"
    try:
        core = max(os.sched_getaffinity(0)) if cpu is None else cpu
        os.sched_setaffinity(0, {core})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (AttributeError, OSError) as e:  # not Linux, or no privilege
        return False, f"normal scheduler (SCHED_FIFO refused: {e})"
    return True, f"SCHED_FIFO priority 50, pinned to core {core}"


def machine_gaps(seconds: float, threshold: float = 2e-4) -> np.ndarray:
    """Gaps [s] longer than ``threshold`` between successive clock reads of a pure busy-wait
    loop on this core: the time the machine (interrupts, the hypervisor) took from it."""
    clock = time.perf_counter
    gaps = []
    gc.disable()
    try:
        prev = start = clock()
        while prev - start < seconds:
            now = clock()
            if now - prev > threshold:
                gaps.append(now - prev)
            prev = now
    finally:
        gc.enable()
    return np.array(gaps)


RT_RUNTIME = "/proc/sys/kernel/sched_rt_runtime_us"


class RealTimeThrottling:
    """Turn the kernel's real-time throttling off for the soak and restore it after.

    By default Linux lets SCHED_FIFO threads run 0.95 s per second: a thread that busy-waits
    its whole period is stopped for 50 ms every second. A dedicated real-time core runs with
    the limit off (``sysctl kernel.sched_rt_runtime_us=-1``); needs root.
    """

    def __init__(self, enabled: bool) -> None:
        self.enabled, self.saved = enabled, None
        self.off = False
        """Whether throttling is off during the run."""
        self.text = "real-time throttling: unknown"

    def __enter__(self) -> RealTimeThrottling:
        try:
            with open(RT_RUNTIME) as f:
                self.saved = f.read().strip()
        except OSError:
            return self
        self.off = self.saved == "-1"
        if self.enabled or self.off:
            self.text = (
                "real-time throttling off"
                if self.off
                else f"real-time throttling on ({self.saved} us per s)"
            )
            return self
        try:
            with open(RT_RUNTIME, "w") as f:
                f.write("-1")
        except OSError as e:
            self.saved = None
            self.text = f"real-time throttling on (could not turn it off: {e})"
            return self
        self.off, self.text = True, "real-time throttling off for the run"
        return self

    def __exit__(self, *exc: object) -> None:
        if self.saved is not None and not self.enabled and self.saved != "-1":
            with open(RT_RUNTIME, "w") as f:
                f.write(self.saved)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="soak length per law [s]")
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz]")
    parser.add_argument(
        "--spin",
        type=float,
        default=None,
        help="busy-wait before each deadline [s]; default: the whole period "
        "with real-time throttling off, else 0.5 ms",
    )
    parser.add_argument(
        "--laws",
        nargs="+",
        default=["none", "constrained", "qp", "qp+posture"],
        help="laws to run; 'none' is the empty loop (the machine's own misses), "
        "'qp+posture' the QP law with a posture task in strict priority",
    )
    parser.add_argument(
        "--priority",
        choices=("fifo", "normal"),
        default="fifo",
        help="real-time scheduler (SCHED_FIFO, one core) or the normal one",
    )
    parser.add_argument(
        "--cpu", type=int, default=None, help="core to pin the loop to (default: the last one)"
    )
    parser.add_argument(
        "--gap-seconds",
        type=float,
        default=20.0,
        help="length of the pure busy-wait pass that measures the machine's "
        "own gaps [s]; 0: skip it",
    )
    parser.add_argument(
        "--rt-throttling",
        choices=("off", "on"),
        default="off",
        help="turn the kernel's real-time throttling off for the run (root; "
        "restored after) so that the loop may busy-wait its whole period",
    )
    args = parser.parse_args(argv)
    fifo, sched = real_time_scheduling(args.priority, args.cpu)
    with RealTimeThrottling(args.rt_throttling == "on") as throttling:
        spin = args.spin
        if spin is None:
            spin = 1.0 / args.rate if (fifo and throttling.off) else 5e-4
        rows = [soak(law, args.seconds, args.rate, spin) for law in args.laws]
        gaps = machine_gaps(args.gap_seconds) if args.gap_seconds > 0 else None
    print(
        f"\nReal-time soak, Panda, m = 4, {args.rate:g} Hz, {args.seconds:g} s per law "
        f"(gc.freeze() after warm-up, gc.disable() in the loop; {sched}; {throttling.text}; "
        f"busy-wait {1e3 * spin:g} ms before each deadline):\n"
    )
    print(
        "| law | implementation | cycles | deadline misses | per 10^4 | misses late by, median "
        "[ms] | steps over budget | host steal [ms] | step median [us] | p99 [us] | p99.9 [us] "
        "| max [us] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        t = r["steps"] * 1e6
        late = f"{1e3 * np.median(r['lateness']):.2f}" if r["misses"] else "-"
        print(
            f"| {r['law']} | {r['implementation']} | {r['cycles']} | {r['misses']} | "
            f"{1e4 * r['misses'] / r['cycles']:.2f} | {late} | {r['over_budget']} | "
            f"{1e3 * r['steal']:.0f} | "
            f"{np.median(t):.1f} | {np.percentile(t, 99):.1f} | {np.percentile(t, 99.9):.1f} | "
            f"{t.max():.1f} |"
        )
    print(
        f"\nA step over budget takes more than {BUDGET_FRACTION:g} of the period; the other "
        "misses are cycles whose step fitted but whose slot the machine took (see 'none'). "
        "Host steal: CPU time the hypervisor gave to others while the loop ran on its core "
        "(/proc/stat)."
    )
    if gaps is not None:
        longest = f"{1e3 * gaps.max():.2f} ms" if gaps.size else "-"
        long_gaps = int((gaps > 1e-3).sum())
        print(
            f"\nThe machine itself: a pure busy-wait loop on the same core for "
            f"{args.gap_seconds:g} s lost the core {gaps.size} time{'s' * (gaps.size != 1)} "
            f"for more than 0.2 ms, {long_gaps} time{'s' * (long_gaps != 1)} for more than "
            f"1 ms (longest {longest})."
        )


if __name__ == "__main__":
    main()
