"""Bootstrap intervals and computed sentences (constrained_servo.studies.stats)."""

from __future__ import annotations

import numpy as np

from constrained_servo.studies import stats


def test_interval_contains_the_estimate_and_is_seeded():
    x = np.random.default_rng(1).normal(2.0, 0.5, 60)
    a, b = stats.mean_ci(x, seed=3), stats.mean_ci(x, seed=3)
    assert a == b
    assert a.low < a.value < a.high
    assert a.value == np.mean(x)
    v = stats.var_ci(x, seed=3)
    assert v.low < np.var(x, ddof=1) < v.high


def test_fewer_samples_give_a_wider_interval():
    x = np.random.default_rng(2).normal(0.0, 1.0, 400)
    wide, narrow = stats.mean_ci(x[:20]), stats.mean_ci(x)
    assert wide.high - wide.low > 2 * (narrow.high - narrow.low)


def test_interval_covers_the_true_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(5)
    hits = sum(
        stats.mean_ci(rng.exponential(1.0, 40), seed=k).excludes(1.0) is False for k in range(60)
    )
    assert 50 <= hits <= 60  # binomial(60, 0.95): 57 expected; BCa on a skewed law


def test_paired_ratio_and_mono_ratio():
    rng = np.random.default_rng(4)
    s = rng.uniform(1, 2, 50)
    iv = stats.bootstrap_ci([2 * s, 3 * s, s], stats.mono_ratio, paired=True)
    assert np.isclose(iv.value, 2.5) and iv.high - iv.low < 1e-9


def test_sentence_flips_with_the_numbers():
    rng = np.random.default_rng(6)
    a, b = rng.normal(1.0, 0.1, 50), rng.normal(2.0, 0.1, 50)
    lo = stats.compare_sentence("A", "B", stats.difference_ci(a, b), "error")
    hi = stats.compare_sentence("A", "B", stats.difference_ci(b, a), "error")
    assert lo.direction == -1 and hi.direction == 1 and lo.significant and hi.significant
    assert "smaller" in lo.sentence and "larger" in hi.sentence and "excludes 0" in lo.sentence
    same = stats.compare_sentence(
        "A", "B", stats.difference_ci(a, a + rng.normal(0, 0.1, 50)), "error"
    )
    assert not same.significant and "includes 0" in same.sentence
    r = stats.compare_sentence("A", "B", stats.ratio_of_means_ci(b, a), "error", ratio=True)
    assert r.significant and "excludes 1" in r.sentence


def test_degenerate_samples():
    assert stats.mean_ci([]).value != stats.mean_ci([]).value  # NaN
    c = stats.mean_ci(np.ones(10))
    assert c.low == c.high == c.value == 1.0


def test_intervals_are_not_clamped_to_contain_the_estimate(monkeypatch):
    """A bootstrap whose intervals exclude the estimate is reported as it is (the old code
    widened it to [min(lo, v), max(hi, v)], hiding the failure)."""
    from types import SimpleNamespace

    calls = []

    def fake(data, statistic, method, **kw):
        calls.append(method)
        return SimpleNamespace(confidence_interval=SimpleNamespace(low=5.0, high=6.0))

    monkeypatch.setattr(stats.stats, "bootstrap", fake)
    iv = stats.mean_ci([1.0, 2.0, 3.0])
    assert (iv.low, iv.high) == (5.0, 6.0) and not iv.contains_value
    assert calls == ["BCa", "percentile"] and iv.method == stats.EXCLUDES_ESTIMATE
    assert "excludes the estimate" in iv.text()
    d = stats.with_ci({}, "x", iv)
    assert d["x_ci95"] == [5.0, 6.0] and d["x_ci95_method"] == stats.EXCLUDES_ESTIMATE


def test_bca_excluding_the_estimate_falls_back_to_percentile_and_says_so(monkeypatch):
    from types import SimpleNamespace

    bounds = {"BCa": (5.0, 6.0), "percentile": (1.5, 2.5)}

    def fake(data, statistic, method, **kw):
        lo, hi = bounds[method]
        return SimpleNamespace(confidence_interval=SimpleNamespace(low=lo, high=hi))

    monkeypatch.setattr(stats.stats, "bootstrap", fake)
    iv = stats.mean_ci([1.0, 2.0, 3.0])
    assert (iv.low, iv.high) == (1.5, 2.5) and iv.method == stats.PERCENTILE_FALLBACK
    assert "BCa interval excluded" in stats.with_ci({}, "x", iv)["x_ci95_method"]


def test_an_ordinary_bca_interval_carries_no_method_note():
    ok = stats.mean_ci(np.random.default_rng(0).normal(0, 1, 30))
    assert ok.method == stats.BCA and "x_ci95_method" not in stats.with_ci({}, "x", ok)
