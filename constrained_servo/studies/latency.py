r"""Study ``latency``: camera rate and latency against convergence, overshoot and stability.

A kinematic arm servoed through a late camera (:mod:`~constrained_servo.studies.delayed_loop`):
frames every :math:`1/f_c` [s], available ``latency`` [s] later, held between frames, with
and without prediction from the commanded motion. Per law (left, stacked stereo,
constrained) over rate and latency: the settling time (3-D error below 2 % of its start
for good), the overshoot along the initial image error and the final 3-D error, at a fixed
gain. Then, per latency, the largest gain that still converges (bisection), beside the
theory line of a delayed integrator :math:`\dot e = -g\, e(t - \tau)`, stable iff
:math:`g \tau < \pi / 2`, with :math:`\tau` = latency + half a camera period (the hold).

Verdict: per latency, the 95 % interval of measured / theory stable gain must lie inside the
band :data:`THEORY_BAND` (a factor 2 either way). A search that ends at its upper bound only
says "at least the cap": an interval that reaches the cap is censored, and gets no verdict
but ``not testable``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..controller.controller import StereoServoController
from ..geometry.stereo import StereoRig
from . import ci_figures
from . import stats as st
from . import verdicts as vd
from .common import robot
from .delayed_loop import delayed_servo
from .framework import OWN, Claim, Context, Option, declare
from .mono_vs_stereo import DEFAULT_GEOMETRY
from .report import Report
from .rigs import generate_rigs

LAWS = ("left", "stereo", "constrained")
RATES = (15.0, 30.0, 60.0, 120.0)
LATENCIES = (0.0, 0.025, 0.05, 0.1)
GAIN_LATENCIES = (0.0, 0.01, 0.025, 0.05, 0.1)
GAIN_RANGE = (2.0, 200.0)
#: Measured / theory stable gain within a factor 2: the delayed-integrator line is a
#: continuous-time model of a sampled loop with a hold and velocity clipping.
THEORY_BAND = vd.Band(0.5, 2.0)


def search_resolution(bisections: int) -> float:
    """Width in log-gain of the bisection's last bracket [-]."""
    return (math.log(GAIN_RANGE[1]) - math.log(GAIN_RANGE[0])) / 2**bisections


def at_cap(gain: float, bisections: int) -> bool:
    """Whether a searched gain is the search's upper bound, within half the search's
    resolution (``exp(log(200))`` is 199.99999999999991, not 200)."""
    if not math.isfinite(gain) or gain <= 0:
        return False
    return bool(math.log(GAIN_RANGE[1]) - math.log(gain) < 0.5 * search_resolution(bisections))


@dataclass(frozen=True)
class LatencyTask:
    """One delayed run (``search`` False) or one stable-gain bisection (True)."""

    position: int
    robot: str
    rig: StereoRig
    law: str
    rate_hz: float
    latency_s: float
    predict: bool
    gain: float
    dt: float
    duration_s: float
    search: bool
    bisections: int
    noise_px: float
    seed: int


class LatencyOutcome(NamedTuple):
    """A run's measures, or a search's largest stable gain."""

    position: int
    law: str
    rate_hz: float
    latency_s: float
    predict: bool
    search: bool
    settling_s: float
    overshoot: float
    final_error_3d_m: float
    stable_gain: float


def _run(task: LatencyTask, gain: float) -> Any:
    setup = robot(task.robot)
    ctrl = StereoServoController(
        setup.model,
        setup.tool_frame,
        task.rig,
        setup.points_tool,
        law=task.law,
        gain=gain,
        dt=task.dt,
        damping=setup.damping,
        q_rest=setup.q_rest,
    )
    return delayed_servo(
        setup,
        ctrl,
        task.rig,
        task.duration_s,
        task.rate_hz,
        task.latency_s,
        task.predict,
        task.noise_px,
        task.seed,
    )


def run_latency(task: LatencyTask) -> LatencyOutcome:
    """One run at the task's gain, or the largest stable gain by bisection in log-gain."""
    if not task.search:
        r = _run(task, task.gain)
        return LatencyOutcome(
            task.position,
            task.law,
            task.rate_hz,
            task.latency_s,
            task.predict,
            False,
            r.settling_time(),
            r.overshoot,
            r.final_error_3d_m,
            math.nan,
        )
    lo, hi = math.log(GAIN_RANGE[0]), math.log(GAIN_RANGE[1])
    if _run(task, math.exp(hi)).stable():
        best = math.exp(hi)
    elif not _run(task, math.exp(lo)).stable():
        best = 0.0
    else:
        for _ in range(task.bisections):
            mid = 0.5 * (lo + hi)
            if _run(task, math.exp(mid)).stable():
                lo = mid
            else:
                hi = mid
        best = math.exp(lo)
    return LatencyOutcome(
        task.position,
        task.law,
        task.rate_hz,
        task.latency_s,
        task.predict,
        True,
        math.nan,
        math.nan,
        math.nan,
        best,
    )


def _grid(ctx: Context) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    if ctx.quick:
        return (30.0, 120.0), (0.0, 0.1), (0.0, 0.1)
    return RATES, LATENCIES, GAIN_LATENCIES


def tasks(ctx: Context) -> list[LatencyTask]:
    """The rate x latency x predict x law grid and the stable-gain searches (stereo law)."""
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed, DEFAULT_GEOMETRY)
    rates, lats, glats = _grid(ctx)
    out = []
    for i, r in enumerate(rigs):
        seed = ctx.seed_of(i)
        for rate in rates:
            for lat in lats:
                for pred in (False, True):
                    for law in LAWS:
                        out.append(
                            LatencyTask(
                                i,
                                ctx.robot,
                                r.rig,
                                law,
                                rate,
                                lat,
                                pred,
                                ctx.gain,
                                ctx.dt,
                                ctx.duration,
                                False,
                                0,
                                ctx.noise,
                                seed,
                            )
                        )
        for lat in glats:
            for pred in (False, True):
                out.append(
                    LatencyTask(
                        i,
                        ctx.robot,
                        r.rig,
                        "stereo",
                        ctx.search_rate,
                        lat,
                        pred,
                        ctx.gain,
                        ctx.dt,
                        ctx.duration,
                        True,
                        ctx.bisections,
                        ctx.noise,
                        seed,
                    )
                )
    return out


def theory_gain(latency_s: float, rate_hz: float) -> float:
    r"""Largest stable gain of a delayed integrator, :math:`\pi / (2 \tau)` with
    :math:`\tau` = latency + half a camera period [1/s]."""
    return math.pi / (2.0 * (latency_s + 0.5 / rate_hz))


def _pick(results: list[LatencyOutcome], **kw: Any) -> list[LatencyOutcome]:
    return sorted(
        (r for r in results if all(getattr(r, k) == v for k, v in kw.items())),
        key=lambda r: r.position,
    )


def summarize(ctx: Context, results: list[LatencyOutcome]) -> dict[str, Any]:
    """Per law, rate, latency and predict: means with intervals; per latency the stable gain."""
    rates, lats, glats = _grid(ctx)
    grid: list[dict[str, Any]] = []
    for law in LAWS:
        for rate in rates:
            for lat in lats:
                for pred in (False, True):
                    g = _pick(
                        results, search=False, law=law, rate_hz=rate, latency_s=lat, predict=pred
                    )
                    seed = ctx.seed + len(grid)
                    cell: dict[str, Any] = {
                        "law": law,
                        "rate_hz": rate,
                        "latency_s": lat,
                        "predict": pred,
                    }
                    settle = np.array([r.settling_s for r in g])
                    cell["converged_fraction"] = float(np.mean(np.isfinite(settle)))
                    st.with_ci(cell, "settling_s", st.mean_ci(settle[np.isfinite(settle)], seed))
                    st.with_ci(cell, "overshoot", st.mean_ci([r.overshoot for r in g], seed + 1))
                    st.with_ci(
                        cell,
                        "final_error_3d_m",
                        st.mean_ci([r.final_error_3d_m for r in g], seed + 2),
                    )
                    grid.append(cell)
    gains: list[dict[str, Any]] = []
    for lat in glats:
        for pred in (False, True):
            g = _pick(results, search=True, latency_s=lat, predict=pred)
            cell = {
                "latency_s": lat,
                "predict": pred,
                "rate_hz": ctx.search_rate,
                "theory_gain": theory_gain(lat, ctx.search_rate),
                "n": len(g),
                "at_search_cap": float(np.mean([at_cap(r.stable_gain, ctx.bisections) for r in g]))
                if g
                else math.nan,
            }
            st.with_ci(
                cell,
                "stable_gain",
                st.mean_ci([r.stable_gain for r in g], ctx.seed + 500 + len(gains)),
            )
            cell["censored"] = bool(
                cell["at_search_cap"] > 0 or at_cap(cell["stable_gain_ci95"][1], ctx.bisections)
            )
            gains.append(cell)
    s = {
        "gain": ctx.gain,
        "dt": ctx.dt,
        "duration_s": ctx.duration,
        "noise_px": ctx.noise,
        "search_rate_hz": ctx.search_rate,
        "gain_range": list(GAIN_RANGE),
        "bisections": ctx.bisections,
        "theory_band": list(THEORY_BAND),
        "grid": grid,
        "stable_gain": gains,
    }
    s["sentences"] = _sentences(s, results, ctx)
    return s


def _sentences(s: dict[str, Any], results: list[LatencyOutcome], ctx: Context) -> dict[str, str]:
    rates, lats, _ = _grid(ctx)
    out = {}
    slow, fast = lats[0], lats[-1]
    rate = rates[-1]
    a = np.array(
        [
            r.overshoot
            for r in _pick(
                results, search=False, law="stereo", rate_hz=rate, latency_s=fast, predict=False
            )
        ]
    )
    b = np.array(
        [
            r.overshoot
            for r in _pick(
                results, search=False, law="stereo", rate_hz=rate, latency_s=slow, predict=False
            )
        ]
    )
    out["overshoot"] = st.compare_sentence(
        f"a {1e3 * fast:g} ms latency",
        f"a {1e3 * slow:g} ms one",
        st.difference_ci(a, b, ctx.seed),
        f"overshoot (stereo law, {rate:g} Hz, no prediction)",
        digits=2,
    ).sentence
    c = np.array(
        [
            r.overshoot
            for r in _pick(
                results, search=False, law="stereo", rate_hz=rate, latency_s=fast, predict=True
            )
        ]
    )
    out["predict"] = st.compare_sentence(
        "the predicted loop",
        "the unpredicted one",
        st.difference_ci(c, a, ctx.seed + 1),
        f"overshoot (stereo, {rate:g} Hz, {1e3 * fast:g} ms)",
        digits=2,
    ).sentence
    # where the theory gain nears the search cap, velocity clipping (joint limits over one
    # period) bounds the loop and the linear theory does not apply
    no_pred = [
        g for g in s["stable_gain"] if not g["predict"] and g["theory_gain"] < GAIN_RANGE[1] / 2
    ]
    ratio = [g["stable_gain"] / g["theory_gain"] for g in no_pred]
    free = [x for g, x in zip(no_pred, ratio) if not g.get("censored")]
    out["theory"] = (
        "Largest stable gain over the theory pi / (2 tau), without prediction (latencies whose "
        "theory gain is below half the search cap): "
        + ", ".join(
            f"{1e3 * g['latency_s']:g} ms: {g['stable_gain']:.3g} / {g['theory_gain']:.3g} "
            f"= {x:.2f}"
            + (
                f" (censored: {g['at_search_cap']:.0%} of the searches "
                "ended at the search cap, so the limit is only known to "
                "be at least that)"
                if g.get("censored")
                else ""
            )
            for g, x in zip(no_pred, ratio)
        )
        + (
            ". Where not censored, the measured limit follows the delayed-integrator line within "
            f"a factor {max(max(free), 1 / min(free)):.2f}."
            if free and all(np.isfinite(free)) and min(free) > 0
            else "."
        )
    )
    stereo_l = np.array(
        [
            r.settling_s
            for r in _pick(
                results, search=False, law="left", rate_hz=rate, latency_s=fast, predict=False
            )
        ]
    )
    stereo_s = np.array(
        [
            r.settling_s
            for r in _pick(
                results, search=False, law="stereo", rate_hz=rate, latency_s=fast, predict=False
            )
        ]
    )
    out["laws"] = st.compare_sentence(
        "the stereo law",
        "the left law",
        st.difference_ci(stereo_s, stereo_l, ctx.seed + 2),
        f"settling time ({rate:g} Hz, {1e3 * fast:g} ms)",
        unit="s",
    ).sentence
    return out


def report(ctx: Context, s: dict[str, Any], results: list[LatencyOutcome], rep: Report) -> None:
    """Tables, the two figures and the sentences."""
    rep.text(
        f"{s['positions']} rig positions; kinematic arm, control period {1e3 * s['dt']:g} ms, "
        f"gain {s['gain']:g} /s, {s['duration_s']:g} s per run, pixel noise {s['noise_px']:g} px. "
        "Means over positions with 95 % bootstrap intervals. Settling: 3-D error below 2 % of "
        "its start for good; overshoot: the largest excursion past the goal along the initial "
        "image error, over its initial size."
    )
    rep.heading("Rate and latency at a fixed gain")
    rows = [
        [
            c["law"],
            c["rate_hz"],
            1e3 * c["latency_s"],
            "yes" if c["predict"] else "no",
            f"{c['settling_s']:.3g} [{c['settling_s_ci95'][0]:.3g}, {c['settling_s_ci95'][1]:.3g}]",
            f"{c['overshoot']:.3g} [{c['overshoot_ci95'][0]:.3g}, {c['overshoot_ci95'][1]:.3g}]",
            f"{1e3 * c['final_error_3d_m']:.3g}",
            c["converged_fraction"],
        ]
        for c in s["grid"]
    ]
    rep.table(
        [
            "law",
            "rate [Hz]",
            "latency [ms]",
            "predict",
            "settling [s]",
            "overshoot [-]",
            "final 3-D error [mm]",
            "settled fraction",
        ],
        rows,
        3,
    )
    rep.text(
        s["sentences"]["overshoot"] + " " + s["sentences"]["predict"] + " " + s["sentences"]["laws"]
    )
    panels: dict[str, dict[str, list[tuple[float, float, float, float]]]] = {}
    for c in s["grid"]:
        if c["law"] != "stereo":
            continue
        key = f"{c['rate_hz']:g} Hz" + (", predict" if c["predict"] else "")
        panels.setdefault("settling time [s]", {}).setdefault(key, []).append(
            (1e3 * c["latency_s"], c["settling_s"], *c["settling_s_ci95"])
        )
        panels.setdefault("overshoot [-]", {}).setdefault(key, []).append(
            (1e3 * c["latency_s"], c["overshoot"], *c["overshoot_ci95"])
        )
    rep.figure(
        ci_figures.curves_with_ci(
            panels,
            {k: "latency [ms]" for k in panels},
            "",
            f"Stereo law at gain {s['gain']:g} /s",
            ncols=2,
        ),
        "latency_settling_overshoot.png",
        "Settling time and overshoot against latency "
        "per camera rate, with and without prediction (stereo law): look at how both grow "
        "with latency and how much prediction takes back",
    )
    rep.heading("Largest stable gain")
    rep.table(
        [
            "latency [ms]",
            "predict",
            "largest stable gain [1/s]",
            "95 % CI",
            "theory pi/(2 tau) [1/s]",
            "at the search cap",
            "censored",
        ],
        [
            [
                1e3 * g["latency_s"],
                "yes" if g["predict"] else "no",
                g["stable_gain"],
                f"[{g['stable_gain_ci95'][0]:.3g}, {g['stable_gain_ci95'][1]:.3g}]",
                g["theory_gain"],
                g["at_search_cap"],
                "yes" if g.get("censored") else "no",
            ]
            for g in s["stable_gain"]
        ],
        3,
    )
    rep.text(
        s["sentences"]["theory"] + f" Searched in {GAIN_RANGE[0]:g}..{GAIN_RANGE[1]:g} /s "
        f"at {s['search_rate_hz']:g} Hz over {s['duration_s']:g} s runs; 'stable' = the "
        "largest image error over the last quarter of the run below 0.9 times that over the "
        "second quarter and below a quarter of the initial one, never above 3 times it."
    )
    series: dict[str, list[tuple[float, float, float, float]]] = {}
    for g in s["stable_gain"]:
        key = "measured, predict" if g["predict"] else "measured"
        series.setdefault(key, []).append(
            (1e3 * g["latency_s"], g["stable_gain"], *g["stable_gain_ci95"])
        )
        if not g["predict"]:
            series.setdefault("theory g tau = pi/2", []).append(
                (1e3 * g["latency_s"], g["theory_gain"], g["theory_gain"], g["theory_gain"])
            )
    rep.figure(
        ci_figures.curves_with_ci(
            {"largest stable gain": series},
            {"largest stable gain": "latency [ms]"},
            "gain [1/s]",
            f"Stereo law, camera at {s['search_rate_hz']:g} Hz",
            logy=True,
        ),
        "latency_stable_gain.png",
        "Largest stable gain against latency, measured (points, 95 % intervals) and the "
        "theory pi / (2 tau) (line): look at whether the points follow the line",
    )


CLAIM = "(not a claim of the paper) the loop is a delayed integrator: g tau < pi/2"


def claims(s: dict[str, Any]) -> list[Claim]:
    """The paper's experiments ran at video rate with latency; it makes no latency claim.
    One row per latency: measured / theory inside :data:`THEORY_BAND`; censored: not
    testable."""
    g = [x for x in s["stable_gain"] if not x["predict"] and x["theory_gain"] < GAIN_RANGE[1] / 2]
    if not g:
        return [
            Claim(
                CLAIM,
                "not testable",
                "no latency with a theory gain well inside the search range",
                0,
                kind=OWN,
                figure="latency_stable_gain.png",
            )
        ]
    band = vd.Band(*s.get("theory_band", THEORY_BAND))
    out = []
    for x in g:
        th = x["theory_gain"]
        iv = st.Interval(x["stable_gain"] / th, *(v / th for v in x["stable_gain_ci95"]))
        name = f"{CLAIM} ({1e3 * x['latency_s']:g} ms latency)"
        n = x.get("n")
        if x.get("censored"):
            reach = (
                " and the interval reaches it"
                if at_cap(x["stable_gain_ci95"][1], int(s.get("bisections", 30)))
                else ""
            )
            out.append(
                Claim(
                    name,
                    vd.NOT_TESTABLE,
                    f"measured / theory {iv.text(3)}, but censored: "
                    f"{x['at_search_cap']:.0%} of the searches ended at the cap "
                    f"{GAIN_RANGE[1]:g} /s (theory {th:.3g} /s){reach}, so the mean "
                    "stable gain is only bounded below",
                    n,
                    kind=OWN,
                    figure="latency_stable_gain.png",
                )
            )
            continue
        r = vd.value_verdict(iv, 1.0, band, n=n, reference="the theory's")
        out.append(
            Claim.ruled(
                name,
                r,
                f"theory pi / (2 tau) = {th:.3g} /s, measured / theory",
                kind=OWN,
                figure="latency_stable_gain.png",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    g = s["stable_gain"]
    return "; ".join(
        f"{1e3 * x['latency_s']:g} ms{' +pred' if x['predict'] else ''}: gmax "
        f"{x['stable_gain']:.3g} (theory {x['theory_gain']:.3g})"
        for x in g
        if not x["predict"] or x["latency_s"] == g[-1]["latency_s"]
    )


STUDY = declare(
    __name__,
    name="latency",
    title="Camera rate and latency: convergence, overshoot and the largest stable gain",
    positions=6,
    quick_positions=2,
    options=(
        Option(
            "--gain", float, 6.0, "task gain at the rate x latency grid [1/s]", low=1e-3, high=1e3
        ),
        Option("--dt", float, 0.005, "control period [s]", low=1e-4, high=0.1),
        Option(
            "--duration", float, 2.0, "simulated time per run [s]", low=0.05, high=60.0, quick=1.0
        ),
        Option("--noise", float, 0.0, "pixel noise of each frame [px]", low=0.0, high=20.0),
        Option(
            "--search-rate",
            float,
            60.0,
            "camera rate of the stable-gain search [Hz]",
            low=1.0,
            high=1000.0,
        ),
        Option(
            "--bisections",
            int,
            7,
            "bisection steps of the stable-gain search",
            low=1,
            high=30,
            quick=3,
        ),
    ),
    trial=run_latency,
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
