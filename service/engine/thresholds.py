"""Detection thresholds for the chi-square-type statistic ``g_s = r' sigma_hat^-1 r``.

Two choices, selectable per stream:

``"chi2"`` -- Proposition 1 of the paper: ``tau = 2 P^-1(m/2, 1 - alpha) = chi2.ppf(1-alpha, m)``.
    Exact when the residual covariance is *known*. With ``sigma_hat`` estimated from only ``T_c``
    residuals it is too low: measured here, m=3, T_c=20, alpha=0.005 gives a false-alarm rate of
    about 2.2 % (4.4x nominal) and m=34, T_c=200, alpha=0.001 about 2.7 % (27x). This is the
    likely cause of the elevated 14-bus FAR that the paper attributes to "the limited covariance
    estimation horizon".

``"exact"`` (default) -- the finite-sample threshold for the estimator Algorithm 1 uses (line 7),
    ``sigma_hat = 1/(T_c-1) * sum_k r[k] r[k]'`` (no centring). Derivation: for iid
    ``r[k] ~ N(0, Sigma)``, ``W = sum_k r[k] r[k]'`` is Wishart ``W_m(T_c, Sigma)``; for a fresh
    ``r ~ N(0, Sigma)`` independent of ``W``, ``T_c r' W^-1 r`` is Hotelling's ``T^2(m, T_c)``, and
    ``T^2(m, n) = n m / (n - m + 1) F(m, n - m + 1)``. Since ``sigma_hat = W / (T_c - 1)``,

        g_s = (T_c - 1) r' W^-1 r  ~  (T_c - 1) m / (T_c - m + 1) * F(m, T_c - m + 1),

    so ``tau_s = (T_c - 1) m / (T_c - m + 1) * F.ppf(1 - alpha, m, T_c - m + 1)``. It tends to
    the Prop. 1 value as ``T_c -> inf``. Like Prop. 1 it assumes iid Gaussian residuals; the
    one-step forecast residuals of a real forecaster are only approximately so.

``T_c <= m`` makes ``sigma_hat`` singular (rank at most ``T_c``), so it is rejected.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy import stats

ThresholdKind = Literal["exact", "chi2", "empirical"]


class ThresholdError(ValueError):
    """A threshold cannot be computed for these parameters."""


def _check_alpha(alpha: float) -> None:
    if not 0.0 < alpha < 1.0:
        raise ThresholdError(f"alpha must lie in (0, 1), got {alpha}")


def chi2_threshold(m: int, alpha: float) -> float:
    """Proposition 1: ``tau = 2 P^-1(m/2, 1 - alpha)``, the chi-square(m) quantile.

    >>> round(chi2_threshold(3, 0.005), 3), round(chi2_threshold(34, 0.001), 3)
    (12.838, 65.247)
    """
    if m < 1:
        raise ThresholdError(f"m must be >= 1, got {m}")
    _check_alpha(alpha)
    # tau = 2 P^-1(m/2, 1 - alpha); the regularised lower incomplete gamma inverse is gammaincinv
    return float(stats.chi2.ppf(1.0 - alpha, m))


def exact_threshold(m: int, T_c: int, alpha: float) -> float:
    """Finite-sample threshold for ``sigma_hat`` of Algorithm 1, line 7 (see module docstring).

    >>> round(exact_threshold(3, 20, 0.005), 2)
    19.09
    """
    if m < 1:
        raise ThresholdError(f"m must be >= 1, got {m}")
    _check_alpha(alpha)
    if T_c <= m:
        raise ThresholdError(
            f"T_c={T_c} calibration residuals cannot estimate a {m}x{m} covariance: "
            f"sigma_hat is singular unless T_c > m"
        )
    d2 = T_c - m + 1
    # g_s ~ (T_c - 1) m / (T_c - m + 1) * F(m, T_c - m + 1)
    return float((T_c - 1) * m / d2 * stats.f.ppf(1.0 - alpha, m, d2))


def threshold(kind: ThresholdKind, m: int, alpha: float, T_c: int) -> float:
    """``tau_s`` for a parametric ``kind`` (``"exact"`` or ``"chi2"``): known before any data.

    ``"empirical"`` needs the calibration scores (:func:`empirical_threshold`); for it this
    returns the ``"exact"`` value, its floor (the detector uses the larger of the two).
    """
    if kind == "chi2":
        return chi2_threshold(m, alpha)
    if kind in ("exact", "empirical"):
        return exact_threshold(m, T_c, alpha)
    raise ThresholdError(f"unknown threshold kind {kind!r}; use 'exact', 'chi2' or 'empirical'")


# ---------------------------------------------------------------------------- calibrated
# Thresholds from the calibration statistics themselves (the ``"empirical"`` kind, default of
# the ``default`` profile). Real forecast residuals are heavy-tailed (load steps: excess
# kurtosis ~12, field notes 6) and the covariance of later minutes differs from the
# calibration window's, so the Gaussian F form above does not hold there.


def conformal_threshold(scores: np.ndarray, alpha: float) -> float | None:
    """The ``ceil((n + 1)(1 - alpha))``-th smallest of ``n`` calibration scores.

    Guarantee (split conformal, Vovk et al. 2005; Angelopoulos & Bates 2021): if a fresh
    online score is exchangeable with the ``n`` calibration scores, ``P(g > tau) <= alpha``,
    and ``>= alpha - 1/(n + 1)`` without ties, whatever their distribution. ``None`` when
    ``n`` is too small for that order statistic to exist (``(n + 1) alpha < 1``).

    >>> conformal_threshold(np.arange(1.0, 100.0), 0.05)  # n = 99: the 95th smallest
    95.0
    """
    _check_alpha(alpha)
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    n = s.size
    j = int(np.ceil((n + 1) * (1.0 - alpha)))
    if j > n or n == 0:
        return None
    return float(s[j - 1])


def gpd_threshold(scores: np.ndarray, alpha: float, tail: float = 0.1) -> float:
    """Peaks over threshold: a generalised Pareto tail fitted above the ``1 - tail`` quantile.

    For a threshold ``u`` high enough, ``P(g > u + y | g > u) ~ (1 + xi y / sigma)^(-1/xi)``
    (Pickands-Balkema-de Haan), so ``tau = u + sigma/xi ((tail/alpha)^xi - 1)`` (``xi -> 0``:
    ``u + sigma log(tail/alpha)``). ``xi`` and ``sigma`` by the method of moments of the
    exceedances (Hosking & Wallis 1987 recommend it over maximum likelihood for fewer than
    ~500 exceedances), ``xi`` clipped to [-0.25, 0.45] so a short sample cannot give an
    absurd tail. An asymptotic, not a finite-sample, guarantee: used where ``alpha`` is too
    small for :func:`conformal_threshold` to have ``1/alpha`` scores to work with.

    >>> rng = np.random.default_rng(0)
    >>> round(gpd_threshold(rng.exponential(size=20000), 0.001), 1)  # exact: log(1000) = 6.9
    6.9
    """
    _check_alpha(alpha)
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    if s.size < 20:
        raise ThresholdError(f"a tail fit needs at least 20 scores, got {s.size}")
    if alpha >= tail:
        return float(np.quantile(s, 1.0 - alpha))
    u = float(np.quantile(s, 1.0 - tail))
    y = s[s > u] - u
    if y.size < 5 or not np.any(y > 0):
        return u
    mean, var = float(y.mean()), float(y.var(ddof=1)) if y.size > 1 else 0.0
    if var <= 0.0:
        return u + mean
    xi = float(np.clip(0.5 * (1.0 - mean * mean / var), -0.25, 0.45))
    sigma = mean * (1.0 - xi)  # E[Y] = sigma / (1 - xi)
    ratio = tail / alpha
    if abs(xi) < 1e-6:
        return u + sigma * float(np.log(ratio))
    return u + sigma / xi * (ratio**xi - 1.0)


def empirical_threshold(scores: np.ndarray, alpha: float, min_exceedances: float = 5.0) -> float:
    """``tau`` from the calibration scores: conformal where ``n alpha >= min_exceedances``,
    else the peaks-over-threshold tail fit (:func:`gpd_threshold`)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    if s.size * alpha >= min_exceedances:
        tau = conformal_threshold(s, alpha)
        if tau is not None:
            return tau
    return gpd_threshold(s, alpha)
