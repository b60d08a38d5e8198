"""The tracked sigma_hat keeps a floor: residuals that stay in a subspace cannot make it
singular (:class:`fmguard.engine.covariance.CovarianceTracker`, "The floor")."""

from __future__ import annotations

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.engine.covariance import FLOOR, CovarianceTracker
from fmguard.forecasters.ar import ARForecaster


def calibrated(m: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(10 * m, m)) * rng.uniform(0.5, 3.0, m)
    return A.T @ A / (10 * m)


def smallest(tr: CovarianceTracker) -> float:
    """The smallest eigenvalue of the tracked sigma in calibrated units."""
    return float(np.linalg.eigvalsh(tr.sigma / np.outer(tr.sd, tr.sd))[0])


@pytest.mark.parametrize("subspace", ["zero", "equal channels"])
def test_residuals_in_a_subspace_for_many_half_lives_leave_sigma_invertible(subspace):
    m, halflife = 4, 20.0
    S = calibrated(m, 0)
    tr = CovarianceTracker(S, halflife, refresh=1000)
    assert tr.refresh == 40  # at most two half-lives between refreshes
    rng = np.random.default_rng(1)
    for n in range(1, 3001):  # 150 half-lives: 2^-150 of the calibration left, unfloored
        r = np.zeros(m) if subspace == "zero" else np.full(m, rng.normal(0, 0.1))
        u = tr.inv @ r
        tr.update(r, float(r @ u), u)  # every refresh inverts sigma: never raises
        if n % tr.refresh == 0:
            assert smallest(tr) >= FLOOR * (1 - 1e-9)
            assert np.allclose(tr.inv @ tr.sigma, np.eye(m), atol=1e-6)
        assert smallest(tr) >= FLOOR / 4 * (1 - 1e-9)  # between refreshes: two half-lives
    assert tr.floored > 0
    # the directions the residuals left are held at the floor, not at 2^-150 of calibration
    assert smallest(tr) < 10 * FLOOR


def test_healthy_residuals_never_reach_the_floor():
    m = 34
    S = calibrated(m, 2)
    a = CovarianceTracker(S, 200.0, refresh=100)
    b = CovarianceTracker(S, 200.0, refresh=100)
    rng = np.random.default_rng(3)
    C = np.linalg.cholesky(S)
    for _ in range(3000):
        r = C @ rng.normal(size=m)
        g = float(r @ a.inv @ r)
        a.update(r, g)
        b.update_reference(r, g)
    assert a.floored == 0 and b.floored == 0
    assert np.array_equal(a.sigma, b.sigma) and np.array_equal(a.inv, b.inv)
    assert smallest(a) > 0.05  # far from the floor: the data's own spread


def test_a_stream_whose_channels_become_equal_keeps_a_floor_in_its_steps():
    """The flood test's stream, in a detector: calibrated on four noisy channels, then four
    equal channels (a period-7 sawtooth with one noise for all, as duplicated sensors
    give): every residual is then equal in all channels, and with the tracker's half-life of
    20 steps its sigma kept 2^-50 of the calibration off that direction at the first refresh
    (1,000 updates), singular in floating point: the refresh's inversion raised in the step
    (or, here, returned an inverse of size 1e23, and from there round-off residuals alarmed
    on most steps, which the tracker then no longer followed: 1,360 of 2,100 online steps
    tracked). Now the refreshes (every 40 updates) hold the floor."""
    cfg = DetectorConfig(m=4, L=20, T_c=40, track_halflife=20.0, tests=("step",))
    det = StreamDetector(cfg)
    fc = ARForecaster(threads=1)
    rng = np.random.default_rng(5)
    n_cal = cfg.T_w + cfg.T_c
    online = 0
    for k in range(n_cal + 2100):
        saw = (k % 7) * 0.01
        noise = rng.normal(0, 0.01, 4) if k < n_cal else np.full(4, rng.normal(0, 0.01))
        (step,) = step_batch([(det, saw + noise)], fc)
        assert not isinstance(step, Exception), step
        online += step.phase.value == "online"
    tr = det._on.tracker
    assert tr is not None and tr.floored >= 1
    assert tr.updates >= 0.99 * online > 2000  # alarms (untracked) at the nominal rate only
    assert smallest(tr) >= FLOOR / 4 * (1 - 1e-9)
    assert np.isfinite(tr.inv).all()
    # a residual of calibrated size off the equal-channel direction: large, but bounded by
    # the floor (it was 2^50 times the calibration's g_s)
    r = tr.sd * np.array([1.0, -1.0, 1.0, -1.0])
    assert float(r @ tr.inv @ r) <= 4 * 4 / FLOOR
