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
from numba import njit

#: channels whose squared differences screen the lags before the full sum (:func:`_replay_step`)
LEADS = 4
#: a lag is screened out when its lead channels' sum reaches ``thresh (1 + _MARGIN)``: the
#: full sum then reaches ``thresh`` whatever the rounding (``(m + LEADS) u << _MARGIN``)
_MARGIN = 1e-12


@njit(cache=True)
def _replay_step(
    hist: np.ndarray,
    leads: np.ndarray,
    lead_ring: np.ndarray,
    run: np.ndarray,
    z: np.ndarray,
    y: np.ndarray,
    inv_d: np.ndarray,
    n: int,
    head: int,
    thresh: float,
) -> int:
    """One :meth:`ReplayFingerprint.update`, compiled; returns the lag index of the longest run.

    ``z = y / d`` (``y * inv_d``). For each lag ``l = 1..n`` (row ``head + H - l`` of the
    doubled ring ``hist`` ``[2H, m]``), ``D m = sum_i (hist[row, i] - z_i)^2`` summed in
    channel order; the run at ``l`` grows where ``D m < thresh`` (``eps m``) and restarts
    elsewhere. Screening, exact: the squared differences are nonnegative, so the sum over a
    few channels (``leads``, kept contiguous over the lags in ``lead_ring`` ``[LEADS, 2H]``)
    bounds the full sum from below; a lag whose lead sum reaches ``thresh (1 + _MARGIN)``
    cannot match and its full sum is not formed (genuine data: almost every lag, so a step
    reads ``LEADS x H`` values instead of ``m x H``). Then ``z`` is written at rows ``head``
    and ``head + H`` (and into ``lead_ring``).
    """
    m = y.shape[0]
    H = run.shape[0]
    nl = leads.shape[0]
    for i in range(m):
        z[i] = y[i] * inv_d[i]
    cut = thresh * (1.0 + _MARGIN)
    for lag in range(1, n + 1):
        row = head + H - lag
        lower = 0.0
        for t in range(nl):
            dv = lead_ring[t, row] - z[leads[t]]
            lower += dv * dv
        if lower >= cut:
            run[lag - 1] = 0
            continue
        s = 0.0
        for i in range(m):
            dv = hist[row, i] - z[i]
            s += dv * dv
        if s < thresh:
            run[lag - 1] += 1
        else:
            run[lag - 1] = 0
    for i in range(m):
        hist[head, i] = z[i]
        hist[head + H, i] = z[i]
    for t in range(nl):
        lead_ring[t, head] = z[leads[t]]
        lead_ring[t, head + H] = z[leads[t]]
    best = 0
    for j in range(1, H):  # np.argmax: the first of the largest
        if run[j] > run[best]:
            best = j
    return best


@njit(cache=True)
def _near_matches(Z: np.ndarray, H: int, thresh: float) -> tuple[int, int]:
    """``(hits, pairs)`` over the pairs ``(k, k - l)``, ``1 <= l <= min(H, n - 1)``, of the rows
    of ``Z`` ``[n, m]``: a hit where ``sum_i (Z[k, i] - Z[k - l, i])^2 < thresh`` (``eps m``).

    The calibration's near-match rate ``p0`` (module docstring), done once per stream when it
    goes online. The numpy form (one ``[n - l, m]`` difference per lag) took about 19 ms of a
    34-channel stream's 30 ms calibration at ``n = 680``, ``H = 250``, and ran in the worker's
    round, stalling every other stream; here the sum stops at the channel where it reaches
    ``thresh`` (the squares are nonnegative, so the outcome is the same), which on genuine
    data is within the first channels. The sum runs in channel order, numpy's mean in its
    own: a pair within a few ulps of ``eps`` could count on either side.
    """
    n, m = Z.shape
    hits = 0
    pairs = 0
    for lag in range(1, min(H, n - 1) + 1):
        for k in range(lag, n):
            s = 0.0
            for i in range(m):
                dv = Z[k, i] - Z[k - lag, i]
                s += dv * dv
                if s >= thresh:
                    break
            if s < thresh:
                hits += 1
        pairs += n - lag
    return hits, pairs


class ReplayFingerprint:
    """Near-match runs per lag over the last ``H`` samples (module docstring).

    :meth:`update` runs a compiled kernel (:func:`_replay_step`: a few us for ``H = 250``,
    ``m = 34``, reading ~8 kB of the stream's ring instead of its 68 kB); :meth:`update_reference`
    is the same step in numpy, the specification the kernel is tested against (the same runs;
    the kernel sums each lag's squares in channel order, numpy's ``einsum`` in its own, so a
    sum within a few ulps of ``eps m`` could fall on either side).
    """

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
        self._inv_d = np.ascontiguousarray(1.0 / d, dtype=np.float64)
        self._thresh = eps * d.size  # D < eps  <=>  sum of squares < eps m
        self._z = np.zeros(d.size)  # the kernel's z = y / d (scratch)
        #: the ring position at which the lead channels are chosen again (once per H steps;
        #: :attr:`fmguard.engine.StreamDetector.stagger` spreads it over streams)
        self.lead_at = 0

    @property
    def _hist(self) -> np.ndarray:
        """The doubled ring of ``z``, ``[2H, m]`` (rows ``i`` and ``i + H`` equal)."""
        return self._ring

    @_hist.setter
    def _hist(self, hist: np.ndarray) -> None:
        # set at construction and by a snapshot's restore: the lead channels follow it
        self._ring = np.ascontiguousarray(hist, dtype=np.float64)
        self._choose_leads()

    def _choose_leads(self) -> None:
        """The screening channels: the ``LEADS`` whose ``z`` varied most over the ring (a
        constant channel screens nothing). Only the speed depends on the choice."""
        ring = self._ring[: self.H]
        k = min(LEADS, ring.shape[1])
        spread = np.var(ring, axis=0) if ring.shape[0] else np.zeros(ring.shape[1])
        self._leads = np.sort(np.argsort(-spread, kind="stable")[:k]).astype(np.int64)
        self._lead_ring = np.ascontiguousarray(self._ring[:, self._leads].T)

    @staticmethod
    def near_match_rate(Y: np.ndarray, d: np.ndarray, H: int, eps: float) -> float:
        """Fraction of calibration pairs ``(k, k - l)``, ``1 <= l <= H``, that near-match
        (``D[k, l] < eps``), compiled (:func:`_near_matches`)."""
        Z = np.ascontiguousarray(np.asarray(Y, dtype=np.float64) / d)
        hits, pairs = _near_matches(Z, H, eps * Z.shape[1])
        return hits / max(pairs, 1)

    @staticmethod
    def near_match_rate_reference(Y: np.ndarray, d: np.ndarray, H: int, eps: float) -> float:
        """:meth:`near_match_rate` in numpy, one lag at a time (its specification)."""
        Z = np.asarray(Y, dtype=np.float64) / d
        n = Z.shape[0]
        hits = pairs = 0
        for lag in range(1, min(H, n - 1) + 1):
            D = np.mean((Z[lag:] - Z[:-lag]) ** 2, axis=1)
            hits += int(np.sum(D < eps))
            pairs += D.size
        return hits / max(pairs, 1)

    @property
    def run(self) -> int:
        """The longest current near-match run over the lags held (it fires at ``W``)."""
        return int(self._run.max()) if self._run.size else 0

    def update(self, y: np.ndarray) -> tuple[bool, int, int]:
        """Fold in sample ``y``; returns ``(fired, longest run, its lag)``."""
        y = np.ascontiguousarray(y, dtype=np.float64)
        n, h = self._n, self._head
        j = _replay_step(
            self._ring, self._leads, self._lead_ring, self._run, self._z, y, self._inv_d, n, h,
            self._thresh,
        )  # fmt: skip
        self._head = (h + 1) % self.H
        self._n = min(n + 1, self.H)
        if self._head == self.lead_at:  # once per H steps: screen with what moves now
            self._choose_leads()
        r = int(self._run[j])
        return r >= self.W, r, j + 1

    def update_reference(self, y: np.ndarray) -> tuple[bool, int, int]:
        """:meth:`update` in numpy: ``D[k, l] m = sum_i (z_i[k - l] - z_i[k])^2`` for the
        lags ``1..n`` held, a run grows where it is below ``eps m`` and restarts elsewhere."""
        z = y * self._inv_d
        n, H, h = self._n, self.H, self._head
        run = self._run
        if n:
            # lags 1..n: rows h+H-1, h+H-2, ..., h+H-n of the doubled ring, one slice
            past = self._ring[h + H - n : h + H][::-1]
            diff = past - z
            match = np.einsum("ij,ij->i", diff, diff) < self._thresh
            head = run[:n]
            head += 1
            head[~match] = 0
        self._ring[h] = z
        self._ring[h + H] = z
        self._lead_ring[:, h] = z[self._leads]
        self._lead_ring[:, h + H] = z[self._leads]
        self._head = (h + 1) % H
        self._n = min(n + 1, H)
        j = int(np.argmax(run))
        return bool(run[j] >= self.W), int(run[j]), j + 1

    def reset(self) -> None:
        self._run[:] = 0
