"""The compiled online tests (:mod:`fmguard.engine.online_tests`) against the Python path.

Two detectors of one configuration see the same samples; one runs the step, CUSUM and lower
tests compiled (the default), the other in Python. The feed has what exercises every branch
of both: a louder regime (the local scale above 1), spikes (step alarms, quarantine and
resynchronisation, the step correction rising), a small sustained bias (the upper CUSUM and
its correction) and a freeze (the lower CUSUM and its correction).
"""

from __future__ import annotations

import numpy as np
from fmguard.engine import DetectorConfig, Phase, StreamDetector
from fmguard.forecasters import make_forecaster


def _feed(n: int, m: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None]
    y = np.sin(0.05 * t * (1 + np.arange(m))) + 0.1 * rng.standard_normal((n, m))
    y[1500:1900] += 0.15 * rng.standard_normal((400, m))  # louder: the scale rises
    y[2000::97] += 3.0  # isolated spikes: step alarms, quarantine, resync
    y[2600:2700] += 0.12  # a small bias: the upper CUSUM
    y[3000:3060] = y[2999]  # a freeze: the lower CUSUM
    return y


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


def test_compiled_tests_equal_the_python_path() -> None:
    m = 5
    y = _feed(3400, m, seed=3)
    cfg = DetectorConfig(m=m, L=40, T_c=400, alpha_s=0.005)
    fast, slow = StreamDetector(cfg), StreamDetector(cfg)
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
        if k % 50 == 0 or a.alarm:
            _assert_same_arrays(fast, slow, k)
        fired += a.alarm
        seen.update(a.tests)
    assert compiled_steps > 2000
    assert {"step", "cusum", "lower"} <= seen, seen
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
