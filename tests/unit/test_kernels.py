"""The compiled and table-driven per-step paths against their numpy references.

``ReplayFingerprint.update`` (numba kernel, lag screening) vs ``update_reference`` (einsum),
``CovarianceTracker.update`` (one compiled pass) vs ``update_reference`` (np.outer, bit for
bit), ``NormalScores.__call__`` (bisection and a table) vs searchsorted + ndtri.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fmguard.engine.covariance import CovarianceTracker
from fmguard.engine.replay import ReplayFingerprint
from fmguard.engine.sequential import NormalScores
from scipy import special


def _signal(n: int, m: int, seed: int) -> np.ndarray:
    """Noisy sinusoids (one channel constant) with a replayed stretch at lag 120."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)[:, None]
    Y = np.sin(rng.uniform(0.01, 0.3, m) * k) + rng.normal(0, 0.02, (n, m))
    Y[:, 3] = 0.5  # constant: screens nothing, the kernel must not depend on it
    Y[600:700] = Y[480:580]  # a replay
    return Y


@pytest.mark.parametrize("m", [1, 3, 34])
def test_replay_kernel_equals_reference(m: int) -> None:
    Y = _signal(900, max(m, 4), 0)[:, :m]
    d = np.full(m, 0.02)
    a = ReplayFingerprint(d, 250, 4, 1e-2)
    b = ReplayFingerprint(d, 250, 4, 1e-2)
    fired = 0
    for y in Y:
        ra, rb = a.update(y), b.update_reference(y)
        assert ra == rb
        fired += ra[0]
        assert a._head == b._head and a._n == b._n
    assert np.array_equal(a._hist, b._hist) and np.array_equal(a._run, b._run)
    assert fired > 0  # the replay was seen


def test_replay_restored_ring_screens_the_same() -> None:
    """A ring set from a snapshot (single or doubled) gets its lead channels and goes on
    exactly as the reference."""
    Y = _signal(800, 34, 1)
    d = np.full(34, 0.02)
    a = ReplayFingerprint(d, 250, 4, 1e-2)
    for y in Y[:400]:
        a.update(y)
    for hist in (a._hist.copy(), a._hist[:250].copy()):
        b = ReplayFingerprint(d, 250, 4, 1e-2)
        c = ReplayFingerprint(d, 250, 4, 1e-2)
        full = hist if hist.shape[0] == 500 else np.concatenate([hist, hist])
        b._hist, c._hist = full, full.copy()
        for x in (b, c):
            x._n, x._head, x._run = a._n, a._head, a._run.copy()
        for y in Y[400:]:
            assert b.update(y) == c.update_reference(y)


@pytest.mark.parametrize("refresh", [7, 1000])
def test_tracker_kernel_is_bit_identical(refresh: int) -> None:
    rng = np.random.default_rng(2)
    m = 34
    A = rng.normal(size=(200, m))
    S = A.T @ A / 200
    a = CovarianceTracker(S, 6800.0, refresh=refresh)
    b = CovarianceTracker(S, 6800.0, refresh=refresh)
    for step in range(60):
        r = rng.normal(size=m)
        u = a.inv @ r
        g = float(r @ u)
        if step % 3 == 0:  # without u: the tracker computes it
            a.update(r, g)
            b.update_reference(r, g)
        else:
            a.update(r, g, u)
            b.update_reference(r, g, u.copy())
        assert np.array_equal(a.sigma, b.sigma)
        assert np.array_equal(a.inv, b.inv)


def test_tracker_restored_non_contiguous() -> None:
    rng = np.random.default_rng(3)
    S = np.eye(5) * 2.0
    a = CovarianceTracker(S, 100.0)
    b = CovarianceTracker(S, 100.0)
    a.inv = np.asfortranarray(a.inv)  # e.g. a restored array of another layout
    r = rng.normal(size=5)
    a.update(r, float(r @ b.inv @ r))
    b.update_reference(r, float(r @ b.inv @ r))
    assert np.array_equal(a.inv, b.inv) and np.array_equal(a.sigma, b.sigma)


def test_normal_scores_table_equals_searchsorted_ndtri() -> None:
    rng = np.random.default_rng(4)
    cal = rng.chisquare(34, 680)
    cal[10:20] = cal[5]  # ties: mid-ranks
    ns = NormalScores(cal)
    xs = [*rng.chisquare(34, 2000), *cal, -1.0, 0.0, 1e300, math.inf, -math.inf, math.nan]
    for x in xs:
        lo = np.searchsorted(ns.sorted, x, side="left")
        hi = np.searchsorted(ns.sorted, x, side="right")
        want = float(special.ndtri((0.5 * float(lo + hi) + 0.5) / (ns.n + 1)))
        assert ns(float(x)) == want
        assert ns.rank(float(x)) == 0.5 * float(lo + hi)
    finite = np.asarray(xs[:-1])
    assert np.array_equal(ns.many(finite), [ns(float(x)) for x in finite])
