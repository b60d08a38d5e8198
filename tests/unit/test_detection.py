"""The default profile's tests and thresholds against their stated false-alarm rates (Monte
Carlo), no lock-in after injected false alarms, and persistent attacks flagged throughout."""

import json

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.engine.detector import longest_run
from fmguard.engine.sequential import Cusum, NormalScores, cusum_threshold, long_run_factor
from fmguard.engine.thresholds import conformal_threshold, gpd_threshold
from fmguard.forecasters import Forecast, Forecaster, make_forecaster


class Zero(Forecaster):
    """Forecasts 0: the residuals are exactly the samples."""

    name = "zero"

    def _forecast(self, contexts, horizon):
        return Forecast(point=np.zeros((len(contexts), horizon)))


def test_conformal_threshold_keeps_alpha_whatever_the_distribution():
    rng = np.random.default_rng(0)
    n, alpha, reps = 499, 0.02, 2000
    cal = rng.standard_t(3, size=(reps, n)) ** 2  # heavy-tailed scores
    fresh = rng.standard_t(3, size=(reps, 50)) ** 2
    far = np.mean(
        [np.mean(f > conformal_threshold(c, alpha)) for c, f in zip(cal, fresh, strict=True)]
    )
    assert alpha - 1 / (n + 1) - 0.002 <= far <= alpha + 0.002  # P(g > tau) <= alpha


@pytest.mark.parametrize("dist", ["chi2", "t"])
def test_gpd_threshold_holds_a_small_alpha_from_a_short_window(dist):
    rng = np.random.default_rng(1)
    alpha, n = 1e-3, 680  # the default window for m = 34: fewer than 1/alpha scores
    draw = {
        "chi2": lambda size: rng.chisquare(34, size),
        "t": lambda size: np.sum(rng.standard_t(5, size=(*np.atleast_1d(size), 34)) ** 2, -1),
    }[dist]
    fars = [np.mean(draw(20_000) > gpd_threshold(draw(n), alpha)) for _ in range(40)]
    assert 0.5 * alpha <= np.mean(fars) <= 2 * alpha


def _upper_cusum_rate(z: np.ndarray, kappa: float, h: float, burn: int) -> float:
    """The share of steps after ``burn`` at which ``S+ > h``, for scores ``z`` [steps, chains]
    (one upper CUSUM per chain)."""
    S, hits = np.zeros(z.shape[1]), 0
    for t in range(z.shape[0]):
        S = np.maximum(0.0, S + z[t] - kappa)
        if t >= burn:
            hits += int(np.sum(S > h))
    return hits / ((z.shape[0] - burn) * z.shape[1])


@pytest.mark.parametrize("alpha", [1e-2, 1e-3])
def test_cusum_threshold_gives_its_per_step_rate_on_exchangeable_scores(alpha):
    n, kappa = 300, 0.5
    h = cusum_threshold(n, kappa, alpha)
    rng = np.random.default_rng(2)
    cal = rng.normal(size=n)
    ns = NormalScores(cal)
    chains, steps = 400, 6000
    x = rng.normal(size=(steps, chains))  # fresh scores, exchangeable with cal
    rate = _upper_cusum_rate(ns.many(x), kappa, h, burn=200)
    assert 0.5 * alpha <= rate <= 2 * alpha


def test_cusum_keeps_its_rate_on_scores_correlated_over_many_lags():
    """Scores with a small autocorrelation at each of 8 lags (a moving average of weights
    1, 0.25, ..., 0.25; true long-run factor 6): the Bartlett factor of 5,000 calibration
    scores keeps the upper CUSUM at or below its rate, the lag-1 AR(1) factor it replaced let
    it run at several times its rate. Measured over seeds 1-5: Bartlett 0.21-0.55x (v =
    4.8-5.3, conservative), AR(1) 4.3-10.7x (v = 2.5-2.8); from 2,000 scores the Bartlett
    estimate is noisier (0.25-4.9x), so the bound is checked on the longer window."""
    rng = np.random.default_rng(1)
    w = np.array([1.0] + [0.25] * 8)

    def scores(n: int, chains: int) -> np.ndarray:
        e = rng.normal(size=(n + w.size - 1, chains))
        x = sum(w[j] * e[w.size - 1 - j : w.size - 1 - j + n] for j in range(w.size))
        return x / np.sqrt(np.sum(w * w))

    n, kappa, alpha = 5000, 0.5, 0.002
    cal = scores(n, 1)[:, 0]
    ns = NormalScores(cal)
    zc = ns.many(cal)
    c = zc - zc.mean()
    rho = float(c[1:] @ c[:-1]) / float(c @ c)
    v_bartlett, v_ar1 = long_run_factor(zc), (1 + rho) / (1 - rho)
    h = cusum_threshold(n, kappa, alpha)
    chains, steps, burn = 300, 6000, 300
    z = ns.many(scores(steps, chains))
    rates = {
        name: _upper_cusum_rate(z / np.sqrt(v), kappa, h, burn)
        for name, v in (("bartlett", v_bartlett), ("ar1", v_ar1))
    }
    assert rates["bartlett"] <= 2 * alpha, rates
    assert rates["ar1"] > 3 * alpha, rates  # what the AR(1) form gave


def test_the_cusum_ceiling_ends_an_alarm_with_its_evidence_and_never_adds_one():
    """Both sides over 40,000 exchangeable scores with two 60-step stretches of evidence (a
    shift up, then a hold: scores at their minimum): with the ceiling, the alarmed steps are
    a subset of those without, the first alarm of each stretch comes at the same step, the
    stretch stays flagged after it (all of the hold; at least 95 % of the shift, where one
    score 3 sd low takes the upper side 1.5 below its ceiling: the stated cost), and the
    alarm ends within 8 steps of the stretch (R = 3 steps of drift); without the ceiling (the
    default, ``cusum_ceiling = 0``) it outlasts each stretch by more than 20 steps."""
    n, rng = 500, np.random.default_rng(5)
    ns = NormalScores(rng.normal(size=n))
    z = ns.many(rng.normal(size=40_000))
    up_at, low_at, span = 10_000, 30_000, 60
    z[up_at : up_at + span] += 2.0  # a sustained shift (upper side)
    z[low_at : low_at + span] = ns.table[0]  # a freeze: the lowest score (lower side)

    def run(ceiling: float) -> np.ndarray:
        c = Cusum(n, 0.5, 1e-3, 1e-3, kappa_low=1.0, ceiling=ceiling)
        return np.array([c.update(float(x)) for x in z])

    capped, free = run(3.0), run(0.0)
    assert not (capped & ~free).any()  # never an alarm the uncapped test would not raise
    for side, at in ((0, up_at), (1, low_at)):
        first = at + int(np.argmax(free[at:, side]))
        assert first < at + span and capped[first, side] and not capped[at:first, side].any()
        flagged = capped[first : at + span, side].mean()  # a persistent attack stays flagged
        assert flagged == 1.0 if side else flagged >= 0.95, (side, flagged)
        after_capped = int(np.argmin(capped[at + span :, side]))  # steps still alarmed
        after_free = int(np.argmin(free[at + span :, side]))
        assert after_capped <= 8 < 20 < after_free, (side, after_capped, after_free)
    # nominal steps alarm at most at the rate without the ceiling (a subset), about 2e-3
    nominal = np.ones(z.size, dtype=bool)
    nominal[up_at : up_at + span + 100] = nominal[low_at : low_at + span + 100] = False
    assert capped[nominal].sum(axis=0).max() <= free[nominal].sum(axis=0).max()


@pytest.mark.slow
@pytest.mark.parametrize("alpha_s", [0.005, 0.02])
def test_default_profile_keeps_alpha_s_on_iid_residuals(alpha_s):
    """Union bound: every test of the default profile together within [0.5, 2] x alpha_s."""
    m, S, n_online = 6, 24, 1500
    cfg = DetectorConfig(m=m, L=10, T_w=11, T_c=300, alpha_s=alpha_s)
    dets = [StreamDetector(cfg) for _ in range(S)]
    rng = np.random.default_rng(3)
    alarms, runs = [], []
    for _ in range(cfg.T_w + cfg.T_c):
        step_batch([(d, rng.standard_t(6, m)) for d in dets], Zero())
    hist = np.zeros((S, n_online), dtype=bool)
    for t in range(n_online):
        for i, s in enumerate(step_batch([(d, rng.standard_t(6, m)) for d in dets], Zero())):
            hist[i, t] = s.alarm
    alarms = hist.mean()
    runs = max(longest_run(h) for h in hist)
    assert 0.5 * alpha_s <= alarms <= 2 * alpha_s, alarms
    # a nominal CUSUM excursion above h lasts a few steps (S falls back by kappa per step on
    # average; it is not reset by an alarm, so a persistent shift stays flagged)
    assert runs <= 10


def ou_channels(n, m, rng, tau=30.0, noise=0.05):
    """m noisy channels of one slow Ornstein-Uhlenbeck process each (a plant with inertia)."""
    a = np.exp(-1 / tau)
    x = np.zeros((n, m))
    e = rng.normal(size=(n, m)) * np.sqrt(1 - a * a)
    for k in range(1, n):
        x[k] = a * x[k - 1] + e[k]
    return x + rng.normal(0, noise, (n, m))


def test_no_lock_in_after_injected_false_alarms():
    """Spikes force alarms on nominal data; the default profile is back to its nominal rate
    within a few steps (quarantine + resync); Algorithm 1 as written locks in."""
    rng = np.random.default_rng(4)
    m, n = 4, 2600
    y = ou_channels(n, m, rng)
    spikes = np.arange(900, n, 300)
    y[spikes] += 2.0  # one corrupted sample each: 40 noise sd
    ar = make_forecaster("ar")
    out = {}
    for profile in ("default", "paper"):
        det = StreamDetector(DetectorConfig(m=m, L=50, T_c=400, alpha_s=0.005, profile=profile))
        out[profile] = np.array([det.step(v, ar).alarm for v in y])
    after = [out["default"][s : s + 300] for s in spikes]
    assert all(a[0] for a in after)  # each spike is an alarm
    assert max(longest_run(a) for a in after) <= 5
    assert np.mean(np.concatenate([a[20:] for a in after])) < 0.02
    assert np.mean(out["paper"][spikes[0] :]) > 0.5  # the paper's buffer locks in


def test_persistent_replay_and_freeze_are_flagged_throughout():
    rng = np.random.default_rng(5)
    m, n, k_a = 4, 1800, 1200
    ar = make_forecaster("ar")
    nominal = ou_channels(n, m, rng)
    replay, freeze = nominal.copy(), nominal.copy()
    for k in range(k_a, n):
        replay[k] = nominal[k_a - 100 + (k - k_a) % 100]  # the previous 2 s, in a loop
        freeze[k] = nominal[k_a - 1]
    for y, tests in ((replay, {"replay"}), (freeze, {"lower", "replay"})):
        det = StreamDetector(DetectorConfig(m=m, L=50, T_c=400, alpha_s=0.005))
        steps = [det.step(v, ar) for v in y]
        att = steps[k_a:]
        assert np.mean([s.alarm for s in att]) >= 0.9, tests
        assert sum(bool(tests & set(s.tests)) for s in att) >= 0.8 * len(att)
        assert "lower" in att[5].tests or y is replay  # a freeze: the lower CUSUM, at once


def test_bias_on_coupled_channels_stays_visible():
    """Six channels driven by two latent states: a bias on two of them leaves the channel
    subspace of calibration, and the subspace test flags it for as long as it lasts."""
    rng = np.random.default_rng(6)
    n, k_a = 1800, 1200
    x = ou_channels(n, 2, rng, noise=0.0) * 5
    A = rng.normal(size=(6, 2))
    y = x @ A.T + rng.normal(0, 0.05, (n, 6))
    y[k_a:, :2] += 0.3  # 6 noise sd on two channels
    tests = ("step", "cusum", "lower", "replay", "subspace")  # the subspace test is opt-in
    det = StreamDetector(DetectorConfig(m=6, L=50, T_c=400, alpha_s=0.005, tests=tests))
    ar = make_forecaster("ar")
    steps = [det.step(v, ar) for v in y]
    att = steps[k_a:]
    assert np.mean([s.alarm for s in att]) >= 0.9
    assert np.mean(["subspace" in s.tests for s in att]) >= 0.9
    assert np.mean([s.alarm for s in steps[det.config.T_w + det.config.T_c : k_a]]) < 0.02


def test_constant_channel_is_set_aside_and_alarms_when_it_moves():
    rng = np.random.default_rng(7)
    n = 800
    y = np.c_[rng.normal(size=n), np.full(n, 3.0)]
    y[700, 1] = 3.5
    det = StreamDetector(DetectorConfig(m=2, L=20, T_c=200, alpha_s=0.01))
    ar = make_forecaster("ar")  # forecasts the constant channel exactly
    steps = [det.step(v, ar) for v in y]
    assert det.degenerate_channels == [] and steps[-1].phase.value == "calibration"
    assert steps[650].phase.value == "online"
    assert "constant" in steps[700].tests and "recalibrate" in steps[700].events
    assert steps[701].phase.value == "calibration"  # calibrating again, channel included


def test_state_round_trip_continues_identically():
    rng = np.random.default_rng(8)
    y = ou_channels(900, 3, rng)
    ar = make_forecaster("ar")
    cfg = DetectorConfig(m=3, L=40, T_c=300, alpha_s=0.01)
    a = StreamDetector(cfg)
    for v in y[:600]:
        a.step(v, ar)
    b = StreamDetector.from_state(a.to_state())
    for v in y[600:]:
        sa, sb = a.step(v, ar), b.step(v, ar)
        assert sa.to_dict() == sb.to_dict()


def test_subspace_test_keeps_its_share_on_structured_iid_measurements():
    """The opt-in subspace test alone, on six channels driven by two latent factors: its
    per-step rate is its share of alpha_s (0.15 alpha_s; calibration scores cross-fitted)."""
    rng = np.random.default_rng(9)
    m, S, T_c, n_online, alpha_s = 6, 20, 400, 1500, 0.04
    A = rng.normal(size=(m, 2))
    cfg = DetectorConfig(m=m, L=10, T_c=T_c, alpha_s=alpha_s, tests=("subspace",))
    dets = [StreamDetector(cfg) for _ in range(S)]

    def draw():
        return A @ (5 * rng.normal(size=2)) + rng.normal(0, 0.05, m)

    for _ in range(cfg.T_w + T_c):
        step_batch([(d, draw()) for d in dets], Zero())
    assert all(d._on.subspace is not None and d._on.subspace.q == m - 2 for d in dets)
    alarms = [
        s.alarm for _ in range(n_online) for s in step_batch([(d, draw()) for d in dets], Zero())
    ]
    share = 0.15 * alpha_s
    assert 0.5 * share <= np.mean(alarms) <= 2 * share


def test_a_calibration_window_quieter_than_what_follows_is_reported():
    """The residual spread doubles slowly after calibration: sigma_hat follows it on the
    non-alarmed samples, and calibration_mismatch (tr(sigma_cal^-1 sigma_now) / m) says the
    window was quieter (the status shows a warning above 2)."""
    from fmguard.runtime.streams import MISMATCH_WARNING, _detection

    rng = np.random.default_rng(10)
    cfg = DetectorConfig(m=3, L=10, T_c=200, alpha_s=0.01)
    det = StreamDetector(cfg)
    for _ in range(cfg.T_w + cfg.T_c):
        det.step(rng.normal(size=3), Zero())
    assert det.calibration_mismatch == 1.0
    for k in range(6000):
        det.step(rng.normal(size=3) * (1 + min(k / 3000, 1.0)), Zero())  # sd 1 -> 2
    assert det.calibration_mismatch > MISMATCH_WARNING
    assert "quieter" in _detection(det).warning


def test_a_stream_whose_every_channel_is_set_aside_survives_a_snapshot():
    """A constant stream calibrates (every channel set aside, only ``constant`` can fire) and
    its state round-trips: the empty sigma_hat comes back 0 x 0, and the restored detector
    still alarms when the channel moves."""
    det = StreamDetector(DetectorConfig(m=1, L=20, T_c=100, alpha_s=0.01))
    ar = make_forecaster("ar")
    for _ in range(200):
        det.step(np.array([5.0]), ar)
    assert det.phase.value == "online" and det.degenerate_channels == [0]
    back = StreamDetector.from_state(json.loads(json.dumps(det.to_state())))
    assert back.sigma_hat.shape == (0, 0)
    assert back.step(np.array([5.0]), ar).alarm is False
    assert "constant" in back.step(np.array([6.0]), ar).tests


def test_a_louder_regime_is_absorbed_by_the_local_scale_and_never_locks_in():
    """The residual sd doubles for 3,000 steps, then falls back (a volatility regime: busy
    hours, a price's turbulent week). Against the calibrated sigma_hat alone
    (``scale_halflife=0``) every loud step risks an alarm; with the local scale
    (:mod:`fmguard.engine.scale`) the stream alarms at the onset, then within a few half-lives
    is back near its nominal rate, and no run of alarms is long."""
    m, T_c, alpha_s, n_loud = 3, 500, 0.005, 3000
    out, scales = {}, {}
    for halflife in (None, 0.0):  # the default (T_c / 5 = 100 steps), and off
        cfg = DetectorConfig(m=m, L=10, T_c=T_c, alpha_s=alpha_s, scale_halflife=halflife)
        det = StreamDetector(cfg)
        noise = np.random.default_rng(12)
        for _ in range(cfg.T_w + T_c):
            det.step(noise.normal(size=m), Zero())
        loud = [det.step(2.0 * noise.normal(size=m), Zero()) for _ in range(n_loud)]
        s_loud = det.local_scale
        quiet = [det.step(noise.normal(size=m), Zero()) for _ in range(1000)]
        scales[halflife] = (s_loud, det.local_scale)
        out[halflife] = (np.array([s.alarm for s in loud]), np.array([s.alarm for s in quiet]))
    loud, quiet = out[None]
    assert loud[:50].sum() >= 3  # the onset is seen
    # the loud regime: 4x the variance, about half followed by the tracker, half by the scale
    assert scales[None][0] > 1.5 and scales[None][1] < 1.3  # then back to ~1
    assert scales[0.0] == (1.0, 1.0)
    assert np.mean(loud[1000:]) <= 2 * alpha_s  # 10 half-lives on: nominal again
    assert longest_run(loud) <= 10 and longest_run(quiet) <= 10
    assert np.mean(quiet) <= 2 * alpha_s  # the scale never goes below 1: quiet is not hidden
    loud_off, _ = out[0.0]
    # without it the loud regime alarms at several times the rate (the corrections alone,
    # 5 % per counted alarm up to adapt_max, catch up only slowly)
    assert np.mean(loud_off[1000:]) > 5 * alpha_s


def test_the_local_scale_keeps_the_step_test_conservative_on_iid_residuals():
    """``s >= 1``: with the scale the per-step rate on calibration-like residuals is at most
    the rate without it (Monte Carlo, same residuals), and both stay within their budget."""
    m, S, n_online, alpha_s = 4, 16, 1500, 0.02
    rates = {}
    for halflife in (None, 0.0):
        cfg = DetectorConfig(m=m, L=10, T_w=11, T_c=300, alpha_s=alpha_s,
                             scale_halflife=halflife, tests=("step",))  # fmt: skip
        dets = [StreamDetector(cfg) for _ in range(S)]
        rng = np.random.default_rng(13)
        for _ in range(cfg.T_w + cfg.T_c):
            step_batch([(d, rng.standard_t(6, m)) for d in dets], Zero())
        alarms = [
            s.alarm
            for _ in range(n_online)
            for s in step_batch([(d, rng.standard_t(6, m)) for d in dets], Zero())
        ]
        rates[halflife] = np.mean(alarms)
    share = 0.6 * alpha_s
    assert rates[None] <= rates[0.0]
    assert 0.5 * share <= rates[None] <= 2 * share, rates


def test_exact_repeats_alarm_lower_only_beyond_what_calibration_repeated():
    """A counted metric (integers: calibration repeats samples, in runs of a few) is no
    freeze for ``lower`` while its repeats are as short as calibration's; once a stall
    outlasts twice the longest of them, it is flagged; a continuous channel frozen the same
    way is flagged at once."""
    rng = np.random.default_rng(14)
    n, k_s = 1400, 1000
    counts = rng.poisson(20, size=(n, 1)).astype(float)
    cont = 20 + rng.normal(0, 4, size=(n, 1))
    ar = make_forecaster("ar")
    lower = {}
    for name, y in (("counts", counts), ("continuous", cont)):
        y = y.copy()
        y[k_s : k_s + 200] = y[k_s - 1]
        det = StreamDetector(DetectorConfig(m=1, L=30, T_c=500, alpha_s=0.005))
        steps = [det.step(v, ar) for v in y]
        assert (det._on.repeats > 0) is (name == "counts")
        nominal = [s.alarm for s in steps[det.config.T_w + det.config.T_c : k_s]]
        assert np.mean(nominal) <= 0.02
        lower[name] = np.array(["lower" in s.tests for s in steps[k_s : k_s + 200]])
        if name == "counts":
            R = det._on.repeats
            assert lower[name][: 2 * R].sum() == 0  # as long as calibration's: no alarm
    assert np.mean(lower["counts"][100:]) >= 0.9  # a stall far longer: a freeze
    assert np.mean(lower["continuous"][30:]) >= 0.9


def test_a_calibration_window_that_held_its_value_turns_the_cusums_off_with_the_reason():
    """A feed that held its value through calibration but for one level step, then alternates
    noisy and held stretches: the CUSUMs' reference would be ties at zero, every noisy
    sample its top rank and the upper CUSUM an alarm every few dozen samples (3.5 % of the
    online steps here, as on a series of ``experiments/univariate.py``). With fewer than
    ``MIN_MOVING`` calibration
    samples that moved, both CUSUMs are off with the reason (status ``tests_off``, kept by a
    snapshot) and the stream stays near its budget. Where calibration held its value on more
    than half of its samples but enough moved, the reference is the scores of those that
    moved; a counted feed (repeats in a minority of samples) keeps every score."""
    from fmguard.engine.detector import MIN_MOVING

    rng = np.random.default_rng(16)
    y = np.full(4000, 5.0)
    y[400:] += 1.5  # one level step inside calibration
    for start in range(900, 4000, 600):
        y[start : start + 300] = 6.0 + rng.normal(0, 1, min(300, 4000 - start))
    ar = make_forecaster("ar")
    det = StreamDetector(DetectorConfig(m=1, L=30, T_c=500, alpha_s=0.005))
    steps = [det.step(np.array([v]), ar) for v in y]
    assert det.phase.value == "online"
    assert det._on.cusum is None and {"cusum", "lower"} <= set(det._on.off)
    assert "repeated exactly" in det._on.off["cusum"]
    online = [s.alarm for s in steps if s.phase.value == "online"]
    assert np.mean(online) <= 2 * 0.005, np.mean(online)
    restored = StreamDetector.from_state(json.loads(json.dumps(det.to_state())))
    assert restored._on.cusum is None and restored._on.off == det._on.off
    counts = rng.poisson(20, size=(1400, 1)).astype(float)
    det = StreamDetector(DetectorConfig(m=1, L=30, T_c=500, alpha_s=0.005))
    for v in counts:
        det.step(v, ar)
    assert det._on.cusum is not None and det._on.repeats > 0 and det._on.scores.n == 500
    mostly_held = np.repeat(rng.normal(0, 1, 700), 3)[:, None]  # each value held 3 samples
    det = StreamDetector(DetectorConfig(m=1, L=30, T_c=500, alpha_s=0.005))
    for v in mostly_held:
        det.step(v, ar)
    assert det._on.cusum is not None
    assert MIN_MOVING <= det._on.scores.n < 250  # the calibration samples that moved
    short = StreamDetector(DetectorConfig(m=1, L=10, T_c=60, alpha_s=0.005))
    for v in rng.normal(0, 1, (200, 1)):
        short.step(v, ar)
    assert short._on.cusum is not None  # a short window that moved keeps them (T_c < 100)


#: where :func:`with_holds_and_a_freeze` holds a feed for 60 samples, and freezes it for 400
HOLDS, FREEZE_AT = (1200, 1800, 2400), 3000


def with_holds_and_a_freeze(y: np.ndarray) -> np.ndarray:
    """``y`` holding its previous sample vector for 60 samples at each of :data:`HOLDS` (a
    stall, an outage) and for 400 from :data:`FREEZE_AT` (a freeze), in place."""
    for k in HOLDS:
        y[k : k + 60] = y[k - 1]
    y[FREEZE_AT : FREEZE_AT + 400] = y[FREEZE_AT - 1]
    return y


def test_a_repeat_allowance_keeps_known_stalls_quiet_and_flags_a_longer_freeze():
    """A metric feed that stalls for 60 samples now and then (``repeat_allowance=120``, the
    operator's knowledge of the feed): no ``lower`` alarm in any stall, where the default
    flags each; a freeze of 400 samples is still flagged once it outlasts the allowance."""
    rng = np.random.default_rng(15)
    n = 4000
    y = (200 + np.cumsum(rng.normal(0, 1, n)) * 0.3 + rng.normal(0, 3, n)).round()[:, None]
    stalls, k_f = HOLDS, FREEZE_AT
    y = with_holds_and_a_freeze(y)
    ar = make_forecaster("ar")
    lower = {}
    for allowance in (0, 120):
        det = StreamDetector(DetectorConfig(m=1, L=30, T_c=500, alpha_s=0.005,
                                            repeat_allowance=allowance))  # fmt: skip
        steps = [det.step(v, ar) for v in y]
        lower[allowance] = np.array(["lower" in s.tests for s in steps])
    in_stalls = {a: sum(int(v[k : k + 60].sum()) for k in stalls) for a, v in lower.items()}
    assert in_stalls[120] == 0 and in_stalls[0] >= 60, in_stalls
    freeze = lower[120][k_f : k_f + 400]
    assert freeze[:120].sum() == 0 and freeze[150:].mean() >= 0.9


def test_an_allowed_hold_of_the_whole_vector_is_no_replay_and_a_longer_freeze_is():
    """A continuous feed whose link drops now and then, the last sample vector held for 60
    samples (a communication outage): with ``repeat_allowance=120`` no test fires inside an
    outage (the replay fingerprint, which matches a hold at every lag, was the one that
    still did); a freeze of 400 samples is flagged by ``lower`` and ``replay`` once it
    outlasts the allowance. One such outage inside the calibration window leaves the
    fingerprint on (its near-match rate counts the samples that moved) and makes later
    outages up to twice as long neutral, while a replay of a recorded stretch is caught; a
    window that mostly held keeps it off."""
    rng = np.random.default_rng(17)
    n, m = 4000, 4
    outages, k_f = HOLDS, FREEZE_AT
    y = with_holds_and_a_freeze(ou_channels(n, m, rng, tau=200.0, noise=0.05))
    ar = make_forecaster("ar")
    fired = {}
    for allowance in (0, 120):
        cfg = DetectorConfig(m=m, L=30, T_c=500, alpha_s=0.005, repeat_allowance=allowance,
                             repeat_learn=0)  # fmt: skip
        det = StreamDetector(cfg)
        steps = [det.step(v, ar) for v in y]
        assert det._on.replay is not None
        fired[allowance] = steps
    inside = {a: [t for k in outages for s in v[k : k + 60] for t in s.tests]
              for a, v in fired.items()}  # fmt: skip
    assert inside[120] == [] and inside[0].count("replay") >= 60, inside
    freeze = fired[120][k_f : k_f + 400]
    assert not any(s.tests for s in freeze[:120])
    for test in ("lower", "replay"):
        assert np.mean([test in s.tests for s in freeze[150:]]) >= 0.9, test

    z = ou_channels(n, m, rng, tau=200.0, noise=0.05)
    z[300:350] = z[299]  # an outage of 50 samples in the calibration window
    for k in (1500, 2500):
        z[k : k + 90] = z[k - 1]  # later outages up to twice as long
    z[3200:3400] = z[3000:3200]  # a replay of the 200 samples before it
    det = StreamDetector(DetectorConfig(m=m, L=30, T_c=500, alpha_s=0.005, repeat_learn=0))
    steps = [det.step(v, ar) for v in z]
    assert det._on.repeats == 50 and det._on.replay is not None
    assert not [t for k in (1500, 2500) for s in steps[k : k + 90] for t in s.tests]
    assert np.mean(["replay" in s.tests for s in steps[3220:3400]]) >= 0.9
    # a window that mostly held (a value every 10 samples): its few moves measure nothing,
    # the holds count and the fingerprint is off, as the CUSUMs' reference is
    held = np.repeat(rng.normal(0, 1, (n // 10, m)), 10, axis=0)
    det = StreamDetector(DetectorConfig(m=m, L=30, T_c=500, alpha_s=0.005))
    for v in held[:700]:
        det.step(v, ar)
    assert det._on.replay is None and "replay" in det._on.off


def test_a_level_change_costs_its_onset_and_the_resync_not_a_ringing_run():
    """A plant's abrupt event (a level step on two of four channels, 30 noise sd) is alarmed
    at its onset and re-synchronised ``resync_after`` samples later (``resync_level``):
    at most 3 alarms an event, where the raw forecast alone (the ``ar`` refit rings on a
    window that ends in a jump) took longer; after the resync B's history before the run
    holds the new level on the stepped channels only (no jump left in the window), and the
    rate between events is nominal."""
    rng = np.random.default_rng(11)
    m, n = 4, 3200
    y = ou_channels(n, m, rng, tau=200.0, noise=0.05) * 0.2
    events = np.arange(1100, n - 200, 400)
    for j, k in enumerate(events):
        y[k:, :2] += (1.5 if j % 2 == 0 else -1.5) * 1.0  # 30 noise sd, channels 0 and 1
    ar = make_forecaster("ar")
    counts, history = {}, None
    for level in (True, False):
        det = StreamDetector(DetectorConfig(m=m, L=50, T_c=400, alpha_s=0.005,
                                            resync_level=level))  # fmt: skip
        steps = []
        for k, v in enumerate(y):
            steps.append(det.step(v, ar))
            if level and k == events[0] + 10:
                history = det.context_view().copy()
        alarms = np.array([s.alarm for s in steps])
        per_event = [int(alarms[k : k + 40].sum()) for k in events]
        assert all(alarms[k] for k in events)  # every onset is reported
        counts[level] = per_event
        if level:
            assert max(per_event) <= 3, per_event
            assert sum("resync" in s.events for s in steps) >= len(events)
            shifts = [s for s in steps if "level_shift" in s.events]
            assert len(shifts) == det.level_shifts >= len(events)
            assert all("resync" in s.events for s in shifts)
            restored = StreamDetector.from_state(json.loads(json.dumps(det.to_state())))
            assert restored.level_shifts == det.level_shifts
            between = np.concatenate([alarms[k + 40 : k + 400] for k in events])
            assert between.mean() < 0.02
    assert sum(counts[False]) > sum(counts[True]), counts
    # the window 10 samples after the first event: the stepped channels sit at the new
    # level throughout (the old part moved by +1.5), the others did not move
    old, new = history[:, :30], history[:, -5:]
    assert np.all(np.abs(old[:2].mean(axis=1) - new[:2].mean(axis=1)) < 0.3)
    raw_old = y[events[0] + 11 - 50 : events[0] + 11 - 20]
    assert np.allclose(old[2:], raw_old[:, 2:].T)


def test_an_abrupt_level_change_costs_its_onset_alone_and_a_gradual_one_its_resync_after():
    """``resync_jump`` (module doc, 3c.): a level step whose first sample fires the step test
    and whose next sample holds the new level is re-synchronised at that next sample (one
    alarm an event, ``resync`` and ``level_shift`` at ``k + 1``); the same change spread over
    8 samples is not held at ``k + 1`` and keeps the ``resync_after`` samples of
    quarantine (its leakage is unchanged); with ``resync_jump = 0`` a step costs 3 as
    before."""
    rng = np.random.default_rng(11)
    m, n = 4, 3200
    base = ou_channels(n, m, rng, tau=200.0, noise=0.05) * 0.2
    events = np.arange(1100, n - 200, 400)
    ar = make_forecaster("ar")

    def run(ramp, **params):
        y = base.copy()
        for j, k in enumerate(events):
            sign = 1.0 if j % 2 == 0 else -1.0
            y[k:, :2] += sign * 1.5 * np.minimum(1.0, np.arange(1, n - k + 1) / ramp)[:, None]
        det = StreamDetector(DetectorConfig(m=m, L=50, T_c=400, alpha_s=0.005, **params))
        steps = [det.step(v, ar) for v in y]
        alarms = np.array([s.alarm for s in steps])
        first_resync = []
        for k in events:
            assert alarms[k], k  # every onset is reported
            after = [s.k - 1 - k for s in steps[k : k + 40] if "resync" in s.events]
            first_resync.append(after[0] if after else None)
        return [int(alarms[k : k + 40].sum()) for k in events], first_resync, steps

    per_event, first, steps = run(1)
    assert first == [1] * len(events), first
    # the onset alone (one event of five had a single later alarm at 1.08x the threshold:
    # the step test's nominal 0.25 % over the 200 samples read here)
    assert sum(per_event) <= len(events) + 1, per_event
    shifts = {s.k - 1 for s in steps if "level_shift" in s.events}
    assert {int(k) + 1 for k in events} <= shifts
    between = np.concatenate([[s.alarm for s in steps[k + 40 : k + 400]] for k in events])
    assert between.mean() < 0.02
    fast = sum(per_event)
    per_event, first, _ = run(1, resync_jump=0.0)
    assert max(per_event) <= 3 and all(f is not None and f >= 3 for f in first), (per_event, first)
    assert sum(per_event) >= fast + 2 * len(events) - 1, per_event
    per_event, first, _ = run(8)
    assert all(f is None or f >= 3 for f in first), first  # never re-admitted at k + 1
