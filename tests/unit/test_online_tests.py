"""The compiled online tests (:mod:`fmguard.engine.online_tests`) against the Python path.

Two detectors of one configuration see the same samples; one runs the step, CUSUM and lower
tests compiled (the default), the other in Python. The feed has what exercises every branch
of both: a louder regime (the local scale above 1), spikes (step alarms, quarantine and
resynchronisation, the step correction rising), a small sustained bias (the upper CUSUM and
its correction) and a freeze (the lower CUSUM and its correction).
"""

from __future__ import annotations

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, Phase, StreamDetector
from fmguard.engine.detector import TESTS
from fmguard.forecasters import make_forecaster


def _feed(n: int, m: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None]
    y = np.sin(0.05 * t * (1 + np.arange(m))) + 0.1 * rng.standard_normal((n, m))
    y[1500:1900] += 0.15 * rng.standard_normal((400, m))  # louder: the scale rises
    y[2000::97] += 3.0  # isolated spikes: step alarms, quarantine, resync
    y[2600:2700] += 0.12  # a small bias: the upper CUSUM
    y[3000:3060] = y[2999]  # a freeze: the lower CUSUM
    k = np.arange(3100, n)
    y[3100:, 0] += np.sin(0.25 * k - 0.04 * np.clip(k - 3100, 0, 40)) - np.sin(0.25 * k)
    return y  # from 3100 a smooth phase slip on channel 0: the horizon test


def _state(det: StreamDetector) -> tuple[float, ...]:
    on = det._on
    assert on is not None
    a, b, lo = on.adaptive, on.adaptive_cusum, on.adaptive_lower
    return (on.cusum.up, on.cusum.low, a.x, a.streak, b.x, b.streak, lo.x, lo.streak,
            on.scale.ewma, on.mismatch, det.consecutive_alarms)  # fmt: skip


def _assert_same_arrays(fast: StreamDetector, slow: StreamDetector, k: int) -> None:
    """The buffers, the tracker and the replay fingerprint hold the same values."""
    f, s = fast._on, slow._on
    assert f is not None and s is not None
    for x, y in ((fast._B, slow._B), (fast._B_raw, slow._B_raw)):
        assert (x.head, x.n) == (y.head, y.n), k
        np.testing.assert_array_equal(x.data, y.data, err_msg=str(k))
    assert f.tracker.updates == s.tracker.updates, k
    np.testing.assert_array_equal(f.tracker.sigma, s.tracker.sigma, err_msg=str(k))
    np.testing.assert_array_equal(f.tracker.inv, s.tracker.inv, err_msg=str(k))
    assert (f.replay._head, f.replay._n) == (s.replay._head, s.replay._n), k
    np.testing.assert_array_equal(f.replay._run, s.replay._run, err_msg=str(k))
    np.testing.assert_array_equal(f.replay._ring, s.replay._ring, err_msg=str(k))


@pytest.mark.parametrize(
    ("stagger", "tests", "ceiling"),
    [(0, None, 0.0), (731, None, 0.0), (0, tuple(t for t in TESTS if t != "horizon"), 0.0),
     (0, None, 3.0)],
)  # fmt: skip
def test_compiled_tests_equal_the_python_path(stagger: int, tests, ceiling: float) -> None:
    m = 5
    y = _feed(3400, m, seed=3)
    cfg = DetectorConfig(m=m, L=40, T_c=400, alpha_s=0.005, tests=tests, cusum_ceiling=ceiling)
    fast, slow = StreamDetector(cfg), StreamDetector(cfg)
    fast.stagger = slow.stagger = stagger  # the periodic work at other steps, both ways
    ar = make_forecaster("ar")
    compiled_steps = fired = 0
    seen: set[str] = set()
    for k, v in enumerate(y):
        if slow.phase is Phase.ONLINE and slow._on is not None and slow._on.compiled is None:
            slow._on.compiled = False  # the Python path for this one
        quarantined = fast.needs_raw_forecast
        a, b = fast.step(v, ar), slow.step(v, ar)
        if a.phase is not Phase.ONLINE:
            continue
        assert fast._on is not None and fast._on.compiled
        compiled_steps += not quarantined
        assert a.tests == b.tests and a.alarm == b.alarm and a.events == b.events, k
        assert a.g_s == b.g_s, k  # the same sums in the same order
        np.testing.assert_array_equal(a.y_hat, b.y_hat)
        np.testing.assert_array_equal(a.estimate, b.estimate)
        assert a.tau_s == b.tau_s or abs(a.tau_s / b.tau_s - 1) < 1e-14, k  # exp's last bit
        np.testing.assert_allclose(_state(fast), _state(slow), rtol=1e-13, atol=0, err_msg=k)
        hf, hs = fast._on.horizon, slow._on.horizon
        if hf is not None:
            assert (hf.quiet, hf.g) == (hs.quiet, hs.g), k  # the same statistic, bit for bit
            np.testing.assert_allclose(
                [hf.adaptive.x, hf.adaptive.streak, hf.scale.ewma],
                [hs.adaptive.x, hs.adaptive.streak, hs.scale.ewma], rtol=1e-13, atol=0,
            )  # fmt: skip
        if k % 50 == 0 or a.alarm:
            _assert_same_arrays(fast, slow, k)
        fired += a.alarm
        seen.update(a.tests)
    assert compiled_steps > 2000
    assert {"step", "cusum", "lower"} <= seen, seen
    assert ("horizon" in seen) == (tests is None), seen  # the default has the horizon test
    assert fast.resyncs == slow.resyncs > 0
    assert fired > 50
    assert fast._on.tracker.updates > fast._on.tracker.refresh  # a refresh step ran
    _assert_same_arrays(fast, slow, len(y))
    assert max(fast._on.adaptive.x, fast._on.adaptive_cusum.x) > 0  # corrections moved


def test_configurations_outside_the_common_case_stay_in_python() -> None:
    """No CUSUM (``tests=('step',)``): the compiled pass does not apply, the step runs."""
    m = 3
    y = _feed(3400, m, seed=4)[:900]
    det = StreamDetector(DetectorConfig(m=m, L=30, T_c=300, tests=("step",)))
    ar = make_forecaster("ar")
    steps = [det.step(v, ar) for v in y]
    assert det._on is not None and det._on.compiled is False
    assert steps[-1].phase is Phase.ONLINE and steps[-1].g_s is not None


def test_stagger_moves_the_periodic_work_of_a_stream() -> None:
    """The mismatch check, the tracker's refresh and the replay leads' choice fall on the
    steps ``(n + stagger) % period == 0``, so streams that came online together do them in
    different rounds; what the tests decide on nominal data does not depend on it."""
    m = 4
    rng = np.random.default_rng(5)
    t = np.arange(3200)[:, None]
    y = np.sin(0.05 * t * (1 + np.arange(m))) + 0.1 * rng.standard_normal((3200, m))
    cfg = DetectorConfig(m=m, L=40, T_c=400, alpha_s=0.005)
    ar = make_forecaster("ar")
    seen = {}
    for stagger in (0, 37, 731):
        det = StreamDetector(cfg)
        det.stagger = stagger
        mismatch_at, refresh_at, leads_at, alarms = [], [], [], 0
        last = None
        for v in y:
            on = det._on
            before = None if on is None else (on.mismatch, on.tracker.inv, on.replay._lead_ring)
            alarms += det.step(v, ar).alarm
            on = det._on
            if before is None or on is None or det.consecutive_alarms:
                continue
            if on.mismatch != before[0]:
                mismatch_at.append(on.steps)
            if on.tracker.inv is not before[1]:
                refresh_at.append(on.tracker.updates)
            if on.replay._lead_ring is not before[2]:
                leads_at.append(on.replay._head)
            last = on
        assert last is not None and mismatch_at and refresh_at and leads_at
        assert all((n + stagger) % 100 == 0 for n in mismatch_at), mismatch_at
        assert all((n + stagger) % last.tracker.refresh == 0 for n in refresh_at), refresh_at
        assert set(leads_at) == {stagger % last.replay.H}, leads_at
        seen[stagger] = (mismatch_at[0], refresh_at[0], alarms)
    assert len({v[0] for v in seen.values()}) == 3 and len({v[1] for v in seen.values()}) == 3
    # nominal data: the same number of alarms within a few (the mismatch feeds `lower`)
    counts = [v[2] for v in seen.values()]
    assert max(counts) - min(counts) <= 3, counts
