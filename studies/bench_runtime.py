"""Benchmark of the wall-clock runtime: ServoRunner on MujocoRealtime (not a test).

Run: ``python studies/bench_runtime.py [--seconds 10] [--rate 500] [--camera-rate 30]``;
the cost of logging and of the live view: ``python studies/bench_runtime.py --compare
[--repeats 3]``.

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

``--log`` and ``--live`` add a column each: the runtime (normal scheduler) recording a bag as
``serve --log`` does, or streaming to a Foxglove live view with a client subscribed to every
channel. ``--compare`` runs only those three (without, ``--log``, ``--live``), on the normal
scheduler and with the control thread on SCHED_FIFO ``--priority`` (0: not), interleaved
``--repeats`` times, and prints one table of their deadline misses and jitter (each run and
the median), the control process's CPU, what the recorder calls cost the control process
(per cycle and per pair, in us) and what was written or sent. The recorders run in their
child processes as ``serve`` runs them (:mod:`~constrained_servo.runtime.log_process`);
``--writers process,thread`` adds rows with their writer threads in the control process
(``in_process=True``, as before), side by side.
"""

from __future__ import annotations

import argparse
import functools
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _pct(x: list[float] | np.ndarray, qs: tuple[float, ...]) -> list[float]:
    a = np.asarray(x, float)
    return [float(np.percentile(a, q)) if a.size else float("nan") for q in qs]


def empty_loop(seconds: float, rate: float, spin: float, priority: int | None = None) -> dict:
    """The fixed-rate loop with no work, on the runtime's scheduler and collector settings:
    the misses and lateness of the machine itself."""
    from constrained_servo.runtime import FixedRate
    from constrained_servo.runtime.hygiene import LoopHygiene

    fr = FixedRate(1.0 / rate, spin_s=spin)
    late: list[float] = []
    with LoopHygiene(priority) as hygiene:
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
        cpu = (time.thread_time() - cpu0) / wall
    return {
        "cycles": fr.cycles,
        "misses": fr.misses,
        "late": late,
        "cpu": {"control": cpu},
        "scheduling": hygiene.scheduling,
    }


def runtime_loop(
    seconds: float,
    rate: float,
    camera_rate: float,
    spin: float,
    gain: float,
    priority: int | None = None,
    sim_nice: int | None = None,
    render_threads: int | None = None,
    live: bool = False,
    log: bool = False,
    writer: str = "process",
) -> dict:
    """ServoRunner on MujocoRealtime (its own process) from the robot file's start to its
    goal; with ``live``, streaming to a Foxglove live view with a client subscribed to
    every channel (:func:`_live_client`); with ``log``, recording a bag
    (:class:`~constrained_servo.runtime.log.BagRecorder`, as ``serve --log``) in a
    temporary folder. ``writer``: 'process' (the recorders in their child processes, as
    ``serve`` runs them) or 'thread' (``in_process=True``: their writer threads in the
    control process, as before). The recorder calls of the control process are timed
    (:class:`_Timed`)."""
    import shutil
    import tempfile

    from constrained_servo import load_robot, make_controller
    from constrained_servo.loops.image_loop import Measurement
    from constrained_servo.runtime import MujocoRealtime, ServoRunner
    from constrained_servo.runtime.detection_process import ProcessMeasure
    from constrained_servo.runtime.mujoco_realtime import DEFAULT_LATENCY_S

    setup = load_robot("panda")
    measure = Measurement(setup)
    sizes = (
        (setup.rig.left.width, setup.rig.left.height),
        (setup.rig.right.width, setup.rig.right.height),
    )
    from constrained_servo.runtime.mujoco_realtime import DEFAULT_NICE

    nice = DEFAULT_NICE if sim_nice is None else sim_nice
    with (
        MujocoRealtime(
            setup, camera_rate_hz=camera_rate, nice=nice, render_threads=render_threads
        ) as sim,
        ProcessMeasure(functools.partial(Measurement, setup), sizes) as worker,
    ):
        s_goal, _ = measure(sim.render_at(setup.q_goal))
        goal = sim.points_world()
        sim.reset(setup.q_start)
        ctrl = make_controller(setup, "constrained", gain, 1.0 / rate)
        runner = ServoRunner(
            ctrl,
            sim.camera,
            sim.robot,
            s_goal,
            measure=worker,
            camera_rate_hz=camera_rate,
            latency_s=DEFAULT_LATENCY_S + 2.0 / camera_rate,
            spin_s=spin,
            realtime_priority=priority,
            truth=lambda: float(np.linalg.norm(sim.points_world() - goal, axis=1).mean()),
        )
        view = client = bag = None
        folder = None
        if log:
            from constrained_servo.runtime.log import BagRecorder

            folder = tempfile.mkdtemp(prefix="bench-runtime-log-")
            bag = BagRecorder(
                Path(folder) / "run",
                setup.joint_names,
                s_goal,
                {"law": "constrained", "gain": gain, "dt": 1.0 / rate},
                setup=setup,
                rig=ctrl.rig,
                in_process=writer == "thread",
            )
        if live:
            from constrained_servo.runtime.live import LiveView

            view = LiveView(
                setup.joint_names, s_goal, setup=setup, port=0, in_process=writer == "thread"
            )
            client = _live_client(view.url)
        if bag is not None and view is not None:
            from constrained_servo.runtime.live import RecorderTee

            runner.recorder = RecorderTee(bag, view)
        else:
            runner.recorder = bag if bag is not None else view
        timed = None
        if runner.recorder is not None:
            timed = _Timed(runner.recorder)
            runner.recorder = timed
        cpu_parent0 = time.process_time()
        summary = runner.run(seconds)
        cpu_parent = time.process_time() - cpu_parent0
        if view is not None and client is not None:
            view.close()
            client.wait(timeout=10.0)
            summary.extra["live_dropped"] = view.dropped
            summary.extra["live_sent"] = sum(view.sent.values())
        if bag is not None:
            t_close = time.perf_counter()
            bag.close()
            summary.extra["log_close_s"] = time.perf_counter() - t_close
            summary.extra["log_written"] = bag.written
            summary.extra["log_dropped"] = bag.dropped
            summary.extra["log_mb"] = (
                sum(
                    f.stat().st_size
                    for f in (Path(folder) / "run").iterdir()  # type: ignore[arg-type]
                )
                / 1e6
            )
            shutil.rmtree(folder, ignore_errors=True)  # type: ignore[arg-type]
    # the simulator's figures come from its process, sent when it closed
    cpu = {**runner.thread_cpu_s, **sim.thread_cpu_s, "control process": cpu_parent}
    return {
        "cycles": summary.cycles,
        "misses": summary.misses,
        "late": runner.lateness,
        "f2c": runner.frame_to_command,
        "summary": summary,
        "detection": runner.detection_s,
        "a2c": runner.arrival_to_command,
        "cpu": {k: v / summary.duration_s for k, v in cpu.items()},
        "render": sim.render_s,
        "lag": sim.max_lag_s,
        "implementation": ctrl.implementation,
        "scheduling": runner.scheduling,
        "calls": {} if timed is None else {"cycle": timed.cycle_s, "frame": timed.frame_s},
        "writer": writer,
    }


class _Timed:
    """A recorder whose calls by the runner are timed in the control process [s]: what
    logging costs the caller (a pipe write and a copy into shared memory with the recorders
    in their processes, a queue put with their threads; not the GIL the threads take)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.cycle_s: list[float] = []
        self.frame_s: list[float] = []

    def frame(self, frame: Any, features: Any) -> None:
        t0 = time.perf_counter()
        self.inner.frame(frame, features)
        self.frame_s.append(time.perf_counter() - t0)

    def cycle(self, record: Any) -> None:
        t0 = time.perf_counter()
        self.inner.cycle(record)
        self.cycle_s.append(time.perf_counter() - t0)

    @property
    def failure(self) -> Any:
        return getattr(self.inner, "failure", None)

    def realtime(self, priority: int | None) -> str:
        realtime = getattr(self.inner, "realtime", None)
        return "normal" if realtime is None else str(realtime(priority))


#: The live view's client: subscribes to every channel and reads until the server closes.
_CLIENT = """
import asyncio, json, sys
import websockets

async def watch(url):
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        n = 0
        try:
            async for msg in ws:
                if isinstance(msg, str):
                    chans = json.loads(msg).get("channels", [])
                    subs = [{"id": n + i + 1, "channelId": c["id"]} for i, c in enumerate(chans)]
                    n += len(subs)
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        except websockets.ConnectionClosed:
            pass

asyncio.run(watch(sys.argv[1]))
"""


def _live_client(url: str) -> subprocess.Popen[bytes]:
    """A WebSocket client (``websockets``) in a process of its own, as Foxglove is,
    subscribed to every channel of the live view at ``url``."""
    proc = subprocess.Popen([sys.executable, "-c", _CLIENT, url])
    time.sleep(1.0)  # connected and subscribed before the run
    return proc


def rows(res: dict) -> dict[str, str]:
    """The table's rows of one loop (name -> value)."""
    n = res["cycles"] + res["misses"]
    p50, p99, p999 = (1e3 * v for v in _pct(res["late"], (50, 99, 99.9)))
    mx = 1e3 * max(res["late"], default=float("nan"))
    out = {
        "control thread's scheduler": res["scheduling"],
        "cycles": f"{res['cycles']}",
        "deadline misses (per 10^4)": f"{res['misses']} ({1e4 * res['misses'] / max(n, 1):.0f})",
        "period jitter p50 / p99 / p99.9 / max [ms]": (
            f"{p50:.3f} / {p99:.3f} / {p999:.3f} / {mx:.2f}"
        ),
    }
    if "f2c" in res:

        def pair(x: Any, fmt: str = "{:.1f} / {:.1f}") -> str:
            return fmt.format(*(1e3 * v for v in _pct(x, (50, 99))))

        s = res["summary"]
        out.update(
            {
                "frame-to-command latency p50 / p99 [ms]": pair(res["f2c"]),
                "arrival-to-command latency p50 / p99 [ms]": pair(res["a2c"]),
                "detection (tracker) p50 / p99 [ms]": pair(res["detection"]),
                "stereo render p50 / p99 [ms]": pair(res["render"]),
                "frames / drops": f"{s.frames} / {s.drops}",
                "stops [cycles]": ", ".join(f"{k} {v}" for k, v in sorted(s.stops.items()))
                or "none",
                "final 3D error [mm]": f"{1e3 * s.final_error_3d_m:.3f}",
                "physics max lag [ms]": f"{1e3 * res['lag']:.1f}",
                "control step": res["implementation"],
            }
        )
    out["CPU per thread and process [% of one core]"] = ", ".join(
        f"{k} {100 * v:.0f}" for k, v in sorted(res["cpu"].items())
    )
    return out


def table(columns: list[tuple[str, dict]], rate: float) -> str:
    """One Markdown table, a column per loop."""
    cols = [(name, rows(res)) for name, res in columns]
    names = list(dict.fromkeys(k for _, r in cols for k in r))
    lines = [
        f"| {rate:g} Hz | " + " | ".join(n for n, _ in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    lines += [f"| {k} | " + " | ".join(r.get(k, "") for _, r in cols) + " |" for k in names]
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
        (
            "misses <= empty loop's + 1 per 10^4",
            f"{per[1]:.1f} vs {per[0]:.1f} + 1 per 10^4",
            per[1] <= per[0] + 1.0,
        ),
        (
            "arrival-to-command p50 <= detection p50 + 2 periods",
            f"{f50:.1f} ms vs {d50:.1f} + {2 * period_ms:.1f} ms",
            f50 <= d50 + 2 * period_ms,
        ),
    ]


#: The configurations ``--compare`` runs side by side: (name, live, log).
COMPARED = (("runtime", False, False), ("--log", False, True), ("--live", True, False))
#: Where ``--compare`` runs the recorders by default (``--writers process,thread``: both).
WRITERS = ("process",)


def compare_table(results: dict[str, list[dict]], rate: float) -> str:
    """One Markdown table: per configuration, the deadline misses and the jitter of each
    run and their medians, the control process's CPU, and what the log or the live view
    wrote or sent and dropped."""

    def med(xs: list[float]) -> float:
        return float(np.median(xs)) if xs else float("nan")

    lines = [
        f"| {rate:g} Hz: configuration, control thread | runs | misses per 10^4: median (each) "
        "| jitter p99 "
        "[ms]: median (each) | jitter p99.9 / max [ms] (median) | control process CPU [%] "
        "| parent us per cycle / per pair p50 (p99) | written or sent / dropped |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, runs in results.items():
        per = [1e4 * r["misses"] / max(r["cycles"] + r["misses"], 1) for r in runs]
        p99 = [1e3 * _pct(r["late"], (99,))[0] for r in runs]
        p999 = [1e3 * _pct(r["late"], (99.9,))[0] for r in runs]
        mx = [1e3 * max(r["late"], default=float("nan")) for r in runs]
        cpu = [100 * r["cpu"].get("control process", float("nan")) for r in runs]
        extra = [r["summary"].extra for r in runs]
        if "log_written" in extra[0]:
            io = ", ".join(
                f"{e['log_written']} messages ({e['log_mb']:.0f} MB) / {e['log_dropped']}"
                for e in extra
            )
        elif "live_sent" in extra[0]:
            io = ", ".join(f"{e['live_sent']} / {e['live_dropped']}" for e in extra)
        else:
            io = ""
        calls = ""
        if runs[0].get("calls"):
            us = {k: [1e6 * v for r in runs for v in r["calls"][k]] for k in ("cycle", "frame")}
            calls = " / ".join(
                f"{_pct(us[k], (50,))[0]:.0f} ({_pct(us[k], (99,))[0]:.0f})"
                for k in ("cycle", "frame")
            )
        lines.append(
            f"| {name} | {len(runs)} | {med(per):.0f} ({', '.join(f'{x:.0f}' for x in per)}) "
            f"| {med(p99):.2f} ({', '.join(f'{x:.2f}' for x in p99)}) "
            f"| {med(p999):.2f} / {med(mx):.2f} | {med(cpu):.0f} | {calls} | {io} |"
        )
    return "\n".join(lines)


def _writers_text(writers: list[str]) -> str:
    """How the compared writers are scheduled (the process's child, the threads' niceness)."""
    from constrained_servo.runtime import log as log_module

    idle = hasattr(os, "SCHED_IDLE") and hasattr(os, "sched_setscheduler")
    where = {
        "process": "writer processes on "
        + ("SCHED_IDLE" if idle else "nice ")
        + ("" if idle else str(log_module.WRITER_NICENESS)),
        "thread": f"writer threads at nice {log_module.WRITER_NICENESS}",
    }
    return ", ".join(where.get(w, w) for w in writers)


def compare(args: argparse.Namespace) -> int:
    """``--compare``: the runtime without, with ``--log`` and with ``--live``, on the normal
    scheduler and (``--priority`` N > 0) with the control thread on SCHED_FIFO N,
    interleaved ``--repeats`` times (so that a change of the machine's load hits all alike),
    one table."""
    load0 = os.getloadavg()
    schedulers: list[int | None] = [None] + ([args.priority] if args.priority else [])
    results: dict[str, list[dict]] = {}
    for _ in range(args.repeats):
        for priority in schedulers:
            which = "normal" if priority is None else f"SCHED_FIFO {priority}"
            for name, live, log, writer in [
                (n if not (lv or lg) or w == "process" else f"{n} (thread)", lv, lg, w)
                for n, lv, lg in COMPARED
                for w in (args.writers if (lv or lg) else ("process",))
            ]:
                run = runtime_loop(
                    args.seconds,
                    args.rate,
                    args.camera_rate,
                    args.spin,
                    args.gain,
                    priority,
                    args.sim_nice,
                    args.render_threads,
                    live=live,
                    log=log,
                    writer=writer,
                )
                results.setdefault(f"{name}, {which}", []).append(run)
    load1 = os.getloadavg()
    print(
        f"**{args.seconds:g} s at {args.rate:g} Hz, runtime on MujocoRealtime, camera "
        f"{args.camera_rate:g} Hz: without, with --log and with --live, {args.repeats} "
        f"interleaved runs each; {_writers_text(args.writers)}**"
    )
    print()
    print(compare_table(results, args.rate))
    print()
    print(
        f"{os.cpu_count()} cores; 1-min load average {load0[0]:.2f} before, {load1[0]:.2f} "
        "after (other users' work included)"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=10.0, help="duration of each loop [s]")
    p.add_argument("--rate", type=float, default=500.0, help="control rate [Hz]")
    p.add_argument("--camera-rate", type=float, default=30.0, help="camera rate [Hz]")
    p.add_argument("--spin", type=float, default=2e-4, help="spin before each deadline [s]")
    p.add_argument("--gain", type=float, default=2.0, help="task gain [1/s]")
    p.add_argument(
        "--priority",
        type=int,
        default=50,
        help="also run both loops with the control thread on SCHED_FIFO at this "
        "priority (0: the normal scheduler only)",
    )
    p.add_argument(
        "--sim-nice",
        type=int,
        default=None,
        help="niceness added to the simulator process; None: MujocoRealtime's",
    )
    p.add_argument(
        "--render-threads",
        type=int,
        default=None,
        help="threads of Mesa's software rasteriser in the simulator; None: one per core",
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="also run the runtime (normal scheduler) streaming to a Foxglove live view "
        "with a client subscribed to every channel, side by side",
    )
    p.add_argument(
        "--log",
        action="store_true",
        help="also run the runtime (normal scheduler) recording a bag (serve --log), side by side",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="only the logging and live cost: the runtime without, with --log and with "
        "--live (normal scheduler, and SCHED_FIFO --priority unless 0), --repeats "
        "interleaved runs each, one table",
    )
    p.add_argument("--repeats", type=int, default=3, help="runs per configuration (--compare)")
    p.add_argument(
        "--writers",
        type=lambda v: tuple(x.strip() for x in v.split(",") if x.strip()),
        default=WRITERS,
        help="where --compare runs the bag writer and the live view: 'process' (their child "
        "processes, as serve does), 'thread' (threads of the control process, as before), or "
        "both ('process,thread')",
    )
    p.add_argument(
        "--writer-nice",
        type=int,
        default=None,
        help="niceness of the bag writer's and the live view's threads; None: the "
        "runtime's (WRITER_NICENESS)",
    )
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    if not args.writers or set(args.writers) - {"process", "thread"}:
        p.error(f"--writers must be 'process', 'thread' or both, got {','.join(args.writers)}")
    try:
        import constrained_servo  # noqa: F401
    except ModuleNotFoundError:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    if args.writer_nice is not None:
        import constrained_servo.runtime.live as live_module
        import constrained_servo.runtime.log as log_module
        from constrained_servo.runtime.log_process import RecorderProcess

        log_module.WRITER_NICENESS = live_module.WRITER_NICENESS = args.writer_nice
        RecorderProcess.niceness = args.writer_nice
    if args.compare:
        return compare(args)
    load0 = os.getloadavg()
    columns: list[tuple[str, dict]] = []
    verdicts: list[tuple[str, list[tuple[str, str, bool]]]] = []
    for priority in [None] + ([args.priority] if args.priority else []):
        which = "normal" if priority is None else f"SCHED_FIFO {priority}"
        empty = empty_loop(args.seconds, args.rate, args.spin, priority)
        loop = functools.partial(
            runtime_loop,
            args.seconds,
            args.rate,
            args.camera_rate,
            args.spin,
            args.gain,
            priority,
            args.sim_nice,
            args.render_threads,
        )
        run = loop()
        columns += [(f"empty loop ({which})", empty), (f"runtime ({which})", run)]
        verdicts.append((which, targets(empty, run, args.rate)))
        if args.live and priority is None:
            with_live = loop(live=True)
            columns.append((f"runtime + --live ({which})", with_live))
            extra = with_live["summary"].extra
            print(
                f"live view: {extra['live_sent']} messages sent, {extra['live_dropped']} "
                "frames or cycles dropped",
                file=sys.stderr,
            )
        if args.log and priority is None:
            with_log = loop(log=True)
            columns.append((f"runtime + --log ({which})", with_log))
            extra = with_log["summary"].extra
            print(
                f"log: {extra['log_written']} messages written ({extra['log_mb']:.0f} MB), "
                f"{extra['log_dropped']} frames or cycles dropped, "
                f"close {extra['log_close_s']:.2f} s",
                file=sys.stderr,
            )
    load1 = os.getloadavg()
    print(
        f"**{args.seconds:g} s at {args.rate:g} Hz, runtime on MujocoRealtime, camera "
        f"{args.camera_rate:g} Hz**"
    )
    print()
    print(table(columns, args.rate))
    print()
    print("| target (issue 18) | scheduler | measured | met |\n|---|---|---|---|")
    for which, ts in verdicts:
        for name, value, ok in ts:
            print(f"| {name} | {which} | {value} | {'yes' if ok else 'no'} |")
    print()
    print(
        f"{os.cpu_count()} cores; 1-min load average {load0[0]:.2f} before, {load1[0]:.2f} "
        "after (other users' work included)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
