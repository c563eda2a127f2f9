r"""Distribution fits of 3-D positioning errors (scipy.stats).

If the 3-D error vector is isotropic Gaussian with per-axis deviation a, its norm is
a·χ₃ (the Maxwell distribution) and its squared norm a²·χ²₃. The paper says the
norm follows "χ²₃"; we fit all three readings and a χ with free degrees of freedom
(its df measures how far the error is from isotropic: 1 = one dominant axis).

Goodness of fit: the Kolmogorov–Smirnov statistic D and p-value (parameters are
fitted on the same data, so the p-values are optimistic, as in Lilliefors' test).
Maxwell on the norm and χ²₃ on the squared norm are the same model (their MLE scales
agree, a² = mean(x²)/3), so they have the same D: KS is invariant under the monotone
map x -> x².
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from ..exceptions import InvalidInputError

#: p-value above which a fit is called "not rejected".
ALPHA = 0.05


class DistributionFit(NamedTuple):
    """One fitted distribution and its goodness of fit."""

    name: str
    """'maxwell (chi3) on |e|', 'chi2(3) on |e|^2', ..."""
    data: str
    """'norm' or 'squared norm'."""
    dist: str
    """scipy.stats name."""
    params: tuple[float, ...]
    """scipy shape(s), loc, scale."""
    ks_statistic: float
    ks_pvalue: float
    log_likelihood: float

    @property
    def accepted(self) -> bool:
        """KS does not reject the fit at :data:`ALPHA`."""
        return self.ks_pvalue > ALPHA

    def pdf(self, x: ArrayLike) -> np.ndarray:
        """Density at x (in the fitted data's units)."""
        return getattr(stats, self.dist).pdf(np.asarray(x, float), *self.params)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return {
            "name": self.name,
            "data": self.data,
            "dist": self.dist,
            "params": list(self.params),
            "ks_statistic": self.ks_statistic,
            "ks_pvalue": self.ks_pvalue,
            "log_likelihood": self.log_likelihood,
            "accepted": self.accepted,
        }


class ErrorFits(NamedTuple):
    """The fits of one sample of error norms."""

    maxwell_norm: DistributionFit
    chi2_squared: DistributionFit
    chi2_norm: DistributionFit
    chi_free_norm: DistributionFit

    @property
    def best_on_norm(self) -> DistributionFit:
        """The fit of the norm itself with the smallest KS statistic."""
        return min(
            (self.maxwell_norm, self.chi2_norm, self.chi_free_norm), key=lambda f: f.ks_statistic
        )

    def verdict(self) -> str:
        """One sentence: which reading of the paper's claim fits."""
        mx, c2n, cf = self.maxwell_norm, self.chi2_norm, self.chi_free_norm

        def ok(f: DistributionFit) -> str:
            return "not rejected" if f.accepted else "rejected"

        return (
            f"Maxwell (chi, 3 DOF) on the norm: {ok(mx)} (D={mx.ks_statistic:.3f}, "
            f"p={mx.ks_pvalue:.2g}; chi2(3) on the squared norm is the same model, same D); "
            f"chi2(3) on the norm itself: {ok(c2n)} (D={c2n.ks_statistic:.3f}, "
            f"p={c2n.ks_pvalue:.2g}); free-DOF chi: df={cf.params[0]:.2f} "
            f"(D={cf.ks_statistic:.3f}); "
            f"best on the norm: {self.best_on_norm.name}."
        )

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return {k: getattr(self, k).as_dict() for k in self._fields} | {
            "best_on_norm": self.best_on_norm.name
        }


def _fit(name: str, data_name: str, dist: str, x: np.ndarray, **fixed: float) -> DistributionFit:
    d = getattr(stats, dist)
    c = float(
        np.sqrt(np.mean(x * x))
    )  # fit unit-scale data: the optimiser's tolerances are absolute
    *shapes, loc, scale = (float(p) for p in d.fit(x / c, **fixed))
    params = (*shapes, loc * c, scale * c)
    ks = stats.kstest(x, dist, args=params)
    ll = float(np.sum(d.logpdf(x, *params)))
    return DistributionFit(name, data_name, dist, params, float(ks.statistic), float(ks.pvalue), ll)


def fit_error_distributions(errors: ArrayLike) -> ErrorFits:
    """Fit Maxwell / χ²₃ / free-DOF χ to positive error norms ``errors`` [m].

    Raises:
        InvalidInputError: with fewer than 3 finite positive values.
    """
    x = np.asarray(errors, dtype=float)
    x = x[np.isfinite(x) & (x > 0)]
    if x.size < 3:
        raise InvalidInputError(f"need at least 3 positive errors to fit, got {x.size}")
    return ErrorFits(
        maxwell_norm=_fit("maxwell (chi, 3 DOF) on |e|", "norm", "maxwell", x, floc=0.0),
        chi2_squared=_fit("chi2(3) on |e|^2", "squared norm", "chi2", x * x, f0=3.0, floc=0.0),
        chi2_norm=_fit("chi2(3) on |e| (paper's wording)", "norm", "chi2", x, f0=3.0, floc=0.0),
        chi_free_norm=_fit("chi (free DOF) on |e|", "norm", "chi", x, floc=0.0),
    )


def gamma_shape(x: ArrayLike, axis: int = -1) -> np.ndarray:
    r"""Maximum-likelihood shape of a gamma law (location 0) fitted to positive ``x``.

    Solves :math:`\log a - \psi(a) = \log \bar x - \overline{\log x}` by Newton's method,
    vectorised along ``axis`` (a bootstrap statistic). The free-DOF χ of a norm ``e`` is the
    gamma of ``e²`` with shape df / 2 (the Jacobian of e -> e² does not depend on the
    parameters, so the MLEs agree): ``chi_df(e) = 2 gamma_shape(e**2)``.
    """
    from scipy import special

    a = np.moveaxis(np.asarray(x, dtype=float), axis, -1)
    s = np.log(a.mean(-1)) - np.log(a).mean(-1)
    s = np.maximum(s, 1e-12)
    k = (3.0 - s + np.sqrt((s - 3.0) ** 2 + 24.0 * s)) / (12.0 * s)  # Minka's start
    for _ in range(8):
        f = np.log(k) - special.digamma(k) - s
        k = np.maximum(k - f / (1.0 / k - special.polygamma(1, k)), 1e-6)
    return k


def chi_df(x: ArrayLike, axis: int = -1) -> np.ndarray:
    """Degrees of freedom of the maximum-likelihood χ (location 0) fitted to norms ``x``."""
    return 2.0 * gamma_shape(np.asarray(x, dtype=float) ** 2, axis=axis)


def _ks_d(x_sorted: np.ndarray, cdf: np.ndarray) -> np.ndarray:
    n = x_sorted.shape[-1]
    i = np.arange(1, n + 1)
    return np.maximum((i / n - cdf).max(-1), (cdf - (i - 1) / n).max(-1))


#: The fixed-shape readings of "the norm is χ²₃" a parametric bootstrap can test, with
#: their scipy law, fixed shape and closed-form maximum-likelihood scale.
MODELS = {
    "maxwell": ("maxwell (chi, 3 DOF) on |e|", lambda x: np.sqrt(np.mean(x * x, -1) / 3.0)),
    "chi2_norm": ("chi2(3) on |e| (paper's wording)", lambda x: np.mean(x, -1) / 3.0),
}


def _cdf(model: str, x: np.ndarray, scale: np.ndarray) -> np.ndarray:
    if model == "maxwell":
        return stats.maxwell.cdf(x / scale[..., None])
    return stats.chi2.cdf(x / scale[..., None], 3)


def _draw(model: str, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    if model == "maxwell":
        return np.sqrt(rng.chisquare(3, shape))
    return rng.chisquare(3, shape)


def parametric_ks(
    errors: ArrayLike, model: str, resamples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """KS statistic of a fixed-shape model with its scale fitted, and its parametric-bootstrap
    p-value (Lilliefors' test: the scale is refitted on every simulated sample, so the
    p-value is not optimistic as the plain KS p-value with fitted parameters is).

    Args:
        errors: Positive error norms.
        model: ``"maxwell"`` (the isotropic Gaussian model: χ₃ on the norm, σ²χ²₃ on its
            square) or ``"chi2_norm"`` (a χ²₃ density on the norm itself).
        resamples: Simulated samples.
        seed: Their seed.

    Returns:
        (D, p).
    """
    if model not in MODELS:
        raise InvalidInputError(f"unknown model {model!r}; valid: {', '.join(MODELS)}")
    x = np.sort(np.asarray(errors, dtype=float))
    x = x[np.isfinite(x) & (x > 0)]
    if x.size < 3:
        raise InvalidInputError(f"need at least 3 positive errors to fit, got {x.size}")
    fit_scale = MODELS[model][1]
    d = float(_ks_d(x, _cdf(model, x, np.asarray(fit_scale(x)))))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1CE]))
    sim = np.sort(_draw(model, rng, (resamples, x.size)), axis=-1)  # unit scale: D is scale-free
    db = _ks_d(sim, _cdf(model, sim, fit_scale(sim)))
    return d, float((1 + np.count_nonzero(db >= d)) / (resamples + 1))
