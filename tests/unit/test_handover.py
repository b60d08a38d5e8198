"""One budget for the stream (``fmguard.engine.detector``, module doc 8., ``handover``): the
step correction targets its share of ``alpha_s`` plus what ``cusum``, ``lower``, ``replay``
and ``horizon`` leave of theirs, so the stream, not each test, runs at ``alpha_s``; the
budget goes back to the others when they alarm, and it survives a snapshot."""

import json

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.forecasters import make_forecaster

M, L, T_W, T_C, ALPHA = 3, 20, 21, 500, 0.01


def detectors(S: int, **params) -> list[StreamDetector]:
    cfg = DetectorConfig(m=M, L=L, T_w=T_W, T_c=T_C, alpha_s=ALPHA, **params)
    return [StreamDetector(cfg) for _ in range(S)]


def noise(rng: np.random.Generator, S: int, k: int) -> np.ndarray:
    """A slow common sinusoid plus unit white noise on each of ``M`` channels."""
    return rng.normal(size=(S, M)) + np.sin(0.05 * k)


def stream_rate(dets: list[StreamDetector], n: int, seed: int) -> float:
    """The pooled online alarm rate (any test) of ``dets`` over ``n`` steps of :func:`noise`."""
    rng, ar = np.random.default_rng(seed), make_forecaster("ar")
    alarms = online = 0
    for k in range(n):
        y = noise(rng, len(dets), k)
        for s in step_batch([(d, y[i]) for i, d in enumerate(dets)], ar):
            if s.g_s is not None:
                online += 1
                alarms += s.alarm
    return alarms / online


def test_the_stream_runs_at_alpha_s_not_at_the_sum_of_what_its_tests_use():
    """Monte Carlo, three streams x 40,000 steps of white noise at ``alpha_s = 0.01``: with
    the shares alone the stream ran at 0.57-0.64 % (the union bound: ``lower``, ``replay``
    and the CUSUMs use little of theirs); with the handover at 0.95-0.98 % (measured, seed
    5). Asserted: inside [0.8, 1.15] x ``alpha_s`` with it, below 0.75 x without, and the
    step test's target between its share and ``alpha_s``."""
    on, off = detectors(3, handover=True), detectors(3, handover=False)
    rate_on, rate_off = stream_rate(on, 40_000, 5), stream_rate(off, 40_000, 5)
    assert 0.8 * ALPHA <= rate_on <= 1.15 * ALPHA
    assert rate_off < 0.75 * ALPHA
    share = on[0].config.alpha("step")
    for d in on:
        assert d.step_rate is not None and share < d.step_rate <= ALPHA
    for d in off:
        assert d.step_rate == share


def test_the_budget_goes_back_when_the_other_tests_alarm():
    """A frozen feed (every channel holds its last value) is ``lower``'s: its alarms use the
    others' budget, so ``step`` returns to exactly its share and never goes below it."""
    (det,) = detectors(1, handover=True)
    rng, ar = np.random.default_rng(7), make_forecaster("ar")
    k = 0
    for k in range(T_W + T_C + 6000):
        det.step(noise(rng, 1, k)[0], ar)
    share = det.config.alpha("step")
    assert det.step_rate is not None and det.step_rate > share
    frozen = noise(rng, 1, k)[0]
    by_lower = 0
    for _ in range(3000):
        s = det.step(frozen, ar)
        by_lower += "lower" in s.tests
        assert det.step_rate >= share
    assert by_lower > 2000
    assert det.step_rate == share


def test_the_handover_survives_a_snapshot():
    """The counts behind ``u_hat`` come back with the detector: the restored stream targets
    the same rate and raises the same alarms."""
    (det,) = detectors(1, handover=True)
    rng, ar = np.random.default_rng(8), make_forecaster("ar")
    ys = [noise(rng, 1, k)[0] for k in range(T_W + T_C + 4000)]
    for y in ys[:-1000]:
        det.step(y, ar)
    back = StreamDetector.from_state(json.loads(json.dumps(det.to_state())))
    ar_back = make_forecaster("ar")
    for y in ys[-1000:]:
        a, b = det.step(y, ar), back.step(y, ar_back)
        assert a.alarm == b.alarm
    assert back.step_rate == det.step_rate > det.config.alpha("step")


def test_a_snapshot_from_before_the_handover_starts_the_step_test_at_its_share():
    """A snapshot without the handover's count (written before it existed) did not count the
    other tests' alarms: they are taken to have used their shares, so the restored stream's
    step test starts at its own share instead of at ``alpha_s``."""
    (det,) = detectors(1, handover=True)
    rng, ar = np.random.default_rng(10), make_forecaster("ar")
    for k in range(T_W + T_C + 3000):
        det.step(noise(rng, 1, k)[0], ar)
    state = json.loads(json.dumps(det.to_state()))
    state["online"].pop("handover_u")
    old = StreamDetector.from_state(state)
    old.step(noise(rng, 1, 0)[0], ar)  # the target is set as each online step starts
    share = det.config.alpha("step")
    assert det.step_rate > share + 0.002 and old.step_rate == pytest.approx(share, abs=1e-4)


def test_the_paper_profile_has_one_test_and_nothing_to_hand_over():
    """``profile: paper`` is Algorithm 1 as written: no correction, so no target to move."""
    cfg = DetectorConfig(profile="paper", m=M, L=L, T_w=T_W, T_c=T_C, alpha_s=ALPHA)
    det, ar = StreamDetector(cfg), make_forecaster("ar")
    rng = np.random.default_rng(9)
    for k in range(T_W + T_C + 50):
        det.step(noise(rng, 1, k)[0], ar)
    assert det.phase.value == "online" and det.step_rate is None
