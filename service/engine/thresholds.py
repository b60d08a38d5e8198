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

from scipy import stats

ThresholdKind = Literal["exact", "chi2"]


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
    """``tau_s`` for the chosen ``kind`` (``"exact"`` or ``"chi2"``)."""
    if kind == "chi2":
        return chi2_threshold(m, alpha)
    if kind == "exact":
        return exact_threshold(m, T_c, alpha)
    raise ThresholdError(f"unknown threshold kind {kind!r}; use 'exact' or 'chi2'")
