"""Benchmark of ``constrained-servo replay``: seconds per minute of log (not a test).

Run: ``python studies/bench_replay.py [--seconds 60] [--repeats 3] [--log BAG]``.

Without ``--log`` it first records a bag of ``--seconds`` with ``serve --world
mujoco-realtime --log`` (Panda, the defaults: 250 Hz control, two 30 Hz 640x480 cameras).
Then it times ``python -m constrained_servo.cli replay BAG`` in a process of its own
``--repeats`` times (wall clock and CPU of the child, as a user runs it: start-up and the
plot included) and reports the median, scaled to one minute of log (issue 27's target:
<= 30 s per minute). Once more in this process it splits the time into reading the bag
(:func:`~constrained_servo.runtime.log.read_log`), the replay itself (tracker and
controller, :func:`~constrained_servo.runtime.log.replay`) and the plot. Prints one
Markdown table and the load average before and after (numbers from a shared machine are
upper bounds of what the code costs).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "constrained_servo.cli", *args]


def record(bag: Path, seconds: float) -> None:
    """A ``serve --world mujoco-realtime`` run of ``seconds`` logged to ``bag``."""
    subprocess.run(
        _cli("serve", "--world", "mujoco-realtime", "--seconds", f"{seconds:g}", "--log", str(bag)),
        check=True,
        stdout=subprocess.DEVNULL,
    )


def time_cli(bag: Path, plot: Path) -> tuple[float, float]:
    """(wall [s], CPU user + system [s]) of one ``replay`` in a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    out = subprocess.run(
        _cli("replay", str(bag), "--plot", str(plot)),
        check=True,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if "| commands identical | yes |" not in out.stdout:
        raise SystemExit(f"replay of {bag} did not reproduce the commands:\n{out.stdout}")
    plot.unlink(missing_ok=True)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def split(bag: Path, plot: Path) -> dict[str, float]:
    """Seconds spent reading, replaying and plotting, in this process."""
    from constrained_servo.runtime.log import plot_replay, read_log, replay

    t0 = time.perf_counter()
    run = read_log(bag)
    t1 = time.perf_counter()
    result = replay(run)
    t2 = time.perf_counter()
    plot_replay(result, plot)
    t3 = time.perf_counter()
    plot.unlink(missing_ok=True)
    return {
        "read": t1 - t0,
        "replay": t2 - t1,
        "plot": t3 - t2,
        "cycles": float(len(run.now)),
        "pairs": float(len(run.frames)),
        "log_s": float(run.now[-1] - run.now[0]) if len(run.now) else 0.0,
    }


def _median(xs: list[float]) -> float:
    s = sorted(xs)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=60.0, help="length of the recorded run [s]")
    p.add_argument("--repeats", type=int, default=3, help="timed replays (the median is kept)")
    p.add_argument("--log", type=Path, default=None, help="replay this bag instead of recording")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    try:
        import constrained_servo  # noqa: F401
    except ModuleNotFoundError:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        bag = args.log
        if bag is None:
            bag = Path(tmp) / "run"
            record(bag, args.seconds)
        size_mb = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
        plot = Path(tmp) / "replay.png"
        load0 = os.getloadavg()
        timed = [time_cli(bag, plot) for _ in range(args.repeats)]
        parts = split(bag, plot)
        load1 = os.getloadavg()
    walls = [w for w, _ in timed]
    cpus = [c for _, c in timed]
    minutes = parts["log_s"] / 60.0
    wall = _median(walls)
    per_min = wall / minutes if minutes > 0 else float("nan")
    print(
        f"**replay of a {parts['log_s']:.1f} s log ({int(parts['cycles'])} cycles, "
        f"{int(parts['pairs'])} stereo pairs, {size_mb:.0f} MB)**"
    )
    print()
    print("| replay | value |\n|---|---|")
    print(
        f"| `replay` wall clock, {args.repeats} runs [s] | "
        + ", ".join(f"{w:.1f}" for w in walls)
        + " |"
    )
    print(f"| median wall clock [s] | {wall:.1f} |")
    print(f"| median CPU (user + system) [s] | {_median(cpus):.1f} |")
    print(f"| **per minute of log [s]** | **{per_min:.1f}** |")
    print(
        f"| in-process: read / replay / plot [s] | {parts['read']:.1f} / "
        f"{parts['replay']:.1f} / {parts['plot']:.1f} |"
    )
    print(f"| target <= 30 s per minute | {'met' if per_min <= 30.0 else 'not met'} |")
    print()
    print(
        f"{os.cpu_count()} cores; 1-min load average {load0[0]:.2f} before, {load1[0]:.2f} "
        "after (other users' work included)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
