"""Replay fingerprint: the newest measurements repeat an earlier stretch exactly.

A replay attack (paper eq. 6) sends recorded measurements again. Each is a plausible sample of
the plant, and a replayed window of exactly one period of an oscillation is nearly
invisible to a forecaster (measured: the mass-spring replay differs from a clean sinusoid by a
0.017 rad phase jump). But recorded samples carry their recorded sensor noise: a genuine
sample never equals an earlier one to within a small fraction of the noise, in every channel,
for several steps in a row at the same lag. With ``z = y / d`` (``d`` the one-step residual
sd),

    D[k, l] = mean_i (z_i[k] - z_i[k - l])^2,     near match: D[k, l] < eps,

and the test fires when ``W`` consecutive samples near-match at one lag ``l <= H`` (a run
along a diagonal of the recurrence plot). Cost ``O(H m)`` per step.

False alarms: where near matches at a lag are rare and independent, ``P(fire) <= H p0^W`` with
``p0`` the near-match rate. ``p0`` is measured on the calibration window (every pair within
``H``): a quantised or discrete feed whose samples do repeat (``p0 > max_p0``) turns the test
off and says so, instead of firing on genuine repeats.
"""

from __future__ import annotations

import numpy as np


class ReplayFingerprint:
    """Near-match runs per lag over the last ``H`` samples (module docstring)."""

    def __init__(self, d: np.ndarray, H: int, W: int, eps: float) -> None:
        self.d = d
        self.H = H
        self.W = W
        self.eps = eps
        # ring of z stored twice (rows i and i + H), newest at self._head - 1, so the last n
        # samples, newest first, are one reversed slice: no gather per step
        self._hist = np.zeros((2 * H, d.size))
        self._n = 0
        self._head = 0
        self._run = np.zeros(H, dtype=np.int64)  # run[l-1]: matches in a row at lag l
        self._inv_d = 1.0 / d
        self._thresh = eps * d.size  # D < eps  <=>  sum of squares < eps m

    @staticmethod
    def near_match_rate(Y: np.ndarray, d: np.ndarray, H: int, eps: float) -> float:
        """Fraction of calibration pairs ``(k, k - l)``, ``1 <= l <= H``, that near-match."""
        Z = np.asarray(Y, dtype=np.float64) / d
        n = Z.shape[0]
        hits = pairs = 0
        for lag in range(1, min(H, n - 1) + 1):
            D = np.mean((Z[lag:] - Z[:-lag]) ** 2, axis=1)
            hits += int(np.sum(D < eps))
            pairs += D.size
        return hits / max(pairs, 1)

    def update(self, y: np.ndarray) -> tuple[bool, int, int]:
        """Fold in sample ``y``; returns ``(fired, longest run, its lag)``."""
        z = y * self._inv_d
        n, H, h = self._n, self.H, self._head
        run = self._run
        if n:
            # lags 1..n: rows h+H-1, h+H-2, ..., h+H-n of the doubled ring, one slice
            past = self._hist[h + H - n : h + H][::-1]
            diff = past - z
            match = np.einsum("ij,ij->i", diff, diff) < self._thresh
            head = run[:n]
            head += 1
            head[~match] = 0
        self._hist[h] = z
        self._hist[h + H] = z
        self._head = (h + 1) % H
        self._n = min(n + 1, H)
        j = int(np.argmax(run))
        return bool(run[j] >= self.W), int(run[j]), j + 1

    def reset(self) -> None:
        self._run[:] = 0
