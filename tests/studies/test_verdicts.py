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
    MAGNITUDE_CONTRADICTED,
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
        (Interval(4.0, 3.5, 4.6), MAGNITUDE_CONTRADICTED),  # misses the band, above 1
        (Interval(3.0, 2.6, 3.4), QUALITATIVE),  # meets the band, not inside it, above 1
        (Interval(1.3, 1.2, 1.5), MAGNITUDE_CONTRADICTED),  # below the band, above 1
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
    order = [REPRODUCED, QUALITATIVE, NOT_TESTABLE]  # centred on 2.3: never misses the band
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
    assert direction_verdict(worse, 1.0, +1, "right / left", margin=0.1).verdict == QUALITATIVE
    assert direction_verdict(worse, 1.0, -1, "right / left", margin=0.1).verdict == CONTRADICTED
    r = direction_verdict(Interval(1.1, 0.7, 1.3), 1.0, +1, "r", margin=0.1)
    assert r.verdict == NOT_TESTABLE
    with pytest.raises(InvalidInputError):
        direction_verdict(worse, 1.0, 0, "r", margin=0.1)
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(InvalidInputError, match="practical margin must be a positive"):
            direction_verdict(worse, 1.0, +1, "r", margin=bad)
    with pytest.raises(TypeError):  # every claim declares its margin
        direction_verdict(worse, 1.0, +1, "r")  # type: ignore[call-arg]


def test_a_direction_needs_a_difference_beyond_the_margin():
    """The 0.05 px smoothness rerun: 0.17 [0.017, 0.55] peaks per run excluded 0 and read
    "reproduced"; against a margin of 0.5 peaks it is not shown, inside ±1 it is none."""
    iv = Interval(0.17, 0.017, 0.55)
    assert direction_verdict(iv, 0.0, +1, "peaks", margin=0.5).verdict == NOT_TESTABLE
    assert direction_verdict(iv, 0.0, +1, "peaks", margin=1.0).verdict == CONTRADICTED
    assert direction_verdict(Interval(-2, -2.5, -1.5), 0, -1, "d", margin=1).verdict == QUALITATIVE
    assert direction_verdict(Interval(0.95, 0.92, 0.98), 1, -1, "d", margin=0.1).verdict == (
        CONTRADICTED  # inside 1 ± 0.1: no practical difference
    )


def _peaks(rng, n, mono_rate, stereo_rate):
    """Peaks per run of n paired runs (Poisson, a shared per-position factor)."""
    shared = rng.gamma(4.0, 0.25, n)
    return rng.poisson(mono_rate * shared), rng.poisson(stereo_rate * shared)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_peaks_direction_at_the_studys_n(seed):
    """30 paired positions (the smoothness study's): a true difference of 0.17 peaks per run
    never reads "reproduced qualitatively" against the 0.5 margin, a true 2 peaks does."""
    from constrained_servo.studies.smoothness import PEAKS_MARGIN
    from constrained_servo.studies.stats import difference_ci

    rng = np.random.default_rng(seed)
    small = difference_ci(*_peaks(rng, 30, 0.2, 0.03), seed=seed)
    r = direction_verdict(small, 0.0, +1, "mono - stereo", margin=PEAKS_MARGIN, n=30)
    assert r.verdict != QUALITATIVE
    big = difference_ci(*_peaks(rng, 30, 2.1, 0.1), seed=seed)
    r = direction_verdict(big, 0.0, +1, "mono - stereo", margin=PEAKS_MARGIN, n=30)
    assert r.verdict == QUALITATIVE


def test_check_verdict_names_the_prediction():
    r = check_verdict(Interval(1.59, 1.55, 1.63), 1.58, Band(1.5, 1.66), "least squares")
    assert r.verdict == CHECK and "predicted 1.58" in r.evidence and "1.59" in r.evidence
    assert (
        check_verdict(Interval(2.0, 1.9, 2.1), 1.58, Band(1.5, 1.66), "ls").verdict == CHECK_FAILED
    )


def test_a_check_needs_the_interval_inside_the_band():
    """The old rule failed a check only when the interval missed the band: a wider interval
    passed more easily ([0.5, 5] "checked" 1.58 ± 5 %)."""
    band = Band(1.5, 1.66)
    assert check_verdict(Interval(1.6, 0.5, 5.0), 1.58, band, "ls").verdict == CHECK_FAILED
    assert check_verdict(Interval(1.6, 1.55, 1.7), 1.58, band, "ls").verdict == CHECK_FAILED
    passed = [
        check_verdict(Interval(1.58, 1.58 - h, 1.58 + h), 1.58, band, "ls").verdict == CHECK
        for h in np.linspace(0.01, 1.0, 40)
    ]
    assert passed[0] and not passed[-1] and passed == sorted(passed, reverse=True)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_2d_check_at_the_studys_n(seed):
    """99 paired positions (mono-vs-stereo's): stereo / mono 2-D residual with a true ratio at
    the prediction passes the ±10 % check; a true ratio 20 % off fails it."""
    from constrained_servo.studies.mono_vs_stereo import CHECK_BAND
    from constrained_servo.studies.stats import ratio_of_means_ci

    rng = np.random.default_rng(seed)
    pred, n = 1.58, 99
    mono = rng.gamma(9.0, 0.05, n)
    band = relative_band(pred, CHECK_BAND)
    for truth, want in ((pred, CHECK), (1.2 * pred, CHECK_FAILED), (0.8 * pred, CHECK_FAILED)):
        stereo = truth * mono * rng.normal(1.0, 0.05, n)
        iv = ratio_of_means_ci(stereo, mono, seed, paired=True)
        assert check_verdict(iv, pred, band, "ls", n=n).verdict == want


@pytest.mark.parametrize("seed", [0, 1])
def test_the_ratio_claim_at_the_studys_n(seed):
    """99 positions: a true mono / stereo ratio of 2.3 is reproduced, a true 4 is "magnitude
    contradicted" (the old rule: "reproduced qualitatively"), a true 0.8 contradicted."""
    from constrained_servo.studies.stats import ratio_of_means_ci

    rng = np.random.default_rng(seed)
    stereo = rng.gamma(9.0, 0.001, 99)
    for truth, want in ((2.3, REPRODUCED), (4.0, MAGNITUDE_CONTRADICTED), (0.8, CONTRADICTED)):
        mono = truth * stereo * rng.normal(1.0, 0.1, 99)
        iv = ratio_of_means_ci(mono, stereo, seed, paired=True)
        assert value_verdict(iv, 2.30, BAND, null=1.0, n=99).verdict == want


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


def test_wilson_bounds_lie_in_0_1_and_contain_the_estimate():
    """Rounding gave 1.39e-17 and 0.9999999999999999 at k = 0 and k = n: bounds that excluded
    their own estimate."""
    from constrained_servo.studies.verdicts import wilson

    for n in range(1, 301):
        assert wilson(0, n)[1] == 0.0 and wilson(n, n)[2] == 1.0
        for k in {0, 1, n // 2, n - 1, n}:
            p, lo, hi = wilson(k, n)
            assert 0.0 <= lo <= p <= hi <= 1.0
    with pytest.raises(InvalidInputError, match="wilson"):
        wilson(5, 4)


def test_paired_proportion_difference_matches_newcombe_method_10():
    """Cavo et al. 2012 (Fagerland, Lydersen and Laake, chapter 8): -0.0621 (-0.1186 to
    -0.0046) by Newcombe's square-and-add interval for paired data; McNemar's exact p."""
    from constrained_servo.studies.verdicts import mcnemar, paired_proportion_difference

    iv = paired_proportion_difference(59, 6, 16, 80)
    assert iv.value == pytest.approx(-0.0621, abs=5e-5)
    assert (iv.low, iv.high) == pytest.approx((-0.1186, -0.0046), abs=5e-5)
    assert mcnemar(6, 16) == pytest.approx(stats.binomtest(6, 22, 0.5).pvalue)
    assert mcnemar(0, 0) == 1.0
    assert np.isnan(paired_proportion_difference(0, 0, 0, 0).value)
    same = paired_proportion_difference(20, 0, 0, 20)
    assert same.low < 0 < same.high  # no discordant pair: no difference shown
    with pytest.raises(InvalidInputError):
        paired_proportion_difference(1, -1, 0, 0)
    with pytest.raises(InvalidInputError):
        mcnemar(-1, 2)


def _paired_outcomes(rng, n, p_mono, gain, flips=0.05):
    """n pairs: mono reaches with p_mono; stereo reaches whenever mono does, and on a
    fraction ``gain`` / (1 - p_mono) of the others (true difference ``gain``), plus a
    discordant noise of ``flips`` both ways."""
    mono = rng.random(n) < p_mono
    extra = rng.random(n) < gain / (1 - p_mono)
    stereo = mono | extra
    flip = rng.random(n) < flips
    mono = np.where(flip, ~mono, mono)
    both = int(np.sum(stereo & mono))
    return (
        both,
        int(np.sum(stereo & ~mono)),
        int(np.sum(~stereo & mono)),
        int(np.sum(~(stereo | mono))),
    )


def test_paired_interval_covers_the_truth_and_judges_at_the_basins_n():
    """200 pairs per level (the basins study's): the paired interval covers the true
    difference about 95 % of the time and is narrower than the independent one; a true
    difference of 0.2 is reproduced qualitatively against the 0.05 margin, none is not."""
    from constrained_servo.studies.basins import REACHED_MARGIN
    from constrained_servo.studies.verdicts import (
        paired_proportion_difference,
        proportion_difference,
    )

    rng = np.random.default_rng(7)
    n, p_mono, gain = 200, 0.6, 0.1
    hits, narrower, reps = 0, 0, 400
    for _ in range(reps):
        a, b, c, d = _paired_outcomes(rng, n, p_mono, gain)
        iv = paired_proportion_difference(a, b, c, d)
        truth = gain - 0.05 * (1 - p_mono) + 0.05 * p_mono  # the flips move mono too
        hits += iv.low <= truth <= iv.high
        ind = proportion_difference(a + b, n, a + c, n)
        narrower += (iv.high - iv.low) < (ind.high - ind.low)
    assert 0.92 <= hits / reps <= 0.98
    assert narrower / reps > 0.95
    # true differences 0.2 (p_mono 0.7) and 0 (p_mono 0.5: the flips cancel)
    for p_mono, gain, want in ((0.7, 0.2, QUALITATIVE), (0.5, 0.0, CONTRADICTED)):
        for _ in range(5):
            a, b, c, d = _paired_outcomes(rng, n, p_mono, gain, flips=0.02)
            iv = paired_proportion_difference(a, b, c, d)
            r = direction_verdict(iv, 0.0, +1, "stereo - mono", margin=REACHED_MARGIN, n=n)
            assert r.verdict == want


def test_magnitude_contradicted_is_a_verdict_and_ranks_below_not_testable():
    from constrained_servo.studies.verdicts import VERDICTS, Ruling, combine

    assert MAGNITUDE_CONTRADICTED in VERDICTS
    r = combine(
        [("a", Ruling(NOT_TESTABLE, "x", 9)), ("b", Ruling(MAGNITUDE_CONTRADICTED, "y", 9))]
    )
    assert r.verdict == MAGNITUDE_CONTRADICTED
    r = combine(
        [("a", Ruling(CONTRADICTED, "x", 9)), ("b", Ruling(MAGNITUDE_CONTRADICTED, "y", 9))]
    )
    assert r.verdict == CONTRADICTED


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
