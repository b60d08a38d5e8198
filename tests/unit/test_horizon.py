"""The horizon test (:mod:`fmguard.engine.horizon`): its share of the false-alarm budget on
nominal data, no lock-in, the smooth attack it exists for, and the same steps through
batching, forecasting ahead and a snapshot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, StreamDetector, prefetch, step_batch
from fmguard.engine.detector import BUDGET, TESTS, longest_run
from fmguard.forecasters import make_forecaster
from fmguard.simulators.reproduce import Reproduction
from test_detection import ou_channels  # m noisy slow OU channels

HORIZON = TESTS  # the default profile's tests, the horizon test among them
ONE_STEP = tuple(t for t in TESTS if t != "horizon")  # the default without it


def test_the_horizon_test_keeps_its_share_and_its_runs_end():
    """Nominal data the forecaster cannot follow exactly: the horizon test alarms at no more
    than its share of alpha_s (plus the conformal slack), and its runs stay short (consecutive
    h-step residuals share h - 1 steps of noise); the whole detector stays within its
    budget with the test's share added."""
    alpha_s, m, n = 0.02, 3, 14000
    ar = make_forecaster("ar")
    rates, runs, totals = [], [], []
    for seed in (1, 2):
        y = ou_channels(n, m, np.random.default_rng(seed))
        det = StreamDetector(DetectorConfig(m=m, L=50, T_c=500, alpha_s=alpha_s, tests=HORIZON))
        steps = [det.step(v, ar) for v in y]
        online = steps[det.config.T_w + det.config.T_c :]
        fired = np.array(["horizon" in s.tests for s in online])
        rates.append(fired.mean())
        runs.append(longest_run(fired))
        totals.append(np.mean([s.alarm for s in online]))
        assert det._on is not None and det._on.horizon is not None  # calibrated, testing
    share = alpha_s * BUDGET["horizon"]  # 0.002
    assert max(rates) <= 2 * share, rates
    assert max(rates) > 0, rates  # the test runs (and can fire) on these feeds
    assert max(runs) <= det.config.horizon, runs
    assert max(totals) <= 2 * alpha_s, totals  # the default budget, the test in it


def test_a_smooth_single_sensor_attack_is_seen_h_steps_later(tmp_path: Path):
    """The Theorem 1 attack on the mass-spring's one sensor (``lti-mitigation``): the one-step
    tests follow it (the forecaster reads the corrupted context afresh); the forecast made
    h steps earlier does not."""
    ar = make_forecaster("ar")
    rate = {}
    for name, tests in (("one-step", ONE_STEP), ("horizon", HORIZON)):
        rep = Reproduction(ar, 10, 3, "exact", tmp_path / name, figures=False, tests=tests)
        row = next(r for r in rep.run("lti-mitigation") if r["detector"] == "g_s")
        rate[name] = row["detection_rate"]
        assert row["nominal_far"] <= 2 * 0.005, row
    assert rate["horizon"] >= 0.9, rate
    assert rate["one-step"] <= 0.6, rate  # what the horizon test adds


@pytest.mark.slow
def test_its_local_scale_does_not_absorb_the_paper_grids_theorem2_attack(tmp_path: Path):
    """The Theorem 2 attack on the paper's IEEE-14 grid (``ieee14-stealthy``, 51 steps) keeps
    the horizon statistic near its threshold for most of its length; a horizon scale with the
    step test's half-life (136 steps here) rose within it (1.04 -> 1.41 in the missed trial)
    and lost one trial of 10 at seed 0; the default, twice that, catches all 10, at the same
    nominal rate."""
    ar = make_forecaster("ar")
    rows = {}
    for name, params in (("default", {}), ("step's half-life", {"horizon_halflife": 136.0})):
        rep = Reproduction(ar, 10, 0, "exact", tmp_path / name, figures=False,
                           detector_params=params)  # fmt: skip
        rows[name] = next(r for r in rep.run("ieee14-stealthy") if r["detector"] == "g_s")
    assert rows["default"]["detection_rate"] == 1.0, rows
    assert rows["step's half-life"]["detection_rate"] <= 0.9, rows  # what the longer one adds
    assert rows["default"]["nominal_far"] <= 2 * 0.001, rows


def _phase_slip(n: int, m: int, k_a: int, seed: int) -> np.ndarray:
    """Noisy sinusoids; from ``k_a`` channel 0 slips 1.6 rad of phase over 40 steps (a
    slower oscillation for a while): smooth, so the one-step tests follow it, but 12 noise
    sd away from where it was heading 16 steps earlier."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    y = np.sin(0.2 * k[:, None] + np.arange(m)) + 0.05 * rng.normal(size=(n, m))
    phi = 0.04 * np.clip(k - k_a, 0, 40)
    y[:, 0] += np.sin(0.2 * k - phi) - np.sin(0.2 * k)
    return y


def test_a_smooth_phase_slip_is_seen_by_the_horizon_test():
    """Seeds 0-5 (measured: the default profile alarms within 60 steps of the slip in 1 of
    6, the horizon test in 6 of 6, 16-24 times)."""
    m, n, k_a = 2, 1100, 800
    ar = make_forecaster("ar")
    seen = {ONE_STEP: 0, HORIZON: 0}
    for seed in range(6):
        y = _phase_slip(n, m, k_a, seed)
        for tests in seen:
            det = StreamDetector(DetectorConfig(m=m, L=40, T_c=300, tests=tests))
            steps = [det.step(v, ar) for v in y]
            before = [s.alarm for s in steps[det.config.T_w + det.config.T_c : k_a]]
            window = [s.tests for s in steps[k_a : k_a + 60]]
            assert sum(before) <= 2
            seen[tests] += any(window)
            if tests is HORIZON:
                assert sum("horizon" in t for t in window) >= 10, seed
    assert seen[HORIZON] == 6 and seen[ONE_STEP] <= 2, seen


def test_batched_and_ahead_forecasts_feed_it_as_a_single_stream_does():
    """step_batch (one call with horizon h for every row) with and without forecasting ahead:
    the same steps bit for bit; and the same alarms and tests as each detector stepping
    alone; the phase slip fires the horizon test."""
    S, m, n, k_a = 3, 2, 1100, 800
    Y = np.stack([_phase_slip(n, m, k_a, s + 1) for s in range(S)], axis=1)
    cfgs = [DetectorConfig(m=m, L=40, T_c=300, tests=HORIZON)] * 2 + [
        DetectorConfig(m=m, L=40, T_c=300, tests=ONE_STEP)
    ]  # one stream without the test: its forecasts ride in the same call

    def batched(ahead: bool) -> list:
        ar = make_forecaster("ar")
        dets = [StreamDetector(c) for c in cfgs]
        out = []
        for t in range(n):
            pairs = [(d, None if (t == 950 and s == 0) else Y[t, s]) for s, d in enumerate(dets)]
            steps = step_batch(pairs, ar)
            out.append([(st.k, st.alarm, st.tests, st.g_s) for st in steps])
            if ahead:
                prefetch(dets, ar)
        return out

    now, early = batched(False), batched(True)
    assert early == now
    alone = []
    for s, c in enumerate(cfgs):
        det, ar = StreamDetector(c), make_forecaster("ar")
        alone.append([det.step(Y[t, s], ar) for t in range(900)])
    for s in range(S):
        assert [row[s][1] for row in now[:900]] == [st.alarm for st in alone[s][:900]]
    fired = [set().union(*(row[s][2] for row in now[k_a:])) for s in range(S)]
    assert "horizon" in fired[0] and "horizon" in fired[1] and "horizon" not in fired[2]


def test_its_state_survives_a_snapshot():
    m, n, cut = 2, 1000, 700
    y = _phase_slip(n, m, 850, 7)
    cfg = DetectorConfig(m=m, L=40, T_c=300, tests=HORIZON)
    ar = make_forecaster("ar")
    det = StreamDetector(cfg)
    for v in y[:cut]:
        det.step(v, ar)
    clone = StreamDetector.from_state(det.to_state())
    a = [det.step(v, ar) for v in y[cut:]]
    b = [clone.step(v, make_forecaster("ar")) for v in y[cut:]]
    assert [(s.alarm, s.tests) for s in a] == [(s.alarm, s.tests) for s in b]
    assert np.allclose([s.g_s for s in a], [s.g_s for s in b], rtol=1e-9)
    assert any("horizon" in s.tests for s in a)  # the slip, after the snapshot
    # a snapshot in calibration keeps the h-step residuals collected so far
    mid = StreamDetector(cfg)
    for v in y[:200]:
        mid.step(v, ar)
    assert len(StreamDetector.from_state(mid.to_state())._r_h) == len(mid._r_h) > 100


def test_held_channels_are_left_out_and_a_single_spike_is_the_step_tests():
    """A sample-and-hold channel (a new value every 20 samples) is not tested by the horizon
    test (a multi-step forecast from a context ending in one of its jumps extrapolates the
    jump); a single 30-sd spike is flagged by ``step``, never by ``horizon`` (the current
    sample's residual enters it clipped at 3 sd, a revision at its bound); a stream whose
    every channel holds has the test off, with the reason."""
    rng = np.random.default_rng(3)
    n, m = 1100, 3
    k = np.arange(n)
    y = np.sin(0.2 * k[:, None] + np.arange(m)) + 0.05 * rng.normal(size=(n, m))
    y[:, 2] = y[(k // 20) * 20, 2]  # sample-and-hold
    spikes = (800, 900, 1000)
    y[list(spikes), 0] += 1.5  # 30 noise sd, one sample each
    ar = make_forecaster("ar")
    det = StreamDetector(DetectorConfig(m=m, L=40, T_c=300, tests=HORIZON))
    steps = {s.k: s for s in (det.step(v, ar) for v in y)}
    assert det._on is not None and det._on.horizon is not None
    assert det._on.horizon.idx.tolist() == [0, 1]
    for j in spikes:
        assert "step" in steps[j + 1].tests and "horizon" not in steps[j + 1].tests
    h, zero = det._on.horizon, np.zeros(m)
    sd = h.clip[0] / 3.0  # the clip: 3 calibrated sd of the one-step residual
    g = [h.statistic(np.array([c * sd, 0.0, 0.0]), zero, zero) for c in (1.0, 3.0, 30.0)]
    assert g[0] < g[1] == g[2]  # a spike counts as 3 sd
    # the revision counts up to its bound, 20 robust sd of calibration's revisions (a
    # multi-step forecast that extrapolated a jump in its context counts no further)
    rb = h.clip[m + 0]
    assert np.isfinite(rb) and rb > 3 * sd
    big = [h.statistic(zero, np.array([c * rb, 0, 0]), zero) for c in (0.5, 1.0, 10.0)]
    assert big[0] < big[1] == big[2] and big[1] > 10 * g[2], (big, g)
    held = StreamDetector(DetectorConfig(m=1, L=40, T_c=300, tests=HORIZON))
    for v in y[:, 2:]:
        held.step(v, ar)
    assert held._on is not None and held._on.horizon is None
    assert "holds its value" in held._on.off["horizon"]


def test_a_wrapping_counter_does_not_put_the_horizon_test_at_its_cap():
    """An energy counter modulo 1,000 among 8 channels (``experiments/feed_pathologies.py``,
    ``wrapping-counter``, seed 6): it wraps every 200 samples, its wraps are in calibration's
    tail, and the 16-step forecast from a context holding a wrap extrapolates it (revisions
    of 24,000 and more). With each channel's revision bounded at 20 robust sd of
    calibration's revisions the horizon test raises no alarm from them and its correction
    stays off its cap; the stream's rate is inside [0.5, 2] x alpha_s (measured without the
    bound: 93 horizon alarms, the correction at its cap 8, 2.74x)."""
    from test_adaptive import run_pathology

    det, steps = run_pathology("wrapping-counter", 6, 0.001)
    horizon = sum("horizon" in s.tests for s in steps)
    rate = sum(s.alarm for s in steps) / len(steps)
    assert horizon <= 5 and det.horizon_factor < 2.0, (horizon, det.horizon_factor)
    assert 0.5e-3 <= rate <= 2e-3, rate


def test_the_revision_bound_survives_a_snapshot_and_an_old_snapshot_has_none():
    """The horizon test's bounds (the one-step residual's and the revision's, ``2 m``
    values) come back from a snapshot as they were; a snapshot from before the revision's
    bound (``m`` values) restores with the revisions unbounded, as that stream ran."""
    from test_adaptive import run_pathology

    det = run_pathology("wrapping-counter", 6, 0.001)[0]
    m, clip = det.m, det._on.horizon.clip
    assert clip.size == 2 * m and np.isfinite(clip[m:]).all()
    state = det.to_state()
    back = StreamDetector.from_state(state)
    assert np.array_equal(back._on.horizon.clip, clip)
    from fmguard.engine.detector import _arr, _load

    state["online"]["horizon"]["clip"] = _arr(_load(state["online"]["horizon"]["clip"])[:m])
    back = StreamDetector.from_state(state)
    assert np.array_equal(back._on.horizon.clip[:m], clip[:m])
    assert np.isinf(back._on.horizon.clip[m:]).all()
