"""Distribution fits and their verdict: a fit that is wrong must be called contradicted."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from constrained_servo.exceptions import InvalidInputError
from constrained_servo.loops.metrics import image_deviation, path_deviation
from constrained_servo.studies.fitting import chi_df, gamma_shape, parametric_ks
from constrained_servo.studies.stats import Interval, bootstrap_ci
from constrained_servo.studies.verdicts import (
    CONTRADICTED,
    NOT_TESTABLE,
    REPRODUCED,
    fit_verdict,
    relative_band,
)

RNG = np.random.default_rng(7)
DF_BAND = relative_band(3.0, 0.2)


def test_chi_df_is_the_maximum_likelihood_of_scipy():
    x = stats.chi.rvs(1.7, scale=0.003, size=150, random_state=RNG)
    ref = stats.chi.fit(x / np.sqrt(np.mean(x * x)), floc=0)[0]
    assert chi_df(x) == pytest.approx(ref, rel=1e-4)
    batch = np.vstack([x, 2 * x])  # vectorised, and scale-free
    np.testing.assert_allclose(chi_df(batch, axis=-1), [chi_df(x)] * 2, rtol=1e-9)
    y = stats.gamma.rvs(1.5, scale=2.0, size=300, random_state=RNG)
    assert gamma_shape(y) == pytest.approx(stats.gamma.fit(y, floc=0)[0], rel=1e-3)


def _judge(x: np.ndarray, seed: int = 0):
    _, p = parametric_ks(x, "maxwell", resamples=500, seed=seed)
    df = bootstrap_ci([x], chi_df, seed)
    return fit_verdict(p, df, DF_BAND, "Maxwell", n=len(x))


def test_fit_verdict_reproduces_a_maxwell_sample_and_contradicts_an_anisotropic_one():
    rng = np.random.default_rng(11)
    maxwell = stats.maxwell.rvs(scale=0.004, size=1000, random_state=rng)
    assert _judge(maxwell).verdict == REPRODUCED
    # one dominant axis: |N(0, diag(10, 1, 1))|, the stereo depth error
    e = rng.normal(size=(400, 3)) * [10.0, 1.0, 1.0]
    r = _judge(np.linalg.norm(e, axis=1))
    assert r.verdict == CONTRADICTED and r.n == 400
    # a chi2(3) density on the norm (the paper's literal wording) is not Maxwell
    assert (
        _judge(stats.chi2.rvs(3, scale=0.002, size=400, random_state=rng)).verdict == CONTRADICTED
    )
    # a few Maxwell draws: not rejected, but not shown either
    assert _judge(stats.maxwell.rvs(size=6, random_state=rng)).verdict == NOT_TESTABLE


def test_fit_verdict_rules():
    inside, wide, off = Interval(3.0, 2.6, 3.4), Interval(3.0, 1.0, 6.0), Interval(1.3, 1.1, 1.5)
    assert fit_verdict(0.5, inside, DF_BAND, "m").verdict == REPRODUCED
    assert fit_verdict(0.01, inside, DF_BAND, "m").verdict == CONTRADICTED  # the test rejects
    assert fit_verdict(0.5, off, DF_BAND, "m").verdict == CONTRADICTED  # the shape is wrong
    assert fit_verdict(0.5, wide, DF_BAND, "m").verdict == NOT_TESTABLE  # too wide
    assert fit_verdict(float("nan"), inside, DF_BAND, "m").verdict == NOT_TESTABLE
    assert fit_verdict(0.5, inside, DF_BAND, "m", n=1).verdict == NOT_TESTABLE


def test_parametric_ks_has_its_level_and_power():
    ps = [
        parametric_ks(stats.maxwell.rvs(size=60, random_state=RNG), "maxwell", 300, i)[1]
        for i in range(60)
    ]
    assert 0.0 <= np.mean(np.array(ps) < 0.05) <= 0.15  # about 5 % under the null
    x = stats.chi2.rvs(3, size=200, random_state=RNG)
    assert parametric_ks(x, "chi2_norm", 500)[1] > 0.01
    assert parametric_ks(x, "maxwell", 500)[1] < 0.01
    with pytest.raises(InvalidInputError):
        parametric_ks(x, "gauss")
    with pytest.raises(InvalidInputError):
        parametric_ks([1.0, 2.0], "maxwell")


def test_path_deviation():
    line = np.linspace([0.0, 0.0], [10.0, 0.0], 11)
    assert path_deviation(line) == pytest.approx(0.0)
    bent = line.copy()
    bent[5, 1] = 3.0
    assert path_deviation(bent) == pytest.approx(3.0)
    assert path_deviation(np.zeros((4, 2))) == 0.0
    f = np.zeros((3, 8))  # two points, left and right images
    f[:, 0] = [0.0, 1.0, 2.0]
    f[1, 1] = 0.5  # point 0 in the left image bends by 0.5 px
    d = image_deviation(f)
    assert d.shape == (2, 2) and d[0, 0] == pytest.approx(0.5) and d[1].sum() == 0.0
