"""``constrained-servo study all``: every study into ``DIR/NAME/``, one index and one HTML report.

``DIR/index.md`` lists the studies, their headline numbers and the paper's claims with our
verdict (one of :data:`~constrained_servo.studies.verdicts.VERDICTS`: reproduced, reproduced
qualitatively, magnitude contradicted, contradicted, not testable, check, check failed), the
number behind it and its sample size, every verdict computed from the summaries by the
rules of :mod:`~constrained_servo.studies.verdicts`. ``DIR/report.html`` is the
same plus every study's report, figures inlined as base64 PNG: one file to open offline.
"""

from __future__ import annotations

import base64
import html
import importlib
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .._paths import check_output_dir
from .._text import PlainRawDescriptionHelpFormatter
from ..exceptions import InvalidInputError
from . import STUDIES, run_study
from .common import Stopwatch
from .framework import Claim, StudyParser

#: Sizes of ``study all`` (default and ``--quick``) for the studies whose own defaults are
#: larger than the 10-minute budget of the whole suite on two cores allows.
SIZES: dict[str, tuple[list[str], list[str]]] = {
    "mono-vs-stereo": (
        ["--sweep-positions", "20"],
        ["--positions", "4", "--no-sweep", "--steps", "40"],
    ),
    "smoothness": (["--positions", "30"], ["--positions", "3", "--steps", "60"]),
    "constrained-vs-stacked": (
        ["--positions", "30"],
        ["--positions", "3", "--steps", "40", "--large-noise", "2"],
    ),
    "closed-form-vs-qp": ([], ["--steps", "150"]),
    "calibration": ([], ["--quick"]),
    "latency": ([], ["--quick"]),
    "under-constrained": ([], ["--quick"]),
    "images": ([], ["--quick", "--positions", "1"]),
    "basins": (["--pairs", "25"], ["--quick"]),
    "rotations": ([], ["--quick"]),
    "target": ([], ["--quick"]),
}


def build_parser() -> StudyParser:
    """Options of ``study all``."""
    p = StudyParser(
        prog="constrained-servo study all",
        description=(__doc__ or "").replace("``", ""),
        formatter_class=PlainRawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("study_output/all"),
        help="output folder (default study_output/all); a non-empty one needs --force",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.add_argument("--quick", action="store_true", help="small sizes (tests, smoke runs)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out")
    p.add_argument("--workers", type=int, default=None, help="local worker processes")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler address")
    p.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="NAME",
        help="run only these studies (default all)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the suite; returns the exit status."""
    args = build_parser().parse_args(None if argv is None else list(argv))
    names = [n for n in STUDIES if n in SIZES]
    if args.only:
        bad = [n for n in args.only if n not in SIZES]
        if bad:
            raise InvalidInputError(
                f"study all: unknown study {bad[0]!r}; valid choices: {', '.join(SIZES)}"
            )
        names = [n for n in names if n in args.only]
    if args.workers is not None and args.workers < 1:
        raise InvalidInputError(f"study all: --workers must be >= 1, got {args.workers}")
    out = check_output_dir(args.out, "study all: --out", force=args.force)
    for n in names:  # fail before any trial runs
        check_output_dir(out / n.replace("-", "_"), f"study all: {n}", force=args.force)
    clock = Stopwatch()
    timings: dict[str, float] = {}
    for n in names:
        sub = out / n.replace("-", "_")
        own = ["--out", str(sub), "--seed", str(args.seed)]
        own += ["--no-progress"] if args.no_progress else []
        own += ["--force"] if args.force else []
        own += ["--workers", str(args.workers)] if args.workers else []
        own += ["--scheduler", args.scheduler] if args.scheduler else []
        t = Stopwatch()
        run_study(n, own + SIZES[n][1 if args.quick else 0])
        timings[n] = t.elapsed
    summaries = {
        n: json.loads((out / n.replace("-", "_") / "summary.json").read_text()) for n in names
    }
    claims = collect_claims(summaries)
    write_index(out, summaries, claims, timings, clock.elapsed, quick=args.quick)
    write_html(out, summaries, claims, timings)
    print(
        f"study all{' (quick: no verdicts)' if args.quick else ''}: {len(names)} studies in "
        f"{clock.elapsed:.0f} s; {out / 'index.md'}, {out / 'report.html'}"
    )
    return 0


def collect_claims(summaries: dict[str, dict[str, Any]]) -> list[tuple[str, Claim]]:
    """The paper's claims, each with our verdict, from the studies' summaries."""
    out: list[tuple[str, Claim]] = []
    for n, s in summaries.items():
        for c in s.get("claims", []):
            out.append((n, Claim(c["claim"], c["verdict"], c["evidence"], c.get("n"))))
    if "images" not in summaries:
        out.append(
            (
                "images",
                Claim(
                    "Detected features from rendered images: left/right "
                    "asymmetry, larger monocular variances, pose-flip peaks",
                    "not testable",
                    "the images study was not run",
                    0,
                ),
            )
        )
    return out


def reconcile_sentence(summaries: dict[str, dict[str, Any]]) -> str:
    """Why constrained-vs-stacked bounds the law difference far below the millimetre while
    the calibration study finds tenths of a millimetre with an estimated F (computed from
    both summaries; empty unless both ran)."""
    cvs, cal = summaries.get("constrained-vs-stacked"), summaries.get("calibration")
    if not (cvs and cal):
        return ""
    base = next(iter(cvs["variants"].values()))
    f = cal.get("kinds", {}).get("fundamental", {}).get("goals", {}).get("taught", [])
    from .calibration import FEW_CORRESPONDENCES

    few = [p for p in f if p["level"] <= FEW_CORRESPONDENCES] or f[:1]
    if not few:
        return ""

    def span(x: list[float], fmt: str) -> str:
        return f"{min(x):{fmt}}-{max(x):{fmt}}" if len(x) > 1 else f"{x[0]:{fmt}}"

    d = [1e3 * p["constrained_minus_stacked_abs_m"] for p in few]
    g = [p["gj_ratio"] for p in few]
    lv = [p["level"] for p in few]
    return (
        f"Constrained vs stacked: at {cvs['noise_px']:g} px the laws differ by at most "
        f"{1e3 * base['max_abs_difference_m']:.2g} mm (|G J|/|J| = "
        f"{base['mean_gj_ratio']:.2g}): that bound holds with an exact model Jacobian, "
        f"G J = 0 up to the measurement noise. The calibration study's "
        f"{span(d, '.2g')} mm with F from {span(lv, 'g')} correspondences (|G J|/|J| = "
        f"{span(g, '.2g')}) is where J, the exact cameras' Jacobian, is not consistent "
        "with the estimated F."
    )


def _headline(s: dict[str, Any]) -> str:
    n = s.get("study")
    module = STUDIES.get(str(n))
    if module is not None:  # the study's own headline line
        line = importlib.import_module(f"{__package__}.{module}").STUDY.headline(s)
        if line:
            return line
    return ", ".join(f"{c['verdict']}" for c in s.get("claims", [])) or "-"


#: How the verdicts are reached (under the claims table).
VERDICT_RULES = (
    "Verdicts (constrained_servo.studies.verdicts): *reproduced* needs the whole 95 % interval "
    "inside the claim's equivalence band around the paper's value (an equality: two one-sided "
    "tests against a practical margin); *magnitude contradicted* an interval that misses the "
    "band on the paper's side of no effect; *reproduced qualitatively* an interval that meets "
    "the band without lying inside it, on the paper's side, or (a direction or a benefit) "
    "beyond the claim's practical margin; *contradicted* the other side of no effect, or a "
    "difference inside the margin; *not testable* an interval too wide, or censored; *check* "
    "a claim that holds by construction, the whole interval inside the prediction's band "
    "(*check failed* otherwise). n: the units (positions, pairs) the verdict rests on."
)

#: What a quick run says instead of a verdict.
QUICK_VERDICT = "none (quick run)"


def write_index(
    out: Path,
    summaries: dict[str, dict[str, Any]],
    claims: list[tuple[str, Claim]],
    timings: dict[str, float],
    total: float,
    quick: bool = False,
) -> Path:
    """``DIR/index.md``; a ``quick`` run (small sizes) says so and gives no verdicts: its
    numbers are too few to judge a claim by."""
    from .report import md_table

    title = "# Studies: every result and the paper's claims"
    banner: list[str] = []
    if quick:
        title = "# Studies (quick run): every result and the paper's claims"
        banner = [
            (
                "**Quick run** (`study all --quick`): small sizes for tests and smoke runs. "
                "Its numbers are too few to judge the paper's claims by, so no verdict is "
                "given; run `constrained-servo study all` without `--quick` for them."
            ),
            "",
        ]
    lines = [
        title,
        "",
        *banner,
        f"Ran {len(summaries)} studies in {total:.0f} s. Not run: "
        + (", ".join(f"`{k}`" for k in STUDIES if k not in summaries) or "none")
        + ".",
        "",
        "## The paper's claims",
        "",
        md_table(
            ["study", "claim", "verdict", "evidence", "n"],
            [
                [
                    n,
                    c.claim,
                    QUICK_VERDICT if quick else c.verdict,
                    c.evidence,
                    "-" if c.n is None else str(c.n),
                ]
                for n, c in claims
            ],
        ),
        "",
        *([] if quick else [VERDICT_RULES, ""]),
        *([reconcile_sentence(summaries), ""] if reconcile_sentence(summaries) else []),
        "## Studies",
        "",
        md_table(
            ["study", "report", "headline", "time [s]"],
            [
                [
                    n,
                    f"[{n.replace('-', '_')}/report.md]({n.replace('-', '_')}/report.md)",
                    _headline(s),
                    f"{timings.get(n, float('nan')):.0f}",
                ]
                for n, s in summaries.items()
            ],
        ),
    ]
    path = out / "index.md"
    path.write_text("\n".join(lines) + "\n")
    return path


_IMG = re.compile(r'<img alt="([^"]*)" src="([^"]+)"\s*/?>')


def _inline_images(body: str, folder: Path) -> str:
    def sub(m: re.Match[str]) -> str:
        p = folder / m.group(2)
        if not p.is_file():
            return m.group(0)
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        return f'<img alt="{m.group(1)}" src="data:image/png;base64,{data}"/>'

    return _IMG.sub(sub, body)


def write_html(
    out: Path,
    summaries: dict[str, dict[str, Any]],
    claims: list[tuple[str, Claim]],
    timings: dict[str, float],
) -> Path:
    """``DIR/report.html``: self-contained (figures inlined), index first, then every report."""
    import markdown

    md = markdown.Markdown(extensions=["tables"])
    parts = [md.convert((out / "index.md").read_text())]
    for n in summaries:
        folder = out / n.replace("-", "_")
        md.reset()
        body = md.convert((folder / "report.md").read_text())
        parts.append(
            f'<hr/><section id="{html.escape(n)}">{_inline_images(body, folder)}</section>'
        )
    style = (
        "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}"
        "table{border-collapse:collapse;font-size:85%}td,th{border:1px solid #bbb;padding:2px 6px}"
        "img{max-width:100%}"
    )
    doc = (
        '<!DOCTYPE html><html><head><meta charset="utf-8"><title>constrained_servo studies'
        f"</title><style>{style}</style></head><body>" + "\n".join(parts) + "</body></html>\n"
    )
    path = out / "report.html"
    path.write_text(doc)
    return path


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
