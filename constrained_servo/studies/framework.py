"""One study framework: a study is a declaration, one runner runs them all.

A :class:`Study` declares its options, its trials (a list of small picklable tasks built
from the options and the seed, and one module-level function that runs a task: a pure
function of it), its summary (dict for ``summary.json``, intervals included), its report
(tables, figures, sentences computed from the numbers) and its claims (verdicts on the
paper's statements, for ``study all``). :func:`execute` owns the rest: the common options
(``--positions --seed --out --workers --scheduler --no-progress --force --quick --robot``),
checking every option before any trial runs, the local pool or Dask
(:class:`~constrained_servo.studies.parallel.TrialRunner`), the tqdm bar, and writing
``summary.json`` and ``report.md``. A study module ends with ``STUDY = declare(__name__, ...)``
(its functions ``tasks``, ``summarize``, ``report``, ``claims``, ``headline`` become the hooks)
and ``main, build_parser = STUDY.main, STUDY.parser``.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from .._paths import check_output_dir
from .._text import PlainRawDescriptionHelpFormatter
from ..exceptions import InvalidInputError
from .common import Stopwatch, default_out, trial_seed, write_json
from .parallel import TrialRunner
from .report import Report
from .verdicts import (
    CHECK,
    CHECK_FAILED,
    MIN_BOOTSTRAP_N,
    NOT_RUN,
    NOT_TESTABLE,
    REPRODUCED,
    Ruling,
)
from .verdicts import VERDICTS as VERDICTS  # re-exported: the verdicts a claim can carry

#: The kinds of row: a claim of the paper, a check that follows from the setup (an
#: identity or a derivation makes it so), a result that is the project's own.
PAPER, CHECK_KIND, OWN = "paper", "check", "own"
KINDS = (PAPER, CHECK_KIND, OWN)


class Claim(NamedTuple):
    """One row of the results: a statement, our verdict, the number behind it, its n.

    Attributes:
        claim: The statement.
        verdict: One of :data:`VERDICTS` (or ``not run``, set by the suite).
        evidence: The sentence behind the verdict.
        n: The units (positions, pairs) it rests on.
        kind: :data:`PAPER`, :data:`CHECK_KIND` or :data:`OWN`.
        section: The paper's section (``5.2.3``, ``Remark 2``, ``Fig. 4``).
        paper: The paper's number as text, with its own sampling interval where the paper
            gives the spread (empty: the paper gives no number).
        value, low, high: The measured value and its 95 % interval (the rule's units).
        reference: The value the rule judged against (the paper's, the prediction).
        band_low, band_high: The band around ``reference`` (None: one-sided).
        scale: Factor from the rule's units to the displayed ones.
        unit: The displayed unit.
        figure: The figure that supports it (a file name in the study's folder).
        why: For a check, the identity or derivation that makes it so.
        quick: Judged in a ``--quick`` run.
    """

    claim: str
    verdict: str
    evidence: str
    n: int | None = None
    kind: str = PAPER
    section: str = ""
    paper: str = ""
    value: float | None = None
    low: float | None = None
    high: float | None = None
    reference: float | None = None
    band_low: float | None = None
    band_high: float | None = None
    scale: float = 1.0
    unit: str = ""
    figure: str = ""
    why: str = ""
    quick: bool = False

    @classmethod
    def ruled(
        cls,
        claim: str,
        ruling: Ruling,
        context: str = "",
        *,
        kind: str = PAPER,
        section: str = "",
        paper: str = "",
        figure: str = "",
        why: str = "",
        holds: tuple[str, ...] = (REPRODUCED, CHECK),
    ) -> Claim:
        """A claim judged by a :mod:`~constrained_servo.studies.verdicts` rule.

        Args:
            claim: The statement.
            ruling: The rule's verdict, evidence, n and interval.
            context: Appended to the evidence.
            kind: :data:`PAPER`, :data:`CHECK_KIND` or :data:`OWN`.
            section: The paper's section.
            paper: The paper's number (text).
            figure: The supporting figure's file name.
            why: A check's identity.
            holds: For a check, the rule's verdicts that mean the identity holds (the
                a-priori correction's "no practical effect" is ``contradicted``): they
                become ``check``; ``not testable`` stays; any other is ``check failed``.

        Raises:
            InvalidInputError: an unknown ``kind``.
        """
        if kind not in KINDS:
            raise InvalidInputError(f"claim kind must be one of {KINDS}, got {kind!r}")
        ev = ruling.evidence + (f"; {context}" if context else "")
        verdict = ruling.verdict
        if kind == CHECK_KIND and verdict != NOT_TESTABLE:
            verdict = CHECK if verdict in holds else CHECK_FAILED
        iv, band = ruling.measured, ruling.band
        return cls(
            claim,
            verdict,
            ev,
            ruling.n,
            kind=kind,
            section=section,
            paper=paper,
            value=None if iv is None else _num(iv.value),
            low=None if iv is None else _num(iv.low),
            high=None if iv is None else _num(iv.high),
            reference=_num(ruling.reference),
            band_low=None if band is None else _num(band.low),
            band_high=None if band is None else _num(band.high),
            scale=ruling.scale,
            unit=ruling.unit,
            figure=figure,
            why=why,
        )

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Claim:
        """A claim from its ``summary.json`` form (older summaries: the first four fields)."""
        return cls(**{k: d[k] for k in cls._fields if k in d})

    @property
    def numeric(self) -> bool:
        """Whether it has a finite measured interval."""
        v = (self.value, self.low, self.high)
        return all(x is not None and math.isfinite(x) for x in v)

    def measured_text(self, digits: int = 3) -> str:
        """``v [lo, hi] unit`` in the displayed units, or ``-``."""
        if not self.numeric:
            return "-"
        f = lambda x: f"{float(x) * self.scale:.{digits}g}"  # noqa: E731
        u = f" {self.unit}" if self.unit else ""
        return f"{f(self.value)} [{f(self.low)}, {f(self.high)}]{u}"

    def judged_quick(self) -> Claim:
        """This claim as a ``--quick`` run gives it: marked quick, and ``not testable``
        (n too small) below :data:`~constrained_servo.studies.verdicts.MIN_BOOTSTRAP_N`
        units, where its interval is no basis for a verdict. A row that did not run stays
        as it is."""
        if self.verdict == NOT_RUN:
            return self
        if self.n is not None and self.n < MIN_BOOTSTRAP_N and self.verdict != NOT_TESTABLE:
            return self._replace(
                verdict=NOT_TESTABLE,
                evidence=f"quick run, n = {self.n}: n too small (fewer than "
                f"{MIN_BOOTSTRAP_N}; the rule alone would say {self.verdict!r}): " + self.evidence,
                quick=True,
            )
        return self._replace(quick=True)


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


@dataclass(frozen=True)
class Option:
    """A study-specific command-line option, with its range.

    Attributes:
        flag: ``--name``.
        type: ``int``, ``float``, ``str`` or ``bool`` (a ``store_true`` switch).
        default: Default value.
        help: Help text (the default is appended).
        low: Smallest valid value (each element for lists).
        high: Largest valid value.
        nargs: argparse ``nargs`` (e.g. ``"+"``).
        choices: Valid values.
        quick: Value under ``--quick`` (None: the default).
    """

    flag: str
    type: type
    default: Any
    help: str
    low: float | None = None
    high: float | None = None
    nargs: int | str | None = None
    choices: tuple[Any, ...] | None = None
    quick: Any = None

    @property
    def dest(self) -> str:
        """The attribute name in the parsed namespace."""
        return self.flag.lstrip("-").replace("-", "_")


def goal_noise_option(default: float = 1.0) -> Option:
    """``--goal-noise``: the Gaussian error on s* [px]."""
    return Option("--goal-noise", float, default, "Gaussian error on s* [px]", low=0.0, high=50.0)


def noise_option(default: float) -> Option:
    """``--noise``: the measurement noise on s [px]."""
    return Option("--noise", float, default, "measurement noise on s [px]", low=0.0, high=50.0)


def steps_option(default: int, quick: int) -> Option:
    """``--steps``: the (maximum) control cycles per run."""
    return Option(
        "--steps", int, default, "max control cycles per run", low=1, high=100000, quick=quick
    )


@dataclass
class Context:
    """What a study's functions see: parsed options and where to write."""

    study: Study
    args: argparse.Namespace
    out: Path

    @property
    def seed(self) -> int:
        """The study seed."""
        return int(self.args.seed)

    @property
    def positions(self) -> int:
        """Number of rig positions."""
        return int(self.args.positions)

    @property
    def robot(self) -> str:
        """Robot name or TOML path."""
        return str(self.args.robot)

    def seed_of(self, *keys: int) -> int:
        """A trial seed derived from the study seed and integer keys."""
        return trial_seed(self.seed, *keys)

    def __getattr__(self, name: str) -> Any:  # the study's own options
        args = self.__dict__.get("args")
        if args is not None and hasattr(args, name):
            return getattr(args, name)
        raise AttributeError(name)


@dataclass(frozen=True)
class Study:
    """A study, declared.

    Attributes:
        name: CLI name (``calibration``).
        title: Report title.
        description: ``--help`` text.
        positions: Default number of rig positions.
        quick_positions: Positions under ``--quick``.
        options: The study's own options.
        tasks: ``tasks(ctx) -> list`` of picklable trial specs (seeded, deterministic).
        trial: Module-level ``trial(task) -> result`` (a pure function of the task).
        summarize: ``summarize(ctx, results) -> dict`` (``summary.json``, intervals included).
        report: ``report(ctx, summary, results, rep)`` adds tables, figures and sentences.
        claims: ``claims(summary) -> list[Claim]`` for ``study all``.
        headline: ``headline(summary) -> str``, the line printed at the end.
        refine: ``refine(ctx, results) -> list`` of more tasks, built from the first
            batch's results (a parameter fitted on them, then tested on new trials); they
            run on the same pool and their results follow the first batch's. None: one batch.
    """

    name: str
    title: str
    description: str
    positions: int
    quick_positions: int
    options: tuple[Option, ...]
    tasks: Callable[[Context], list[Any]]
    trial: Callable[[Any], Any]
    summarize: Callable[[Context, list[Any]], dict[str, Any]]
    report: Callable[[Context, dict[str, Any], list[Any], Report], None]
    claims: Callable[[dict[str, Any]], list[Claim]] = field(default=lambda s: [])
    headline: Callable[[dict[str, Any]], str] = field(default=lambda s: "")
    refine: Callable[[Context, list[Any]], list[Any]] | None = None

    @property
    def module(self) -> str:
        """Folder-friendly name (``constrained_vs_stacked``)."""
        return self.name.replace("-", "_")

    def main(self, argv: Sequence[str] | None = None) -> int:
        """Run from the command line; returns the exit status."""
        return execute(self, argv).status

    def parser(self) -> StudyParser:
        """The study's command-line parser (common options and its own)."""
        return build_parser(self)


#: The functions :func:`declare` takes from a study module, by name.
HOOKS = ("tasks", "summarize", "report", "claims", "headline", "refine")


def declare(module: str, **fields: Any) -> Study:
    """A :class:`Study` whose hooks are the module's functions of the same names.

    Args:
        module: ``__name__`` of the study module; its functions ``tasks``, ``summarize``,
            ``report`` and, if defined, ``claims`` and ``headline`` become the hooks, and its
            docstring the ``--help`` text unless ``description`` is given.
        **fields: The other :class:`Study` fields (``name``, ``title``, ``positions``, ...).

    Returns:
        The declaration.
    """
    mod = sys.modules[module]
    for hook in HOOKS:
        if hook not in fields and hasattr(mod, hook):
            fields[hook] = getattr(mod, hook)
    fields.setdefault("description", mod.__doc__ or "")
    fields.setdefault("options", ())
    return Study(**fields)


class StudyParser(argparse.ArgumentParser):
    """argparse whose errors raise :class:`InvalidInputError` (one line, no usage dump)."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        raise InvalidInputError(f"{self.prog}: {message}")


def build_parser(study: Study) -> StudyParser:
    """The study's parser: common options, then its own."""
    p = StudyParser(
        prog=f"constrained-servo study {study.name}",
        description=study.description,
        formatter_class=PlainRawDescriptionHelpFormatter,
    )
    folder = default_out(study.name)
    p.add_argument(
        "--out",
        type=Path,
        default=folder,
        help=f"output folder (default {folder}); a non-empty one needs --force",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of rigs and noise (default 0)")
    p.add_argument(
        "--positions",
        type=int,
        default=None,
        help=f"number of rig positions (default {study.positions}; "
        f"{study.quick_positions} with --quick)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="Dask scheduler address (tcp://host:port), or 'local' for a loopback "
        "LocalCluster; default: a local process pool",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local worker processes (default: all cores; 1 = serial)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--force", action="store_true", help="overwrite the files of a non-empty --out folder"
    )
    p.add_argument("--quick", action="store_true", help="small sizes (tests, smoke runs)")
    p.add_argument("--robot", default="panda", help="robot name or TOML path (default panda)")
    for o in study.options:
        if o.type is bool:
            p.add_argument(o.flag, action="store_true", help=o.help)
            continue
        extra = f" (default {o.default}" + (
            f"; {o.quick} with --quick)" if o.quick is not None else ")"
        )
        p.add_argument(
            o.flag, type=o.type, default=None, nargs=o.nargs, choices=o.choices, help=o.help + extra
        )
    return p


def parse_options(study: Study, argv: Sequence[str] | None) -> argparse.Namespace:
    """Parsed and checked options (defaults resolved, ``--quick`` applied).

    Raises:
        InvalidInputError: a wrong type, a value out of range, an unusable output folder.
    """
    args = build_parser(study).parse_args(None if argv is None else list(argv))
    if args.positions is None:
        args.positions = study.quick_positions if args.quick else study.positions
    _check(f"{study.name}: --positions", args.positions, 1, None)
    if args.workers is not None:
        _check(f"{study.name}: --workers", args.workers, 1, None)
    for o in study.options:
        v = getattr(args, o.dest)
        if o.type is bool:
            continue
        if v is None:
            v = o.quick if (args.quick and o.quick is not None) else o.default
            setattr(args, o.dest, v)
        for x in v if isinstance(v, (list, tuple)) else [v]:
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                _check(f"{study.name}: {o.flag}", x, o.low, o.high)
    check_out_folder(args.out, args.force, study.name)
    return args


def _check(name: str, value: float, low: float | None, high: float | None) -> None:
    ok = value == value and value not in (float("inf"), float("-inf"))
    if not ok or (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        raise InvalidInputError(f"{name} must be in [{lo}, {hi}], got {value}")


def check_out_folder(out: Path, force: bool, name: str) -> None:
    """Refuse a file, an unwritable folder, or a non-empty folder without ``--force``."""
    out = check_output_dir(out, f"{name}: --out", force=force)
    try:  # root passes os.access: create the folder and a probe file for real
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as e:
        raise InvalidInputError(
            f"{name}: output folder {str(out)!r} is not writable ({e.strerror})"
        ) from e


class StudyResult(NamedTuple):
    """What :func:`execute` wrote."""

    status: int
    summary: dict[str, Any]
    out: Path
    claims: list[Claim]


def execute(study: Study, argv: Sequence[str] | None = None) -> StudyResult:
    """Check the options, run the trials, write ``summary.json`` and ``report.md``."""
    args = parse_options(study, argv)
    clock = Stopwatch()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(study, args, out)
    tasks = study.tasks(ctx)
    with TrialRunner(args.scheduler, args.workers, not args.no_progress) as run:
        results = run.map(study.trial, tasks, desc=f"{study.name}: trials")
        if study.refine is not None:
            more = study.refine(ctx, results)
            tasks = [*tasks, *more]
            results = [*results, *run.map(study.trial, more, desc=f"{study.name}: stage 2")]
        where = run.description
    t_trials = clock.elapsed
    summary: dict[str, Any] = {
        "study": study.name,
        "seed": ctx.seed,
        "positions": ctx.positions,
        "robot": ctx.robot,
        "quick": bool(args.quick),
    }
    summary.update(study.summarize(ctx, results))
    summary["executor"] = where
    summary["trials"] = len(tasks)
    rep = Report(out, study.title)
    study.report(ctx, summary, results, rep)
    claims = study.claims(summary)
    if args.quick:
        claims = [c.judged_quick() for c in claims]
    if claims:
        rep.heading("Claims, checks and own results tested here")
        rep.table(
            ["kind", "claim", "section", "paper", "measured", "verdict", "evidence", "n"],
            [
                [
                    c.kind,
                    c.claim,
                    c.section or "-",
                    c.paper or "-",
                    c.measured_text(),
                    c.verdict + (" (quick)" if c.quick else ""),
                    c.evidence,
                    "-" if c.n is None else str(c.n),
                ]
                for c in claims
            ],
        )
    rep.text(f"Trials ran on: {where}; {len(tasks)} trials in {t_trials:.1f} s.")
    rep.write()
    summary["claims"] = [c._asdict() for c in claims]
    summary["timing_s"] = {"trials": t_trials, "total": clock.elapsed}
    write_json(out / "summary.json", summary)
    line = study.headline(summary)
    print(
        f"{study.name}: {line}{'; ' if line else ''}{clock.elapsed:.1f} s; "
        f"report: {out / 'report.md'}"
    )
    return StudyResult(0, summary, out, claims)
