"""Sequential tests beside the per-step ``g_s``: CUSUMs on the calibration normal scores.

The per-step test ``g_s > tau_s`` of Algorithm 1 (line 11) sees one sample at a time. A
sustained small shift or a slow ramp (each ``g_s`` a little above its nominal mean) and a
frozen sensor or a replayed constant (each ``g_s`` far *below* it: the residuals vanish)
never cross ``tau_s``. Two one-sided CUSUMs (Page 1954) see them:

    S+[k] = max(0, S+[k-1] + z[k] - kappa),    S-[k] = max(0, S-[k-1] - z[k] - kappa),

on the normal score ``z[k] = Phi^-1((j + 1/2) / (n + 1))`` of ``g_s[k]``, where ``j`` is the
(mid-)rank of ``g_s[k]`` among the ``n`` cross-fitted calibration scores
(:class:`NormalScores`). If an online score is exchangeable with the calibration scores and
independent of the past ones, ``j`` is uniform on ``0..n`` whatever the residuals'
distribution, so the law of ``S`` is known exactly and the threshold ``h`` giving a per-step
alarm rate ``alpha`` is computed once (:func:`cusum_threshold`), with no Gaussian assumption.

The alarm is ``S > h``; ``S`` is not reset by an alarm, so a persistent shift keeps the test
alarming for as long as it lasts, and a nominal excursion ends once ``S`` falls back
(``S`` drifts down by ``kappa`` per step on average).

A ceiling ends the alarm with its evidence (``ceiling`` ``R``, :class:`Cusum`): each side is
held at or below its applied threshold plus ``R`` steps of its drift,

    S <- min(S, h c + R kappa),

``c`` the side's online correction (:mod:`.adaptive`). Without it a run is as long as ``S``
takes to drift back down from wherever the evidence left it: a coarsely quantised tank that
held its sample vector for 40 samples (its calibration's longest hold was 12) left the lower
side at 6.2 times its threshold and alarming 20 samples after the hold had ended (a run of
42), a quiet stretch of the grid at 25 Hz a run of 15 (``experiments/plant_variants.py``,
seed 11, ``alpha_s = 0.005``, forecaster ``ar``). With the ceiling an alarm ends about ``R``
steps after the evidence stops, and for as long as the evidence lasts (a freeze, a replayed
constant, a sustained shift) ``S`` stays at the ceiling, above the threshold: flagged
throughout, as before. Guarantee, stated: the ceiling lies above the threshold, so the
first alarm comes at the same step, and ``min`` and ``max(0, .)`` are monotone, so the capped
``S`` never exceeds the uncapped one on any sequence: the capped test alarms on a subset of
the uncapped test's steps, and its per-step rate is at most the rate :func:`cusum_threshold`
gives (exactly that for first alarms, lower in alarmed steps: runs are shorter).

Cost, stated and measured: a persistent attack whose evidence per step is weak sits close to
the ceiling and dips below the threshold on a step that happens to look nominal (a noise
removal on the thermal plant was flagged on 98 % of its steps without a ceiling, 85 % with
``R = 3``, 96 % with 10 and 30; ``fmguard evaluate``, forecaster ``ar``). The default
profile's ceiling is ``R = 30`` (``cusum_ceiling``, since 2026-12-24; it had none before):
large enough to cost noise removal's coverage 1-2 points, small enough that the alarm after
a long freeze ends about 30 steps after it (a 507-sample freeze of a univariate feed left the
uncapped lower side alarming through the next 549 noisy samples).

Serial correlation: one-step residuals of a real plant are not quite white, and a CUSUM sums
scores, so positively correlated scores cross ``h`` far more often than independent ones
(measured by ``fmguard evaluate`` before this correction: 3-25x the CUSUM's share of
``alpha_s`` on the realistic plants). The scores are therefore divided by the square root of
their long-run variance factor ``v = 1 + 2 sum_j (1 - j / (b + 1)) rho_j``, the Bartlett-kernel
(Newey & West 1987) estimate from the autocorrelations ``rho_j``, ``j = 1..b``, of the
calibration window's normal scores in time order, bandwidth ``b = round(n^(1/3))`` (the rate
of Andrews 1991 for this kernel), clipped to [1, 19], so the sums have the spread the
threshold assumes.

Why not the lag-1 AR(1) form ``(1 + rho_1) / (1 - rho_1)`` used before: the scores of every
realistic plant here carry a small positive autocorrelation over many lags (the residual
energy moves slowly: valve cycles, load noise, pump regimes), which the AR(1) form misses.
Measured on 3,334 calibration scores (forecaster ``ar``, seed 1): AR(1) 1.06-1.30 against the
Bartlett estimate 1.27-2.31 and batch means of 25 1.22-2.65 (quadtank, cstr, water,
ieee14-realistic, thermal); the CUSUM then ran at 3.5-5x its share on the stirred-tank
reactor with its online correction (:mod:`.adaptive`) at 2.7-3.9, near its cap. On scores of
a stationary linear process correlated over 8 lags the Bartlett factor of 5,000 calibration
scores keeps the CUSUM at 0.21-0.55x its rate where the AR(1) form gave 4.3-10.7x (seeds
1-5; ``test_cusum_keeps_its_rate_on_scores_correlated_over_many_lags``); from fewer scores
the estimate is noisy (2,000: 0.25-4.9x). It is a variance
correction, not a model of the scores' tail: where the residual energy clusters (a scale that
wanders, volatility clustering: simulated, 4-9x its rate with it, 15-32x with the AR(1) form),
the online correction of the threshold does the rest.
"""

from __future__ import annotations

from array import array
from bisect import bisect_left, bisect_right
from functools import lru_cache

import numpy as np
from scipy import optimize, special

from .slots import Slot


class NormalScores:
    """``x -> Phi^-1((j + 1/2)/(n + 1))``, ``j`` the mid-rank of ``x`` among calibration scores.

    A mid-rank is ``(lo + hi) / 2`` with ``lo``/``hi`` the left/right insertion points of ``x``
    in the sorted scores, so a score takes one of ``2n + 1`` values: they are tabulated once
    (``ndtri`` of each, the values :meth:`many` computes), and a scalar call is two bisections
    of a packed array and one lookup (~0.6 us, against ~4 us for two ``searchsorted`` and a
    scalar ``ndtri``), the same value bit for bit.

    >>> ns = NormalScores(np.arange(99.0))
    >>> round(ns(49.0), 6), ns(-1.0) < -2.5, ns(1e9) > 2.5
    (0.0, True, True)
    """

    def __init__(self, scores: np.ndarray) -> None:
        self.sorted = np.sort(np.asarray(scores, dtype=np.float64).ravel())
        self.n = self.sorted.size
        # packed float64 (8 bytes a value, not a list's ~32): bisect and index them directly
        self._list = array("d", self.sorted.tobytes())
        #: ``_table[lo + hi]``: the normal score of mid-rank ``(lo + hi) / 2``
        twice = np.arange(2 * self.n + 1, dtype=np.float64)
        self.table = special.ndtri((0.5 * twice + 0.5) / (self.n + 1))
        self._table = array("d", self.table.tobytes())  # the same values, for scalar lookups

    def _bounds(self, x: float) -> tuple[int, int]:
        """``searchsorted`` left and right of ``x`` (NaN sorts last, as numpy puts it)."""
        if x != x:
            return self.n, self.n
        return bisect_left(self._list, x), bisect_right(self._list, x)

    def rank(self, x: float) -> float:
        lo, hi = self._bounds(x)
        return 0.5 * float(lo + hi)

    def __call__(self, x: float) -> float:
        lo, hi = self._bounds(x)
        return self._table[lo + hi]

    def many(self, x: np.ndarray) -> np.ndarray:
        """:meth:`__call__` on an array (vectorised)."""
        lo = np.searchsorted(self.sorted, x, side="left")
        hi = np.searchsorted(self.sorted, x, side="right")
        return special.ndtri((0.5 * (lo + hi) + 0.5) / (self.n + 1))


#: the largest long-run variance factor (the AR(1) form's value at rho = 0.9)
LONG_RUN_MAX = 19.0


def long_run_factor(z: np.ndarray) -> float:
    """``v = 1 + 2 sum_{j=1..b} (1 - j/(b+1)) rho_j`` (Bartlett kernel, ``b = round(n^(1/3))``;
    module docstring), clipped to ``[1, LONG_RUN_MAX]``; 1 for fewer than 10 values.

    >>> rng = np.random.default_rng(0)
    >>> e = rng.normal(size=20001)
    >>> v_iid, v_ma1 = long_run_factor(e[1:]), long_run_factor(e[1:] + e[:-1])  # 1 and 2
    >>> bool(1.0 <= v_iid < 1.1), bool(1.9 < v_ma1 < 2.2)
    (True, True)
    """
    z = np.asarray(z, dtype=np.float64)
    n = z.size
    if n < 10:
        return 1.0
    zc = z - z.mean()
    den = float(zc @ zc)
    if den <= 0:
        return 1.0
    b = max(1, round(n ** (1.0 / 3.0)))
    v = 1.0
    for j in range(1, b + 1):
        v += 2.0 * (1.0 - j / (b + 1.0)) * float(zc[j:] @ zc[:-j]) / den
    return min(max(v, 1.0), LONG_RUN_MAX)


def _score_table(n: int) -> np.ndarray:
    return special.ndtri((np.arange(n + 1) + 0.5) / (n + 1))


@lru_cache(maxsize=256)
def cusum_threshold(n: int, kappa: float, alpha: float, seed: int = 20261216) -> float:
    """``h`` with ``P(S > h) = alpha`` in the stationary regime, for ``z`` uniform on the
    ``n + 1`` normal scores of :class:`NormalScores` (the nominal law; module docstring).

    The stationary tail of a reflected random walk with increments ``X = z - kappa`` is
    exponential, ``P(S > h) ~ C exp(-theta h)`` with ``theta > 0`` solving
    ``E exp(theta X) = 1`` (Cramer-Lundberg; Siegmund 1985, ch. X). ``C`` comes from a
    Monte Carlo run at a rate ``p0 = 2e-3`` that it resolves well (5 M steps), and the
    exponential tail carries it to ``alpha``: ``h = h0 + log(p0 / alpha) / theta``. Cached per
    ``(n, kappa, alpha)``; deterministic (fixed seed).
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    z = _score_table(n) - kappa
    theta = optimize.brentq(lambda t: float(np.mean(np.exp(t * z))) - 1.0, 1e-6, 50.0)
    rng = np.random.default_rng(seed)
    chains, steps, burn = 2000, 2700, 200
    S = np.zeros(chains)
    kept = np.empty((steps - burn, chains))
    for t in range(steps):
        S = np.maximum(0.0, S + z[rng.integers(0, n + 1, size=chains)])
        if t >= burn:
            kept[t - burn] = S
    flat = kept.ravel()
    p0 = 2e-3
    if alpha >= p0:
        return float(np.quantile(flat, 1.0 - alpha))
    h0 = float(np.quantile(flat, 1.0 - p0))
    return h0 + float(np.log(p0 / alpha)) / theta


class Cusum:
    """The two one-sided CUSUMs on normal scores (module docstring); ``update`` per step."""

    def __init__(
        self,
        n: int,
        kappa: float,
        alpha_up: float | None,
        alpha_low: float | None,
        kappa_low: float | None = None,
        v: float = 1.0,
        ceiling: float = 0.0,
    ) -> None:
        """``alpha_up`` / ``alpha_low``: per-step rate of each side (``None``: that side off);
        ``kappa_low``: the lower side's reference (default ``kappa``); ``v``: the scores'
        long-run variance factor (:func:`long_run_factor`; 1 for independent scores);
        ``ceiling``: ``R`` of the module docstring, in steps of each side's drift (0: none)."""
        self.kappa = kappa
        self.v = v
        self.ceiling = float(ceiling)
        self._scale = 1.0 / float(np.sqrt(v))
        self.kappa_low = kappa if kappa_low is None else kappa_low
        inf = float("inf")
        self.h_up = inf if alpha_up is None else cusum_threshold(n, kappa, alpha_up)
        self.h_low = inf if alpha_low is None else cusum_threshold(n, self.kappa_low, alpha_low)
        #: the statistics ``[up, low]`` in one float64 array, which the compiled online step
        #: updates in place (:mod:`.online_tests`)
        self.values = np.zeros(2)

    up = Slot(0)
    low = Slot(1)

    def update(
        self, z: float, z_low: float | None = None, up_factor: float = 1.0,
        low_factor: float = 1.0,
    ) -> tuple[bool, bool]:  # fmt: skip
        """Fold in ``z`` (and ``z_low`` for the lower side, default ``z``: the detector
        feeds the upper side the locally scaled score, :mod:`fmguard.engine.scale`);
        returns ``(upper alarm, lower alarm)``, each side against its threshold times its
        factor (``h_up up_factor``, ``h_low low_factor``: the online corrections of
        :mod:`fmguard.engine.adaptive`, 1 without them)."""
        zl = (z if z_low is None else z_low) * self._scale
        z *= self._scale
        v = self.values
        h_up, h_low = self.h_up * up_factor, self.h_low * low_factor
        up = max(0.0, float(v[0]) + z - self.kappa)
        low = max(0.0, float(v[1]) - zl - self.kappa_low)
        if self.ceiling:  # the alarm ends with its evidence (module docstring)
            up = min(up, h_up + self.ceiling * self.kappa)
            low = min(low, h_low + self.ceiling * self.kappa_low)
        v[0], v[1] = up, low
        return up > h_up, low > h_low

    def reset(self) -> None:
        self.values[:] = 0.0
