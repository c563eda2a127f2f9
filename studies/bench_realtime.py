"""Real-time soak: the full control step in a 1 kHz loop, deadline misses and worst cases.

Run: ``python studies/bench_realtime.py [--seconds 60] [--rate 1000] [--laws constrained qp]``.
Per law (Panda, 4 points, the controller's default ``accelerate='auto'``), a closed loop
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
(and says so) without it. The loop sleeps most of each period, so it cannot starve the
machine.

Prints a Markdown table: cycles, misses, misses per 10^4, step median, p99, p99.9, max.
"""

from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np

from constrained_servo import KinematicState, load_robot, make_controller


def soak(law: str, seconds: float, rate: float, spin: float) -> dict:
    """One soak run; returns the per-cycle step times [s] and the miss count.

    ``law="none"`` runs the same loop with no work in it: the misses the machine itself
    causes (a virtual machine's vCPU can be descheduled by its host), the floor of the
    others.
    """
    if law == "none":
        return _soak_loop(lambda q: (q, 0.0), None, seconds, rate, spin, law, "-")
    setup = load_robot("panda")
    ctrl = make_controller(setup, law, qp={"backend": "daqp"} if law == "qp" else None)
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


def _soak_loop(cycle, q, seconds: float, rate: float, spin: float, law: str,
               implementation: str) -> dict:
    clock, sleep = time.perf_counter, time.sleep
    period = 1.0 / rate
    n = int(seconds * rate)
    steps = np.empty(n)
    late = np.zeros(n, dtype=bool)
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        deadline = clock() + period
        for k in range(n):
            q, steps[k] = cycle(q)
            now = clock()
            late[k] = now > deadline
            if late[k]:  # skip the missed slots, keep the grid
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
    return {"law": law, "implementation": implementation, "steps": steps,
            "misses": int(late.sum()), "cycles": n}


def real_time_scheduling(priority: str) -> str:
    """Ask for SCHED_FIFO on the last core; returns what the loop got."""
    if priority != "fifo":
        return "normal scheduler"
    try:
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (AttributeError, OSError) as e:  # not Linux, or no privilege
        return f"normal scheduler (SCHED_FIFO refused: {e})"
    return "SCHED_FIFO priority 50, pinned to one core"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="soak length per law [s]")
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz]")
    parser.add_argument("--spin", type=float, default=5e-4,
                        help="busy-wait before each deadline [s]")
    parser.add_argument("--laws", nargs="+", default=["none", "constrained", "qp"],
                        help="laws to run; 'none' is the empty loop (the machine's own misses)")
    parser.add_argument("--priority", choices=("fifo", "normal"), default="fifo",
                        help="real-time scheduler (SCHED_FIFO, one core) or the normal one")
    args = parser.parse_args(argv)
    sched = real_time_scheduling(args.priority)
    rows = [soak(law, args.seconds, args.rate, args.spin) for law in args.laws]
    print(f"\nReal-time soak, Panda, m = 4, {args.rate:g} Hz, {args.seconds:g} s per law "
          f"(gc.freeze() after warm-up, gc.disable() in the loop; {sched}):\n")
    print("| law | implementation | cycles | deadline misses | per 10^4 | step median [us] "
          "| p99 [us] | p99.9 [us] | max [us] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        t = r["steps"] * 1e6
        print(f"| {r['law']} | {r['implementation']} | {r['cycles']} | {r['misses']} | "
              f"{1e4 * r['misses'] / r['cycles']:.2f} | {np.median(t):.1f} | "
              f"{np.percentile(t, 99):.1f} | {np.percentile(t, 99.9):.1f} | {t.max():.1f} |")


if __name__ == "__main__":
    main()
