"""``constrained-servo study all``: every study into ``DIR/NAME/``, one index and one HTML report.

``DIR/index.md`` starts with a scoreboard (rows per verdict), then three tables: the paper's
claims (with the paper's section and number), the checks that follow from the setup (with
the identity that makes them so), and the project's own results. Each row gives the
measured value with its 95 % interval, the verdict (one of
:data:`~constrained_servo.studies.verdicts.VERDICTS`: reproduced, reproduced qualitatively,
magnitude contradicted, contradicted, not testable, check, check failed; or *not run*), the
evidence and n, every verdict computed from the summaries by the rules of
:mod:`~constrained_servo.studies.verdicts`. ``DIR/report.html`` leads with the same
scoreboard, a forest plot and the three tables (badges, thumbnails), then every study's
report, figures inlined as base64 PNG: one file to open offline.

``--quick`` runs every study at small sizes (the ``QUICK`` sizes below) and still judges:
each verdict is marked quick with its n, and a row resting on fewer than 20 units says
"n too small" (not testable) instead.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .._paths import check_output_dir
from .._text import PlainRawDescriptionHelpFormatter
from ..exceptions import InvalidInputError
from . import STUDIES, run_study
from .common import Stopwatch
from .framework import Claim, StudyParser
from .verdicts import MIN_BOOTSTRAP_N, NOT_RUN, STATES

#: Sizes of ``study all`` (default and ``--quick``) for the studies whose own defaults are
#: larger than the 10-minute budget of the whole suite on two cores allows. The quick sizes
#: give n >= 20 (a verdict) where a unit is cheap (mono-vs-stereo, constrained-vs-stacked:
#: 20 positions; basins: 7 pairs x 3 levels) and the smallest run elsewhere.
SIZES: dict[str, tuple[list[str], list[str]]] = {
    "mono-vs-stereo": (
        ["--sweep-positions", "20"],
        ["--quick", "--positions", "20", "--no-sweep", "--steps", "40"],
    ),
    "smoothness": (["--positions", "30"], ["--quick", "--positions", "3", "--steps", "60"]),
    "constrained-vs-stacked": (
        ["--positions", "30"],
        ["--quick", "--positions", "20", "--steps", "40", "--large-noise", "2"],
    ),
    "closed-form-vs-qp": ([], ["--quick", "--positions", "10", "--steps", "150"]),
    "calibration": ([], ["--quick"]),
    "latency": ([], ["--quick"]),
    "under-constrained": ([], ["--quick", "--positions", "1", "--steps", "60"]),
    "images": ([], ["--quick", "--positions", "1"]),
    "basins": (["--pairs", "25"], ["--quick", "--pairs", "7"]),
    "rotations": ([], ["--quick"]),
    "target": ([], ["--quick"]),
    "error-model": ([], ["--quick"]),
}

#: What each study's ``--quick`` size leaves out against ``study all`` at its defaults
#: (said at the start of a quick run and in ``--help``).
QUICK_LEAVES_OUT: dict[str, str] = {
    "mono-vs-stereo": "the baseline / distance / goal-noise sweep, 79 of the 99 positions, "
    "cycles beyond 40",
    "smoothness": "27 of the 30 positions (its rows: n too small), cycles beyond 60, the noise "
    "sweep's levels other than 0.05 and 1 px and 7 of its 10 positions",
    "constrained-vs-stacked": "10 of the 30 positions, cycles beyond 40; large noise 2 px only",
    "closed-form-vs-qp": "cycles beyond 150",
    "calibration": "37 of the 40 positions and most error levels (its rows: n too small)",
    "latency": "4 of the 6 positions and most latencies (its rows: n too small)",
    "under-constrained": "9 of the 10 positions, cycles beyond 60 (its rows: n too small)",
    "images": "29 of the 30 rendered positions and the extra conditions (n too small)",
    "basins": "18 of the 25 pairs per level and most levels",
    "error-model": "93 of the 99 fit positions and 91 of the 99 prediction positions "
    "(n too small), cycles beyond 40",
}


def quick_plan(names: Sequence[str]) -> str:
    """What ``study all --quick`` runs and what it leaves out, one line per study."""
    lines = [
        f"study all --quick: {len(names)} studies at small sizes; a verdict on fewer than "
        f"{MIN_BOOTSTRAP_N} units reads 'not testable (n too small)'."
    ]
    for n in names:
        flags = " ".join(SIZES.get(n, ([], []))[1]) or "its defaults"
        lines.append(f"  {n}: {flags} (leaves out: {QUICK_LEAVES_OUT.get(n, 'nothing named')})")
    not_run = [n for n in STUDIES if n not in names]
    if not_run:
        lines.append(f"  not run: {', '.join(not_run)}")
    return "\n".join(lines)


def build_parser() -> StudyParser:
    """Options of ``study all``."""
    p = StudyParser(
        prog="constrained-servo study all",
        description=(__doc__ or "").replace("``", "")
        + "\n"
        + quick_plan([n for n in STUDIES if n in SIZES]),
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
        "--report-only",
        action="store_true",
        help="run nothing: rebuild index.md and report.html from the summaries in --out "
        "(a missing or corrupt summary.json is named as not run)",
    )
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
    if args.report_only:
        return rebuild(Path(args.out), names)
    out = check_output_dir(args.out, "study all: --out", force=args.force)
    for n in names:  # fail before any trial runs
        check_output_dir(out / n.replace("-", "_"), f"study all: {n}", force=args.force)
    clock = Stopwatch()
    timings: dict[str, float] = {}
    failed: dict[str, str] = {}
    if args.quick:
        print(quick_plan(names), flush=True)
    for n in names:
        sub = out / n.replace("-", "_")
        own = ["--out", str(sub), "--seed", str(args.seed)]
        own += ["--no-progress"] if args.no_progress else []
        own += ["--force"] if args.force else []
        own += ["--workers", str(args.workers)] if args.workers else []
        own += ["--scheduler", args.scheduler] if args.scheduler else []
        t = Stopwatch()
        try:
            run_study(n, own + SIZES[n][1 if args.quick else 0])
        except InvalidInputError:
            raise
        except Exception as e:  # one study's failure is named in the report, the rest run
            failed[n] = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
            print(f"study all: {n} failed ({failed[n]}); continuing", flush=True)
        timings[n] = t.elapsed
    summaries, unreadable = load_summaries(out, [n for n in names if n not in failed])
    unreadable.update({n: f"failed: {why}" for n, why in failed.items()})
    claims = collect_claims(summaries, unreadable, list(SIZES))
    if args.quick:  # every row of a quick suite, whatever its study's own flag says
        claims = [(n, c.judged_quick()) for n, c in claims]
    write_index(out, summaries, claims, timings, clock.elapsed, quick=args.quick)
    write_html(out, summaries, claims, timings, quick=args.quick)
    board = ", ".join(f"{v} {k}" for v, k in verdict_counts(claims).items() if k)
    print(
        f"study all{' (quick: verdicts marked quick)' if args.quick else ''}: {len(names)} "
        f"studies in {clock.elapsed:.0f} s; {board}; {out / 'index.md'}, {out / 'report.html'}"
        + (f"; FAILED: {', '.join(failed)}" if failed else "")
    )
    return 1 if failed else 0


def rebuild(out: Path, names: Sequence[str]) -> int:
    """``--report-only``: ``index.md`` and ``report.html`` from the summaries already in
    ``out`` (a study folder absent altogether is not run; one without a readable
    ``summary.json`` is not run, unreadable)."""
    if not out.is_dir():
        raise InvalidInputError(f"study all: --out {str(out)!r} is not a folder of results")
    present = [n for n in names if (out / n.replace("-", "_")).is_dir()]
    summaries, unreadable = load_summaries(out, present)
    quick = any(bool(s.get("quick")) for s in summaries.values())
    timings = {}
    for n, s in summaries.items():
        t = s.get("timing_s", {})
        timings[n] = float(t.get("total", float("nan"))) if isinstance(t, dict) else float("nan")
    claims = collect_claims(summaries, unreadable, list(SIZES))
    if quick:
        claims = [(n, c.judged_quick()) for n, c in claims]
    total = sum(v for v in timings.values() if v == v)
    write_index(out, summaries, claims, timings, total, quick=quick)
    write_html(out, summaries, claims, timings, quick=quick)
    print(f"study all --report-only: {out / 'index.md'}, {out / 'report.html'}")
    return 0


def load_summaries(
    out: Path, names: Sequence[str]
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Each study's ``summary.json`` under ``out``, and the reason for each one that could
    not be read (missing, corrupt, not an object): never an exception."""
    good: dict[str, dict[str, Any]] = {}
    bad: dict[str, str] = {}
    for n in names:
        path = out / n.replace("-", "_") / "summary.json"
        try:
            s = json.loads(path.read_text())
        except FileNotFoundError:
            bad[n] = f"no {path.name} in {path.parent.name}/"
            continue
        except (OSError, UnicodeDecodeError, ValueError) as e:
            bad[n] = f"corrupt {path.name}: {str(e).splitlines()[0][:120]}"
            continue
        if not isinstance(s, dict) or not isinstance(s.get("claims", []), list):
            bad[n] = f"{path.name} is not a study summary (an object with a list of claims)"
            continue
        good[n] = s
    return good, bad


def _claim(d: object) -> Claim | None:
    if not isinstance(d, dict) or not all(k in d for k in ("claim", "verdict", "evidence")):
        return None
    try:
        return Claim.from_json(d)
    except TypeError:
        return None


def collect_claims(
    summaries: dict[str, dict[str, Any]],
    unreadable: dict[str, str] | None = None,
    expected: Sequence[str] = (),
) -> list[tuple[str, Claim]]:
    """Every row (paper claims, checks, own results), each with our verdict, from the
    studies' summaries; a study whose summary is unreadable is one row "not run
    (unreadable: reason)", a study of ``expected`` (and the images study) that did not run
    one row "not run"."""
    out: list[tuple[str, Claim]] = []
    for n, s in summaries.items():
        rows = [_claim(c) for c in s.get("claims", [])]
        if s.get("quick"):  # a quick run's rows, as its rules judge them (idempotent)
            rows = [c if c is None else c.judged_quick() for c in rows]
        out += [(n, c) for c in rows if c is not None]
        if any(c is None for c in rows):
            out.append(
                (
                    n,
                    Claim(
                        f"the {n} study's claims",
                        NOT_RUN,
                        "not run (unreadable: a claim without claim/verdict/evidence)",
                        None,
                    ),
                )
            )
    for n, why in (unreadable or {}).items():
        text = why if why.startswith("failed: ") else f"unreadable: {why}"
        out.append((n, Claim(f"the {n} study's claims", NOT_RUN, f"not run ({text})", None)))
    for n in expected:
        if n != "images" and n not in summaries and n not in (unreadable or {}):
            out.append(
                (n, Claim(f"the {n} study's claims", NOT_RUN, "not run: not part of this run"))
            )
    if "images" not in summaries and "images" not in (unreadable or {}):
        out.append(
            (
                "images",
                Claim(
                    "Detected features from rendered images: left/right "
                    "asymmetry, larger monocular variances, pose-flip peaks",
                    NOT_RUN,
                    "not run: the images study was not part of this run",
                    None,
                ),
            )
        )
    return out


def verdict_counts(claims: Sequence[tuple[str, Claim]]) -> dict[str, int]:
    """Rows per state (every verdict and "not run", zeros kept), in :data:`STATES` order."""
    out = dict.fromkeys(STATES, 0)
    for _, c in claims:
        out[c.verdict] = out.get(c.verdict, 0) + 1
    return out


def reconcile_sentence(summaries: dict[str, dict[str, Any]]) -> str:
    """Why constrained-vs-stacked bounds the law difference far below the millimetre while
    the calibration study finds tenths of a millimetre with an estimated F (computed from
    both summaries; empty unless both ran)."""
    try:
        return _reconcile(summaries)
    except (KeyError, TypeError, ValueError, IndexError, StopIteration):  # an old summary
        return ""


def _reconcile(summaries: dict[str, dict[str, Any]]) -> str:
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
        try:
            line = importlib.import_module(f"{__package__}.{module}").STUDY.headline(s)
        except (KeyError, TypeError, ValueError, IndexError) as e:  # an old or partial summary
            return f"- (no headline: the summary lacks {e})"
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
    "(*check failed* otherwise). *not run*: no verdict, the study did not run or its "
    "summary is unreadable. n: the units (positions, pairs) the verdict rests on."
)

#: The three tables of the index and the report: kind -> heading.
KIND_TABLES = {
    "paper": "The paper's claims",
    "check": "Checks that follow from the setup",
    "own": "The project's own results",
}


def _verdict_cell(c: Claim) -> str:
    return c.verdict + (" (quick)" if c.quick else "")


def _rows_md(kind: str, claims: Sequence[tuple[str, Claim]]) -> str:
    from .report import md_table

    head = ["study", "claim", "section", "paper's number", "measured [95 % CI]", "verdict", "n"]
    head += ["identity"] if kind == "check" else []
    head += ["figure", "evidence"]
    rows = []
    for n, c in claims:
        folder = n.replace("-", "_")
        r = [n, c.claim, c.section or "-", c.paper or "-", c.measured_text(), _verdict_cell(c)]
        r += ["-" if c.n is None else str(c.n)]
        r += [c.why or "-"] if kind == "check" else []
        r += [f"[{c.figure}]({folder}/{c.figure})" if c.figure else "-", c.evidence]
        rows.append(r)
    return md_table(head, rows) if rows else "none"


def scoreboard_md(claims: Sequence[tuple[str, Claim]]) -> str:
    """The scoreboard of ``index.md``: one row per state, its count."""
    from .report import md_table

    return md_table(["verdict", "rows"], [[v, str(k)] for v, k in verdict_counts(claims).items()])


def write_index(
    out: Path,
    summaries: dict[str, dict[str, Any]],
    claims: list[tuple[str, Claim]],
    timings: dict[str, float],
    total: float,
    quick: bool = False,
) -> Path:
    """``DIR/index.md``: the scoreboard, then one table per kind of row; a ``quick`` run
    says so at the top, and its verdicts are marked quick."""
    from .report import md_table

    if quick:
        claims = [(n, c.judged_quick()) for n, c in claims]
    title = "# Studies: every result and the paper's claims"
    banner: list[str] = []
    if quick:
        title = "# Studies (quick run): every result and the paper's claims"
        banner = [
            (
                "**Quick run** (`study all --quick`): small sizes for tests and smoke runs. "
                "Every verdict is marked *(quick)* with its n; a row on fewer than "
                f"{MIN_BOOTSTRAP_N} units is *not testable* (n too small). Run "
                "`constrained-servo study all` without `--quick` for the full sizes."
            ),
            "",
        ]
    not_run = [k for k in STUDIES if k not in summaries]
    lines = [
        title,
        "",
        *banner,
        f"Ran {len(summaries)} studies in {total:.0f} s. Not run: "
        + (", ".join(f"`{k}`" for k in not_run) or "none")
        + ".",
        "",
        "## Scoreboard",
        "",
        scoreboard_md(claims),
        "",
    ]
    for kind, heading in KIND_TABLES.items():
        mine = [(n, c) for n, c in claims if c.kind == kind]
        lines += [f"## {heading}", "", _rows_md(kind, mine), ""]
    lines += [VERDICT_RULES, ""]
    rs = reconcile_sentence(summaries)
    lines += [rs, ""] if rs else []
    lines += [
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


def write_html(
    out: Path,
    summaries: dict[str, dict[str, Any]],
    claims: list[tuple[str, Claim]],
    timings: dict[str, float],
    quick: bool = False,
) -> Path:
    """``DIR/report.html``: self-contained, the verdicts first (see
    :mod:`~constrained_servo.studies.results_html`), then every study's report."""
    from . import results_html

    if quick:
        claims = [(n, c.judged_quick()) for n, c in claims]
    rows = [(n, _headline(s), f"{timings.get(n, float('nan')):.0f}") for n, s in summaries.items()]
    not_run = [k for k in STUDIES if k not in summaries]
    pre = [
        f"{len(summaries)} studies. Not run: {', '.join(not_run) or 'none'}.",
        reconcile_sentence(summaries),
    ]
    title = "constrained_servo studies" + (" (quick run)" if quick else "")
    return results_html.write_html(
        out, summaries, claims, rows, title=title, preamble=pre, rules=VERDICT_RULES, quick=quick
    )


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
