"""Benchmark of the wall-clock runtime: ServoRunner on MujocoRealtime (not a test).

Run: ``python studies/bench_runtime.py [--seconds 10] [--rate 500] [--camera-rate 30]``.

Two loops of ``--seconds`` each, on this machine, one after the other:

* **empty**: :class:`~constrained_servo.runtime.FixedRate` at ``--rate`` with no work and no
  other thread of ours: the deadline misses and wake-up lateness the machine itself causes
  (other processes, the scheduler, a virtual machine's host);
* **runtime**: :class:`~constrained_servo.runtime.ServoRunner` (Panda, constrained law, the
  compiled step where available, prediction on) on
  :class:`~constrained_servo.runtime.MujocoRealtime` (its own process: 1 kHz physics, both
  640x480 cameras rendered at ``--camera-rate``), the tag tracker in a
  :class:`~constrained_servo.runtime.detection_process.ProcessMeasure` worker process; the
  control thread on the normal scheduler, or SCHED_FIFO with ``--priority N``.

Prints a Markdown table per loop: cycles, deadline misses (per 10^4 deadlines), the control
period's jitter (wake-up lateness after the deadline, p50/p99/p99.9/max), and for the
runtime the frame-to-command latency (capture to the first command that used the pair,
p50/p99: it includes the simulated camera's rendering and transport), the
arrival-to-command latency (from when the detection thread took the pair), the tracker's
time per pair, frames and drops, the final 3D error, and CPU time per thread and per
process as a share of the run's wall-clock time. Then issue 18's targets, each met or not:
jitter p99 <= 1 ms, misses <= the empty loop's + 1 per 10^4, and arrival-to-command median
<= the tracker's median + 2 control periods (the camera's own capture-to-delivery time is
the camera's, not the runtime's). Last ``uptime``'s load average, which says how busy the
machine was: numbers from a shared machine are upper bounds of what the code costs.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from pathlib import Path

import numpy as np


def _pct(x: list[float] | np.ndarray, qs: tuple[float, ...]) -> list[float]:
    a = np.asarray(x, float)
    return [float(np.percentile(a, q)) if a.size else float("nan") for q in qs]


def empty_loop(seconds: float, rate: float, spin: float) -> dict:
    """The fixed-rate loop with no work: misses and lateness of the machine itself."""
    from constrained_servo.runtime import FixedRate

    fr = FixedRate(1.0 / rate, spin_s=spin)
    late: list[float] = []
    cpu0 = time.thread_time()
    t0 = time.monotonic()
    fr.start(t0)
    while True:
        tick = fr.wait()
        if tick.now - t0 >= seconds:
            break
        late.append(tick.lateness)
        fr.finish()
    wall = time.monotonic() - t0
    return {"cycles": fr.cycles, "misses": fr.misses, "late": late,
            "cpu": {"control": (time.thread_time() - cpu0) / wall}}


def runtime_loop(seconds: float, rate: float, camera_rate: float, spin: float,
                 gain: float, priority: int | None = None) -> dict:
    """ServoRunner on MujocoRealtime (its own process) from the robot file's start to its
    goal."""
    from constrained_servo import load_robot, make_controller
    from constrained_servo.loops.image_loop import Measurement
    from constrained_servo.runtime import MujocoRealtime, ServoRunner
    from constrained_servo.runtime.detection_process import ProcessMeasure
    from constrained_servo.runtime.mujoco_realtime import DEFAULT_LATENCY_S

    setup = load_robot("panda")
    measure = Measurement(setup)
    sizes = ((setup.rig.left.width, setup.rig.left.height),
             (setup.rig.right.width, setup.rig.right.height))
    with MujocoRealtime(setup, camera_rate_hz=camera_rate) as sim, \
            ProcessMeasure(functools.partial(Measurement, setup), sizes) as worker:
        s_goal, _ = measure(sim.render_at(setup.q_goal))
        goal = sim.points_world()
        sim.reset(setup.q_start)
        ctrl = make_controller(setup, "constrained", gain, 1.0 / rate)
        runner = ServoRunner(
            ctrl, sim.camera, sim.robot, s_goal, measure=worker, camera_rate_hz=camera_rate,
            latency_s=DEFAULT_LATENCY_S + 2.0 / camera_rate, spin_s=spin,
            realtime_priority=priority,
            truth=lambda: float(np.linalg.norm(sim.points_world() - goal, axis=1).mean()))
        cpu_parent0 = time.process_time()
        summary = runner.run(seconds)
        cpu_parent = time.process_time() - cpu_parent0
    # the simulator's figures come from its process, sent when it closed
    cpu = {**runner.thread_cpu_s, **sim.thread_cpu_s, "control process": cpu_parent}
    return {"cycles": summary.cycles, "misses": summary.misses, "late": runner.lateness,
            "f2c": runner.frame_to_command, "summary": summary,
            "detection": runner.detection_s, "a2c": runner.arrival_to_command,
            "cpu": {k: v / summary.duration_s for k, v in cpu.items()},
            "render": sim.render_s, "lag": sim.max_lag_s, "implementation": ctrl.implementation,
            "scheduling": runner.scheduling}


def table(name: str, res: dict, rate: float) -> str:
    n = res["cycles"] + res["misses"]
    p50, p99, p999 = (1e3 * v for v in _pct(res["late"], (50, 99, 99.9)))
    mx = 1e3 * max(res["late"], default=float("nan"))
    rows = [
        ("cycles", f"{res['cycles']}"),
        ("deadline misses", f"{res['misses']} ({1e4 * res['misses'] / max(n, 1):.0f} per 10^4)"),
        (
            "period jitter p50 / p99 / p99.9 / max [ms]",
            f"{p50:.3f} / {p99:.3f} / {p999:.3f} / {mx:.3f}",
        ),
    ]
    if "f2c" in res:
        f50, f99 = (1e3 * v for v in _pct(res["f2c"], (50, 99)))
        s = res["summary"]
        r50, r99 = (1e3 * v for v in _pct(res["render"], (50, 99)))
        rows += [
            ("frame-to-command latency p50 / p99 [ms]", f"{f50:.1f} / {f99:.1f}"),
            ("arrival-to-command latency p50 / p99 [ms]",
             "{:.1f} / {:.1f}".format(*(1e3 * v for v in _pct(res["a2c"], (50, 99))))),
            ("detection (tracker) p50 / p99 [ms]",
             "{:.1f} / {:.1f}".format(*(1e3 * v for v in _pct(res["detection"], (50, 99))))),
            ("frames / drops", f"{s.frames} / {s.drops}"),
            ("stereo render p50 / p99 [ms]", f"{r50:.1f} / {r99:.1f}"),
            ("stops", ", ".join(f"{k} {v}" for k, v in sorted(s.stops.items())) or "none"),
            ("final 3D error [mm]", f"{1e3 * s.final_error_3d_m:.3f}"),
            ("physics max lag [ms]", f"{1e3 * res['lag']:.1f}"),
            ("control step", res["implementation"]),
            ("control thread's scheduler", res["scheduling"]),
        ]
    rows.append(("CPU per thread and process [% of one core]",
                 ", ".join(f"{k} {100 * v:.0f}" for k, v in sorted(res["cpu"].items()))))
    w = max(len(k) for k, _ in rows)
    lines = [f"**{name}** ({rate:g} Hz)", "", f"| {'':<{w}} | value |", f"|{'-' * (w + 2)}|---|"]
    lines += [f"| {k:<{w}} | {v} |" for k, v in rows]
    return "\n".join(lines)


def targets(empty: dict, run: dict, rate: float) -> list[tuple[str, str, bool]]:
    """Issue 18's targets: (target, measured, met)."""
    period_ms = 1e3 / rate
    p99 = 1e3 * _pct(run["late"], (99,))[0]
    per = [1e4 * r["misses"] / max(r["cycles"] + r["misses"], 1) for r in (empty, run)]
    f50 = 1e3 * _pct(run["a2c"], (50,))[0]  # the camera's own delivery time left out
    d50 = 1e3 * _pct(run["detection"], (50,))[0]
    return [
        ("jitter p99 <= 1 ms", f"{p99:.3f} ms", p99 <= 1.0),
        ("misses <= empty loop's + 1 per 10^4",
         f"{per[1]:.1f} vs {per[0]:.1f} + 1 per 10^4", per[1] <= per[0] + 1.0),
        ("arrival-to-command p50 <= detection p50 + 2 periods",
         f"{f50:.1f} ms vs {d50:.1f} + {2 * period_ms:.1f} ms", f50 <= d50 + 2 * period_ms),
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="duration of each loop [s]")
    p.add_argument("--rate", type=float, default=500.0, help="control rate [Hz]")
    p.add_argument("--camera-rate", type=float, default=30.0, help="camera rate [Hz]")
    p.add_argument("--spin", type=float, default=2e-4, help="spin before each deadline [s]")
    p.add_argument("--gain", type=float, default=2.0, help="task gain [1/s]")
    p.add_argument("--priority", type=int, default=None,
                   help="SCHED_FIFO priority of the runtime's control thread (default: the "
                        "normal scheduler)")
    args = p.parse_args(argv)
    try:
        import constrained_servo  # noqa: F401
    except ModuleNotFoundError:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    load0 = os.getloadavg()
    empty = empty_loop(args.seconds, args.rate, args.spin)
    run = runtime_loop(args.seconds, args.rate, args.camera_rate, args.spin, args.gain,
                       args.priority)
    load1 = os.getloadavg()
    print(table("empty loop", empty, args.rate))
    print()
    print(table(f"runtime on MujocoRealtime, camera {args.camera_rate:g} Hz", run, args.rate))
    print()
    print("| target (issue 18) | measured | met |\n|---|---|---|")
    for name, value, ok in targets(empty, run, args.rate):
        print(f"| {name} | {value} | {'yes' if ok else 'no'} |")
    print()
    print(f"{os.cpu_count()} cores; 1-min load average {load0[0]:.2f} before, {load1[0]:.2f} "
          "after (other users' work included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
