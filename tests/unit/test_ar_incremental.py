"""``ar`` with keys: the sliding-window update forecasts what the full refit forecasts.

Every test runs with both kernels (``kernel="numba"`` and the numpy reference).

Tolerance (the equivalence claim), for every row and every step:
``|f_incremental - f_full| <= 1e-8 * std(window) + 8 ulp(max |window|)``. The second term is
the float64 resolution of the level (1e6 plus a signal of spread 1e-3 cannot be forecast to
better than ~1e-10 by either path). Measured over these series: at most 0.125 of the bound
(one ulp of a 1e6 level); below 0.015 of it on zero-mean series.

Windows that are mostly constant (a frozen sensor) have nearly singular normal equations, whose
forecast is only defined to their condition number times the round-off (perturbing each value
by one ulp moves the full refit by up to ~1e-3 of the window's spread): ``ar`` refits those
rows instead of updating them, so they are equal too (kind 2 below).
"""

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.forecasters import Forecast, Forecaster, ForecasterError, RowBlocks
from fmguard.forecasters.ar import ENV_KERNEL, ARForecaster

RTOL = 1e-8
ULPS = 8
KINDS = 7


@pytest.fixture(autouse=True, params=["numba", "numpy"])
def kernel(request, monkeypatch):
    """Every test here runs with both kernels (the compiled one and the numpy reference)."""
    monkeypatch.setenv(ENV_KERNEL, request.param)
    return request.param


def varied_series(N, length, seed):
    """Rows of seven kinds: noisy sinusoids, random walks, constant stretches, 1e6 + small
    sinusoid, 1e6 + small random walk, a noise-free periodic pattern (rank-deficient lags),
    a quantised signal (many repeated values)."""
    rng = np.random.default_rng(seed)
    t = np.arange(length)
    S = np.empty((N, length))
    for i in range(N):
        kind = i % KINDS
        if kind == 0:
            w = rng.uniform(0.01, 0.5)
            S[i] = np.sin(w * t + rng.uniform(0, 6)) + rng.normal(0, 0.05, length)
        elif kind == 1:
            S[i] = rng.standard_normal(length).cumsum()
        elif kind == 2:
            x = rng.normal(0, 1, length)
            a, b = sorted(rng.integers(0, length, 2))
            x[a:b] = rng.normal()  # a constant stretch
            x[length // 2 : length // 2 + 150] = 3.0
            S[i] = x
        elif kind == 3:
            S[i] = 1e6 + 0.01 * np.sin(0.1 * t) + 1e-3 * rng.standard_normal(length)
        elif kind == 4:
            S[i] = 1e6 + 1e-3 * rng.standard_normal(length).cumsum()
        elif kind == 5:
            pattern = rng.normal(size=rng.integers(2, 9))
            S[i] = pattern[t % pattern.size]
        else:
            S[i] = np.round(3 * np.sin(0.05 * t) + rng.normal(0, 0.2, length))
    return S


def tolerance(Y):
    return RTOL * Y.std(axis=1) + ULPS * np.spacing(np.abs(Y).max(axis=1))


@pytest.mark.parametrize(
    ("L", "jump_every"),
    [
        pytest.param(20, 0, marks=pytest.mark.slow),
        (50, 0),
        pytest.param(100, 0, marks=pytest.mark.slow),
        pytest.param(50, 97, marks=pytest.mark.slow),
    ],
)
def test_incremental_forecasts_equal_the_full_refit(L, jump_every):
    """2,000 steps of 42 rows; with ``jump_every``, a few rows' windows are replaced by other
    series' at times (buffer restored, stream reset)."""
    N, T = 6 * KINDS, 2000
    S = varied_series(N, L + T, seed=L + jump_every)
    other = varied_series(N, L + T, seed=99)
    inc, full = ARForecaster(threads=1), ARForecaster(threads=1, incremental=False)
    keys = [("s", i) for i in range(N)]
    worst = 0.0
    for k in range(T):
        Y = S[:, k : k + L].copy()
        if jump_every and k % jump_every == 0:
            Y[k % N] = other[k % N, k : k + L]  # this row jumps; the next step jumps back
        a = inc.forecast(Y, keys=keys).point[:, 0]
        b = full.forecast(Y).point[:, 0]
        worst = max(worst, (np.abs(a - b) / tolerance(Y)).max())
    assert worst <= 1.0


def test_multi_step_forecasts_and_lists_of_rows():
    N, L, T = 30, 60, 300
    S = varied_series(N, L + T, seed=5)
    inc, full = ARForecaster(threads=1), ARForecaster(threads=1, incremental=False)
    keys = [("s", i) for i in range(N)]
    for k in range(T):
        Y = S[:, k : k + L]
        a = inc.forecast(list(Y), horizon=3, keys=keys).point
        b = full.forecast(Y, horizon=3).point
        # the recursion carries the one-step difference on: 10x the one-step bound
        assert (np.abs(a - b) <= 10 * tolerance(Y)[:, None]).all()


@pytest.mark.parametrize(
    "edit",
    [
        lambda y: y.__setitem__(20, y[20] + 1e-12),  # one value, one ulp-ish change
        lambda y: y.__setitem__(slice(10, 12), y[11:9:-1].copy()),  # two values swapped
        lambda y: y.__setitem__(30, -y[30]),  # a sign flip (2^63 in the bits)
        lambda y: y.__setitem__(0, y[0] + 1.0),  # the oldest value
    ],
)
def test_a_window_that_is_not_the_shift_is_refitted_exactly(edit):
    rng = np.random.default_rng(1)
    s = rng.standard_normal(200).cumsum()
    inc, full = ARForecaster(threads=1), ARForecaster(threads=1, incremental=False)
    for k in range(20):
        inc.forecast(s[None, k : k + 50], keys=["x"])
    y = s[20:70].copy()
    edit(y)
    # a refit is bit-for-bit the full refit; an update would differ in the last digits
    assert np.array_equal(inc.forecast(y[None], keys=["x"]).point, full.forecast(y[None]).point)
    # and the same window shifted again is an update (not bit-identical, but equal)
    y2 = np.append(y[1:], s[70])
    np.testing.assert_allclose(
        inc.forecast(y2[None], keys=["x"]).point, full.forecast(y2[None]).point, rtol=1e-10
    )


def test_refresh_refits_every_row_within_the_period():
    rng = np.random.default_rng(2)
    N, L = 12, 40
    S = rng.standard_normal((N, 200)).cumsum(axis=1)
    inc = ARForecaster(threads=1, refresh=4)
    full = ARForecaster(threads=1, incremental=False)
    keys = list(range(N))
    exact = np.zeros((60, N), dtype=bool)
    for k in range(60):
        Y = S[:, k : k + L]
        exact[k] = inc.forecast(Y, keys=keys).point[:, 0] == full.forecast(Y).point[:, 0]
    # each row is refitted (bit-identical) at least once in every 4 consecutive steps
    window = np.lib.stride_tricks.sliding_window_view(exact, 4, axis=0).any(axis=2)
    assert window.all()
    # refresh=1: every step is a refit
    every = ARForecaster(threads=1, refresh=1)
    for k in range(5):
        Y = S[:, k : k + L]
        assert np.array_equal(every.forecast(Y, keys=keys).point, full.forecast(Y).point)


def test_state_is_made_on_the_second_call_and_evicted_when_unseen():
    rng = np.random.default_rng(3)
    S = rng.standard_normal((20, 300)).cumsum(axis=1)
    ar = ARForecaster(threads=1, evict_after=5)
    gone = [("gone", i) for i in range(20)]
    ar.forecast(S[:, :50], keys=gone)
    assert ar.state_size() == 0  # a key seen once at a length is only pending (warm-up)
    ar.forecast(S[:, 1:51], keys=gone)
    assert ar.state_size() == 20
    kept = [("kept", i) for i in range(4)]
    for k in range(2, 8):
        ar.forecast(S[:4, k : k + 50], keys=kept)
    assert ar.state_size() == 4  # "gone" not seen for 5 calls: evicted
    # a growing context (warm-up) never gets state; the old length's state is freed at once
    for n in range(60, 64):
        ar.forecast(S[:4, 10 : 10 + n], keys=kept)
        assert ar.state_size() == 0 and not ar._sums
    ar.forecast(S[:4, 11:74], keys=kept)
    assert ar.state_size() == 4 and set(ar._sums) == {63}
    for k in range(12, 30):
        ar.forecast(S[:4, k : k + 63], keys=kept)
    assert set(ar._pending) == set()  # pending marks expire too
    ar.reset()
    assert ar.state_size() == 0


def _stream(n, m, w, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None]
    y = np.sin(w * t + np.arange(m)) + rng.normal(0, 0.05, (n, m))
    y[300:320] += 2.0  # an alarm run: the raw buffer is forecast too
    return y


def _record(steps):
    """Every number a step publishes, as one row (NaN where absent), compared bit for bit."""
    out = []
    for st in steps:
        y_hat = np.full(4, np.nan) if st.y_hat is None else st.y_hat
        g = np.nan if st.g_s is None else st.g_s
        out.append(np.r_[y_hat, g, float(st.alarm)])
    return np.array(out)


def test_a_streams_numbers_do_not_depend_on_what_shares_its_batch():
    """A stream's forecasts, statistics and alarms are the same, bit for bit, stepped alone
    and stepped beside streams that come and go (created before it, after it, removed,
    replaced by a detector that may be given the freed one's address, with a longer forecast
    horizon). Slots in ``ar``'s state depend on all of that; nothing else may (module
    _SlidingSums.allocate and SeriesKey: a phase of the refresh period set by the slot, and
    ``id(detector)`` as the key, made them differ by round-off, which near-singular fits turn
    into different alarms)."""
    import gc

    m, n = 4, 420
    one_step = DetectorConfig(m=m, L=40, T_c=100, alpha_s=0.01, tests=("step", "cusum"))
    horizon = DetectorConfig(m=m, L=40, T_c=100, alpha_s=0.01)
    assert horizon.horizon > 1 and "horizon" not in one_step.test_names
    y = _stream(n, m, 0.07, 1)
    alone_f = ARForecaster(threads=1, refresh=16)
    x = StreamDetector(one_step)
    alone = _record(step_batch([(x, y[k])], alone_f)[0] for k in range(n))

    f = ARForecaster(threads=1, refresh=16, evict_after=3)
    others = {i: StreamDetector(horizon) for i in range(3)}
    ys = {i: _stream(n, m, 0.03 + 0.01 * i, 10 + i) for i in range(8)}
    x = StreamDetector(one_step)
    rows = []
    for k in range(n):
        if k == 60:  # one leaves, its memory freed; new ones may take its address
            freed = id(others.pop(0))
            gc.collect()
            for i in range(3, 8):
                others[i] = StreamDetector(horizon)
                if id(others[i]) == freed:
                    break
        if k == 150:
            others.pop(1)  # evicted after 3 calls: its slots go to the next block
            others[9] = StreamDetector(one_step)
            ys[9] = _stream(n, m, 0.05, 19)
        pairs = [(d, ys[i][k]) for i, d in others.items()]
        # x's place in the batch: last (its state slots after the others') until k = 200,
        # then moving
        pos = len(pairs) if k < 200 else min(len(pairs), k % 3)
        pairs.insert(pos, (x, y[k]))
        rows.append(step_batch(pairs, f)[pos])
    beside = _record(rows)
    assert np.nansum(beside[:, -1]) >= 2  # the offset alarmed (its raw buffer forecast)
    same = (alone == beside) | (np.isnan(alone) & np.isnan(beside))
    assert same.all(), np.flatnonzero(~same.all(axis=1))[:5]


def test_each_detector_is_its_own_series_to_the_forecaster():
    """A detector's key (``series_key``) is held by the forecaster while it keeps state for it,
    so no later detector can be given that state (``id(detector)``, the key before, is reused
    once the detector is freed); a copy is a new series."""
    import copy
    import gc

    from fmguard.forecasters import SeriesKey

    cfg = DetectorConfig(m=2, L=10, T_c=20, alpha_s=0.01)
    f = ARForecaster(threads=1)
    rng = np.random.default_rng(5)
    det = StreamDetector(cfg)
    key = det.series_key
    for _ in range(15):
        step_batch([(det, rng.normal(size=2))], f)
    assert (key, 0) in f._index
    del det
    gc.collect()
    later = [StreamDetector(cfg) for _ in range(50)]
    assert all(d.series_key != key and (d.series_key, 0) not in f._index for d in later)
    twin = copy.deepcopy(later[0])
    assert isinstance(twin.series_key, SeriesKey) and twin.series_key != later[0].series_key
    pair = copy.deepcopy([later[1], later[1].series_key])  # one copy, reached twice
    assert pair[0].series_key is pair[1] and pair[1] != later[1].series_key
    assert repr(key) == f"SeriesKey({key.serial})"


def test_keys_are_validated():
    ar = ARForecaster()
    Y = np.random.default_rng(4).standard_normal((3, 30))
    with pytest.raises(ForecasterError, match="keys"):
        ar.forecast(Y, keys=["a", "b"])
    with pytest.raises(ForecasterError, match="twice"):
        ar.forecast(Y, keys=["a", "b", "a"])
    # forecasters that keep no state accept and ignore keys
    from fmguard.forecasters import make_forecaster

    p = make_forecaster("persistence")
    assert np.array_equal(p.forecast(Y, keys=["a", "b", "c"]).point, p.forecast(Y).point)


def test_fed_its_own_forecasts_stays_bounded_with_keys():
    """The stability guarantee holds on the incremental path (the protected buffer in a long
    alarm run holds only forecasts)."""
    rng = np.random.default_rng(3)
    worst = 0.0
    N = 20
    k = np.arange(50)
    ctx = np.stack(
        [
            np.cos(0.3 * k + trial) + rng.normal(0, 0.05, 50) + 0.3 * rng.normal(size=50).cumsum()
            for trial in range(N)
        ]
    )
    scale = np.abs(ctx - ctx.mean(axis=1, keepdims=True)).max(axis=1)
    ar = ARForecaster(order=8)
    for _ in range(400):
        nxt = ar.forecast(ctx, keys=list(range(N))).point[:, 0]
        ctx = np.concatenate([ctx[:, 1:], nxt[:, None]], axis=1)
    worst = (np.abs(ctx - ctx.mean(axis=1, keepdims=True)).max(axis=1) / scale).max()
    assert worst < 3.0


class KeyRecorder(Forecaster):
    name = "recorder"
    keyed = True

    def __init__(self):
        self.keys = []

    def _forecast(self, contexts, horizon, keys=None):
        self.keys.append(keys)
        return Forecast(point=np.zeros((len(contexts), horizon)))

    def _forecast_block(self, Y, horizon, keys=None):
        return self._forecast(list(Y), horizon, keys)


class DuckForecaster:
    """A wrapper with the old signature (the runtime's timing proxy has this shape)."""

    name = "duck"

    def __init__(self, inner):
        self.inner = inner

    def forecast(self, contexts, horizon=1):
        return self.inner.forecast(contexts, horizon)


def test_step_batch_passes_one_stable_key_per_row():
    cfg = DetectorConfig(m=3, L=10, T_c=20, alpha_s=0.01)
    dets = [StreamDetector(cfg) for _ in range(2)]
    rec = KeyRecorder()
    rng = np.random.default_rng(6)
    for _ in range(15):
        step_batch([(d, rng.normal(size=3)) for d in dets], rec)
    last = rec.keys[-1]
    # one key block per detector buffer (O(streams) per round), read as one key per row
    assert isinstance(last, RowBlocks)
    assert last.blocks == tuple(((d.series_key, 0), 3) for d in dets)
    assert list(last) == [(d.series_key, 0, c) for d in dets for c in range(3)]
    assert all(k == last for k in rec.keys[-3:])
    # a wrapper without the keys argument still works (called without keys) ...
    out = step_batch([(d, rng.normal(size=3)) for d in dets], DuckForecaster(ARForecaster()))
    assert len(out) == 2
    # ... and one that forwards them gets them (the runtime's timing proxy, once it does)
    inner = KeyRecorder()
    step_batch([(d, rng.normal(size=3)) for d in dets], KeyedDuck(inner))
    assert list(inner.keys[-1]) == [(d.series_key, 0, c) for d in dets for c in range(3)]


class KeyedDuck(DuckForecaster):
    def forecast(self, contexts, horizon=1, keys=None):
        return self.inner.forecast(contexts, horizon, keys=keys)


def fits_with_outside_roots(M, p, seed):
    """AR fits with roots inside the unit circle but one real root or one conjugate pair (and
    for every fifth row two real roots) outside."""
    from fmguard.forecasters.ar import _coefficients_from_roots

    rng = np.random.default_rng(seed)
    roots = np.empty((M, p), dtype=complex)
    for i in range(M):
        z = rng.uniform(0.1, 0.95, p // 2) * np.exp(1j * rng.uniform(0, np.pi, p // 2))
        roots[i] = np.concatenate([z, np.conj(z)])
        if i % 2 == 0:
            roots[i, -1] = rng.choice([-1, 1]) * rng.uniform(1.000002, 1.1)
            roots[i, p // 2 - 1] = rng.uniform(-0.9, 0.9)  # keep the polynomial real
        else:
            z = rng.uniform(1.0001, 1.1) * np.exp(1j * rng.uniform(0.1, 3.0))
            roots[i, 0], roots[i, p // 2] = z, np.conj(z)
        if i % 5 == 0:
            roots[i, 1], roots[i, p // 2 + 1] = 1.05, -1.03
    return np.concatenate([np.zeros((M, 1)), _coefficients_from_roots(roots)], axis=1)


def test_projection_from_a_hint_is_the_eigenvalue_projection():
    """The O(p^2) path (Newton from last step's root, deflation, Schur-Cohn certificate) gives
    the eigenvalue path's coefficients, falls back where it cannot certify (two roots
    outside, a poor hint), and leaves no root outside the unit circle."""
    M, p = 2000, 8
    beta = fits_with_outside_roots(M, p, seed=7)
    ref = beta.copy()
    changed_ref = ARForecaster._stabilise(ref)
    root, known = np.zeros(M, dtype=complex), np.zeros(M, dtype=bool)
    ARForecaster._stabilise(beta.copy(), (root, known))  # eigenvalues; remembers the roots
    assert known[np.arange(M) % 5 != 0].all() and not known[::5].any()
    rng = np.random.default_rng(8)
    hint = root * (1 + 1e-3 * rng.standard_normal(M))  # the next step's fit moved a little
    known[1::7] = True  # some rows get a hint that is wrong (two roots outside, or 0.5)
    hint[1::7] = 0.5
    got = beta.copy()
    changed = ARForecaster._stabilise(got, (hint, known))
    assert set(changed.tolist()) == set(changed_ref.tolist())
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    # roots projected onto the circle, up to the eigenvalue solver's resolution of the double
    # roots a projection can make (two real roots outside onto -1: ~sqrt(eps))
    assert spectral_radius(got).max() <= 1.0 + 1e-6
    assert spectral_radius(ref).max() <= 1.0 + 1e-6


def spectral_radius(beta):
    M, p = beta.shape[0], beta.shape[1] - 1
    companion = np.zeros((M, p, p))
    companion[:, 0, :] = beta[:, 1:]
    companion[:, np.arange(1, p), np.arange(p - 1)] = 1.0
    return np.abs(np.linalg.eigvals(companion)).max(axis=1)


def test_step_batch_with_keys_tracks_the_full_refit_through_alarms():
    """Detectors stepped by step_batch (keys on, protected and raw buffers, quarantine and
    resynchronisation after injected spikes) forecast what a keyless full refit forecasts."""
    rng = np.random.default_rng(11)
    m, S, n = 3, 4, 700
    t = np.arange(n)[:, None]
    ys = [np.sin(0.05 * (s + 1) * t + np.arange(m)) + rng.normal(0, 0.05, (n, m)) for s in range(S)]
    for y in ys[:2]:
        y[400:430] += 3.0  # an alarm run: buffers protected, raw buffer forecast too
    # resync_jump off: each offset keeps resync_after samples of quarantine (raw forecasts)
    # instead of one (an abrupt onset that holds its level)
    cfg = DetectorConfig(m=m, L=60, T_c=200, alpha_s=0.01, resync_jump=0.0)
    inc_dets = [StreamDetector(cfg) for _ in range(S)]
    full_dets = [StreamDetector(cfg) for _ in range(S)]
    inc, full = ARForecaster(), ARForecaster(incremental=False)
    alarms = raw_rows = resyncs = 0
    for k in range(n):
        a = step_batch([(d, y[k]) for d, y in zip(inc_dets, ys, strict=True)], inc)
        b = step_batch([(d, y[k]) for d, y in zip(full_dets, ys, strict=True)], full)
        for sa, sb in zip(a, b, strict=True):
            assert sa.alarm == sb.alarm and sa.phase == sb.phase
            if sa.y_hat is not None:
                np.testing.assert_allclose(sa.y_hat, sb.y_hat, rtol=0, atol=1e-9)
            alarms += bool(sa.alarm)
            resyncs += "resync" in sa.events
        rows = [v[1].size for k, v in inc._index.items() if k[1] == 1]
        rows += [v[1] for k, v in inc._pending.items() if k[1] == 1]
        raw_rows = max(raw_rows, sum(rows))
    # each offset's onset and end: alarms, then a resync (its history moved to the new level)
    assert alarms >= 8 and resyncs >= 4, (alarms, resyncs)
    assert raw_rows >= 2 * m  # quarantined streams: their raw buffers were forecast, keyed
