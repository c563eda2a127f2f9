"""Soak test: many randomised closed-loop episodes with injected faults, through the public API.

Each episode draws (from its own seed) a robot (Panda or UR5), 3-12 control points on the
tool, a start and a goal inside the limits, a gain, a period, a law (closed form, or the QP
with an installed backend, strict or weighted posture) and a fault injected mid-run: none,
an absurd feature (1e50 px), one outlier cycle of 50 or 500 px, an epipolar outlier, a lost
point (NaN) for ten cycles, a point far outside its image. Half of the episodes run with the
measurement gate on.

Every cycle is checked: no NaN, |qdot| <= the velocity limit and q + qdot dt inside the
position limits after ``pin.integrate`` (strict comparisons), cycle wall time, no exception
from outside the project's tree. The report is a Markdown table per law x fault, the
acceptance figures of issue 8, and one reproducer line per misbehaving episode:
``python studies/soak.py --replay SEED:INDEX``.
"""

from __future__ import annotations

import argparse
import time
import traceback
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .._text import PlainRawDescriptionHelpFormatter
from ..laws.output import ControlStatus, CycleInfo
from ..laws.registry import camera_of

NAME = "soak"
FAULTS: tuple[str, ...] = (
    "none",
    "absurd",
    "outlier-500",
    "outlier-50",
    "epipolar",
    "lost",
    "off-image",
)
CLOSED_FORM: tuple[str, ...] = ("left", "right", "stereo", "constrained")
QP_SPECS: tuple[str, ...] = (
    "daqp",
    "osqp",
    "proxsuite",
    "qpsolvers:proxqp",
    "qpsolvers:osqp",
    "casadi:osqp",
)
#: The hard bound of one cycle [s].
HARD_CYCLE_S = 1.0
#: A converged episode ends with an RMS image error below this [px].
CONVERGED_PX = 1.0


class Episode(NamedTuple):
    """Where an episode comes from: the run's seed and its number (everything else is drawn)."""

    seed: int
    number: int
    """The episode's index in the run (``index`` would shadow ``tuple.index``)."""
    steps: int


def _laws() -> list[str]:
    from ..qp import available_backends

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        have = set(available_backends())
    return [*CLOSED_FORM, *(f"qp:{b}" for b in QP_SPECS if b in have)]


def draw(ep: Episode) -> dict[str, Any]:
    """The episode's parameters, a pure function of (seed, index)."""
    rng = np.random.default_rng([ep.seed, ep.number])
    laws = _laws()
    spec = {
        "robot": ("panda", "ur5")[int(rng.integers(2))],
        "m": int(rng.integers(3, 13)),
        "law": laws[int(rng.integers(len(laws)))],
        "fault": FAULTS[int(rng.integers(len(FAULTS)))],
        "gated": bool(rng.integers(2)),
        "gain": float(np.exp(rng.uniform(np.log(0.5), np.log(60.0)))),
        "dt": float(rng.choice([0.005, 0.01, 0.02, 0.05])),
        "priority": ("strict", "weighted")[int(rng.integers(2))],
        "posture": bool(rng.integers(2)),
        "fault_cycle": int(rng.integers(5, max(6, ep.steps // 2))),
        "rng": rng,
    }
    return spec


def _points(rng: np.random.Generator, m: int, setup: Any) -> np.ndarray:
    centre = np.asarray(setup.points_tool, float).mean(axis=0)
    pts = centre + rng.uniform(-0.05, 0.05, size=(m, 3))
    pts[:, 2] = centre[2] + rng.uniform(-0.01, 0.03, m)
    return pts


def run_episode(ep: Episode) -> dict[str, Any]:
    """One episode; returns its counters (never raises)."""
    import pinocchio as pin

    from .. import ConstrainedServoError, KinematicState, StereoServoController, load_robot
    from ..qp import QPOptions

    sp = draw(ep)
    rng = sp.pop("rng")
    res: dict[str, Any] = {
        **sp,
        "seed": ep.seed,
        "index": ep.number,
        "nan": 0,
        "vel_cross": 0,
        "pos_cross": 0,
        "foreign": "",
        "project_error": "",
        "cycles": 0,
        "over_hard": 0,
        "over_budget": 0,
        "times": [],
        "cpu": [],
        "fallback_cycles": 0,
        "zero_fallback_cycles": 0,
        "gate_fired": False,
        "growth": None,
        "converged": False,
        "feasible": False,
        "cause": "",
        "statuses": {},
    }
    try:
        setup = load_robot(sp["robot"])
        kin = KinematicState(setup.model, setup.tool_frame)
        pts = _points(rng, sp["m"], setup)
        lo, hi = kin.lower, kin.upper
        span = hi - lo
        q0 = np.clip(
            setup.q_start + rng.normal(0, 0.15, kin.nq), lo + 0.02 * span, hi - 0.02 * span
        )
        qg = np.clip(setup.q_goal + rng.normal(0, 0.15, kin.nq), lo + 0.02 * span, hi - 0.02 * span)
        rig = setup.rig
        kin.update(qg)
        s_goal = rig.features(kin.points_world(pts), check=False)
        kin.update(q0)
        s0 = rig.features(kin.points_world(pts), check=False)
        res["feasible"] = bool(rig.in_images(s_goal, 0.0).all() and rig.in_images(s0, 0.0).all())
        law = sp["law"]
        kw: dict[str, Any] = {}
        if law.startswith("qp:"):
            sec = ("posture",) if sp["posture"] else ()
            kw["qp"] = QPOptions(backend=law[3:], secondary=sec, priority=sp["priority"])
            kw["posture_gain"] = 0.5 if sp["posture"] else 0.0
        else:
            kw["posture_gain"] = 0.5 if sp["posture"] and kin.nv > 6 else 0.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ctrl = StereoServoController(
                setup.model,
                setup.tool_frame,
                rig,
                pts,
                law=law.split(":")[0],
                gain=sp["gain"],
                dt=sp["dt"],
                damping=setup.damping,
                q_rest=setup.q_rest,
                gate=sp["gated"],
                **kw,
            )
        budget = getattr(getattr(ctrl.law_step, "qp", None), "time_budget", sp["dt"])
        q = q0.copy()
        prev_norm = None
        at_limit_tail = 0
        stopped = 0
        for k in range(ep.steps):
            kin.update(q)
            s = rig.features(kin.points_world(pts), check=False)
            fault, fc = sp["fault"], sp["fault_cycle"]
            if fault == "lost" and fc <= k < fc + 10:
                s[4:8] = np.nan
            elif k == fc:
                if fault == "absurd":
                    s[0] = 1e50
                elif fault == "outlier-500":
                    s[0] += 500.0
                elif fault == "outlier-50":
                    s[1] += 50.0
                elif fault == "epipolar":
                    s[3] += 12.0
                elif fault == "off-image":
                    s[0] = -300.0
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    out = ctrl.compute(q, s, s_goal)
            except ConstrainedServoError as e:
                res["project_error"] = f"{type(e).__name__}: {e}"[:200]
                break
            dt_c, cpu = time.perf_counter() - t0, time.thread_time() - c0
            res["times"].append(dt_c)
            res["cpu"].append(cpu)
            res["cycles"] += 1
            res["over_hard"] += dt_c > HARD_CYCLE_S
            res["over_budget"] += cpu > budget
            st = str(out.status)
            res["statuses"][st] = res["statuses"].get(st, 0) + 1
            info = out.info if out.info is not None else CycleInfo()
            if info.get("qp_fallback"):
                res["fallback_cycles"] += 1
                res["zero_fallback_cycles"] += info.get("status") == ControlStatus.ZERO_FALLBACK
            if "gate" in info:
                res["gate_fired"] = True
            if out.status.is_stop:
                stopped += 1
            qd = out.qdot
            if not np.all(np.isfinite(qd)):
                res["nan"] += 1
                break
            res["vel_cross"] += int(np.any(np.abs(qd) > kin.velocity_limit))
            q_next = pin.integrate(setup.model, q, qd * sp["dt"])
            inside = np.all(q >= lo) and np.all(q <= hi)
            res["pos_cross"] += int(inside and (np.any(q_next < lo) or np.any(q_next > hi)))
            norm = float(np.linalg.norm(qd))
            if k == sp["fault_cycle"] and fault == "outlier-500" and prev_norm:
                res["growth"] = norm / prev_norm - 1.0
            prev_norm = norm
            if k >= ep.steps * 0.9 and out.at_limit.size:
                at_limit_tail += 1
            q = q_next
        kin.update(q)
        s_end = rig.features(kin.points_world(pts), check=False)
        rms = float(np.sqrt(np.mean((s_end - s_goal) ** 2)))
        res["final_px"] = rms
        res["converged"] = bool(rms < CONVERGED_PX)
        if not res["converged"]:
            res["cause"] = _cause(res, sp, at_limit_tail, stopped)
    except ConstrainedServoError as e:
        res["project_error"] = f"{type(e).__name__}: {e}"[:200]
    except Exception as e:  # the point of the soak: anything from outside the tree is a finding
        res["foreign"] = f"{type(e).__name__}: {e} @ {traceback.format_exc(limit=-1).strip()[:200]}"
    times = np.asarray(res.pop("times"), float)
    res["t_max"] = float(times.max()) if times.size else 0.0
    res["t_samples"] = np.sort(times)[-20:].tolist() if times.size else []
    res["t_all"] = times.astype(np.float32)
    res["c_all"] = np.asarray(res.pop("cpu"), np.float32)
    return res


def _cause(res: dict[str, Any], sp: dict[str, Any], at_limit_tail: int, stopped: int) -> str:
    if res["project_error"]:
        return "raised: " + res["project_error"].split(":")[0]
    if sp["gain"] * sp["dt"] > 1.0:
        return "g*dt > 1"
    if res["fallback_cycles"]:
        return "QP fallbacks"
    if stopped:
        return "stopped"
    if at_limit_tail:
        return "joint limit"
    if sp["law"].startswith("qp:") and sp["posture"] and sp["priority"] == "weighted":
        return "weighted task"
    if camera_of(sp["law"]) is not None:  # a law reading one camera alone
        return "monocular (other image not a task)"
    if not res["feasible"]:
        return "infeasible start/goal"
    return "slow (not settled in time)"


def misbehaved(r: dict[str, Any]) -> list[str]:
    """The acceptance violations of one episode."""
    bad = []
    if r["nan"]:
        bad.append("NaN")
    if r["vel_cross"] or r["pos_cross"]:
        bad.append("limit crossed")
    if r["foreign"]:
        bad.append("foreign exception " + r["foreign"][:80])
    if r["over_hard"]:
        bad.append(f"cycle over {HARD_CYCLE_S:g} s")
    if (
        r["fault"] == "none"
        and r["law"].startswith("qp:")
        and r["zero_fallback_cycles"] > 0.5 * max(r["cycles"], 1)
    ):
        bad.append("fault-free QP locked at zero")
    if (
        r["fault"] == "outlier-500"
        and r["gated"]
        and r["growth"] is not None
        and r["growth"] > 0.10
    ):
        bad.append(f"|qdot| grew {100 * r['growth']:.0f} % after the outlier")
    return bad


def report(results: list[dict[str, Any]], where: str, seconds: float, steps: int) -> str:
    """The Markdown report."""
    laws = sorted({r["law"] for r in results}, key=lambda x: (x.startswith("qp"), x))
    cells: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        cells[(r["law"], r["fault"])].append(r)
    times = np.concatenate([r["t_all"] for r in results if len(r["t_all"])]).astype(float)
    cpu = np.concatenate([r["c_all"] for r in results if len(r["c_all"])]).astype(float)
    lines = [
        f"# Soak: {len(results)} episodes x up to {steps} cycles",
        "",
        f"{where}; {seconds:.0f} s wall clock; {times.size} cycles.",
        "",
    ]
    bad = [(r, misbehaved(r)) for r in results]
    bad = [(r, b) for r, b in bad if b]
    nan = sum(r["nan"] for r in results)
    cross = sum(r["vel_cross"] + r["pos_cross"] for r in results)
    foreign = sum(bool(r["foreign"]) for r in results)
    over = sum(r["over_hard"] for r in results)
    over_b = sum(r["over_budget"] for r in results)
    ff_qp = [r for r in results if r["fault"] == "none" and r["law"].startswith("qp:")]
    locked = sum(r["zero_fallback_cycles"] > 0.5 * max(r["cycles"], 1) for r in ff_qp)
    growth = [
        r["growth"]
        for r in results
        if r["fault"] == "outlier-500" and r["gated"] and r["growth"] is not None
    ]
    lines += [
        "## Acceptance",
        "",
        "| figure | value |",
        "|---|---|",
        f"| NaN commands | {nan} |",
        f"| position or velocity limit crossings (strict) | {cross} |",
        f"| exceptions from outside the project's tree | {foreign} |",
        f"| cycles over {HARD_CYCLE_S:g} s | {over} |",
        f"| cycles whose CPU time exceeds the QP time budget (0.8 dt) or dt | {over_b} |",
        f"| wall cycle time median / p99 / p99.9 / max [ms] | {1e3 * np.median(times):.3g} / "
        f"{1e3 * np.quantile(times, 0.99):.3g} / {1e3 * np.quantile(times, 0.999):.3g} / "
        f"{1e3 * times.max():.3g} |",
        f"| CPU cycle time median / p99 / p99.9 / max [ms] | {1e3 * np.median(cpu):.3g} / "
        f"{1e3 * np.quantile(cpu, 0.99):.3g} / {1e3 * np.quantile(cpu, 0.999):.3g} / "
        f"{1e3 * cpu.max():.3g} |",
        f"| fault-free QP episodes locked at zero by fallbacks | {locked} of {len(ff_qp)} |",
        f"| fault-free QP episodes with any fallback cycle | "
        f"{sum(r['fallback_cycles'] > 0 for r in ff_qp)} of {len(ff_qp)} |",
        f"| largest |qdot| growth after a 500 px outlier, gated [%] | "
        f"{100 * max(growth):.2g} (over {len(growth)} episodes) |"
        if growth
        else "| largest |qdot| growth after a 500 px outlier, gated | no such episode |",
        f"| episodes raising from the tree (e.g. a pose not estimable) | "
        f"{sum(bool(r['project_error']) for r in results)} |",
        "",
    ]
    lines += [
        "## Convergence of fault-free feasible episodes per law",
        "",
        "| law | episodes | converged | rate | causes of the others |",
        "|---|---|---|---|---|",
    ]
    for law in laws:
        ff = [r for r in results if r["law"] == law and r["fault"] == "none" and r["feasible"]]
        if not ff:
            continue
        conv = sum(r["converged"] for r in ff)
        causes: dict[str, int] = defaultdict(int)
        for r in ff:
            if not r["converged"]:
                causes[r["cause"]] += 1
        text = ", ".join(f"{c}: {n}" for c, n in sorted(causes.items(), key=lambda x: -x[1])) or "-"
        lines.append(f"| {law} | {len(ff)} | {conv} | {100 * conv / len(ff):.0f} % | {text} |")
    lines += [
        "",
        "## Cycle time per law",
        "",
        "Wall clock (includes the OS descheduling a worker on a shared machine), then the "
        "thread's CPU time (what the controller itself spent). Over budget: CPU time.",
        "",
        "| law | cycles | wall median / p99 / p99.9 / max [ms] | CPU median / p99 / p99.9 / max "
        "[ms] "
        "| over budget | over 1 s |",
        "|---|---|---|---|---|---|",
    ]
    for law in laws:
        rs = [r for r in results if r["law"] == law and len(r["t_all"])]
        if not rs:
            continue
        t = np.concatenate([r["t_all"] for r in rs]).astype(float) * 1e3
        c = np.concatenate([r["c_all"] for r in rs]).astype(float) * 1e3
        lines.append(
            f"| {law} | {t.size} | {_q(t)} | {_q(c)} | "
            f"{sum(r['over_budget'] for r in rs)} | {sum(r['over_hard'] for r in rs)} |"
        )
    lines += [
        "",
        "## Per law x fault",
        "",
        "Cells: episodes / misbehaving / gate fired (gated episodes) / converged.",
        "",
        "| law | " + " | ".join(FAULTS) + " |",
        "|---|" + "---|" * len(FAULTS),
    ]
    for law in laws:
        row = [law]
        for f in FAULTS:
            rs = cells.get((law, f), [])
            if not rs:
                row.append("-")
                continue
            nb = sum(bool(misbehaved(r)) for r in rs)
            gated = [r for r in rs if r["gated"]]
            fired = sum(r["gate_fired"] for r in gated)
            conv = sum(r["converged"] for r in rs)
            row.append(f"{len(rs)} / {nb} / {fired} of {len(gated)} / {conv}")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", f"## Misbehaving episodes ({len(bad)})", ""]
    for r, b in bad[:200]:
        lines.append(
            f"- `python studies/soak.py --replay {r['seed']}:{r['index']} --steps {steps}` "
            f"({r['law']}, {r['fault']}, {r['robot']}): {'; '.join(b)}"
        )
    if not bad:
        lines.append("None.")
    return "\n".join(lines) + "\n"


def _q(t: np.ndarray) -> str:
    return " / ".join(
        f"{v:.3g}" for v in (np.median(t), np.quantile(t, 0.99), np.quantile(t, 0.999), t.max())
    )


def build_parser() -> argparse.ArgumentParser:
    """The command line of the study."""
    p = argparse.ArgumentParser(
        prog="studies/soak.py",
        description=__doc__,
        formatter_class=PlainRawDescriptionHelpFormatter,
    )
    p.add_argument("--episodes", type=int, default=10_000, help="number of episodes (default 10^4)")
    p.add_argument("--steps", type=int, default=150, help="cycles per episode (default 150)")
    p.add_argument("--seed", type=int, default=0, help="seed of the run (default 0)")
    p.add_argument(
        "--out", type=Path, default=Path("soak.md"), help="Markdown report (default soak.md)"
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="Dask scheduler address, or 'local' for a loopback LocalCluster "
        "(default: the local process pool)",
    )
    p.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: cores)"
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--replay",
        default=None,
        metavar="SEED:INDEX",
        help="run one episode in this process and print what it did",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the soak and write the report; 1 if an episode misbehaved."""
    from .parallel import TrialRunner

    args = build_parser().parse_args(argv)
    if args.replay:
        seed, _, index = args.replay.partition(":")
        r = run_episode(Episode(int(seed), int(index), args.steps))
        r.pop("t_all")
        r.pop("c_all")
        for k, v in r.items():
            print(f"{k}: {v}")
        print("misbehaved:", misbehaved(r) or "no")
        return 1 if misbehaved(r) else 0
    tasks = [Episode(args.seed, i, args.steps) for i in range(args.episodes)]
    t0 = time.perf_counter()
    with TrialRunner(args.scheduler, args.workers, progress=not args.no_progress) as runner:
        results = runner.map(run_episode, tasks, desc="episodes")
        where = runner.description
    text = report(results, where, time.perf_counter() - t0, args.steps)
    args.out.write_text(text)
    print(text)
    return 1 if any(misbehaved(r) for r in results) else 0
