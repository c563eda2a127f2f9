r"""Verdict rules that can fail: equivalence bands, two one-sided tests, direction checks.

A claim of the paper is judged from an interval, never from a point estimate, and a wider
interval never makes a claim easier to pass:

* **A value** (the paper's 2.30 ratio): ``reproduced`` when the whole 95 % interval lies
  inside an equivalence band declared for the claim (:func:`relative_band`, e.g. ±25 % of
  2.30); ``magnitude contradicted`` when it misses the band entirely but excludes the null
  value on the paper's side (the direction holds, the paper's size does not);
  ``reproduced qualitatively`` when it meets the band without lying inside it and excludes
  the null on the paper's side (e.g. a ratio above 1); ``contradicted`` when it excludes
  the null on the other side, or (no null) misses the band entirely; otherwise
  ``not testable`` (too wide to decide).
* **An equality** (constrained = stacked): two one-sided tests (TOST) against a practical
  margin: ``reproduced`` when both reject at 5 % (the 90 % interval of the mean difference
  inside ±margin), ``contradicted`` when the 95 % interval lies outside ±margin, otherwise
  ``not testable``.
* **A direction** (the right camera worse than the left): every claim declares a practical
  margin (a difference smaller than it is none): ``reproduced qualitatively`` when the
  interval lies beyond null ± margin on the claimed side, ``contradicted`` when it excludes
  the null on the other side or lies inside null ± margin (no practical difference),
  otherwise ``not testable``.
* **An effect** (the goal correction improves the result; eq. 9 beats eq. 4): a benefit
  must exceed a practical margin (:func:`effect_verdict`): ``reproduced qualitatively`` when
  the 95 % interval lies beyond it on the claimed side, ``contradicted`` when TOST shows the
  effect is smaller than the margin or the interval excludes 0 on the other side.
* **A distribution** (the 3-D error norm is χ²₃): :func:`fit_verdict` combines a
  goodness-of-fit test with the interval of a free shape parameter: ``reproduced`` when the
  test does not reject *and* the shape's 95 % interval lies inside the band declared around
  the model's shape; ``contradicted`` when the test rejects or the interval misses the band;
  otherwise ``not testable`` (not rejected, but too few data to show the shape).
* **A check**: a claim that follows from the setup by construction (2-D error of stereo
  larger under i.i.d. goal noise) is labelled ``check`` when the whole interval lies inside
  the prediction's band and ``check failed`` when not (a wider interval never passes more
  easily), with the prediction beside the measurement.
* **A proportion**: :func:`wilson` (a Wilson score interval, clipped to [0, 1] and containing
  its estimate); two proportions from independent samples by :func:`proportion_difference`
  (Newcombe's hybrid score), from paired runs (the same start/goal pairs) by
  :func:`paired_proportion_difference` (Newcombe's method 10) and :func:`mcnemar` (exact).

Every rule returns a :class:`Ruling`: the verdict, the sentence behind it and the sample size;
:func:`combine` makes one verdict (the least favourable) of a claim's several conditions.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats as sps

from ..exceptions import InvalidInputError
from .stats import Interval

REPRODUCED = "reproduced"
QUALITATIVE = "reproduced qualitatively"
CONTRADICTED = "contradicted"
#: The interval misses the paper's band, on the paper's side of no effect.
MAGNITUDE_CONTRADICTED = "magnitude contradicted"
NOT_TESTABLE = "not testable"
CHECK = "check"
CHECK_FAILED = "check failed"
#: Every verdict a claim can carry.
VERDICTS = (
    REPRODUCED,
    QUALITATIVE,
    MAGNITUDE_CONTRADICTED,
    CONTRADICTED,
    NOT_TESTABLE,
    CHECK,
    CHECK_FAILED,
)
#: Not a verdict: the state of a row whose study did not run (or whose summary is
#: unreadable), kept apart from "not testable" (ran, too wide to decide).
NOT_RUN = "not run"
#: Every state a row of ``study all`` can show: a verdict, or not run.
STATES = (*VERDICTS, NOT_RUN)
#: Fewest units for which a bootstrap interval is printed (fewer: "n too small").
MIN_BOOTSTRAP_N = 20


class Band(NamedTuple):
    """An equivalence band ``[low, high]`` around a claimed value."""

    low: float
    high: float

    def contains(self, iv: Interval) -> bool:
        """Whether the whole interval lies inside the band."""
        return bool(self.low <= iv.low and iv.high <= self.high)

    def misses(self, iv: Interval) -> bool:
        """Whether the interval and the band do not meet."""
        return bool(iv.high < self.low or iv.low > self.high)

    def text(self, digits: int = 3, scale: float = 1.0) -> str:
        """``[low, high]``."""
        return f"[{self.low * scale:.{digits}g}, {self.high * scale:.{digits}g}]"


class Ruling(NamedTuple):
    """A verdict, the sentence behind it and the number of units it rests on.

    Attributes:
        verdict: One of :data:`VERDICTS`.
        evidence: The sentence behind it.
        n: The units (positions, pairs) it rests on.
        measured: The interval the rule judged (None: no interval).
        reference: The value it was judged against (the paper's, the prediction, the
            margin's edge).
        band: The band around ``reference`` (None: a one-sided rule).
        scale: Factor from the interval's units to the displayed ones (1e3: m to mm).
        unit: The displayed unit.
    """

    verdict: str
    evidence: str
    n: int | None = None
    measured: Interval | None = None
    reference: float | None = None
    band: Band | None = None
    scale: float = 1.0
    unit: str = ""


def relative_band(value: float, fraction: float) -> Band:
    """``value`` ± ``fraction`` · |value|.

    Raises:
        InvalidInputError: unless ``fraction`` is positive and finite.
    """
    check_band(fraction, "equivalence band")
    half = abs(value) * fraction
    return Band(value - half, value + half)


def check_band(width: float, name: str = "equivalence band") -> float:
    """``width`` if it is a positive finite number.

    Raises:
        InvalidInputError: otherwise (one line, names the option).
    """
    if not (isinstance(width, (int, float)) and math.isfinite(width) and width > 0):
        raise InvalidInputError(f"{name} must be a positive number, got {width!r}")
    return float(width)


def _finite(iv: Interval) -> bool:
    return bool(np.isfinite(iv.value) and np.isfinite(iv.low) and np.isfinite(iv.high))


def _untestable(iv: Interval, n: int | None) -> Ruling | None:
    if n is not None and n < 2:
        return Ruling(NOT_TESTABLE, f"n = {n}: no interval", n)
    if not _finite(iv):
        return Ruling(NOT_TESTABLE, "no finite interval (n too small or a degenerate sample)", n)
    return None


def _check_direction(expected: int) -> None:
    if expected not in (1, -1):
        raise InvalidInputError(f"expected direction must be +1 or -1, got {expected!r}")


def _side(iv: Interval, null: float) -> int:
    """+1 / -1 when the interval excludes ``null`` above / below it, 0 when it contains it."""
    return 1 if iv.low > null else -1 if iv.high < null else 0


def value_verdict(
    iv: Interval,
    paper: float,
    band: Band,
    *,
    null: float | None = None,
    n: int | None = None,
    digits: int = 3,
    scale: float = 1.0,
    unit: str = "",
    reference: str = "the paper's",
) -> Ruling:
    """Judge a measured interval against the paper's value and its equivalence band.

    Args:
        iv: The measurement and its 95 % interval.
        paper: The paper's value.
        band: The equivalence band declared for the claim.
        null: The value of "no effect" (1 for a ratio, 0 for a difference), if the claim
            has a direction; the paper's value gives the side.
        n: Sample size (units: positions, pairs).
        digits, scale, unit: Formatting of the numbers.
        reference: Whose value ``paper`` is ("the theory's" for a model's prediction).
    """
    bad = _untestable(iv, n)
    if bad is not None:
        return bad
    return _value_ruling(iv, paper, band, null, n, digits, scale, unit, reference)._replace(
        measured=iv, reference=paper, band=band, scale=scale, unit=unit
    )


def _value_ruling(
    iv: Interval,
    paper: float,
    band: Band,
    null: float | None,
    n: int | None,
    digits: int,
    scale: float,
    unit: str,
    reference: str,
) -> Ruling:
    u = f" {unit}" if unit else ""
    ev = (
        f"measured {iv.text(digits, scale)}{u} against {reference} "
        f"{paper * scale:.{digits}g}{u}, band {band.text(digits, scale)}"
    )
    if band.contains(iv):
        return Ruling(REPRODUCED, ev + ": the interval lies inside the band", n)
    if null is not None:
        side, want = _side(iv, null), int(np.sign(paper - null))
        if side and side == want:
            if band.misses(iv):
                return Ruling(
                    MAGNITUDE_CONTRADICTED,
                    ev + f": misses the band, on {reference} side of {null * scale:g}",
                    n,
                )
            return Ruling(
                QUALITATIVE,
                ev + f": not inside the band, on {reference} side of {null * scale:g}",
                n,
            )
        if side:
            return Ruling(CONTRADICTED, ev + f": on the other side of {null * scale:g}", n)
    elif band.misses(iv):
        return Ruling(CONTRADICTED, ev + ": the interval misses the band", n)
    return Ruling(NOT_TESTABLE, ev + ": too wide to decide", n)


class Equivalence(NamedTuple):
    """Two one-sided tests of |mean difference| < margin."""

    mean: float
    p_value: float
    ci90: tuple[float, float]
    margin: float
    n: int

    @property
    def equivalent(self) -> bool:
        """Both one-sided tests reject at 5 %."""
        return bool(self.p_value < 0.05)


def tost(differences: ArrayLike, margin: float) -> Equivalence:
    r"""Two one-sided t-tests of :math:`-m < \mu < m` on paired differences.

    Raises:
        InvalidInputError: when the margin is not positive.
    """
    m = check_band(margin, "equivalence margin")
    d = np.asarray(differences, dtype=float).ravel()
    d = d[np.isfinite(d)]
    n = int(d.size)
    if n < 2:
        return Equivalence(float(d.mean()) if n else math.nan, math.nan, (math.nan, math.nan), m, n)
    mean = float(d.mean())
    se = float(d.std(ddof=1) / math.sqrt(n))
    if se == 0.0:  # a constant sample: the tests are exact
        p = 0.0 if abs(mean) < m else 1.0
        return Equivalence(mean, p, (mean, mean), m, n)
    lower = sps.ttest_1samp(d, -m, alternative="greater").pvalue
    upper = sps.ttest_1samp(d, m, alternative="less").pvalue
    t = float(sps.t.ppf(0.95, n - 1))
    return Equivalence(mean, float(max(lower, upper)), (mean - t * se, mean + t * se), m, n)


def equality_verdict(
    differences: ArrayLike,
    margin: float,
    iv95: Interval | None = None,
    *,
    digits: int = 3,
    scale: float = 1.0,
    unit: str = "",
) -> Ruling:
    """Judge "a = b" from paired differences a - b by TOST against ``margin``.

    ``iv95`` (the 95 % interval of the mean difference, e.g. a bootstrap) decides
    "contradicted": it lies outside ±margin. Without it the t interval is used.
    """
    eq = tost(differences, margin)
    if eq.n < 2:
        return Ruling(NOT_TESTABLE, f"n = {eq.n}: no test", eq.n)
    u = f" {unit}" if unit else ""
    f = lambda v: f"{v * scale:.{digits}g}"  # noqa: E731
    ev = (
        f"mean difference {f(eq.mean)}{u} (90 % CI {f(eq.ci90[0])}..{f(eq.ci90[1])}), "
        f"TOST against ±{f(margin)}{u}: p = {eq.p_value:.2g}"
    )
    if iv95 is None:
        t = float(sps.t.ppf(0.975, eq.n - 1))
        t95 = float(sps.t.ppf(0.95, eq.n - 1))
        half = (eq.ci90[1] - eq.ci90[0]) / 2 / t95 * t if math.isfinite(eq.ci90[0]) else math.nan
        iv95 = Interval(eq.mean, eq.mean - half, eq.mean + half)
    band = Band(-margin, margin)
    if eq.equivalent:
        return Ruling(
            REPRODUCED, ev + ": equal within the margin", eq.n, iv95, 0.0, band, scale, unit
        )
    if iv95.low > margin or iv95.high < -margin:
        verdict, why = CONTRADICTED, ": the 95 % interval lies outside the margin"
    else:
        verdict, why = NOT_TESTABLE, ": equivalence not shown, nor a difference beyond it"
    return Ruling(verdict, ev + why, eq.n, iv95, 0.0, band, scale, unit)


def direction_verdict(
    iv: Interval,
    null: float,
    expected: int,
    what: str,
    *,
    margin: float,
    n: int | None = None,
    digits: int = 3,
    scale: float = 1.0,
    unit: str = "",
) -> Ruling:
    """Judge a claimed direction: ``expected`` = +1 (above ``null``) or -1 (below), by more
    than the claim's practical ``margin`` (in the interval's units; a difference smaller
    than it is none).

    ``reproduced qualitatively`` when the 95 % interval lies beyond ``null`` ± ``margin``
    on the claimed side; ``contradicted`` when it excludes ``null`` on the other side, or
    lies inside ``null`` ± ``margin`` (no practical difference); otherwise ``not testable``.
    A consistent but tiny difference (0.17 [0.017, 0.55] peaks per run against a margin of
    1) is therefore no direction shown.

    Raises:
        InvalidInputError: unless ``margin`` is positive and finite and ``expected`` ±1.
    """
    m = check_band(margin, "practical margin")
    _check_direction(expected)
    bad = _untestable(iv, n)
    if bad is not None:
        return bad
    u = f" {unit}" if unit else ""
    f = lambda v: f"{v * scale:.{digits}g}"  # noqa: E731
    ev = (
        f"{what} {iv.text(digits, scale)}{u}, claimed {'above' if expected > 0 else 'below'} "
        f"{f(null + expected * m)}{u} ({f(null)} {'+' if expected > 0 else '-'} the margin "
        f"{f(m)}{u})"
    )
    edge = null + expected * m
    if (expected > 0 and iv.low > null + m) or (expected < 0 and iv.high < null - m):
        verdict, why = QUALITATIVE, ": beyond the margin, on the claimed side"
    elif _side(iv, null) == -expected:
        verdict, why = CONTRADICTED, f": excludes {f(null)} on the other side"
    elif null - m < iv.low and iv.high < null + m:
        verdict, why = CONTRADICTED, f": inside {f(null)} ± {f(m)}{u}, no practical difference"
    else:
        verdict, why = NOT_TESTABLE, ": neither a difference beyond the margin nor its absence"
    return Ruling(verdict, ev + why, n, iv, edge, None, scale, unit)


def check_verdict(
    iv: Interval,
    prediction: float,
    band: Band,
    why: str,
    *,
    n: int | None = None,
    digits: int = 3,
    scale: float = 1.0,
    unit: str = "",
) -> Ruling:
    """A claim that follows from the setup: the prediction beside the measurement."""
    bad = _untestable(iv, n)
    if bad is not None:
        return Ruling(CHECK_FAILED, bad.evidence, n)
    u = f" {unit}" if unit else ""
    ev = (
        f"predicted {prediction * scale:.{digits}g}{u} ({why}), measured "
        f"{iv.text(digits, scale)}{u}"
    )
    if not band.contains(iv):
        how = "misses" if band.misses(iv) else "is not inside"
        return Ruling(
            CHECK_FAILED,
            ev + f": the interval {how} the band {band.text(digits, scale)}",
            n,
            iv,
            prediction,
            band,
            scale,
            unit,
        )
    return Ruling(
        CHECK,
        ev + f", inside the band {band.text(digits, scale)}",
        n,
        iv,
        prediction,
        band,
        scale,
        unit,
    )


def fit_verdict(
    p_value: float,
    shape: Interval,
    band: Band,
    model: str,
    *,
    n: int | None = None,
    alpha: float = 0.05,
    digits: int = 3,
) -> Ruling:
    """Judge "the sample follows ``model``" from a goodness-of-fit p-value and the 95 %
    interval of a free shape parameter (e.g. the degrees of freedom of a free χ, which the
    model fixes at 3).

    A test that does not reject is not evidence of fit by itself (few data never reject):
    the model is ``reproduced`` only when, besides, the shape's interval lies inside
    ``band``.
    """
    bad = _untestable(shape, n)
    if bad is not None or not math.isfinite(p_value):
        return bad or Ruling(NOT_TESTABLE, "no goodness-of-fit p-value", n)
    ev = (
        f"{model}: goodness-of-fit p = {p_value:.2g}; free shape {shape.text(digits)} "
        f"against the model's band {band.text(digits)}"
    )
    if p_value < alpha:
        verdict, why = CONTRADICTED, f": the test rejects the model at {alpha:g}"
    elif band.misses(shape):
        verdict, why = CONTRADICTED, ": the shape's interval misses the band"
    elif band.contains(shape):
        verdict, why = REPRODUCED, ": not rejected, and the shape's interval lies inside the band"
    else:
        verdict, why = (
            NOT_TESTABLE,
            ": not rejected, but the shape's interval is too wide to show the fit",
        )
    centre = (band.low + band.high) / 2
    return Ruling(verdict, ev + why, n, shape, centre, band)


def interval_or_small(iv: Interval, n: int, digits: int = 3, scale: float = 1.0) -> str:
    """``v [lo, hi]``, or ``v (n too small)`` below :data:`MIN_BOOTSTRAP_N` units."""
    v = f"{iv.value * scale:.{digits}g}"
    if n < MIN_BOOTSTRAP_N:
        return f"{v} (n = {n}: n too small for an interval)"
    return f"{v} [{iv.low * scale:.{digits}g}, {iv.high * scale:.{digits}g}]"


def effect_verdict(
    differences: ArrayLike,
    margin: float,
    expected: int,
    what: str,
    iv95: Interval | None = None,
    *,
    digits: int = 3,
    scale: float = 1.0,
    unit: str = "",
) -> Ruling:
    """Judge a claimed effect (a benefit): a mean paired difference beyond ``margin`` on the
    ``expected`` side (+1: above, -1: below 0).

    ``reproduced qualitatively`` when the 95 % interval (``iv95``, else the t interval) lies
    beyond the margin on the claimed side; ``contradicted`` when TOST shows the effect is
    smaller than the margin (equivalence with no effect) or the interval excludes 0 on the
    other side; otherwise ``not testable``. A tiny but consistent effect (a 3e-6 mm gain)
    is therefore no benefit.
    """
    _check_direction(expected)
    eq = tost(differences, margin)
    if eq.n < 2:
        return Ruling(NOT_TESTABLE, f"n = {eq.n}: no test", eq.n)
    if iv95 is None:
        t975, t95 = float(sps.t.ppf(0.975, eq.n - 1)), float(sps.t.ppf(0.95, eq.n - 1))
        half = (eq.ci90[1] - eq.ci90[0]) / 2 / t95 * t975
        iv95 = Interval(eq.mean, eq.mean - half, eq.mean + half)
    u = f" {unit}" if unit else ""
    f = lambda v: f"{v * scale:.{digits}g}"  # noqa: E731
    side = "below -" if expected < 0 else "above +"
    ev = (
        f"{what}: mean {f(eq.mean)}{u} (95 % CI {f(iv95.low)}..{f(iv95.high)}), claimed "
        f"{side}{f(margin)}{u}; TOST against ±{f(margin)}{u}: p = {eq.p_value:.2g}"
    )
    if (expected < 0 and iv95.high < -margin) or (expected > 0 and iv95.low > margin):
        verdict, why = QUALITATIVE, ": an effect beyond the margin, on the claimed side"
    elif eq.equivalent:
        verdict, why = CONTRADICTED, ": the effect is smaller than the margin (no practical effect)"
    elif _side(iv95, 0.0) == -expected:
        verdict, why = CONTRADICTED, ": the interval excludes 0 on the other side"
    else:
        verdict, why = (
            NOT_TESTABLE,
            ": neither an effect beyond the margin nor its absence is shown",
        )
    return Ruling(verdict, ev + why, eq.n, iv95, expected * margin, None, scale, unit)


#: How strongly a verdict speaks against a claim when several rulings make one verdict.
_WORST = (
    CHECK_FAILED,
    CONTRADICTED,
    MAGNITUDE_CONTRADICTED,
    NOT_TESTABLE,
    QUALITATIVE,
    CHECK,
    REPRODUCED,
)


def combine(rulings: list[tuple[str, Ruling]], sep: str = "; ") -> Ruling:
    """One verdict from several labelled rulings (the conditions of one claim): the least
    favourable verdict; every condition's evidence, labelled; n the smallest sample size."""
    if not rulings:
        return Ruling(NOT_TESTABLE, "no condition to judge", None)
    verdict = min((r.verdict for _, r in rulings), key=_WORST.index)
    ns = [r.n for _, r in rulings if r.n is not None]
    if len(rulings) == 1:
        label, r = rulings[0]
        return r._replace(evidence=f"{label}: {r.evidence}" if label else r.evidence)
    ev = sep.join(f"{label}: {r.verdict} ({r.evidence})" for label, r in rulings)
    decisive = next(r for _, r in rulings if r.verdict == verdict)  # its interval is shown
    return decisive._replace(evidence=ev, n=min(ns) if ns else None, verdict=verdict)


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float, float]:
    """A proportion ``k / n`` and its 95 % Wilson score interval (NaNs for n = 0).

    The bounds lie in [0, 1] and contain the estimate: exactly 0 at k = 0 and 1 at k = n
    (rounding would give 1.4e-17 and 0.9999999999999999, excluding the estimate).

    Raises:
        InvalidInputError: unless 0 <= k <= n.
    """
    if n <= 0:
        return math.nan, math.nan, math.nan
    if not 0 <= k <= n:
        raise InvalidInputError(f"wilson: k must be in [0, n = {n}], got {k}")
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else min(p, max(0.0, mid - half))
    hi = 1.0 if k == n else max(p, min(1.0, mid + half))
    return p, lo, hi


def proportion_difference(k1: int, n1: int, k2: int, n2: int) -> Interval:
    """``k1/n1 - k2/n2`` and its 95 % Newcombe (hybrid Wilson score) interval."""
    p1, l1, u1 = wilson(k1, n1)
    p2, l2, u2 = wilson(k2, n2)
    if not (n1 > 0 and n2 > 0):
        return Interval(math.nan, math.nan, math.nan, "none (empty sample)")
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return Interval(d, lo, hi, "Newcombe")


def paired_proportion_difference(
    both: int, first_only: int, second_only: int, neither: int
) -> Interval:
    """``p1 - p2`` of two proportions measured on the same units (the same start/goal pairs)
    and its 95 % interval by Newcombe's method 10 (1998: square-and-add of the two Wilson
    intervals with the correlation of the paired estimates, continuity-corrected).

    Args:
        both: Units with a success under both conditions.
        first_only: Success under the first only.
        second_only: Success under the second only.
        neither: Success under neither.

    Raises:
        InvalidInputError: when a count is negative.
    """
    cells = (both, first_only, second_only, neither)
    if any(int(c) != c or c < 0 for c in cells):
        raise InvalidInputError(f"paired counts must be non-negative integers, got {cells}")
    a, b, c, d = (int(x) for x in cells)
    n = a + b + c + d
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, "none (empty sample)")
    p1, l1, u1 = wilson(a + b, n)
    p2, l2, u2 = wilson(a + c, n)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    cross = a * d - b * c
    corrected = cross - n / 2 if cross > n / 2 else (0.0 if cross >= 0 else cross)
    phi = corrected / math.sqrt(margins) if margins > 0 else 0.0
    dl1, du1, dl2, du2 = p1 - l1, u1 - p1, p2 - l2, u2 - p2
    delta = p1 - p2
    lo = delta - math.sqrt(max(0.0, dl1 * dl1 - 2 * phi * dl1 * du2 + du2 * du2))
    hi = delta + math.sqrt(max(0.0, du1 * du1 - 2 * phi * du1 * dl2 + dl2 * dl2))
    return Interval(delta, max(-1.0, lo), min(1.0, hi), "Newcombe paired (method 10)")


def mcnemar(first_only: int, second_only: int) -> float:
    """Two-sided p-value of McNemar's exact test (the discordant units: a binomial test of
    ``first_only`` out of ``first_only + second_only`` at 1/2); 1 with no discordant unit.

    Raises:
        InvalidInputError: when a count is negative.
    """
    if first_only < 0 or second_only < 0:
        raise InvalidInputError(
            f"McNemar: discordant counts must be non-negative, got {first_only}, {second_only}"
        )
    k, m = int(first_only), int(first_only) + int(second_only)
    return 1.0 if m == 0 else float(sps.binomtest(k, m, 0.5).pvalue)


def interval_effect_verdict(
    iv: Interval,
    margin: float,
    expected: int,
    what: str,
    *,
    n: int | None = None,
    digits: int = 3,
    scale: float = 1.0,
    unit: str = "",
) -> Ruling:
    """:func:`effect_verdict` from a 95 % interval alone (no paired sample at hand):
    ``reproduced qualitatively`` beyond ``margin`` on the claimed side; ``contradicted``
    inside ±margin (no practical effect, a stricter test than TOST's 90 % interval) or
    excluding 0 on the other side; otherwise ``not testable``."""
    m = check_band(margin, "equivalence margin")
    _check_direction(expected)
    bad = _untestable(iv, n)
    if bad is not None:
        return bad
    u = f" {unit}" if unit else ""
    f = lambda v: f"{v * scale:.{digits}g}"  # noqa: E731
    ev = f"{what} {iv.text(digits, scale)}{u}, claimed {'below -' if expected < 0 else 'above +'}"
    ev += f"{f(m)}{u}"
    if (expected < 0 and iv.high < -m) or (expected > 0 and iv.low > m):
        verdict, why = QUALITATIVE, ": beyond the margin, on the claimed side"
    elif -m < iv.low and iv.high < m:
        verdict, why = CONTRADICTED, f": inside ±{f(m)}{u}, no practical effect"
    elif _side(iv, 0.0) == -expected:
        verdict, why = CONTRADICTED, ": the interval excludes 0 on the other side"
    else:
        verdict, why = NOT_TESTABLE, ": neither shown"
    return Ruling(verdict, ev + why, n, iv, expected * m, None, scale, unit)
