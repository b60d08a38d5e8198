"""The compiled and table-driven per-step paths against their numpy references.

``ReplayFingerprint.update`` (numba kernel, lag screening) vs ``update_reference`` (einsum)
and its calibration near-match rate vs numpy lag by lag,
``CovarianceTracker.update`` (one compiled pass) vs ``update_reference`` (np.outer, bit for
bit), ``NormalScores.__call__`` (bisection and a table) vs searchsorted + ndtri, the
online step's residual statistic and paired buffer pushes vs numpy, and the binary codec
(no-copy decode, cached estimate header parts) vs the forms they replaced.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fmguard.engine.buffer import Ring, push_blend, push_pair
from fmguard.engine.covariance import CovarianceTracker, residual_statistic
from fmguard.engine.detector import Phase, Step
from fmguard.engine.replay import ReplayFingerprint
from fmguard.engine.sequential import NormalScores
from fmguard.payloads import (
    ESTIMATE_HEADER,
    EVENT_BITS,
    PHASES,
    TEST_BITS,
    PayloadError,
    decode,
    decode_estimate,
    encode_binary,
    encode_estimate_binary,
)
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


@pytest.mark.parametrize("m", [1, 8, 34])
def test_near_match_rate_equals_reference(m: int) -> None:
    """The calibration's near-match rate p0, compiled, against numpy lag by lag: the same
    on genuine samples (0), on a replayed stretch (> 0) and on a quantised feed (many)."""
    Y = _signal(720, max(m, 4), 2)[:, :m]
    d = np.full(m, 0.02)
    H, eps = 250, 1e-2
    fast = ReplayFingerprint.near_match_rate
    slow = ReplayFingerprint.near_match_rate_reference
    assert fast(Y, d, H, eps) == slow(Y, d, H, eps)
    assert fast(Y, d, H, eps) > 0  # the replay at lag 120
    Q = np.round(Y * 2) / 2  # quantised: pairs repeat in every channel
    assert fast(Q, d, H, eps) == slow(Q, d, H, eps) > 5e-4
    clean = np.random.default_rng(3).normal(0, 0.02, (680, m))
    assert fast(clean, d, H, eps) == slow(clean, d, H, eps)
    assert fast(Y[:1], d, H, eps) == slow(Y[:1], d, H, eps) == 0.0


def test_residual_statistic_equals_numpy() -> None:
    """r exactly, u = sigma^-1 r and g_s = r'u to the round-off of a different summation
    order, on readonly and strided inputs as the runtime hands them (decoded bytes, views)."""
    rng = np.random.default_rng(5)
    m = 34
    A = rng.normal(size=(300, m))
    inv = np.linalg.inv(A.T @ A / 300)
    for scale in (1e-3, 1.0, 1e3):
        y = rng.normal(size=m) * scale
        y.setflags(write=False)
        y_hat = (rng.normal(size=2 * m) * scale)[::2]  # a strided view
        r, u = np.empty(m), np.empty(m)
        g = residual_statistic(y, y_hat, inv, r, u)
        assert np.array_equal(r, y - y_hat)
        np.testing.assert_allclose(u, inv @ (y - y_hat), rtol=1e-12, atol=1e-12 * np.abs(u).max())
        assert g == pytest.approx(float((y - y_hat) @ inv @ (y - y_hat)), rel=1e-12)


def test_paired_pushes_equal_numpy_and_keep_the_last_L() -> None:
    """push_blend writes line 12's blend with numpy's bits and the raw value beside it;
    past L pushes each ring's view is its last L values, oldest first."""
    rng = np.random.default_rng(6)
    m, L = 5, 7
    theta = np.array([0.8, 1.0, 0.8, 0.5, 1.0])  # per channel: 1 on held ones
    B, R = Ring(m, L), Ring(m, L)
    blends, raws = [], []
    for k in range(3 * L + 2):
        y, y_hat = rng.normal(size=m), rng.normal(size=m)
        if k % 3:
            push_blend(B, R, y, y_hat, theta)
            blends.append(theta * y + (1.0 - theta) * y_hat)
        else:  # an alarm: the forecast stands in
            push_pair(B, R, y_hat, y)
            blends.append(y_hat)
        raws.append(y)
        n = min(k + 1, L)
        assert B.head == R.head and B.n == R.n == n
        assert np.array_equal(B.view(), np.array(blends[-n:]).T)
        assert np.array_equal(R.view(), np.array(raws[-n:]).T)
        assert np.array_equal(B.newest(), blends[-1])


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


def test_binary_decode_is_a_view_and_checks_finiteness() -> None:
    y = np.random.default_rng(5).normal(size=34)
    p, e, a = encode_binary(7, y, 1.5)
    meas = decode(p, e, a, m=34)
    assert meas.k == 7 and meas.t == 1.5 and np.array_equal(meas.y, y)
    assert meas.y.dtype == np.float64 and not meas.y.flags.writeable  # no copy
    # finite values whose sum overflows are finite
    big = decode(*encode_binary(1, [1e308, 1e308, -1e308]))
    assert np.array_equal(big.y, [1e308, 1e308, -1e308])
    for bad in ([1.0, math.nan], [math.inf, 1.0], [math.inf, -math.inf]):
        with pytest.raises(PayloadError) as exc:
            decode(*encode_binary(1, bad))
        assert exc.value.reason == "non_finite"


def _reference_estimate_binary(seq: int, step: Step, t: float | None) -> bytes:
    """The encoder as it was (np.full, PHASES.index, a sum per call)."""

    def nan(x: float | None) -> float:
        return math.nan if x is None else x

    def bits(names: tuple[str, ...], table: tuple[str, ...]) -> int:
        return sum(1 << table.index(n) for n in names)

    either = step.y_hat if step.y_hat is not None else step.estimate
    assert either is not None
    head = ESTIMATE_HEADER.pack(
        seq, step.k, nan(t), nan(step.g_s), nan(step.tau_s), PHASES.index(step.phase.value),
        step.alarm, step.missing, bits(step.tests, TEST_BITS), bits(step.events, EVENT_BITS),
    )  # fmt: skip
    full = np.full(either.size, np.nan)
    y_hat = full if step.y_hat is None else step.y_hat
    est = full if step.estimate is None else step.estimate
    return head + np.ascontiguousarray(y_hat, "<f8").tobytes() + est.astype("<f8").tobytes()


def test_binary_estimate_equals_the_reference_encoder() -> None:
    rng = np.random.default_rng(6)
    y, h = rng.normal(size=34), rng.normal(size=34)
    steps = [
        Step(1, Phase.WARMUP, y, None, None, None, None, False, y),
        Step(60, Phase.CALIBRATION, y, h, y - h, None, None, False, y),
        Step(
            900,
            Phase.ONLINE,
            y,
            h,
            y - h,
            3.0,
            2.0,
            True,
            h,
            tests=("step", "replay"),
            events=("resync",),
        ),
        Step(901, Phase.ONLINE, None, h, None, None, 2.0, False, h, True),
        Step(
            902,
            Phase.ONLINE,
            y,
            h[::2].repeat(2),
            y - h,
            1.0,
            2.0,
            False,
            y,
            tests=("constant",),
            events=("recalibrate", "resync"),
        ),
        Step(
            903,
            Phase.ONLINE,
            y,
            h,
            y - h,
            1.0,
            2.0,
            False,
            y,
            events=("resync", "level_shift", "parity_settle"),
        ),
    ]
    for step in steps:
        for t in (None, 12.5):
            got = encode_estimate_binary("s", 42, step, t)
            assert got == _reference_estimate_binary(42, step, t)
            decoded = decode_estimate(got, "application/octet-stream")
            assert decoded["k"] == 42
            assert sorted(decoded["events"]) == sorted(step.events)
