"""Proposition 1 and the exact finite-sample threshold (Monte Carlo FAR)."""

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, ThresholdError, chi2_threshold, exact_threshold
from fmguard.engine.detector import sigma_hat_from_residuals


def test_prop1_numbers_from_the_paper():
    assert chi2_threshold(3, 0.005) == pytest.approx(12.838, abs=5e-4)
    assert chi2_threshold(1, 0.005) == pytest.approx(7.879, abs=5e-4)
    assert chi2_threshold(34, 0.001) == pytest.approx(65.247, abs=5e-4)


def test_exact_threshold_tends_to_prop1():
    assert exact_threshold(3, 20, 0.005) > chi2_threshold(3, 0.005)
    assert exact_threshold(3, 10**6, 0.005) == pytest.approx(chi2_threshold(3, 0.005), rel=1e-3)


@pytest.mark.parametrize("m,T_c", [(3, 3), (34, 34), (34, 20)])
def test_singular_calibration_window_is_rejected(m, T_c):
    with pytest.raises(ThresholdError, match="singular"):
        exact_threshold(m, T_c, 0.01)
    with pytest.raises(ValueError, match="singular"):
        DetectorConfig(profile="paper", m=m, T_c=T_c)


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 2.0])
def test_alpha_out_of_range(alpha):
    with pytest.raises(ThresholdError):
        chi2_threshold(3, alpha)


def _monte_carlo_far(m, T_c, alpha, calibrations, tests_each, seed):
    """FAR of g_s = r' sigma_hat^-1 r with sigma_hat estimated as the detector does."""
    rng = np.random.default_rng(seed)
    far = {"chi2": 0.0, "exact": 0.0}
    tau = {"chi2": chi2_threshold(m, alpha), "exact": exact_threshold(m, T_c, alpha)}
    chunk = 250
    for start in range(0, calibrations, chunk):
        n = min(chunk, calibrations - start)
        R = rng.standard_normal((n, T_c, m))  # calibration residuals, Sigma = I wlog
        S_inv = np.linalg.inv(sigma_hat_from_residuals(R))
        r = rng.standard_normal((n, tests_each, m))  # fresh nominal residuals
        g = np.einsum("ntm,nmj,ntj->nt", r, S_inv, r)
        for kind in far:
            far[kind] += float((g > tau[kind]).sum())
    total = calibrations * tests_each
    return {k: v / total for k, v in far.items()}


@pytest.mark.parametrize(
    "m,T_c,alpha,calibrations,tests_each",
    [(3, 20, 0.005, 20000, 100), pytest.param(34, 200, 0.001, 4000, 500, marks=pytest.mark.slow)],
)
def test_monte_carlo_far_prop1_misses_and_exact_hits(m, T_c, alpha, calibrations, tests_each):
    far = _monte_carlo_far(m, T_c, alpha, calibrations, tests_each, seed=m * 1000 + T_c)
    # Prop. 1 with an estimated covariance: far above its nominal FAR (measured 4x and 27x)
    assert far["chi2"] > 3 * alpha
    # the exact finite-sample threshold: within +-30 % of alpha
    assert abs(far["exact"] - alpha) < 0.3 * alpha, far
