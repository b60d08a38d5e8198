"""The default profile's online step for a stream that is not quarantined, in one compiled pass.

Per online step the default profile computes Algorithm 1's statistic (lines 9-10), tests it
against the locally scaled, corrected threshold (line 11 with :mod:`.scale` and
:mod:`.adaptive`), updates that correction, turns ``g_s`` into normal scores
(:class:`fmguard.engine.sequential.NormalScores`), steps both CUSUMs
(:class:`fmguard.engine.sequential.Cusum`) and their corrections, folds ``g_s`` into the local
scale, runs the replay fingerprint (:mod:`.replay`), and, when no test fired, writes line 12's
blend into both buffers (:mod:`.buffer`) and folds the residual into the tracked
``sigma_hat`` (:class:`fmguard.engine.covariance.CovarianceTracker`). In Python that is some
forty small calls and attribute updates per stream and step; :func:`online_step` does them in
one call. The objects keep their state in small float64 arrays (``values`` of the corrections, the
CUSUM and the local scale; the rings, the fingerprint's and the tracker's arrays), which the
kernel updates in place, so snapshots, status and the Python path see one state; the
detector does the integer bookkeeping (ring heads, the tracker's count) after the call.

It is the same arithmetic, in the same order, as the Python path of
:meth:`fmguard.engine.StreamDetector._online` (``tests/unit/test_online_tests.py`` steps a
detector both ways over nominal data, alarms, quarantines and resyncs and compares every
step and the state after it); ``g_s`` is :func:`fmguard.engine.covariance.residual_statistic`'s,
summed in index order. It runs where the default profile's common case holds (every channel
active, the step, CUSUM and lower tests with their corrections, the local scale, no exact
repeats in calibration, no subspace or parity test) and the stream is not quarantined; every
other step takes the Python path. Alarmed steps (the forecast stands in the buffer) and the
tracker's periodic refresh are finished in Python.

Numba's cache (``cache=True``) keys :func:`online_step` on this file alone: a change of a
compiled function it calls from another module (:func:`fmguard.engine.horizon.horizon_statistic`,
whose revision bound came on 2026-12-24) is not seen, and a stale cache would run the old
callee here while the Python path runs the new one. Change this file with any such change
(this paragraph did), or delete ``service/engine/__pycache__/*.nb[ic]``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .adaptive import boosted, implausible
from .buffer import _write_blend
from .covariance import _track_step, residual_statistic
from .horizon import horizon_statistic
from .replay import _replay_step

#: ``flags`` bits of :func:`online_step`: the tests that fired, and whether the buffers and
#: the tracker were written (no test fired)
STEP, CUSUM, LOWER, REPLAY, WRITTEN, HORIZON = 1, 2, 4, 8, 16, 32

#: ``params`` of :func:`online_step`, by index: the three corrections' ``(alpha, eta,
#: log c_max, run, K, T_0)`` (step, upper CUSUM, lower CUSUM; ``K``, ``T_0`` the warm start,
#: ``T_0 = 0`` none), the CUSUM's ``(kappa, 1/sqrt(v), kappa_low, h_up, h_low)``, the local
#: scale's ``(g_bar, tau, lam)``, the replay window ``W``, the CUSUMs' ceiling ``R``
#: (:mod:`.sequential`; 0: none) and the three corrections' floors ``log c_min`` (line 12's
#: ``theta`` is an argument of its own: one per channel)
N_PARAMS = 31


_implausible = njit(cache=True, inline="always")(implausible)
_boosted = njit(cache=True, inline="always")(boosted)


@njit(cache=True, inline="always")
def _adapt(exceeded: bool, p: np.ndarray, i: int, v: np.ndarray, x_min: float) -> None:
    """:meth:`fmguard.engine.adaptive.AdaptiveThreshold.update` on ``v = [x, streak, c, n,
    k, t0]`` with the parameters ``p[i : i + 6] = (alpha, eta, log c_max, run, K, T_0)`` and
    the floor ``x_min = log c_min``."""
    v[3] += 1.0
    if exceeded:
        v[1] += 1.0
        return
    x, streak = v[0], v[1]
    if x == x_min and streak == 0.0:
        return
    alpha = p[i]
    if 0.0 < streak <= p[i + 3]:
        v[4] += 1.0  # an episode
        if p[i + 5] != 0.0 and v[5] == 0.0 and _implausible(v[4], v[3], alpha):
            v[5] = v[3]  # the warm start engages
    eta = _boosted(p[i + 1], p[i + 4], p[i + 5], v[3], v[5])  # AdaptiveThreshold.rate
    x = x - eta * alpha
    if streak <= p[i + 3]:
        x += eta * (1.0 - alpha) * streak
    x = min(p[i + 2], max(x_min, x))
    v[0] = x
    v[1] = 0.0
    v[2] = math.exp(x)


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
def online_step(
    y: np.ndarray, y_hat: np.ndarray, r: np.ndarray, u: np.ndarray, mismatch: float,
    rp_n: int, rp_head: int, head: int, track: bool,
    inv: np.ndarray, tau_s: float, p: np.ndarray,
    a_v: np.ndarray, b_v: np.ndarray, l_v: np.ndarray, cu_v: np.ndarray, sc_v: np.ndarray,
    sorted_: np.ndarray, table: np.ndarray,
    replay: bool, hist: np.ndarray, leads: np.ndarray, lead_ring: np.ndarray,
    run: np.ndarray, z: np.ndarray, inv_d: np.ndarray, rp_thresh: float,
    B: np.ndarray, R: np.ndarray, L: int, theta: np.ndarray, sigma: np.ndarray, lam: float,
    hz_idx: np.ndarray, hz_clip: np.ndarray, hz_inv: np.ndarray, hz_r: np.ndarray,
    hz_p: np.ndarray, hz_a_v: np.ndarray, hz_sc_v: np.ndarray, hz_q: np.ndarray,
    hz_g: np.ndarray, has_far: bool, far: np.ndarray,
) -> tuple[int, float, float]:  # fmt: skip
    """One online step (module docstring); returns ``(flags, g_s, c_s)``, ``flags`` the
    bits :data:`STEP` ... :data:`HORIZON`, ``c_s = s c`` the step threshold's factor (the
    threshold is ``tau_s c_s``). The first nine arguments and the last two change every
    step; the others only with the detector's arrays (``StreamDetector._kernel_args``).
    ``r``, ``u`` are written; ``a_v``, ``b_v``, ``l_v`` (the corrections' ``[x, streak,
    c]``), ``cu_v`` (``[up, low]``), ``sc_v`` (``[ewma]``), the replay arrays (``replay``:
    the fingerprint runs, at ``rp_n`` held samples and ring position ``rp_head``), ``B``,
    ``R`` (at ``head``, when no test fired) and, with ``track`` and no test fired, ``sigma``
    and ``inv`` are updated in place. The horizon test (:mod:`.horizon`) runs where
    ``has_far`` (this sample's ``h``-step forecast ``far`` exists): ``hz_idx``, ``hz_clip``,
    ``hz_inv`` its channels, clip and inverse, ``hz_r`` scratch, ``hz_p`` its parameters
    ``(tau, g_bar, lam, alpha, eta, log c_max, run, K, T_0, h, scale tau, log c_min)``;
    ``hz_a_v`` (its
    correction), ``hz_sc_v`` (its scale), ``hz_q`` (``[quiet]``) and ``hz_g`` (``[g_h]``) are
    updated in place.
    """
    # lines 9-10: r = y~ - y_hat, u = sigma^-1 r, g_s = r' u
    g = residual_statistic(y, y_hat, inv, r, u)
    # line 11 against tau_s s c (local scale, online correction)
    s = sc_v[0]
    c_s = s * a_v[2]
    step = g > tau_s * c_s
    _adapt(step, p, 0, a_v, p[28])
    # the CUSUMs on normal scores: the upper side on the locally scaled score, the lower
    # side against the louder of the calibrated and the tracked sigma_hat
    z_up = _score(sorted_, table, g / s)
    cm = max(1.0, mismatch)
    zs = z_up if (s == 1.0 and cm == 1.0) else _score(sorted_, table, g * cm)
    z_scale = p[19]
    zl = zs * z_scale
    zu = z_up * z_scale
    h_up = p[21] * b_v[2]
    h_low = p[22] * l_v[2]
    up = max(0.0, cu_v[0] + zu - p[18])
    low = max(0.0, cu_v[1] - zl - p[20])
    if p[27] > 0.0:  # the ceiling: an alarm ends with its evidence
        up = min(up, h_up + p[27] * p[18])
        low = min(low, h_low + p[27] * p[20])
    cu_v[0] = up
    cu_v[1] = low
    cusum = up > h_up
    lower = low > h_low
    _adapt(cusum, p, 6, b_v, p[29])
    _adapt(lower, p, 12, l_v, p[30])
    # the horizon test (.horizon), where this sample's h-step forecast exists: quiet for h
    # samples after a step or cusum alarm, else against tau_h s_h c_h
    horizon = False
    if has_far:
        gh = horizon_statistic(y, y_hat, far, hz_idx, hz_clip, hz_inv, hz_r)
        hz_g[0] = gh
        if step or cusum:
            hz_q[0] = np.int64(hz_p[9])
        if hz_q[0] > 0:
            hz_q[0] -= 1
        else:
            s_h = hz_sc_v[0]
            horizon = gh > hz_p[0] * s_h * hz_a_v[2]
            _adapt(horizon, hz_p, 3, hz_a_v, hz_p[11])
            e_h = min(gh, hz_p[10] * s_h) / hz_p[1]
            hz_sc_v[0] = max(1.0, s_h + hz_p[2] * (e_h - s_h))
    # the replay fingerprint (independent of the buffer)
    hit = False
    if replay:
        j = _replay_step(hist, leads, lead_ring, run, z, y, inv_d, rp_n, rp_head, rp_thresh)
        hit = run[j] >= p[26]
    flags = (STEP if step else 0) | (CUSUM if cusum else 0) | (LOWER if lower else 0)
    flags |= (REPLAY if hit else 0) | (HORIZON if horizon else 0)
    if flags == 0:
        # line 12 on both rings, and sigma_hat follows the non-alarmed residual
        _write_blend(B, R, head, L, y, y_hat, theta)
        if track:
            c = lam / (1.0 - lam)
            _track_step(sigma, inv, r, u, lam, c / (1.0 + c * g))
        flags |= WRITTEN
    # the local scale folds in this step's g_s (clipped at tau s) for the next step
    e = min(g, p[24] * s) / p[23]
    sc_v[0] = max(1.0, s + p[25] * (e - s))
    return flags, g, c_s


def pack_params(corrections: tuple, cusum, scale, replay_window: int) -> np.ndarray:
    """The ``params`` array of :func:`online_step` from the detector's objects (once per
    calibration: none of these change online)."""
    p = np.empty(N_PARAMS)
    for k, a in enumerate(corrections):
        p[6 * k : 6 * k + 6] = (a.alpha, a.eta, a.x_max, a.run, a.boost, a.warm)
    p[18:23] = (cusum.kappa, cusum._scale, cusum.kappa_low, cusum.h_up, cusum.h_low)
    p[23:26] = (scale.g_bar, scale.tau, scale.lam)
    p[26] = replay_window
    p[27] = cusum.ceiling
    p[28:31] = [a.x_min for a in corrections]
    return p
