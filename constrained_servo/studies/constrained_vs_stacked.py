"""Study ``constrained-vs-stacked`` (paper, section 5.3): when do the two stereo laws differ?

Over the mono-vs-stereo rig positions, with precise detection (measurement noise
``--noise``, default 0.05 px), the stacked law (eq. 4) and the constrained law (eq. 9)
are run from the same start to the same noisy goal with the same noise draws: the
per-position 3-D errors and their difference (Figure 9) and the screws of one run
(Figure 10). Then the cases where they really differ (conventions note: they are
identical when G J = 0): no noise (control), the desired Jacobian, a miscalibrated rig
(the controller's right-camera extrinsics off), larger noise, and the goal corrected
onto the epipolar manifold beforehand (Sampson step, ``correct_goal``).

Verdicts: "constrained = stacked" is an equivalence, two one-sided tests of the mean paired
difference against ``--margin`` (0.1 mm: "well under a millimetre"); the noiseless control
is a check (G J = 0 by construction); the goal correction's claimed benefit must exceed the
same margin (:func:`~constrained_servo.studies.verdicts.effect_verdict`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from .._types import FloatArray
from ..geometry.epipolar import epipolar_gradient_rows, epipolar_residual
from ..loops.simulation import REACHED_3D_M, REACHED_PX, Trace
from . import figures, stats
from . import verdicts as vd
from .common import robot
from .framework import (
    CHECK_KIND,
    Claim,
    Context,
    Option,
    declare,
    goal_noise_option,
    noise_option,
    steps_option,
)
from .mono_vs_stereo import DEFAULT_GEOMETRY, DEFAULT_GOAL_NOISE
from .outcomes import Outcome
from .report import Report
from .rigs import generate_rigs, perturb_rig
from .trials import (
    LawRun,
    TrialTask,
    build_controller,
    outcome_cell,
    outcome_fractions,
    outcome_of_run,
    run_trial,
)

NAME = "constrained-vs-stacked"
PAIR = ("stereo", "constrained")
#: Default equivalence margin of "constrained = stacked" [m]: "well under a millimetre" read
#: as an order of magnitude below it.
MARGIN_M = 1e-4


@dataclasses.dataclass(frozen=True)
class Variant:
    """One condition under which both laws run.

    Attributes:
        name: Label.
        noise_px: Measurement noise [px] (None: the study's ``--noise``).
        jacobian: 'current', 'desired' or 'estimated'.
        miscalibrated: Give the controller a perturbed rig.
        correct_goal: Correct s* onto the controller rig's epipolar manifold first.
        why: What makes G J non-zero here (for the report).
    """

    name: str
    noise_px: float | None = None
    jacobian: str = "current"
    miscalibrated: bool = False
    correct_goal: bool = False
    why: str = ""

    @property
    def miscalibration_scale(self) -> float:
        """Factor on the study's miscalibration (1 unless the name says 'xN')."""
        tail = self.name.rsplit(" x", 1)
        return float(tail[1]) if self.miscalibrated and len(tail) == 2 else 1.0


def variants(noise: float, large: Sequence[float], gross: float = 4.0) -> list[Variant]:
    """The conditions of the study, the paper's first; ``gross`` scales the miscalibration
    of the second miscalibrated variant."""
    out = [
        Variant("paper (noise)", why="G taken at noisy s: G J = O(noise)"),
        Variant("noiseless", noise_px=0.0, why="G J = 0 exactly: identical laws (control)"),
        Variant(
            "desired J",
            jacobian="desired",
            why="J evaluated at the (noisy, inconsistent) goal, G at the current s",
        ),
        Variant(
            "miscalibrated rig",
            miscalibrated=True,
            why="F and J of the wrong rig: true features violate the assumed constraint",
        ),
        Variant(
            f"miscalibrated x{gross:g}",
            miscalibrated=True,
            why=f"the same, with a {gross:g} times larger extrinsics error",
        ),
    ]
    out += [Variant(f"noise {v:g} px", noise_px=v, why="G J grows with the noise") for v in large]
    # the paper's Figures 9-10 condition: J re-estimated every cycle from the measured images
    out += [
        Variant(
            f"estimated J, {v:g} px",
            noise_px=v,
            jacobian="estimated",
            why="depths triangulated from the noisy images every cycle",
        )
        for v in dict.fromkeys((noise, 0.05, 0.5))
    ]
    out += [
        Variant(
            "goal corrected", correct_goal=True, why="s* moved onto h = 0 first; G J still O(noise)"
        ),
        Variant(
            "miscalibrated, goal corrected",
            miscalibrated=True,
            correct_goal=True,
            why="goal consistent with the wrong F; features are not",
        ),
    ]
    return out


class PairOutcome(NamedTuple):
    """Both laws under one variant at one position."""

    position: int
    variant: str
    error_3d_m: dict[str, float]
    screw_rel_diff: float
    """Mean over cycles of |T_c - T_s| / |T_s| [-]."""
    gj_ratio: float
    """|G_n J|_F / |J|_F at the start (G at the measured s, unit rows; 0: identical laws) [-]."""
    goal_sampson_px: float
    """RMS Sampson distance of s* to the controller's epipolar manifold [px]."""
    failures: dict[str, str]
    traces: dict[str, Trace] | None
    outcome: dict[str, Outcome] | None = None
    """How each law's run ended (:data:`~constrained_servo.studies.trials.OUTCOMES`)."""


@dataclasses.dataclass(frozen=True)
class PairTask:
    """A trial of both laws plus its variant."""

    trial: TrialTask
    variant: str
    jacobian: str


def run_pair(task: PairTask) -> PairOutcome:
    """Run both laws; measure their difference and how far G J is from zero."""
    res = run_trial(dataclasses.replace(task.trial, keep_traces=True, record_measured=True))
    traces = res.traces or {}
    err = {k: o.error_3d_m for k, o in res.outcomes.items()}
    rel, gj, samp = float("nan"), float("nan"), float("nan")
    if all(k in traces for k in PAIR):
        a, b = traces["stereo"].screw, traces["constrained"].screw
        n = min(len(a), len(b))
        rel = float(
            np.mean(
                np.linalg.norm(a[:n] - b[:n], axis=1)
                / np.maximum(np.linalg.norm(a[:n], axis=1), 1e-12)
            )
        )
        ctrl = build_controller(task.trial, task.trial.runs[0])
        tr = traces["stereo"]
        ctrl.kin.update(tr.q[0])
        s0 = tr.extra["measured"][0] if "measured" in tr.extra else tr.features[0]
        J = ctrl.image_jacobian(s0, tr.goal_features)
        g = epipolar_gradient_rows(ctrl.F, s0)
        gn = g / np.linalg.norm(g, axis=1, keepdims=True)
        m = g.shape[0]
        GJ = np.einsum("mi,mij->mj", gn, J.reshape(m, 4, 6))
        gj = float(np.linalg.norm(GJ) / np.linalg.norm(J))
        gs = epipolar_gradient_rows(ctrl.F, tr.goal_features)
        h = epipolar_residual(ctrl.F, tr.goal_features)
        samp = float(np.sqrt(np.mean(h**2 / np.sum(gs**2, axis=1))))
    keep = traces if task.trial.keep_traces else None
    for tr in traces.values():
        tr.extra.pop("measured", None)
    ends = {k: outcome_of_run(o) for k, o in res.outcomes.items()}
    return PairOutcome(res.position, task.variant, err, rel, gj, samp, res.failures, keep, ends)


def tasks(ctx: Context) -> list[PairTask]:
    """Every variant at every position (the first variant's position 0 keeps its traces)."""
    vd.check_band(ctx.margin, f"{NAME}: --margin (equivalence margin)")
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed, DEFAULT_GEOMETRY)
    out: list[PairTask] = []
    for vi, v in enumerate(variants(ctx.noise, ctx.large_noise)):
        for i, r in enumerate(rigs):
            wrong = None
            if v.miscalibrated:
                rng = np.random.default_rng(ctx.seed_of(i, 777))
                k = v.miscalibration_scale
                wrong = perturb_rig(
                    r.rig, k * ctx.miscalibration[0], k * ctx.miscalibration[1], rng
                )
            runs = tuple(
                LawRun(
                    law, law, jacobian=v.jacobian, controller_rig=wrong, correct_goal=v.correct_goal
                )
                for law in PAIR
            )
            noise = ctx.noise if v.noise_px is None else v.noise_px
            trial = TrialTask(
                i,
                ctx.robot,
                r.rig,
                ctx.seed_of(i),
                runs,
                goal_noise_px=ctx.goal_noise,
                noise_px=noise,
                steps=ctx.steps,
                keep_traces=(vi == 0 and i == 0),
            )
            out.append(PairTask(trial, v.name, v.jacobian))
    return out


def summarize(ctx: Context, results: list[PairOutcome]) -> dict[str, Any]:
    """Per variant: both laws' errors, their difference, |G J|/|J|, means with intervals."""
    vs = variants(ctx.noise, ctx.large_noise)
    table: dict[str, Any] = {}
    for k, v in enumerate(vs):
        rs = [r for r in results if r.variant == v.name and all(x in r.error_3d_m for x in PAIR)]
        es = np.array([r.error_3d_m["stereo"] for r in rs])
        ec = np.array([r.error_3d_m["constrained"] for r in rs])
        d = ec - es
        row: dict[str, Any] = {
            "noise_px": ctx.noise if v.noise_px is None else v.noise_px,
            "jacobian": v.jacobian,
            "miscalibrated": v.miscalibrated,
            "goal_corrected": v.correct_goal,
            "why": v.why,
        }
        stats.put_means(
            row,
            ctx.seed + 10 * k,
            mean_3d_error_stacked_m=es,
            mean_3d_error_constrained_m=ec,
            mean_abs_difference_m=np.abs(d),
            mean_difference_m=d,
            mean_screw_rel_difference=[r.screw_rel_diff for r in rs],
            mean_gj_ratio=[r.gj_ratio for r in rs],
            goal_sampson_rms_px=[r.goal_sampson_px for r in rs],
        )
        row["outcomes"] = {
            law: outcome_fractions(
                [(r.outcome or {}).get(law, Outcome.UNSETTLED) for r in rs],
                es if law == "stereo" else ec,
                ctx.seed + 10 * k + 7,
            )
            for law in PAIR
        }
        row.update(
            {
                "max_abs_difference_m": float(np.abs(d).max(initial=0.0)),
                "errors_3d_stacked_m": es.tolist(),
                "errors_3d_constrained_m": ec.tolist(),
                "position_ids": [r.position for r in rs],
                "positions_ok": len(rs),
            }
        )
        table[v.name] = row
    base = table[vs[0].name]
    s: dict[str, Any] = {
        "noise_px": ctx.noise,
        "goal_noise_px": ctx.goal_noise,
        "steps": ctx.steps,
        "equivalence_margin_m": ctx.margin,
        "miscalibration": {
            "rotation_deg": ctx.miscalibration[0],
            "translation_m": ctx.miscalibration[1],
        },
        "variants": table,
        "max_abs_difference_m": base["max_abs_difference_m"],
        "well_under_1mm": bool(base["max_abs_difference_m"] < 1e-4),
        "rig_geometry": dataclasses.asdict(DEFAULT_GEOMETRY),
        "failures": {f"{r.variant}/{r.position}": r.failures for r in results if r.failures},
    }
    eq = equality(base, ctx.margin, ctx.seed + 999)
    s["sentences"] = {
        "base": f"Constrained - stacked 3-D error at {ctx.noise:g} px: {eq.evidence} (n = {eq.n}).",
        "reading": _reading(s),
    }
    return s


def _differences(row: dict[str, Any]) -> FloatArray:
    return np.asarray(row["errors_3d_constrained_m"]) - np.asarray(row["errors_3d_stacked_m"])


def equality(row: dict[str, Any], margin: float, seed: int = 0) -> vd.Ruling:
    """The claim "constrained = stacked" for one variant: TOST of the paired differences against
    ``margin`` [m] (the 95 % bootstrap interval decides "contradicted")."""
    iv = stats.difference_ci(row["errors_3d_constrained_m"], row["errors_3d_stacked_m"], seed)
    return vd.equality_verdict(_differences(row), margin, iv, digits=2, scale=1e3, unit="mm")


def correction_effect(
    raw: dict[str, Any],
    corrected: dict[str, Any],
    margin: float,
    law: str = "constrained",
    seed: int = 0,
) -> vd.Ruling:
    """The goal correction's claimed benefit: the paired (same position, same noise draws)
    change of ``law``'s final 3-D error, corrected - raw, must lie below -``margin`` [m]."""
    key = f"errors_3d_{law}_m"
    a = dict(zip(raw.get("position_ids", range(len(raw[key]))), raw[key]))
    b = dict(zip(corrected.get("position_ids", range(len(corrected[key]))), corrected[key]))
    common = sorted(set(a) & set(b))
    xa, xb = np.array([a[i] for i in common]), np.array([b[i] for i in common])
    iv = stats.difference_ci(xb, xa, seed) if len(common) > 1 else None
    return vd.effect_verdict(
        xb - xa,
        margin,
        -1,
        f"corrected - uncorrected {law} 3-D error",
        iv,
        digits=2,
        scale=1e3,
        unit="mm",
    )


def claims(s: dict[str, Any]) -> list[Claim]:
    """Equivalence at precise detection (TOST), the noiseless check, the goal correction."""
    t, margin, noise = s["variants"], s["equivalence_margin_m"], s["noise_px"]
    names = list(t)
    est = f"estimated J, {noise:g} px"
    conds = [(names[0], equality(t[names[0]], margin, s["seed"] + 999))]
    if est in t:
        conds.append(
            (
                est + " (the paper's Figures 9-10: J from the images)",
                equality(t[est], margin, s["seed"] + 998),
            )
        )
    out = [
        Claim.ruled(
            f"With precise detection ({noise:g} px) constrained and stacked 3-D results differ by "
            "well under a millimetre (section 5.3)",
            vd.combine(conds),
            f"largest single difference {1e3 * t[names[0]]['max_abs_difference_m']:.2g} mm; "
            f"margin {1e3 * margin:g} mm = a tenth of the paper's millimetre",
            kind=CHECK_KIND,
            section="5.3, Fig. 9",
            paper="< 1 mm",
            figure="fig9_errors_and_difference.png",
            why="with the exact F, G J = 0 up to the noise (|G J|/|J| ~ 3e-6): eq. 9 and "
            "eq. 4 have the same fixed point, so the TOST cannot fail",
        )
    ]
    nl = t.get("noiseless")
    if nl and nl["positions_ok"]:
        iv = stats.Interval(nl["mean_difference_m"], *nl["mean_difference_m_ci95"])
        out.append(
            Claim.ruled(
                "Without noise the two laws are identical (eqs. 10-12: G J = 0)",
                vd.check_verdict(
                    iv,
                    0.0,
                    vd.Band(-margin, margin),
                    "G J = 0 by construction: "
                    "the features come from rigid points seen by the modelled rig",
                    n=nl["positions_ok"],
                    digits=2,
                    scale=1e3,
                    unit="mm",
                ),
                f"|G J|/|J| = {nl['mean_gj_ratio']:.1g}",
                kind=CHECK_KIND,
                section="eqs. 10-12",
                paper="0",
                figure="difference_per_variant.png",
                why="G J = 0: rigid points seen by the modelled rig",
            )
        )
    if "goal corrected" in t:
        raw, cor = t[names[0]], t["goal corrected"]
        r = correction_effect(raw, cor, margin, "constrained", s["seed"] + 997)
        stk = correction_effect(raw, cor, margin, "stacked", s["seed"] + 996)
        out.append(
            Claim.ruled(
                "An a priori correction of s* onto the epipolar manifold improves the result of "
                "the "
                "constrained law (section 4, advantage 2)",
                r,
                f"s* Sampson distance {raw['goal_sampson_rms_px']:.2g} -> "
                f"{cor['goal_sampson_rms_px']:.1g} px; stacked law: {stk.verdict}; the Sampson "
                "step moves s* along G^T and J^T G^T = 0, so to first order the fixed point does "
                "not move",
                kind=CHECK_KIND,
                section="4 (advantage 2)",
                paper="improves (no number)",
                figure="difference_per_variant.png",
                holds=(vd.CONTRADICTED,),
                why="J^T G^T = 0: the Sampson step moves s* along G^T, which the law does "
                "not see (no practical effect is the identity holding)",
            )
        )
    return out


def report(ctx: Context, summary: dict[str, Any], results: list[PairOutcome], rep: Report) -> None:
    """Tables, figures and sentences."""
    t = summary["variants"]
    base = next(iter(t.values()))
    rep.text(
        f"{summary['positions']} rig positions (as mono-vs-stereo, seed {summary['seed']}), goal "
        f"noise {summary['goal_noise_px']:g} px, measurement noise {summary['noise_px']:g} px "
        f"unless the variant says otherwise; both laws see the same goal and the same noise "
        f"draws. The difference is constrained minus stacked final 3-D error per position; "
        "[low, high]: 95 % bootstrap intervals over positions."
    )
    rep.heading("Precise detection: the paper's result (Figures 9 and 10)")
    below = "below" if base["max_abs_difference_m"] < 1e-3 else "NOT below"
    rep.text(
        f"At {summary['noise_px']:g} px the two laws differ by "
        f"{stats.cell(base, 'mean_abs_difference_m', 2, 1e3)} mm on average and "
        f"{1e3 * base['max_abs_difference_m']:.2g} mm at most, {below} the millimetre (paper: "
        f"'below the millimetre'); mean 3-D errors "
        f"{stats.cell(base, 'mean_3d_error_stacked_m', 3, 1e3)} mm (stacked) and "
        f"{stats.cell(base, 'mean_3d_error_constrained_m', 3, 1e3)} mm (constrained). "
        + summary["sentences"]["base"]
    )
    rep.figure(
        figures.per_position(
            {
                "stacked": np.array(base["errors_3d_stacked_m"]),
                "constrained": np.array(base["errors_3d_constrained_m"]),
            },
            "3-D error [mm]",
            "3-D error at convergence (Figure 9)",
            difference=("constrained", "stacked"),
            scale=1e3,
            diff_unit="mm",
        ),
        "fig9_errors_and_difference.png",
        "Figure 9: 3-D errors of both laws per rig position (left; stacked solid with filled "
        "circles, constrained dashed with hollow squares: they overlay) and their difference "
        "(right). Look at the right panel's scale: a difference far below the millimetre is "
        "the paper's result",
    )
    ex = next((r for r in results if r.traces), None)
    if ex is not None and ex.traces:
        rep.figure(
            figures.screws(
                {
                    "stacked": ex.traces["stereo"].screw,
                    "constrained": ex.traces["constrained"].screw,
                },
                ex.traces["stereo"].dt,
                f"screws at rig position {ex.position} (Figure 10)",
                overlay=True,
            ),
            "fig10_screws.png",
            "Figure 10: screws of both laws over one run (superposed)",
        )
    rep.heading("Where they really differ")
    rep.text(
        "The conventions note: if the features come from real rigid points seen by the rig the "
        "controller models, h(s) = 0, so G J = 0, P J = J and the laws are identical for any "
        "error, even an inconsistent s*. They differ only where G J != 0. The column |G J|/|J| "
        "(unit-normalised gradient rows, at the start) measures that, the Sampson column how "
        "far s* is from the controller's epipolar manifold."
    )
    rows = [
        [
            name,
            v["noise_px"],
            stats.cell(v, "mean_3d_error_stacked_m"),
            stats.cell(v, "mean_3d_error_constrained_m"),
            stats.cell(v, "mean_abs_difference_m"),
            v["max_abs_difference_m"],
            stats.cell(v, "mean_screw_rel_difference"),
            stats.cell(v, "mean_gj_ratio", 2),
            stats.cell(v, "goal_sampson_rms_px", 2),
            v["why"],
        ]
        for name, v in t.items()
    ]
    rep.table(
        [
            "variant",
            "noise [px]",
            "stacked 3-D err [m]",
            "constrained 3-D err [m]",
            "mean abs diff [m]",
            "max abs diff [m]",
            "screw rel. diff",
            "|G J|/|J|",
            "s* Sampson [px]",
            "why G J != 0",
        ],
        rows,
        3,
    )
    rep.text(summary["sentences"]["reading"])
    if all("outcomes" in v for v in t.values()):
        rep.table(
            [
                "variant",
                *(
                    f"{law}: reached / stalled / settled elsewhere / unsettled"
                    for law in ("stacked", "constrained")
                ),
            ],
            [[name, *(outcome_cell(v["outcomes"][law]) for law in PAIR)] for name, v in t.items()],
        )
        rep.text(
            f"How each run ended (reached: final 3-D error <= {1e3 * REACHED_3D_M:g} mm "
            f"and RMS image error <= {REACHED_PX:g} px; stalled: the controller's stall "
            "report; settled elsewhere: at rest, "
            "neither; unsettled: still moving at the cap), with the mean 3-D error of the "
            "reached runs beside it; the errors above are those of all runs."
        )
    rep.figure(
        figures.boxes(
            {
                k: np.abs(
                    np.array(v["errors_3d_constrained_m"]) - np.array(v["errors_3d_stacked_m"])
                )
                for k, v in t.items()
            },
            "|constrained - stacked| [m]",
            "difference per variant",
            reference=1e-3,
        ),
        "difference_per_variant.png",
        "Difference of the final 3-D errors per variant (1 mm dashed)",
    )
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- {k}: {v}" for k, v in summary["failures"].items()))


def _reading(summary: dict[str, Any]) -> str:
    """What the variant table says, with its numbers."""
    t = summary["variants"]
    names = list(t)
    base, nl = t[names[0]], t["noiseless"]
    des, mis = t["desired J"], t["miscalibrated rig"]
    gross = next(n for n in names if n.startswith("miscalibrated x"))
    cor, mcor = t["goal corrected"], t["miscalibrated, goal corrected"]
    big = [n for n in names if n.startswith("noise ")]
    parts = [
        (
            f"Noiseless, the laws differ by at most {nl['max_abs_difference_m']:.1g} m ("
            f"|G J|/|J| = {nl['mean_gj_ratio']:.1g}). With {summary['noise_px']:g} px noise, "
            f"|G J|/|J| = {base['mean_gj_ratio']:.2g} and the difference is at most "
            f"{1e3 * base['max_abs_difference_m']:.2g} mm."
        ),
        (
            f"Desired Jacobian: |G J|/|J| = {des['mean_gj_ratio']:.2g}; the laws differ by "
            f"{1e3 * des['mean_abs_difference_m']:.3g} mm on average (max "
            f"{1e3 * des['max_abs_difference_m']:.3g} mm): J at s* is not tangent to the manifold "
            f"at the current s, so P changes what J^T sees."
        ),
        (
            f"Miscalibrated rig ({summary['miscalibration']['rotation_deg']:g} deg, "
            f"{1e3 * summary['miscalibration']['translation_m']:g} mm on the right camera): |G "
            "J|/|J| = "
            f"{mis['mean_gj_ratio']:.2g}, difference {1e3 * mis['mean_abs_difference_m']:.3g} mm "
            "on "
            f"average (max {1e3 * mis['max_abs_difference_m']:.3g} mm); {gross}: |G J|/|J| = "
            f"{t[gross]['mean_gj_ratio']:.2g}, difference "
            f"{1e3 * t[gross]['mean_abs_difference_m']:.3g} mm "
            f"(max {1e3 * t[gross]['max_abs_difference_m']:.3g} mm). The controller's J is the "
            "wrong "
            "rig's Jacobian at the true points, consistent with the wrong F; G is taken at the "
            "true "
            f"features, which violate it by a few pixels. (3-D errors: "
            f"{1e3 * mis['mean_3d_error_stacked_m']:.3g} mm stacked, "
            f"{1e3 * t[gross]['mean_3d_error_stacked_m']:.3g} mm grossly miscalibrated, vs "
            f"{1e3 * base['mean_3d_error_stacked_m']:.3g} mm calibrated.)"
        ),
    ]
    prev = base
    for n in big:
        grows = t[n]["mean_abs_difference_m"] > prev["mean_abs_difference_m"]
        parts.append(
            f"{n}: difference {1e3 * t[n]['mean_abs_difference_m']:.3g} mm on average "
            f"(max {1e3 * t[n]['max_abs_difference_m']:.3g} mm), |G J|/|J| = "
            f"{t[n]['mean_gj_ratio']:.2g}: the difference "
            f"{'grows' if grows else 'does not grow'} with the noise."
        )
        prev = t[n]
    parts.append(
        f"Goal corrected onto h = 0 (Sampson distance of s* "
        f"{base['goal_sampson_rms_px']:.2g} -> {cor['goal_sampson_rms_px']:.1g} px): the laws "
        f"differ by {1e3 * cor['mean_abs_difference_m']:.2g} mm (uncorrected "
        f"{1e3 * base['mean_abs_difference_m']:.2g} mm). The correction moves where they "
        "converge by "
        f"{1e3 * abs(cor['mean_3d_error_stacked_m'] - base['mean_3d_error_stacked_m']):.2g} mm "
        "(3-D error "
        f"{1e3 * base['mean_3d_error_stacked_m']:.4g} -> "
        f"{1e3 * cor['mean_3d_error_stacked_m']:.4g} mm): "
        f"the Sampson step moves s* along G^T, and J^T G^T = (G J)^T = 0, so J^T (s - s*), "
        f"whose zero is the fixed point, does not see it to first order. With the miscalibrated "
        f"rig, correcting the goal onto the wrong manifold gives a difference of "
        f"{1e3 * mcor['mean_abs_difference_m']:.3g} mm."
    )
    parts.append(
        "Summary: every source of G J != 0 tested here leaves the laws within "
        f"{1e3 * max(v['max_abs_difference_m'] for v in t.values()):.2g} mm of each other. The "
        "third case of the note, an under-constrained task (too "
        "few points), is the under-constrained study's."
    )
    return " ".join(parts)


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    return (
        f"at {s['noise_px']:g} px the laws differ by at most "
        f"{1e3 * s['max_abs_difference_m']:.2g} mm"
    )


STUDY = declare(
    __name__,
    name=NAME,
    positions=99,
    quick_positions=3,
    trial=run_pair,
    title="Constrained vs stacked stereo servoing (paper, section 5.3)",
    options=(
        noise_option(0.05),
        goal_noise_option(DEFAULT_GOAL_NOISE),
        Option(
            "--large-noise",
            float,
            [0.5, 2.0],
            "larger measurement noises to compare [px]",
            low=0.0,
            high=50.0,
            nargs="*",
            quick=[2.0],
        ),
        Option(
            "--miscalibration",
            float,
            (0.5, 0.005),
            "right-camera extrinsics error of the "
            "miscalibrated rig: rotation [deg] and translation [m]",
            low=0.0,
            high=90.0,
            nargs=2,
        ),
        steps_option(60, 40),
        Option(
            "--margin",
            float,
            MARGIN_M,
            "equivalence margin of constrained = stacked and "
            "the smallest benefit of the goal correction [m]",
            high=1.0,
        ),
    ),
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
