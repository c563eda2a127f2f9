r"""Seeded bootstrap confidence intervals and sentences computed from them.

Every mean, variance and ratio a study reports carries a 95 % interval ``X_ci95 = [low,
high]`` from :func:`scipy.stats.bootstrap` (BCa, or percentile where BCa is undefined,
e.g. a constant sample, or where the BCa interval does not contain the estimate). Intervals
are never widened to contain the estimate: a percentile fallback is named in
``Interval.method`` (and ``X_ci95_method`` in a summary), and a percentile interval that
still excludes the estimate is reported as it is. Sentences comparing two quantities are
built from the numbers: which way the comparison goes and whether the interval excludes "no
difference" (0 for a difference, 1 for a ratio); verdicts on the paper's claims are
:mod:`~constrained_servo.studies.verdicts`' (equivalence bands, TOST, directions).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from .._types import FloatArray
from ..exceptions import InvalidInputError

#: Bootstrap resamples unless given (enough for stable 95 % bounds at study sizes).
RESAMPLES = 2000
LEVEL = 0.95


#: How an interval was computed (``Interval.method``).
BCA = "BCa"
PERCENTILE = "percentile"
#: BCa was finite but excluded the estimate: percentile instead.
PERCENTILE_FALLBACK = "percentile (the BCa interval excluded the estimate)"
#: Neither interval contains the estimate: the percentile one, as it is.
EXCLUDES_ESTIMATE = "percentile, excludes the estimate"


class Interval(NamedTuple):
    """A point estimate and its bootstrap interval (not clamped to contain the estimate)."""

    value: float
    low: float
    high: float
    method: str = BCA
    """:data:`BCA`, or which fallback gave the bounds."""

    @property
    def contains_value(self) -> bool:
        """Whether ``low <= value <= high``."""
        return bool(self.low <= self.value <= self.high)

    @property
    def ci(self) -> list[float]:
        """``[low, high]`` (the JSON form)."""
        return [self.low, self.high]

    def excludes(self, x: float) -> bool:
        """Whether ``x`` lies outside the interval."""
        return bool(x < self.low or x > self.high)

    def text(self, digits: int = 3, scale: float = 1.0, unit: str = "") -> str:
        """``v [lo, hi] unit`` with ``digits`` significant digits."""
        u = f" {unit}" if unit else ""
        f = lambda v: f"{v * scale:.{digits}g}"  # noqa: E731
        how = "" if self.method == BCA else f", {self.method}"
        return f"{f(self.value)} (95 % CI {f(self.low)}..{f(self.high)}{how}){u}"


def _clean(x: ArrayLike) -> FloatArray:
    a = np.asarray(x, dtype=float).ravel()
    return a[np.isfinite(a)]


def bootstrap_ci(
    samples: Sequence[ArrayLike],
    statistic: Callable[..., float],
    seed: int = 0,
    paired: bool = False,
    resamples: int = RESAMPLES,
) -> Interval:  # noqa: D417
    """Statistic of ``samples`` and its 95 % bootstrap interval (seeded: same seed, same bounds).

    Args:
        samples: One or more 1-D samples (non-finite values dropped unless ``paired``).
        statistic: ``statistic(*samples, axis=-1)``, vectorised over ``axis`` as numpy's
            reductions are (scipy calls it on batches of resamples).
        seed: Seed of the resampling.
        paired: Resample the samples together (same length, same index = same unit).
        resamples: Number of bootstrap resamples.

    Returns:
        The point estimate on the full samples and its interval (BCa; percentile where BCa
        fails or excludes the estimate, named in ``method``; never widened to contain the
        estimate); NaNs for empty samples, ``[v, v]`` for a single observation.
    """
    data = [np.asarray(s, dtype=float).ravel() for s in samples]
    if paired:
        keep = np.logical_and.reduce([np.isfinite(d) for d in data])
        data = [d[keep] for d in data]
    else:
        data = [d[np.isfinite(d)] for d in data]
    if any(len(d) == 0 for d in data):
        return Interval(math.nan, math.nan, math.nan, "none (empty sample)")
    value = float(statistic(*data))
    if any(len(d) < 2 for d in data) or all(np.ptp(d) == 0 for d in data):
        return Interval(value, value, value, "exact (a constant or single-unit sample)")

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB007]))
    found: dict[str, tuple[float, float]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # degenerate BCa warns; we fall back below
        for method in ("BCa", "percentile"):
            try:
                res = stats.bootstrap(
                    tuple(data),
                    statistic,
                    n_resamples=resamples,
                    confidence_level=LEVEL,
                    method=method,
                    paired=paired,
                    vectorized=True,
                    random_state=rng,
                )
            except (ValueError, FloatingPointError):
                continue
            lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
            if not (np.isfinite(lo) and np.isfinite(hi)):
                continue
            found[method] = (lo, hi)
            if lo <= value <= hi:
                how = (
                    BCA
                    if method == "BCa"
                    else (PERCENTILE_FALLBACK if "BCa" in found else PERCENTILE)
                )
                return Interval(value, lo, hi, how)
    if "percentile" in found:  # no interval contains the estimate: reported as it is
        return Interval(value, *found["percentile"], EXCLUDES_ESTIMATE)
    if "BCa" in found:
        return Interval(value, *found["BCa"], "BCa, excludes the estimate")
    return Interval(value, math.nan, math.nan, "none (bootstrap failed)")


def mean_ci(x: ArrayLike, seed: int = 0) -> Interval:
    """Mean and its interval."""
    return bootstrap_ci([_clean(x)], np.mean, seed)


def _var(x: FloatArray, axis: int = -1) -> Any:
    return np.var(x, ddof=1, axis=axis)


def _ratio(x: FloatArray, y: FloatArray, axis: int = -1) -> Any:
    return np.mean(x, axis=axis) / np.mean(y, axis=axis)


def _diff(x: FloatArray, y: FloatArray, axis: int = -1) -> Any:
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def mono_ratio(left: FloatArray, right: FloatArray, stereo: FloatArray, axis: int = -1) -> Any:
    """(mean(left) + mean(right)) / 2 / mean(stereo): pooled mono over stereo."""
    return (np.mean(left, axis=axis) + np.mean(right, axis=axis)) / 2 / np.mean(stereo, axis=axis)


def var_ci(x: ArrayLike, seed: int = 0) -> Interval:
    """Sample variance (ddof = 1) and its interval."""
    a = _clean(x)
    if len(a) < 2:
        return Interval(0.0 if len(a) else math.nan, math.nan, math.nan)
    return bootstrap_ci([a], _var, seed)


def ratio_of_means_ci(a: ArrayLike, b: ArrayLike, seed: int = 0, paired: bool = False) -> Interval:
    """mean(a) / mean(b) and its interval (``paired``: a[i], b[i] from the same unit)."""
    return bootstrap_ci(
        [np.asarray(a, float).ravel(), np.asarray(b, float).ravel()], _ratio, seed, paired=paired
    )


def difference_ci(a: ArrayLike, b: ArrayLike, seed: int = 0, paired: bool = True) -> Interval:
    """mean(a) - mean(b) and its interval (paired by default: same positions)."""
    return bootstrap_ci(
        [np.asarray(a, float).ravel(), np.asarray(b, float).ravel()], _diff, seed, paired=paired
    )


def describe(x: ArrayLike, seed: int = 0, prefix: str = "") -> dict[str, Any]:
    """``{prefix}mean``, ``{prefix}mean_ci95``, ``{prefix}var``, ``{prefix}var_ci95``, ``n``."""
    m, v = mean_ci(x, seed), var_ci(x, seed + 1)
    return {
        f"{prefix}mean": m.value,
        f"{prefix}mean_ci95": m.ci,
        f"{prefix}var": v.value,
        f"{prefix}var_ci95": v.ci,
        "n": int(len(_clean(x))),
    }


def with_ci(d: dict[str, Any], key: str, iv: Interval) -> dict[str, Any]:
    """Set ``d[key]`` and ``d[key + '_ci95']`` (and ``d[key + '_ci95_method']`` when the
    interval is not BCa's); returns ``d``."""
    d[key] = iv.value
    d[key + "_ci95"] = iv.ci
    if iv.method != BCA:
        d[key + "_ci95_method"] = iv.method
    return d


def cell(d: dict[str, Any], key: str, digits: int = 3, scale: float = 1.0) -> str:
    """A table cell ``value [low, high]`` from ``d[key]`` and ``d[key + '_ci95']`` (times
    ``scale``)."""
    lo, hi = d.get(key + "_ci95") or (None, None)

    def f(v: float | None) -> str:
        return "-" if v is None or not np.isfinite(v) else f"{v * scale:.{digits}g}"

    return f"{f(d.get(key))} [{f(lo)}, {f(hi)}]" if key in d else "-"


def put_means(d: dict[str, Any], seed: int, **samples: ArrayLike) -> dict[str, Any]:
    """``d[key]`` = mean of each sample and ``d[key + '_ci95']`` its interval; returns ``d``."""
    for i, (key, x) in enumerate(samples.items()):
        with_ci(d, key, mean_ci(np.asarray(x, dtype=float), seed + i))
    return d


class Verdict(NamedTuple):
    """Which way a comparison goes and whether its interval excludes no difference."""

    direction: int
    """+1: the first is larger, -1: smaller, 0: equal estimates."""
    significant: bool
    """The interval excludes the null value (0 for differences, 1 for ratios)."""
    sentence: str


def compare_sentence(
    name_a: str,
    name_b: str,
    iv: Interval,
    quantity: str,
    *,
    ratio: bool = False,
    digits: int = 3,
    scale: float = 1.0,
    unit: str = "",
) -> Verdict:
    """A sentence on ``iv`` = difference a - b (or ratio a / b with ``ratio``).

    Example: "The 3-D error of stereo is smaller than that of mono: ratio 0.43 (95 % CI
    0.38..0.49); the interval excludes 1: the difference is significant at 95 %."
    """
    null = 1.0 if ratio else 0.0
    if not np.isfinite(iv.value):
        return Verdict(0, False, f"{quantity}: {name_a} vs {name_b} not measured (no valid runs).")
    d = iv.value - null
    direction = int(np.sign(d))
    word = {1: "larger", -1: "smaller", 0: "equal"}[direction]
    sig = bool(np.isfinite(iv.low) and iv.excludes(null))
    kind = "ratio" if ratio else "difference"
    body = (
        f"the {quantity} of {name_a} is {word} than that of {name_b}"
        if direction
        else f"the {quantity} of {name_a} and of {name_b} are equal"
    )
    body = body[0].upper() + body[1:]
    num = iv.text(digits, 1.0 if ratio else scale, "" if ratio else unit)
    tail = (
        f"the interval excludes {null:g}: the difference is significant at 95 %"
        if sig
        else f"the interval includes {null:g}: no difference is shown at 95 %"
    )
    return Verdict(direction, sig, f"{body}: {kind} {num}; {tail}.")


def check_level(
    name: str, value: float, low: float | None = None, high: float | None = None
) -> None:
    """Raise :class:`InvalidInputError` unless low <= value <= high (one line, names the option)."""
    if (
        not np.isfinite(value)
        or (low is not None and value < low)
        or (high is not None and value > high)
    ):
        rng = f"[{'-inf' if low is None else low:g}, {'inf' if high is None else high:g}]"
        raise InvalidInputError(f"{name} must be in {rng}, got {value}")
