"""The default profile's upper- and lower-tail tests of one online step, in one compiled pass.

Per online step the default profile computes Algorithm 1's statistic (lines 9-10), tests it
against the locally scaled, corrected threshold (line 11 with :mod:`.scale` and
:mod:`.adaptive`), updates the step threshold's correction, turns ``g_s`` into normal scores
(:class:`fmguard.engine.sequential.NormalScores`), steps both CUSUMs
(:class:`fmguard.engine.sequential.Cusum`), updates their corrections and folds ``g_s`` into
the local scale. In Python that is about twenty small calls and attribute updates per stream
and step; :func:`online_tests` does all of it in one call, on the objects' scalars passed in
and their new values returned (the objects keep their state: the caller writes the values
back, so snapshots, status and the Python path see one state).

It is the same arithmetic, in the same order, as the Python path of
:meth:`fmguard.engine.StreamDetector._online` (``tests/unit/test_online_tests.py`` steps a
detector both ways over nominal data, alarms, quarantines and resyncs and compares every
step); ``g_s`` is :func:`fmguard.engine.covariance.residual_statistic`'s, summed in index
order. It runs where the default profile's common case holds (every channel active, the
step, CUSUM and lower tests with their corrections, the local scale, no exact repeats in
calibration, no subspace or parity test) and the stream is not quarantined (the local scale
then folds in this step's final ``g_s``); every other step takes the Python path.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _adapt(
    exceeded: bool, alpha: float, eta: float, x_max: float, run: int, x: float, streak: int,
    c: float,
) -> tuple[float, int, float]:  # fmt: skip
    """:meth:`fmguard.engine.adaptive.AdaptiveThreshold.update`: the new ``(x, streak, c)``."""
    if exceeded:
        return x, streak + 1, c
    if x == 0.0 and streak == 0:
        return x, streak, c
    nx = x - eta * alpha
    if streak <= run:
        nx += eta * (1.0 - alpha) * streak
    nx = min(x_max, max(0.0, nx))
    return nx, 0, math.exp(nx)


@njit(cache=True, inline="always")
def _score(sorted_: np.ndarray, table: np.ndarray, x: float) -> float:
    """:meth:`fmguard.engine.sequential.NormalScores.__call__` (``x`` finite): the table
    entry at the sum of the left and right insertion points of ``x``."""
    n = sorted_.shape[0]
    lo, hi = 0, n
    while lo < hi:  # bisect_left
        mid = (lo + hi) // 2
        if sorted_[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    left = lo
    hi = n
    while lo < hi:  # bisect_right, from the left point on
        mid = (lo + hi) // 2
        if x < sorted_[mid]:
            hi = mid
        else:
            lo = mid + 1
    return table[left + lo]


@njit(cache=True)
def online_tests(
    y: np.ndarray, y_hat: np.ndarray, inv: np.ndarray, r: np.ndarray, u: np.ndarray,
    tau_s: float, mismatch: float,
    a_alpha: float, a_eta: float, a_xmax: float, a_run: int, a_x: float, a_streak: int,
    a_c: float,
    b_alpha: float, b_eta: float, b_xmax: float, b_run: int, b_x: float, b_streak: int,
    b_c: float,
    l_alpha: float, l_eta: float, l_xmax: float, l_run: int, l_x: float, l_streak: int,
    l_c: float,
    sorted_: np.ndarray, table: np.ndarray,
    kappa: float, z_scale: float, kappa_low: float, h_up: float, h_low: float, up: float,
    low: float,
    g_bar: float, s_tau: float, s_lam: float, ewma: float,
):  # fmt: skip
    """One online step's tests (module docstring); ``r``, ``u`` are written.

    Arguments: the sample and forecast, ``sigma_hat^-1`` (tracked), ``tau_s``, the tracked
    covariance's mismatch; the three corrections' ``(alpha, eta, log c_max, run, x, streak,
    c)`` (``a_`` step, ``b_`` upper CUSUM, ``l_`` lower CUSUM); the normal scores' sorted
    calibration scores and table; the CUSUM's ``(kappa, 1/sqrt(v), kappa_low, h_up, h_low,
    up, low)``; the local scale's ``(g_bar, tau, lam, ewma)``.

    Returns ``(g_s, c_s, step, cusum, lower, a_x, a_streak, a_c, b_x, b_streak, b_c,
    l_x, l_streak, l_c, up, low, ewma)``: the statistic, the step threshold's factor
    ``c_s = s c`` (the threshold is ``tau_s c_s``), which tests fired, and every new state
    value.
    """
    # lines 9-10: r = y~ - y_hat, u = sigma^-1 r, g_s = r' u
    m = y.shape[0]
    for i in range(m):
        r[i] = y[i] - y_hat[i]
    g = 0.0
    for i in range(m):
        acc = 0.0
        for j in range(m):
            acc += inv[i, j] * r[j]
        u[i] = acc
        g += r[i] * acc
    # line 11 against tau_s s c (local scale, online correction)
    s = ewma
    c_s = s * a_c
    step = g > tau_s * c_s
    a_x, a_streak, a_c = _adapt(step, a_alpha, a_eta, a_xmax, a_run, a_x, a_streak, a_c)
    # the CUSUMs on normal scores: the upper side on the locally scaled score, the lower
    # side against the louder of the calibrated and the tracked sigma_hat
    z_up = _score(sorted_, table, g / s)
    cm = max(1.0, mismatch)
    z = z_up if (s == 1.0 and cm == 1.0) else _score(sorted_, table, g * cm)
    zl = z * z_scale
    zu = z_up * z_scale
    up = max(0.0, up + zu - kappa)
    low = max(0.0, low - zl - kappa_low)
    cusum = up > h_up * b_c
    lower = low > h_low * l_c
    b_x, b_streak, b_c = _adapt(cusum, b_alpha, b_eta, b_xmax, b_run, b_x, b_streak, b_c)
    l_x, l_streak, l_c = _adapt(lower, l_alpha, l_eta, l_xmax, l_run, l_x, l_streak, l_c)
    # the local scale folds in this step's g_s (clipped at tau s) for the next step
    e = min(g, s_tau * s) / g_bar
    ewma = max(1.0, ewma + s_lam * (e - ewma))
    return (g, c_s, step, cusum, lower, a_x, a_streak, a_c, b_x, b_streak, b_c,
            l_x, l_streak, l_c, up, low, ewma)  # fmt: skip
