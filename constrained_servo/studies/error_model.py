r"""Study ``error-model`` (paper, 5.2.3): the paper's numbers from a realistic image error.

The paper explains its right camera's larger error (right / left = 1.92) by the images: the
control points' "lighting conditions ... were in favour of the left camera (less skew, less
specularities and better contrast)". If that is so, one factor on the right camera's image
error, fitted to that one ratio, must give the paper's other numbers: left / stereo, right /
stereo, mono / stereo, the ratios of the variances and the spread of each law's error.

The goal features s* carry the error of an image pipeline (:class:`ImageErrorModel`):
corner detection (Gaussian), the residual of the calibrated lens model (a smooth radial and
decentring field per camera and position, largest at the image corners), defocus blur (the
detection deviation grows with the point's distance from the focus plane) and detector
outliers (a corner off by several pixels, with a probability per point and image). The
right camera's lighting factor b multiplies its detection deviation and its outlier rate.

Stage 1 fits b on ``--fit-positions`` rig positions: right / left of the mean 3-D error at
convergence over a grid of b (common random numbers: one draw per position for every b),
b where the curve crosses 1.92 (interpolated, its interval bootstrapped over positions).
Stage 2 runs ``--positions`` new rig positions (another seed: out of sample) at the fitted
b with the left, right and stacked-stereo laws and predicts the other numbers, each judged
against the paper's value with the paper's own sampling interval (a parametric bootstrap
from the means and variances it reports, 99 runs each, gamma-distributed errors). The same
is done for the paper's Gaussian model (detection error only) as the comparator.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from .._types import FloatArray
from ..geometry.stereo import CAMERA_NAMES, StereoRig, camera_rows
from . import stats
from . import verdicts as vd
from .common import robot
from .framework import OWN, Claim, Context, Option, declare, steps_option
from .mono_vs_stereo import DEFAULT_GEOMETRY, PAPER, PAPER_RUNS
from .report import Report
from .rigs import generate_rigs
from .trials import LawRun, TrialOutcome, TrialTask, run_trial

NAME = "error-model"
LAWS = ("left", "right", "stereo")
#: The paper's right / left ratio of mean 3-D errors, the one number b is fitted to.
PAPER_RIGHT_OVER_LEFT = PAPER["right"][0] / PAPER["left"][0]
#: The grid of b in stage 1 (common random numbers make the curve smooth in b).
FIT_FACTORS = tuple(float(b) for b in np.arange(0.5, 4.01, 0.25))
#: Seed offset of the stage-2 rig positions (new rigs and draws: out of sample).
PREDICT_SEED = 7919
#: Draws of the paper's parametric bootstrap.
PAPER_DRAWS = 4000


@dataclasses.dataclass(frozen=True)
class ImageErrorModel:
    """The error of one detection of every control point in both images.

    Attributes:
        detection_px: Deviation of the Gaussian corner-detection error in a well-lit,
            focused image [px] (the studies' 1 px goal error).
        distortion_residual_px: Deviation of the lens model's residual at the image corner
            [px]: OpenCV calibrations end at 0.1-0.5 px RMS reprojection error, larger
            toward the corners.
        blur_gain: Growth of the detection deviation per relative defocus
            :math:`|Z - Z_f| / Z_f` [-] (a point 10 % off the focus plane, gain 1: +10 %).
        focus_m: Focus distance :math:`Z_f` [m] (the rig's working distance).
        outlier_rate: Probability that a detection is an outlier, per point and image [-].
        outlier_px: Range of an outlier's offset [px] (uniform, in a uniform direction).
        right_factor: Lighting factor b of the right camera: multiplies its detection
            deviation and its outlier rate (specularities make both noise and false
            corners) [-].
    """

    detection_px: float = 1.0
    distortion_residual_px: float = 0.5
    blur_gain: float = 1.0
    focus_m: float = DEFAULT_GEOMETRY.distance_m
    outlier_rate: float = 0.05
    outlier_px: tuple[float, float] = (3.0, 8.0)
    right_factor: float = 1.0

    def with_factor(self, b: float) -> ImageErrorModel:
        """The same model with the right camera's lighting factor ``b``."""
        return dataclasses.replace(self, right_factor=float(b))

    def draw(
        self, rig: StereoRig, points_world: FloatArray, rng: np.random.Generator
    ) -> FloatArray:
        """(4m,) error of the goal features of ``points_world`` (m, 3) [m], in pixels.

        The random numbers are drawn in one fixed order whatever the parameters, so two
        models (two values of b) on one ``rng`` seed share them (common random numbers).
        """
        pts = np.asarray(points_world, dtype=float)
        m = len(pts)
        z = rng.standard_normal((2, m, 2))  # detection, per camera, point, axis
        kappa = rng.standard_normal(2)  # radial residual per camera
        tau = rng.standard_normal((2, 2)) / np.sqrt(2.0)  # decentring residual per camera
        u = rng.random((2, m))  # outlier test
        size = rng.uniform(*self.outlier_px, (2, m))
        angle = rng.uniform(0.0, 2.0 * np.pi, (2, m))
        err = np.zeros(4 * m)
        for c, name in enumerate(CAMERA_NAMES):
            cam = rig.camera(name)
            factor = self.right_factor if name == "right" else 1.0
            proj = cam.project(pts, check=False)
            defocus = np.abs(proj.depths / self.focus_m - 1.0)
            sigma = self.detection_px * factor * (1.0 + self.blur_gain * defocus)
            e = sigma[:, None] * z[c]
            # the lens residual: radial (kappa rho^3) and decentring (tau rho^2), rho the
            # distance to the principal point over the half diagonal
            centre = cam.K[:2, 2]
            corner = 0.5 * np.hypot(cam.width, cam.height)
            d = (proj.pixels - centre) / corner  # (m, 2), |d| = rho
            rho2 = np.sum(d * d, axis=1, keepdims=True)
            e += self.distortion_residual_px * (kappa[c] * rho2 * d + tau[c] * rho2)
            out = u[c] < min(1.0, self.outlier_rate * factor)
            e[out] += size[c, out, None] * np.c_[np.cos(angle[c, out]), np.sin(angle[c, out])]
            err[camera_rows(name, m)] = e.reshape(-1)
        return err


#: The two models: this study's, and the paper's Gaussian error (detection only).
MODELS: dict[str, ImageErrorModel] = {
    "realistic": ImageErrorModel(),
    "gaussian": ImageErrorModel(distortion_residual_px=0.0, blur_gain=0.0, outlier_rate=0.0),
}


# -- the paper's numbers and their sampling intervals ----------------------------------------
def _ratio(a: FloatArray, b: FloatArray, axis: int = -1) -> Any:
    return np.mean(a, axis=axis) / np.mean(b, axis=axis)


def _var_ratio(a: FloatArray, b: FloatArray, axis: int = -1) -> Any:
    return np.var(a, ddof=1, axis=axis) / np.var(b, ddof=1, axis=axis)


def _spread(a: FloatArray, axis: int = -1) -> Any:
    """var / mean^2 of the error norm (0.18 for an isotropic Gaussian error: Maxwell)."""
    return np.var(a, ddof=1, axis=axis) / np.mean(a, axis=axis) ** 2


def _mono(left: FloatArray, right: FloatArray, axis: int = -1) -> FloatArray:
    return np.concatenate([left, right], axis=axis)


#: name -> (statistic of the per-law errors, the laws it takes, kind of number).
QUANTITIES: dict[str, tuple[Callable[..., Any], tuple[str, ...], str]] = {
    "right / left": (_ratio, ("right", "left"), "mean"),
    "left / stereo": (_ratio, ("left", "stereo"), "mean"),
    "right / stereo": (_ratio, ("right", "stereo"), "mean"),
    "mono / stereo": (
        lambda lft, rgt, st, axis=-1: _ratio(_mono(lft, rgt, axis), st, axis),
        ("left", "right", "stereo"),
        "mean",
    ),
    "var right / left": (_var_ratio, ("right", "left"), "variance"),
    "var left / stereo": (_var_ratio, ("left", "stereo"), "variance"),
    "var right / stereo": (_var_ratio, ("right", "stereo"), "variance"),
    "var mono / stereo": (
        lambda lft, rgt, st, axis=-1: _var_ratio(_mono(lft, rgt, axis), st, axis),
        ("left", "right", "stereo"),
        "variance",
    ),
    "spread left": (_spread, ("left",), "spread"),
    "spread right": (_spread, ("right",), "spread"),
    "spread stereo": (_spread, ("stereo",), "spread"),
}


def paper_intervals(seed: int = 0, draws: int = PAPER_DRAWS) -> dict[str, stats.Interval]:
    """Each quantity at the paper's means and variances, with its sampling interval.

    The value is the paper's own (its table of means and variances); the interval is the
    2.5 and 97.5 percentiles of the quantity over ``draws`` repetitions of the experiment:
    99 independent runs per law from a gamma distribution with the paper's mean and
    variance (the norm of an error is positive and the paper's spread is wide).
    """
    rng = np.random.default_rng(seed)
    sample = {}
    for law in LAWS:
        mean, var = PAPER[law]
        shape, scale = mean * mean / var, var / mean
        sample[law] = rng.gamma(shape, scale, (draws, PAPER_RUNS[law]))
    exact = {law: np.asarray(PAPER[law]) for law in LAWS}
    out = {}
    for name, (fn, laws, kind) in QUANTITIES.items():
        reps = np.asarray(fn(*(sample[law] for law in laws), axis=-1))
        value = _paper_value(name, laws, kind, exact)
        lo, hi = np.percentile(reps, [2.5, 97.5])
        out[name] = stats.Interval(value, float(lo), float(hi), "parametric bootstrap (gamma)")
    return out


def _paper_value(name: str, laws: Sequence[str], kind: str, exact: dict[str, FloatArray]) -> float:
    if name.startswith("mono") or name.startswith("var mono"):
        mono = PAPER["mono"]
        stereo = exact["stereo"]
        return float(mono[0] / stereo[0] if kind == "mean" else mono[1] / stereo[1])
    if kind == "mean":
        return float(exact[laws[0]][0] / exact[laws[1]][0])
    if kind == "variance":
        return float(exact[laws[0]][1] / exact[laws[1]][1])
    mean, var = exact[laws[0]]
    return float(var / mean**2)


# -- trials -----------------------------------------------------------------------------------
def _task(
    ctx: Context,
    position: int,
    rig: StereoRig,
    seed: int,
    model: ImageErrorModel,
    laws: Sequence[str],
    tags: dict[str, Any],
) -> TrialTask:
    return TrialTask(
        position,
        ctx.robot,
        rig,
        seed,
        tuple(LawRun(law, law) for law in laws),
        steps=ctx.steps,
        tags=tags,
        goal_error_model=model,
    )


def tasks(ctx: Context) -> list[TrialTask]:
    """Stage 1: per model, fit position and b of the grid, the right law (and the left
    once per position: it does not see b)."""
    rigs = generate_rigs(robot(ctx.robot), ctx.fit_positions, ctx.seed, DEFAULT_GEOMETRY)
    out = []
    for name, model in MODELS.items():
        for i, r in enumerate(rigs):
            seed = ctx.seed_of(i)
            for k, b in enumerate(FIT_FACTORS):
                laws = ("left", "right") if k == 0 else ("right",)
                tags = {"stage": "fit", "model": name, "factor": b}
                out.append(_task(ctx, i, r.rig, seed, model.with_factor(b), laws, tags))
    return out


def refine(ctx: Context, results: list[TrialOutcome]) -> list[TrialTask]:
    """Stage 2: per model with a fitted b, new rig positions with every law at that b."""
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed + PREDICT_SEED, DEFAULT_GEOMETRY)
    out = []
    for name, model in MODELS.items():
        fit = fit_factor(_fit_errors(results, name), ctx.seed)
        if not np.isfinite(fit.value):
            continue
        for i, r in enumerate(rigs):
            tags = {"stage": "predict", "model": name, "factor": fit.value}
            seed = ctx.seed_of(PREDICT_SEED, i)
            out.append(_task(ctx, i, r.rig, seed, model.with_factor(fit.value), LAWS, tags))
    return out


# -- stage 1: the fit -------------------------------------------------------------------------
def _fit_errors(results: Sequence[TrialOutcome], model: str) -> tuple[FloatArray, FloatArray]:
    """(left errors (n,), right errors (n, len(FIT_FACTORS))) of the fit positions [m]."""
    runs = [r for r in results if r.tags.get("stage") == "fit" and r.tags["model"] == model]
    positions = sorted({r.position for r in runs})
    left = np.full(len(positions), np.nan)
    right = np.full((len(positions), len(FIT_FACTORS)), np.nan)
    row = {p: j for j, p in enumerate(positions)}
    for r in runs:
        j, k = row[r.position], FIT_FACTORS.index(r.tags["factor"])
        if "left" in r.outcomes:
            left[j] = r.outcomes["left"].error_3d_m
        if "right" in r.outcomes:
            right[j, k] = r.outcomes["right"].error_3d_m
    keep = np.isfinite(left) & np.all(np.isfinite(right), axis=1)
    return left[keep], right[keep]


def crossing(curve: FloatArray, target: float = PAPER_RIGHT_OVER_LEFT) -> float:
    """b where the ratio ``curve`` over :data:`FIT_FACTORS` first reaches ``target``
    (linear interpolation between grid points); NaN if it never does."""
    c = np.asarray(curve, dtype=float)
    above = np.flatnonzero(c >= target)
    if not len(above) or not np.isfinite(c).all():
        return float("nan")
    k = int(above[0])
    if k == 0:
        return FIT_FACTORS[0] if c[0] == target else float("nan")
    b0, b1, c0, c1 = FIT_FACTORS[k - 1], FIT_FACTORS[k], c[k - 1], c[k]
    return float(b0 + (target - c0) * (b1 - b0) / (c1 - c0))


def fit_factor(errors: tuple[FloatArray, FloatArray], seed: int) -> stats.Interval:
    """The fitted b and its 95 % interval (percentiles of the fit over resampled positions)."""
    left, right = errors
    if len(left) < 2:
        return stats.Interval(float("nan"), float("nan"), float("nan"), "too few positions")
    b = crossing(right.mean(0) / left.mean())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(left), (stats.RESAMPLES, len(left)))
    curves = right[idx].mean(1) / left[idx].mean(1)[:, None]
    boot = np.array([crossing(c) for c in curves])
    boot = boot[np.isfinite(boot)]
    if not np.isfinite(b) or len(boot) < 0.9 * len(curves):
        return stats.Interval(b, float("nan"), float("nan"), "no crossing in most resamples")
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return stats.Interval(b, float(lo), float(hi), "percentile bootstrap over positions")


# -- stage 2: the predictions -----------------------------------------------------------------
def predicted_errors(results: Sequence[TrialOutcome], model: str) -> dict[str, FloatArray]:
    """Per law, the 3-D errors [m] of the prediction positions where every law ran."""
    runs = [r for r in results if r.tags.get("stage") == "predict" and r.tags["model"] == model]
    ok = sorted(
        (r for r in runs if all(law in r.outcomes for law in LAWS)), key=lambda r: r.position
    )
    return {law: np.array([r.outcomes[law].error_3d_m for r in ok]) for law in LAWS}


def predictions(errors: dict[str, FloatArray], seed: int) -> dict[str, stats.Interval]:
    """Every quantity of :data:`QUANTITIES` with its paired bootstrap interval (positions)."""
    out = {}
    for j, (name, (fn, laws, _)) in enumerate(QUANTITIES.items()):
        out[name] = stats.bootstrap_ci([errors[law] for law in laws], fn, seed + j, paired=True)
    return out


def summarize(ctx: Context, results: list[TrialOutcome]) -> dict[str, Any]:
    """Per model: the fit (grid, curve, b) and the predictions beside the paper's."""
    paper = paper_intervals(ctx.seed)
    s: dict[str, Any] = {
        "paper_right_over_left": PAPER_RIGHT_OVER_LEFT,
        "fit_factors": list(FIT_FACTORS),
        "fit_positions": ctx.fit_positions,
        "paper": {k: stats.with_ci({}, "value", iv) for k, iv in paper.items()},
        "models": {},
    }
    for j, name in enumerate(MODELS):
        left, right = _fit_errors(results, name)
        fit = fit_factor((left, right), ctx.seed + 100 * j)
        d: dict[str, Any] = {
            "model": dataclasses.asdict(MODELS[name]),
            "fit_n": len(left),
            "fit_curve": (right.mean(0) / left.mean()).tolist() if len(left) else [],
        }
        stats.with_ci(d, "factor", fit)
        errors = predicted_errors(results, name)
        d["n"] = len(errors["left"])
        d["mean_3d_error_m"] = {
            law: float(np.mean(e)) if len(e) else None for law, e in errors.items()
        }
        d["predicted"] = {
            k: stats.with_ci({}, "value", iv)
            for k, iv in (predictions(errors, ctx.seed + 100 * j + 10).items() if d["n"] else ())
        }
        s["models"][name] = d
    return s


def _interval(d: dict[str, Any]) -> stats.Interval:
    lo, hi = d.get("value_ci95") or (float("nan"), float("nan"))
    return stats.Interval(d["value"], lo, hi)


def rulings(s: dict[str, Any], model: str) -> dict[str, vd.Ruling]:
    """Each predicted quantity judged against the paper's value and sampling interval."""
    d = s["models"][model]
    out = {}
    for name, (_, _, kind) in QUANTITIES.items():
        if name not in d["predicted"]:
            out[name] = vd.Ruling(vd.NOT_TESTABLE, "not predicted (no fitted factor)", d["n"])
            continue
        p = _interval(s["paper"][name])
        band = vd.Band(p.low, p.high)
        iv = _interval(d["predicted"][name])
        null = 1.0 if kind != "spread" else None
        out[name] = vd.value_verdict(iv, p.value, band, null=null, n=d["n"], digits=3)
    return out


def _of_kind(r: dict[str, vd.Ruling], kind: str) -> list[tuple[str, vd.Ruling]]:
    """The rulings of one kind of quantity, right / left (the fitted one) left out."""
    return [(k, r[k]) for k, q in QUANTITIES.items() if q[2] == kind and k != "right / left"]


def claims(s: dict[str, Any]) -> list[Claim]:
    """Out-of-sample predictions of the realistic model (paper, 5.2.3), the fit's own check,
    and the Gaussian model's spread (own result)."""
    real = rulings(s, "realistic")
    gauss = rulings(s, "gaussian")
    d = s["models"]["realistic"]
    b = d["factor"]
    fit = (
        f"b = {b:.2f} fitted to right / left = {PAPER_RIGHT_OVER_LEFT:.2f} on {d['fit_n']} "
        "positions"
    )

    def paper(kind: str) -> str:
        return ", ".join(f"{k} {s['paper'][k]['value']:.3g}" for k, _ in _of_kind(real, kind))

    return [
        Claim.ruled(
            "The left / right difference comes from the images (lighting, specularity): one "
            "right-camera factor fitted to right / left gives left / stereo, right / stereo "
            "and mono / stereo on new positions (5.2.3)",
            vd.combine(_of_kind(real, "mean")),
            fit + "; realistic image error (detection, lens residual, blur, outliers)",
            section="5.2.3",
            paper=paper("mean"),
            figure="predictions.png",
        ),
        Claim.ruled(
            "... and the ratios of the variances (5.2.3)",
            vd.combine(_of_kind(real, "variance")),
            fit,
            section="5.2.3",
            paper=paper("variance"),
            figure="predictions.png",
        ),
        Claim.ruled(
            "... and each law's spread, var / mean^2 of the 3-D error (5.2.3)",
            vd.combine(_of_kind(real, "spread")),
            fit + "; an isotropic Gaussian error gives 0.18 (Maxwell)",
            section="5.2.3",
            paper=paper("spread"),
            figure="predictions.png",
        ),
        Claim.ruled(
            "The factor fitted on one set of positions gives right / left = 1.92 on new ones",
            real["right / left"],
            fit + "; the fit's own sampling error is the width of b's interval",
            kind=OWN,
            section="5.2.3",
            paper=f"right / left {s['paper']['right / left']['value']:.3g}",
            figure="fit.png",
        ),
        Claim.ruled(
            "A Gaussian image error (the paper's model) with its own fitted factor gives the "
            "paper's spread, var / mean^2",
            vd.combine(_of_kind(gauss, "spread")),
            f"Gaussian detection error only, b = {s['models']['gaussian']['factor']:.2f}",
            kind=OWN,
            section="5.2.3",
            figure="predictions.png",
        ),
    ]


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    d = s["models"]["realistic"]
    pred = d["predicted"]
    if not pred:
        return f"no factor fitted (b = {d['factor']:.2f})"
    return (
        f"b = {d['factor']:.2f}; predicted mono / stereo {pred['mono / stereo']['value']:.2f} "
        f"(paper {s['paper']['mono / stereo']['value']:.2f}), spread stereo "
        f"{pred['spread stereo']['value']:.2f} (paper {s['paper']['spread stereo']['value']:.2f})"
    )


# -- report -----------------------------------------------------------------------------------
def _fit_figure(s: dict[str, Any]) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, d in s["models"].items():
        if d["fit_curve"]:
            ax.plot(
                s["fit_factors"], d["fit_curve"], "o-", ms=3, label=f"{name}: b = {d['factor']:.2f}"
            )
    ax.axhline(PAPER_RIGHT_OVER_LEFT, color="k", ls="--", lw=1, label="paper: 1.92")
    ax.set_xlabel("right camera's lighting factor b [-]")
    ax.set_ylabel("right / left, mean 3-D error [-]")
    ax.set_title(f"Stage 1: the fit ({s['fit_positions']} positions)")
    ax.legend()
    return fig


def _prediction_figure(s: dict[str, Any]) -> plt.Figure:
    names = list(QUANTITIES)
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(names) + 1.2))
    y = np.arange(len(names))[::-1]
    p = [_interval(s["paper"][k]) for k in names]
    ax.barh(
        y,
        [x.high - x.low for x in p],
        left=[x.low for x in p],
        height=0.6,
        color="0.85",
        label="paper, sampling interval",
    )
    ax.plot([x.value for x in p], y, "k|", ms=12, label="paper")
    for off, (name, d) in zip((0.15, -0.15), s["models"].items()):
        iv = [_interval(d["predicted"][k]) if k in d["predicted"] else None for k in names]
        pts = [(yy + off, x) for yy, x in zip(y, iv) if x is not None]
        if pts:
            ax.errorbar(
                [x.value for _, x in pts],
                [yy for yy, _ in pts],
                xerr=[[x.value - x.low for _, x in pts], [x.high - x.value for _, x in pts]],
                fmt="o",
                ms=4,
                capsize=2,
                label=f"{name} model (b = {d['factor']:.2f})",
            )
    ax.set_yticks(y, names)
    ax.set_xscale("log")
    ax.set_xlabel("value [-] (log scale)")
    ax.set_title("Stage 2: predictions on new positions against the paper")
    ax.legend(fontsize=8, loc="lower right")
    return fig


def report(ctx: Context, s: dict[str, Any], results: list[TrialOutcome], rep: Report) -> None:
    """The fit, the predictions beside the paper's numbers, the figures."""
    rep.text(
        f"Stage 1 fitted the right camera's lighting factor b to the paper's right / left = "
        f"{PAPER_RIGHT_OVER_LEFT:.2f} on {s['fit_positions']} rig positions; stage 2 ran "
        f"{ctx.positions} new positions (seed + {PREDICT_SEED}) at that b. The paper's "
        "intervals are its own sampling error: 99 runs per law, gamma errors with its means "
        "and variances."
    )
    rep.table(
        ["model", "b [95 % CI]", "fit positions", "prediction positions"],
        [[name, stats.cell(d, "factor", 3), d["fit_n"], d["n"]] for name, d in s["models"].items()],
    )
    rep.figure(_fit_figure(s), "fit.png", "Right / left against b; b where it crosses 1.92")
    ruled = {name: rulings(s, name) for name in s["models"]}
    rep.table(
        [
            "quantity",
            "paper [sampling 95 %]",
            *(f"{n} model [95 % CI]" for n in s["models"]),
            *(f"{n}: verdict" for n in s["models"]),
        ],
        [
            [
                k,
                stats.cell(s["paper"][k], "value", 3),
                *(
                    stats.cell(d["predicted"][k], "value", 3) if k in d["predicted"] else "-"
                    for d in s["models"].values()
                ),
                *(ruled[n][k].verdict for n in s["models"]),
            ]
            for k in QUANTITIES
        ],
    )
    rep.figure(
        _prediction_figure(s),
        "predictions.png",
        "Predicted ratios and spreads (dots, 95 % CI) against the paper's sampling intervals",
    )


STUDY = declare(
    __name__,
    name=NAME,
    title="The paper's numbers from a realistic image error model (paper, 5.2.3)",
    positions=99,
    quick_positions=8,
    options=(
        steps_option(60, 40),
        Option(
            "--fit-positions",
            int,
            99,
            "rig positions of stage 1, the fit of b",
            low=2,
            high=10000,
            quick=6,
        ),
    ),
    trial=run_trial,
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
