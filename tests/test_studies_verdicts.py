"""The verdict rules: a wider interval never passes a claim more easily."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from constrained_servo.exceptions import InvalidInputError
from constrained_servo.studies.framework import Claim
from constrained_servo.studies.stats import Interval
from constrained_servo.studies.verdicts import (
    CHECK,
    CHECK_FAILED,
    CONTRADICTED,
    NOT_TESTABLE,
    QUALITATIVE,
    REPRODUCED,
    Band,
    check_verdict,
    direction_verdict,
    equality_verdict,
    interval_or_small,
    relative_band,
    tost,
    value_verdict,
)

BAND = relative_band(2.30, 0.25)  # [1.725, 2.875]


def test_relative_band_and_bad_widths():
    assert BAND == pytest.approx((1.725, 2.875))
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(InvalidInputError, match="must be a positive number"):
            relative_band(2.3, bad)


@pytest.mark.parametrize(
    ("iv", "verdict"),
    [
        (Interval(2.2, 2.0, 2.5), REPRODUCED),  # inside the band
        (Interval(2.2, 0.7, 9.0), NOT_TESTABLE),  # contains the paper's value, far too wide
        (Interval(4.0, 3.5, 4.6), QUALITATIVE),  # above the band, above 1
        (Interval(0.8, 0.7, 0.9), CONTRADICTED),  # below 1
        (Interval(1.2, 0.9, 1.5), NOT_TESTABLE),  # contains 1
    ],
)
def test_value_verdict_with_a_direction(iv, verdict):
    r = value_verdict(iv, 2.30, BAND, null=1.0, n=30)
    assert r.verdict == verdict and r.n == 30


def test_a_wider_interval_never_passes_more_easily():
    # the old rule ("paper value inside the CI") passed the [0.747, 1.96e6] interval
    assert value_verdict(Interval(3.0, 0.747, 1.96e6), 2.30, BAND, null=1.0).verdict == NOT_TESTABLE
    order = [REPRODUCED, QUALITATIVE, NOT_TESTABLE]
    last = 0
    for half in np.linspace(0.05, 5.0, 50):  # the same estimate, ever less precise
        v = value_verdict(Interval(2.3, 2.3 - half, 2.3 + half), 2.30, BAND, null=1.0).verdict
        assert order.index(v) >= last
        last = order.index(v)
    assert last == order.index(NOT_TESTABLE)


def test_value_verdict_without_a_direction_and_degenerate_intervals():
    assert value_verdict(Interval(5.0, 4.0, 6.0), 2.3, BAND).verdict == CONTRADICTED
    assert value_verdict(Interval(2.0, 1.0, 3.0), 2.3, BAND).verdict == NOT_TESTABLE
    assert value_verdict(Interval(2.0, np.nan, np.nan), 2.3, BAND).verdict == NOT_TESTABLE
    assert value_verdict(Interval(2.0, 2.0, 2.0), 2.3, BAND, n=1).verdict == NOT_TESTABLE


def test_tost_equals_the_90_percent_interval_rule():
    """TOST at 5 % rejects exactly when the 90 % t interval lies inside ±margin."""
    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(200):
        n = int(rng.integers(3, 40))
        d = rng.normal(rng.uniform(-0.15, 0.15), rng.uniform(0.01, 0.3), n)
        eq = tost(d, 0.1)
        lo, hi = stats.t.interval(0.90, n - 1, loc=d.mean(), scale=stats.sem(d))
        assert eq.ci90 == pytest.approx((lo, hi))
        assert eq.equivalent == (-0.1 < lo and hi < 0.1)
        seen.add(eq.equivalent)
    assert seen == {True, False}


def test_equality_verdict():
    rng = np.random.default_rng(0)
    tiny = rng.normal(3e-6, 1e-6, 30)  # a 3e-6 gap that the old rule called significant
    assert equality_verdict(tiny, 0.1).verdict == REPRODUCED
    assert equality_verdict(rng.normal(0.5, 0.05, 30), 0.1).verdict == CONTRADICTED
    assert equality_verdict(rng.normal(0.0, 1.0, 5), 0.1).verdict == NOT_TESTABLE
    assert equality_verdict([0.0], 0.1).verdict == NOT_TESTABLE
    with pytest.raises(InvalidInputError, match="equivalence margin"):
        equality_verdict(tiny, 0.0)


def test_direction_verdict_checks_the_direction():
    worse = Interval(1.9, 1.5, 2.4)  # right / left
    assert direction_verdict(worse, 1.0, +1, "right / left").verdict == QUALITATIVE
    assert direction_verdict(worse, 1.0, -1, "right / left").verdict == CONTRADICTED
    assert direction_verdict(Interval(1.1, 0.9, 1.3), 1.0, +1, "r").verdict == NOT_TESTABLE
    with pytest.raises(InvalidInputError):
        direction_verdict(worse, 1.0, 0, "r")


def test_check_verdict_names_the_prediction():
    r = check_verdict(Interval(1.59, 1.55, 1.63), 1.58, Band(1.5, 1.66), "least squares")
    assert r.verdict == CHECK and "predicted 1.58" in r.evidence and "1.59" in r.evidence
    assert (
        check_verdict(Interval(2.0, 1.9, 2.1), 1.58, Band(1.5, 1.66), "ls").verdict == CHECK_FAILED
    )


def test_claim_from_a_ruling_keeps_its_sample_size():
    c = Claim.ruled("ratio", value_verdict(Interval(2.2, 2.0, 2.5), 2.3, BAND, n=90), "rig")
    assert c.verdict == REPRODUCED and c.n == 90 and c.evidence.endswith("; rig")


def test_interval_or_small():
    iv = Interval(1.0, 0.5, 1.5)
    assert "n too small" in interval_or_small(iv, 4)
    assert interval_or_small(iv, 20) == "1 [0.5, 1.5]"


def test_effect_verdict_needs_an_effect_beyond_the_margin():
    from constrained_servo.studies.verdicts import effect_verdict

    rng = np.random.default_rng(1)
    # a consistent 1.6e-7 m gain (the goal correction): "the interval excludes 0" passed it
    tiny = rng.normal(-1.6e-7, 1e-8, 30)
    assert effect_verdict(tiny, 1e-4, -1, "corrected - raw").verdict == CONTRADICTED
    assert effect_verdict(rng.normal(-5e-4, 1e-4, 30), 1e-4, -1, "d").verdict == QUALITATIVE
    assert effect_verdict(rng.normal(5e-4, 1e-4, 30), 1e-4, -1, "d").verdict == CONTRADICTED
    assert effect_verdict(rng.normal(-1e-4, 3e-4, 8), 1e-4, -1, "d").verdict == NOT_TESTABLE
    assert effect_verdict([1.0], 1e-4, -1, "d").verdict == NOT_TESTABLE
    with pytest.raises(InvalidInputError):
        effect_verdict(tiny, -1.0, -1, "d")
    with pytest.raises(InvalidInputError):
        effect_verdict(tiny, 1e-4, 0, "d")


def test_combine_takes_the_least_favourable_verdict_and_the_smallest_n():
    from constrained_servo.studies.verdicts import Ruling, combine

    r = combine([("a", Ruling(REPRODUCED, "x", 30)), ("b", Ruling(NOT_TESTABLE, "y", 12))])
    assert r.verdict == NOT_TESTABLE and r.n == 12 and "a: reproduced (x)" in r.evidence
    assert (
        combine([("a", Ruling(CHECK, "x", 3)), ("b", Ruling(CHECK_FAILED, "y", 3))]).verdict
        == CHECK_FAILED
    )
    assert combine([]).verdict == NOT_TESTABLE


def test_proportion_difference_interval():
    from constrained_servo.studies.verdicts import proportion_difference, wilson

    p, lo, hi = wilson(10, 20)
    assert p == 0.5 and lo < 0.5 < hi
    iv = proportion_difference(18, 20, 10, 20)
    assert iv.value == pytest.approx(0.4) and 0 < iv.low < 0.4 < iv.high < 1
    same = proportion_difference(10, 20, 10, 20)
    assert same.low < 0 < same.high
    assert np.isnan(proportion_difference(0, 0, 1, 2).value)


def test_interval_effect_verdict():
    from constrained_servo.studies.verdicts import interval_effect_verdict as iev

    assert iev(Interval(-7e-6, -1.7e-5, -9e-7), 1e-4, -1, "d").verdict == CONTRADICTED
    assert iev(Interval(-7e-4, -1.2e-3, -1.8e-4), 1e-4, -1, "d").verdict == QUALITATIVE
    assert iev(Interval(2e-4, 1e-5, 4e-4), 1e-4, -1, "d").verdict == CONTRADICTED
    assert iev(Interval(-1e-4, -8e-4, 1e-5), 1e-4, -1, "d").verdict == NOT_TESTABLE
    with pytest.raises(InvalidInputError):
        iev(Interval(0, 0, 0), 0.0, -1, "d")
