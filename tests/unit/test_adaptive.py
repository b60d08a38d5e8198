"""The step threshold's online correction (:mod:`fmguard.engine.adaptive`): its rate bound on
sequences calibration did not see, conservative on calibration-like ones, never raised by a
sustained attack, and the stated leakage for isolated alarms."""

import math

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.engine.adaptive import AdaptiveThreshold
from fmguard.forecasters import Forecast, Forecaster, make_forecaster
from scipy import stats


class Zero(Forecaster):
    """Forecasts 0: the residuals are exactly the samples."""

    name = "zero"

    def _forecast(self, contexts, horizon):
        return Forecast(point=np.zeros((len(contexts), horizon)))


def run(g: np.ndarray, tau: float, a: AdaptiveThreshold | None) -> tuple[np.ndarray, float]:
    """The step test over scores ``g`` against ``tau c``: its alarms, and the largest c."""
    out = np.empty(len(g), dtype=bool)
    c_top = 1.0
    for i, gi in enumerate(g):
        c = 1.0 if a is None else a.c
        c_top = max(c_top, c)
        out[i] = hit = gi > tau * c
        if a is not None:
            a.update(bool(hit))
    return out, c_top


@pytest.mark.parametrize("kind", ["heavier", "drifting"])
def test_the_rate_bound_holds_on_sequences_calibration_did_not_see(kind):
    """tau is the chi2(8) quantile at alpha; the scores are not chi2(8): heavier-tailed
    (Student-t(12) components of unit variance: 4.1x alpha, the 1 - alpha quantile 1.30 tau),
    or a noise level drifting up 40 % over the run (5.5x, 1.23 tau). Uncorrected the test runs
    far above alpha; corrected, within the module's bound and not below alpha / 2."""
    alpha, eta, c_max, r = 2e-3, 0.05, 2.0, 5
    N, m = 200_000, 8
    rng = np.random.default_rng(21)
    if kind == "heavier":
        g = np.sum((rng.standard_t(12, (N, m)) / math.sqrt(12 / 10)) ** 2, axis=1)
    else:
        g = rng.chisquare(m, N) * np.linspace(1.0, 1.4, N)
    tau = stats.chi2.ppf(1 - alpha, m)
    raw = run(g, tau, None)[0].mean()
    a = AdaptiveThreshold(alpha, eta, c_max, r)
    alarms, c_top = run(g, tau, a)
    held = alarms.mean()
    assert raw > 3 * alpha, raw  # the calibrated threshold alone does not hold
    assert c_top < c_max  # the bound's condition: the factor never reached its cap
    assert 0.5 * alpha <= held <= alpha + (math.log(c_max) + eta * r) / (eta * N), (raw, held)


def test_it_stays_near_one_and_conservative_on_calibration_like_scores():
    alpha, N, m = 5e-3, 100_000, 4
    rng = np.random.default_rng(22)
    g = rng.chisquare(m, N)
    tau = stats.chi2.ppf(1 - alpha, m)
    cs = []
    a = AdaptiveThreshold(alpha, 0.05, 2.0, 5)
    alarms = 0
    for gi in g:
        hit = gi > tau * a.c
        alarms += hit
        a.update(bool(hit))
        cs.append(a.c)
    assert 0.5 * alpha <= alarms / N <= alpha  # c >= 1: never above the calibrated rate
    assert np.mean(cs) < 1.15 and min(cs) == 1.0


def test_a_floor_below_one_pulls_a_loud_calibrations_threshold_down_to_the_rate():
    """tau is the chi2(8) quantile at alpha; online the scores are 8 % quieter (a calibration
    window louder than what follows): with the calibrated threshold as a floor (``c_min = 1``)
    the test runs at about half its rate; with the floor at 0.9 the correction moves below 1
    (it spends part of the run at its floor, where the feed is quieter than 0.9 tau allows)
    and the rate comes back to within 0.75-1 alpha, never above the two-sided bound."""
    alpha, eta, c_max, c_min, r = 2e-3, 0.05, 4.0, 0.9, 5
    N, m = 200_000, 8
    rng = np.random.default_rng(23)
    g = 0.92 * rng.chisquare(m, N)
    tau = stats.chi2.ppf(1 - alpha, m)
    floor_one = run(g, tau, AdaptiveThreshold(alpha, eta, c_max, r))[0].mean()
    a = AdaptiveThreshold(alpha, eta, c_max, r, c_min=c_min)
    alarms = np.empty(N, dtype=bool)
    cs = np.empty(N)
    for i, gi in enumerate(g):
        cs[i] = a.c
        alarms[i] = hit = gi > tau * a.c
        a.update(bool(hit))
    held = alarms.mean()
    bound = (math.log(c_max / c_min) + eta * r) / (eta * N)
    assert floor_one < 0.6 * alpha, floor_one
    assert cs.min() == pytest.approx(c_min) and np.mean(cs[N // 2 :]) < 1.0
    assert 0.75 * alpha <= held <= alpha + bound, (held, bound)


def test_a_floor_below_one_is_a_fraction_of_the_calibrated_threshold_and_no_lower():
    a = AdaptiveThreshold(1e-3, 0.05, 4.0, 5, c_min=0.9)
    for _ in range(100_000):  # a long quiet stretch
        a.update(False)
    assert a.c == pytest.approx(0.9) and a.x == pytest.approx(math.log(0.9))
    with pytest.raises(ValueError, match="c_min"):
        AdaptiveThreshold(1e-3, 0.05, 4.0, 5, c_min=1.5)
    # a snapshot's state from another floor or cap starts inside this one's
    assert AdaptiveThreshold(1e-3, 0.05, 4.0, 5, x=-0.5).c == 1.0
    assert AdaptiveThreshold(1e-3, 0.05, 4.0, 5, x=2.0).c == pytest.approx(4.0)


def test_the_floor_of_a_many_channel_test_keeps_it_within_ten_times_its_rate():
    """Chi-square scores of many channels concentrate: at 2,000 channels 0.9 of the 1e-3
    quantile lies below the median. :func:`floor_for` raises the floor there so that the
    floored threshold alarms on at most about ten times alpha of Gaussian-residual scores
    (Monte Carlo), and leaves it at ``c_min`` for the channel counts of the plants here."""
    from fmguard.engine.adaptive import FLOOR_RATE_RATIO, floor_for

    alpha, m, N = 1e-3, 2000, 200_000
    tau = stats.chi2.ppf(1 - alpha, m)
    g = np.random.default_rng(31).chisquare(m, N)
    assert np.mean(g > 0.9 * tau) > 0.5  # the plain floor: most steps alarm
    c = floor_for(0.9, alpha, m)
    assert 0.9 < c < 1.0
    assert np.mean(g > c * tau) <= 1.2 * FLOOR_RATE_RATIO * alpha
    assert [floor_for(0.9, 5e-4, k) for k in (1, 4, 8, 34)] == [0.9] * 4
    assert floor_for(1.0, alpha, m) == 1.0


def test_a_sustained_attack_never_raises_the_step_threshold():
    a = AdaptiveThreshold(1e-3, 0.05, 2.0, 5, x=0.3)
    for _ in range(5000):  # a persistent attack: every step alarms
        a.update(True)
    a.update(False)
    assert a.x == pytest.approx(0.3 - 0.05 * 1e-3)  # only the one quiet step moved it, down
    for _ in range(5):  # a short run (<= run) is counted, once it has ended
        a.update(True)
    a.update(False)
    assert a.x == pytest.approx(0.3 - 2 * 0.05e-3 + 5 * 0.05 * (1 - 1e-3))


def test_isolated_alarms_raise_it_by_at_most_the_stated_leakage():
    alpha, eta, c_max = 1e-3, 0.05, 2.0
    a = AdaptiveThreshold(alpha, eta, c_max, 5)
    for n in range(1, 40):
        a.update(True)
        a.update(False)
        assert a.c <= min(c_max, math.exp(eta * n * (1 - alpha))) + 1e-12
    assert a.c == pytest.approx(c_max)  # an attacker can push it to its cap, no further


def gaussian_then(test, online, factor, seed, m=3, S=8, n_online=6000, alpha_s=0.02):
    """``S`` streams running ``test`` alone, calibrated on Gaussian residuals and then fed
    ``online(rng)``, with the default correction (key None) and without it (0.0): the alarm
    rate and each stream's final ``factor`` (a detector property) per setting."""
    rates, factors = {}, {}
    for rate in (None, 0.0):
        cfg = DetectorConfig(m=m, L=10, T_w=11, T_c=300, alpha_s=alpha_s, adapt_rate=rate,
                             tests=(test,))  # fmt: skip
        dets = [StreamDetector(cfg) for _ in range(S)]
        rng = np.random.default_rng(seed)
        for _ in range(cfg.T_w + cfg.T_c):
            step_batch([(d, rng.normal(size=m)) for d in dets], Zero())
        alarms = [
            s.alarm
            for _ in range(n_online)
            for s in step_batch([(d, online(rng)) for d in dets], Zero())
        ]
        rates[rate] = np.mean(alarms)
        factors[rate] = [getattr(d, factor) for d in dets]
    return rates, factors


def test_a_quieter_feed_pulls_the_step_threshold_down_to_its_floor_and_the_cusums_not_below_one():
    """Calibration sees Gaussian residuals; online they are 10 % quieter. The step test's
    correction moves below 1 (to ``adapt_min`` at the lowest) and its rate rises from 0.6x
    to about its share; the CUSUMs' corrections keep the calibrated threshold as their floor (their
    alarms come in runs a lower threshold would lengthen); a snapshot carries ``c < 1``. A
    floor of 0.9 (the default before the budget handover, which is off here so that the
    step test's target is its share: ``tests/unit/test_handover.py``) binds, 1 keeps it."""
    m, alpha_s = 3, 0.02
    cfg = DetectorConfig(m=m, L=10, T_w=11, T_c=300, alpha_s=alpha_s, handover=False)
    runs = {}
    for floor in (0.9, 1.0):
        det = StreamDetector(cfg.model_copy(update={"adapt_min": floor}))
        rng = np.random.default_rng(29)
        for _ in range(cfg.T_w + cfg.T_c):
            det.step(rng.normal(size=m), Zero())
        step_alarms, c_step, c_cusums = 0, [], []
        for _ in range(20_000):
            s = det.step(0.9 * rng.normal(size=m), Zero())
            step_alarms += "step" in s.tests
            c_step.append(det.threshold_factor)
            c_cusums.append(min(det.cusum_factor, det.lower_factor))
        runs[floor] = (step_alarms, min(c_step), min(c_cusums), det)
    (n_floor, c_low, cu_low, det), (n_one, c_one, cu_one, _) = runs[0.9], runs[1.0]
    assert c_low == pytest.approx(0.9) and c_one == 1.0
    assert cu_low >= 1.0 and cu_one >= 1.0
    expected = 0.5 * alpha_s * 20_000  # the step test's share
    assert n_one < 0.7 * expected and 0.75 * expected <= n_floor <= 1.25 * expected, (
        n_floor,
        n_one,
    )
    back = StreamDetector.from_state(det.to_state())
    assert back.threshold_factor == det.threshold_factor
    assert back.to_state() == det.to_state()


def test_the_detector_holds_its_step_rate_when_online_tails_are_heavier_than_calibration():
    """Calibration sees Gaussian residuals; online they are Student-t(3) of the same
    variance (a feed whose bad-data and load steps come later). The step test runs above its
    share with the calibrated threshold alone (``adapt_rate=0``) and within [0.5, 2] x its
    share with the default correction; a snapshot carries the correction over."""
    m, S, alpha_s = 3, 8, 0.02
    rates, factors = gaussian_then(
        "step", lambda rng: rng.standard_t(3, m) / math.sqrt(3), "threshold_factor", seed=23
    )
    share = 0.6 * alpha_s
    assert rates[0.0] > 2 * share and factors[0.0] == [1.0] * S, rates
    assert 0.5 * share <= rates[None] <= 2 * share, rates
    assert all(1.0 < c < 4.0 for c in factors[None]), factors  # below adapt_max: the bound holds
    cfg = DetectorConfig(m=m, L=10, T_w=11, T_c=300, alpha_s=alpha_s, tests=("step",))
    det = StreamDetector(cfg)
    rng = np.random.default_rng(24)
    for _ in range(cfg.T_w + cfg.T_c + 2000):
        det.step(rng.standard_t(3, m), Zero())
    back = StreamDetector.from_state(det.to_state())
    assert back.threshold_factor == det.threshold_factor > 1.0
    y = rng.standard_t(3, m)
    assert back.step(y, Zero()).tau_s == det.step(y, Zero()).tau_s


def test_the_upper_cusum_keeps_its_rate_bound_when_the_scores_wander():
    """The CUSUM's threshold comes from the calibration scores' law; online scores whose mean
    wanders slowly (setpoint changes, a drifting operating point: an AR(1) level of sd 0.18
    and a 200-step memory) run it at 3.3x its rate. With the correction on ``h`` its rate over
    the counted steps (runs of at most ``run``) is within the module's bound (0.68x), and
    over all steps 1.75x; the long runs, sustained shifts the CUSUM is for, still alarm."""
    from fmguard.engine.sequential import Cusum, NormalScores

    alpha, eta, c_max, r, N, n = 2e-3, 0.05, 2.0, 5, 200_000, 680
    rng = np.random.default_rng(25)
    ns = NormalScores(rng.normal(size=n))
    phi = 1 - 1 / 200
    e = rng.normal(size=N) * math.sqrt(1 - phi**2) * 0.18
    level = np.empty(N)
    mu = 0.0
    for k in range(N):
        mu = phi * mu + e[k]
        level[k] = mu
    z = ns.many(rng.normal(size=N) + level)
    rates = {}
    for corrected in (False, True):
        cu = Cusum(n, 0.5, alpha, None)
        a = AdaptiveThreshold(alpha, eta, c_max, r) if corrected else None
        alarms = np.empty(N, dtype=bool)
        counted = np.ones(N, dtype=bool)
        c_top = 1.0
        for k in range(N):
            c = 1.0 if a is None else a.c
            c_top = max(c_top, c)
            alarms[k] = up = cu.update(float(z[k]), None, c)[0]
            if a is not None:
                a.update(up)
        # the counted steps: every step outside the alarm runs longer than r
        edges = np.flatnonzero(np.diff(np.r_[0, alarms.astype(int), 0]))
        for s0, s1 in zip(edges[::2], edges[1::2], strict=True):
            if s1 - s0 > r:
                counted[s0:s1] = False
        rates[corrected] = (alarms.mean(), alarms[counted].mean(), c_top, counted.sum())
    raw, _, _, _ = rates[False]
    held_all, held, c_top, N_counted = rates[True]
    assert raw > 3 * alpha, rates
    assert c_top < c_max
    assert held <= alpha + (math.log(c_max) + eta * r) / (eta * N_counted), rates
    assert held_all < 0.6 * raw  # and fewer alarms in all (long runs included)


def test_a_correction_at_its_cap_is_reported_in_the_status():
    """Online tails far heavier than calibration's (Student-t(2) after Gaussian) push the step
    correction to ``adapt_max``, where its rate is no longer held: the status says so; on
    calibration-like data it does not."""
    from fmguard.runtime.streams import _detection

    m = 3
    warnings = {}
    for name, draw in (
        ("heavy", lambda r: r.standard_t(2, m)),
        ("like", lambda r: r.normal(size=m)),
    ):
        cfg = DetectorConfig(m=m, L=10, T_w=11, T_c=300, alpha_s=0.02, adapt_max=1.5,
                             tests=("step",))  # fmt: skip
        det = StreamDetector(cfg)
        rng = np.random.default_rng(26)
        for _ in range(cfg.T_w + cfg.T_c):
            det.step(rng.normal(size=m), Zero())
        for _ in range(4000):
            det.step(draw(rng), Zero())
        warnings[name] = (det.threshold_factor, _detection(det).warning)
    c, warning = warnings["heavy"]
    assert c >= 0.99 * 1.5 and "step threshold correction is at its cap (1.5x)" in warning
    assert warnings["like"][1] is None and warnings["like"][0] < 1.5


def loud_calibration(seed: int, loud: bool = True, **params):
    """A detector (3 channels, ``T_c = 300``, alpha_s = 0.02) calibrated on Gaussian
    residuals with a 6-sd jump on one channel in 5 % of its samples (a window that held a
    plant's switches; ``loud=False``: the same noise, no jumps), and its noise generator."""
    cfg = DetectorConfig(m=3, L=10, T_w=11, T_c=300, alpha_s=0.02, **params)
    det = StreamDetector(cfg)
    rng = np.random.default_rng(seed)
    for _ in range(cfg.T_w + cfg.T_c):
        y = rng.normal(size=3)
        if loud and rng.random() < 0.05:
            y[rng.integers(3)] += 6.0
        det.step(y, Zero())
    return det, rng


def test_a_correction_held_at_its_floor_by_a_loud_calibration_is_reported_in_the_status():
    """A loud calibration (:func:`loud_calibration`); online the plant is quiet: the same
    noise, no jumps. Without recalibrations (``recalibrate_low = 0``) the step threshold
    comes down to its floor (the chi-square guard, 0.55 here) and no further, the test runs
    far below its rate (measured: no alarm in 6,000 steps, 103 on calibration-like data),
    and the status says why; on calibration-like data it does not."""
    from fmguard.runtime.streams import _detection

    out = {}
    for name, loud in (("loud", True), ("like", False)):
        det, rng = loud_calibration(27, loud, recalibrate_low=0)
        step_alarms = 0
        for _ in range(6000):
            step_alarms += "step" in det.step(rng.normal(size=3), Zero()).tests
        out[name] = (step_alarms, det.held_low, _detection(det).warning, det.threshold_factor)
    share = 0.5 * 0.02 * 6000
    alarms, low, warning, c = out["loud"]
    assert alarms < 0.1 * share and low == ["step"] and c < 0.6
    assert "step threshold correction sits at its floor" in warning
    assert "0 of recalibrate_low=0 automatic recalibrations used" in warning
    alarms, low, warning, c = out["like"]
    assert alarms > 0.5 * share and low == [] and warning is None


def test_a_calibration_louder_than_what_followed_is_done_again_and_the_rate_recovers():
    """The same loud calibration with the default ``recalibrate_low``: once the step
    correction sits at its floor with implausibly few alarms, the stream calibrates again
    (event ``recalibrate``, once: the quiet window it calibrates on next describes the
    feed), and after it the stream runs inside [0.5, 2] x alpha_s, where it ran at under
    0.1x of the step share without it (previous test); on calibration-like data it never
    recalibrates. Over 4 seeds; a snapshot keeps the count."""
    from fmguard.runtime.streams import _detection

    alpha_s, after = 0.02, []
    for seed in range(4):
        det, rng = loud_calibration(30 + seed)
        like = loud_calibration(40 + seed, loud=False)[0]
        at, alarms = None, 0
        for i in range(16000):
            y = rng.normal(size=3)
            st = det.step(y, Zero())
            assert "recalibrate" not in like.step(y, Zero()).events
            if "recalibrate" in st.events:
                assert at is None  # once
                at = i
            elif at is not None and st.phase.value == "online":
                alarms += st.alarm
        assert at is not None and at < 8000, at
        assert det.low_recalibrations == 1 and like.low_recalibrations == 0
        assert _detection(det).low_recalibrations == 1 and not det.held_low
        after.append(alarms / (16000 - at - det.config.calibration_length))
        back = StreamDetector.from_state(det.to_state())
        assert back.low_recalibrations == 1 and back.last_alarm_k == det.last_alarm_k
    assert all(0.5 * alpha_s <= r <= 2 * alpha_s for r in after), after


def test_a_freeze_another_test_flags_holds_the_recalibration_off():
    """The loud calibration, then the sensors freeze for 60 samples in every 250 (vanished
    noise, ``lower``'s), as an attacker would to make the stream calibrate on his samples:
    the step correction falls to its floor with almost no alarm, but the freezes hold the
    recalibration off, so the stream never recalibrates (measured without that condition: it
    recalibrated on them and flagged 587 of the freezes' samples instead of 4,174). The
    first ``repeat_learn`` = 3 freezes are flagged throughout; then the stream takes holds
    of twice their length as part of the feed (event ``repeats_learned``, the stated
    leakage), still without recalibrating on them, and a freeze longer than that is flagged
    again once it outlasts it. After ``recalibrate_low`` recalibrations a stream
    recalibrates no more."""
    det, rng = loud_calibration(33)
    steps = []
    for i in range(12000):
        steps.append(det.step(np.full(3, 0.1) if i % 250 < 60 else rng.normal(size=3), Zero()))
    assert not any("recalibrate" in st.events for st in steps) and det.low_recalibrations == 0
    assert "step" in det.held_low  # the condition the recalibration waits on, held off
    flagged = [[st.alarm for i, st in enumerate(steps) if i // 250 == j and 20 <= i % 250 < 60]
               for j in range(48)]  # fmt: skip
    assert np.mean(flagged[:3]) > 0.95  # the first three freezes, before anything is learned
    learned = [i for i, st in enumerate(steps) if "repeats_learned" in st.events]
    assert len(learned) == 1 and 500 <= learned[0] < 750, learned  # as the third one ends
    assert det.learned_repeats == 2 * 59 and np.mean(flagged[4:]) < 0.05
    long = [det.step(np.full(3, 0.2), Zero()).alarm for _ in range(400)]
    assert not any(long[:100]) and np.mean(long[150:]) > 0.95  # beyond the allowance: flagged
    back = StreamDetector.from_state(det.to_state())  # what was learned survives a restart
    assert back.learned_repeats == det.learned_repeats and back._on.last_hold_k == det.k
    off, rng = loud_calibration(33, repeat_learn=0)  # 0: never learned, every freeze flagged
    frozen = [off.step(np.full(3, 0.1) if i % 250 < 60 else rng.normal(size=3), Zero()).alarm
              for i in range(3000)]  # fmt: skip
    assert off.learned_repeats == 0
    assert np.mean([a for i, a in enumerate(frozen) if 20 <= i % 250 < 60]) > 0.95
    count = {}
    for cap in (1, 2):  # every calibration window loud: the stream recalibrates up to its cap
        det, rng = loud_calibration(34, recalibrate_low=cap)
        loud_until, n = 0, 0
        for i in range(24000):
            y = rng.normal(size=3)
            if i < loud_until and rng.random() < 0.05:
                y[rng.integers(3)] += 6.0
            if "recalibrate" in det.step(y, Zero()).events:
                loud_until, n = i + 1 + 300, n + 1
        count[cap] = (n, det.low_recalibrations)
    assert count == {1: (1, 1), 2: (2, 2)}, count


def test_the_lower_cusum_holds_its_rate_when_online_scores_sit_low():
    """Calibration sees Gaussian residuals; online they are 15 % quieter (online normal
    scores below the calibration ones, as on the water plant). The lower CUSUM runs at about
    2x its share with its calibrated threshold alone (``adapt_rate=0``) and near its share
    with its own correction, which a snapshot carries over; a frozen sensor (a sustained
    run, which the correction never counts) is still flagged throughout."""
    m, S, alpha_s = 3, 8, 0.02
    rates, factors = gaussian_then(
        "lower", lambda rng: 0.85 * rng.normal(size=m), "lower_factor", seed=27
    )
    share = 0.15 * alpha_s
    assert rates[0.0] > 1.6 * share and factors[0.0] == [1.0] * S, rates
    assert rates[None] <= 1.3 * share and rates[None] < 0.7 * rates[0.0], rates
    assert max(factors[None]) > 1.0 and all(c < 4.0 for c in factors[None]), factors
    cfg = DetectorConfig(m=m, L=10, T_w=11, T_c=300, alpha_s=alpha_s, tests=("lower",))
    det = StreamDetector(cfg)
    rng = np.random.default_rng(28)
    for _ in range(cfg.T_w + cfg.T_c):
        det.step(rng.normal(size=m), Zero())
    for _ in range(3000):
        det.step(0.85 * rng.normal(size=m), Zero())
    back = StreamDetector.from_state(det.to_state())
    assert back.lower_factor == det.lower_factor > 1.0
    frozen = [det.step(np.zeros(m), Zero()).alarm for _ in range(500)]  # vanished noise
    assert np.mean(frozen[20:]) > 0.95


def test_the_warm_start_engages_on_a_misjudged_tail_catches_up_sooner_and_keeps_the_bound():
    """Scores whose tail is heavier than the calibrated threshold assumes (Student-t(6)
    components of unit variance: c of about 2 needed) from the first online step, as on a
    plant whose calibration window held none of its jumps: the warm start (K = 4, T_0 =
    2,500) engages within the first 2,000 steps of at least 7 of 8 seeds, the correction's
    excess alarms over the first 10,000 steps are fewer than without it by at least a third,
    and over the whole run the rate keeps the module's bound for one engagement, ``((2 -
    1/K) log c_max + eta run) / (eta N)`` above alpha. On scores like the calibration ones it
    engages in at most one of eight runs and the rate stays at most alpha. (A milder
    misjudgment, Student-t(12) components, 4.1x alpha uncorrected, is held by the plain
    correction and does not engage it.)"""
    alpha, eta, c_max, r, m, K = 2e-3, 0.05, 4.0, 5, 8, 4.0
    N, early = 100_000, 10_000
    tau = stats.chi2.ppf(1 - alpha, m)
    bound = alpha + ((2 - 1 / K) * math.log(c_max) + eta * r) / (eta * N)
    excess, engaged = {}, []
    for warm in (0.0, 2500.0):
        rows = []
        for seed in range(8):
            rng = np.random.default_rng(100 + seed)
            g = np.sum((rng.standard_t(6, (N, m)) / math.sqrt(6 / 4)) ** 2, axis=1)
            a = AdaptiveThreshold(alpha, eta, c_max, r, boost=K, warm=warm)
            alarms, c_top = run(g, tau, a)
            assert c_top < c_max  # the bound's condition
            assert alarms.mean() <= bound
            rows.append(alarms[:early].sum() - alpha * early)
            if warm:
                engaged.append(a.t0)
        excess[warm] = float(np.mean(rows))
    assert excess[2500.0] <= (2 / 3) * excess[0.0], excess
    assert sum(0 < t0 <= 2000 for t0 in engaged) >= 7, engaged
    calm = 0
    for seed in range(8):
        g = np.random.default_rng(200 + seed).chisquare(m, N)
        a = AdaptiveThreshold(alpha, eta, c_max, r, boost=K, warm=2500.0)
        alarms, _ = run(g, tau, a)
        calm += a.t0 > 0
        assert alarms.mean() <= alpha
    assert calm <= 1, calm


def test_engaging_needs_implausibly_many_alarms_and_then_speeds_the_correction_by_K():
    """Isolated alarms at alpha = 1e-3, three in the first 300 steps and a fourth at step 301
    (the Chernoff bound on P(X >= 4) is 1.3e-3): not engaged, each raises c by exp(eta (1 -
    alpha)); a fifth at step 303 (bound 8.8e-5 < 1e-3) engages the warm start, and from then
    on an alarm raises c by up to exp(K eta)."""
    alpha, eta = 1e-3, 0.05
    a = AdaptiveThreshold(alpha, eta, 4.0, 5, boost=4.0, warm=2500.0)
    for _ in range(3):
        a.update(True)
        for _ in range(99):
            a.update(False)
    a.update(True)
    a.update(False)
    assert a.t0 == 0 and a.rate() == eta and a.k == 4
    assert a.c == pytest.approx(math.exp(4 * eta * (1 - alpha) - 298 * eta * alpha), rel=1e-9)
    a.update(True)
    a.update(False)
    assert a.t0 == a.n == 304 and a.rate() == pytest.approx(4.0 * eta)
    c = a.c
    a.update(True)
    a.update(False)
    assert c < a.c <= c * math.exp(4.0 * eta)


def test_a_resync_overrules_the_step_exceedance_in_its_correction_too():
    """A resync re-tests the sample against the raw buffer and withdraws the step alarm; the
    correction counts the step as the non-exceedance it became
    (:meth:`AdaptiveThreshold.overrule`), so over counted steps ``x`` moves by exactly ``eta
    (alarms - alpha n)``: it counts the step test's reported alarms and no more. Before,
    every abrupt level change (an onset alarm, then its resync at ``k + 1``) counted two
    exceedances for one alarm, and the step test ran at 0.6-0.7x its rate on feeds with many
    resyncs."""
    from test_detection import ou_channels

    rng = np.random.default_rng(5)
    m, n = 4, 4000
    y = ou_channels(n, m, rng, tau=200.0, noise=0.05) * 0.2
    events = np.arange(1100, n - 200, 300)
    for j, k in enumerate(events):
        y[k:, :2] += (1.0 if j % 2 == 0 else -1.0) * 1.5
    cfg = DetectorConfig(m=m, L=50, T_c=400, alpha_s=0.005, adapt_boost=1.0, handover=False,
                         adapt_min=0.05)  # fmt: skip
    det = StreamDetector(cfg)
    ar = make_forecaster("ar")
    steps = [det.step(v, ar) for v in y]
    a = det._on.adaptive
    online = [s for s in steps if s.phase.value == "online"]
    alarms = sum("step" in s.tests for s in online)
    withdrawn = [s for s in online if "resync" in s.events and s.k - 2 in set(events)]
    assert len(withdrawn) >= len(events) - 1  # the onsets' resyncs at k + 1 (1-based k + 2)
    assert a.x_min < a.x < a.x_max and a.streak == 0  # never clipped here: the identity holds
    assert a.x == pytest.approx(a.eta * (alarms - a.alpha * a.n), abs=1e-9)


def test_the_floor_guard_comes_from_the_threshold_calibration_gave_and_its_scores():
    """:func:`guard_for`: below the chi-square form, at the floor it gives neither a
    chi-square(m) statistic nor the calibration scores alarm at more than ten times the rate
    (Monte Carlo), and it is never above that form (heavier calibration tails keep it there);
    a threshold the tail fit inflated (1.5x the chi-square quantile, Gaussian scores) is let
    down to where the scores' law puts ten times the rate, where the chi-square form stopped
    it at 0.79 of it (the step test then ran at 0.5x)."""
    from fmguard.engine.adaptive import FLOOR_RATE_RATIO, guard_for

    rng = np.random.default_rng(3)
    m, alpha = 8, 5e-4
    q = stats.chi2.ppf(1 - alpha, m)
    rel = guard_for(alpha, m)
    for inflate in (1.5, 1.0, 1.2):
        scores, tau = rng.chisquare(m, 500), inflate * q
        g = guard_for(alpha, m, scores, tau)
        assert g <= rel + 1e-12
        big = rng.chisquare(m, 400_000)
        assert np.mean(big > g * tau) <= FLOOR_RATE_RATIO * alpha * 1.05
        assert np.mean(scores > g * tau) <= FLOOR_RATE_RATIO * alpha + 1 / scores.size
    gauss = guard_for(alpha, m, rng.chisquare(m, 500), 1.5 * q)
    assert gauss < 0.6 < rel  # let down: 0.52-0.56 of the inflated threshold, not 0.79
    # heavier calibration tails than the threshold: the chi-square form, as before
    heavy = 3.0 * rng.standard_t(3, 500) ** 2 + m
    assert guard_for(alpha, m, heavy, 1.5 * q) == rel


def test_a_surprise_that_did_not_move_the_measurement_moves_no_history():
    """A resync after an abrupt onset moves the history (a level change) only where the onset
    sample moved from the one before it by more than the step test allows
    (:meth:`StreamDetector._stepped`). On a fast-moving feed (``experiments/
    feed_pathologies.py``, ``jitter``, seed 1: three slow latent states mixed into 8 channels,
    2 % of samples delivered twice) the forecaster's surprises were taken as level changes and
    each moved window surprised it again: 100 moves in 150 s, the step correction at its cap
    and 3.3x alpha_s over 15 minutes. With the check: within [0.5, 2] x alpha_s, the
    correction far from its cap, and a level move for at most one alarm in three."""
    det, steps = run_pathology("jitter", 1, 0.001)
    alarms = sum(s.alarm for s in steps)
    assert 0.5 <= alarms / len(steps) / 0.001 <= 2.0, alarms
    assert det.threshold_factor < 2.0
    assert det.level_shifts <= alarms / 3 + 5, (det.level_shifts, alarms)


def test_the_floor_guard_survives_a_snapshot_and_an_old_snapshot_keeps_the_chi_square_form():
    """The step and horizon corrections keep the guard their calibration gave (``guard`` in
    their state), so a restored stream has the same floor; a snapshot from before the guard
    (no ``guard``) restores with the chi-square form it ran with."""
    import json

    from fmguard.engine.adaptive import floor_for
    from test_detection import ou_channels

    rng = np.random.default_rng(3)
    y = ou_channels(1500, 6, rng, tau=50.0, noise=0.05)
    det, ar = StreamDetector(DetectorConfig(m=6, alpha_s=0.005)), make_forecaster("ar")
    for v in y:
        det.step(v, ar)

    def corrections(d):  # the step and the horizon correction of a detector
        return d._on.adaptive, d._on.horizon.adaptive

    on, cfg = det._on, det.config
    state = json.loads(json.dumps(det.to_state()))
    back = StreamDetector.from_state(state)
    for a, b in zip(corrections(det), corrections(back), strict=True):
        assert a.guard is not None and b.guard == a.guard and b.x_min == a.x_min
    state["online"]["adaptive"].pop("guard")
    state["online"]["horizon"]["adaptive"].pop("guard")
    old = StreamDetector.from_state(state)
    m_step = int(on.active.sum())
    m_hz = m_step if on.horizon.idx is None else on.horizon.idx.size
    for a, b, test, m in zip(corrections(det), corrections(old), ("step", "horizon"),
                             (m_step, m_hz), strict=True):  # fmt: skip
        chi2_form = floor_for(cfg.adapt_min, cfg.alpha(test), m)
        assert np.exp(b.x_min) == pytest.approx(chi2_form)
        assert np.exp(a.x_min) < chi2_form


def test_a_feed_whose_calibrated_tail_came_out_high_is_let_down_to_its_rate():
    """``experiments/feed_pathologies.py``'s clipping feed (8 channels, one saturating at its
    70th percentile), seed 0, alpha_s = 0.005, 15 minutes: its 1e-3 tail came out 1.3x the
    chi-square quantile. With the chi-square ratio floor and every resync counted twice it
    ran at 0.48x; with the floor guard from its scores and the resync overrule, near its
    rate."""
    det, steps = run_pathology("clipping", 0, 0.005)
    rate = sum(s.alarm for s in steps) / len(steps) / 0.005
    assert 0.75 <= rate <= 1.5, rate
    assert not det.held_low


def run_pathology(kind, seed, alpha_s):
    """The default detector over 15 minutes of ``experiments/feed_pathologies.py``'s feed
    ``kind`` at ``seed`` (as that script seeds it), one batch per sample as the service
    steps: the detector and its online steps."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
    from feed_pathologies import KINDS, feed

    y = feed(kind, 45000, np.random.default_rng([seed, KINDS.index(kind)]))
    det, ar = StreamDetector(DetectorConfig(m=y.shape[1], alpha_s=alpha_s)), make_forecaster("ar")
    steps = []
    for v in y:
        s = step_batch([(det, v)], ar)[0]
        if isinstance(s, Exception):
            raise s
        if s.phase.value == "online":
            steps.append(s)
    return det, steps
