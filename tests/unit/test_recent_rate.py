"""The status warning on the recent alarm rate (``fmguard.runtime.streams.recent_rate_p``).

The bound's claim, checked by Monte Carlo: for alarms that come independently at the stated
rate, the EWMA the stream keeps reaches a value whose bound is ``q`` on at most a fraction
``q`` of the steps. And on a real stream stepped through the service's own parts: quiet on
nominal data, the warning once a run of alarms is implausible at ``alpha_s``.
"""

from __future__ import annotations

import numpy as np
import pytest
from fmguard.engine.recent_rate import RATE_WARNING_P, ewma, recent_rate_p, warned, warning_level
from fmguard.forecasters.ar import ARForecaster
from fmguard.payloads import decode, encode_json
from fmguard.runtime import StreamSpec, StreamState
from fmguard.runtime.accounting import Ledger, account_step
from fmguard.runtime.events import StepRecord
from fmguard.runtime.metrics import Metrics
from fmguard.runtime.stepping import Admitted, step_admitted

W = StreamState.RATE_WINDOW


@pytest.mark.parametrize("alpha", [0.001, 0.005, 0.02])
def test_the_bound_holds_for_alarms_at_the_stated_rate(alpha):
    """Bernoulli(alpha) alarms, 400 streams x 25,000 steps, the stream's own EWMA: the
    fraction of steps whose bound is at most q stays below q (for q = 1e-2 and 1e-3; the
    warning's 1e-6 cannot be reached by sampling, the same inequality covers it)."""
    rng = np.random.default_rng(int(alpha * 1e6))
    S, N = 400, 25_000
    levels = {q: warning_level(alpha, W, q) for q in (1e-2, 1e-3)}
    R = np.zeros(S)
    hits = dict.fromkeys(levels, 0)
    for _ in range(N):
        R += ((rng.random(S) < alpha) - R) / W  # StreamState.count_alarm_rate
        for q, r in levels.items():
            hits[q] += int((R >= r).sum())
    for q in levels:
        print(f"alpha {alpha}: bound <= {q:g} on {hits[q] / (S * N):.2e} of the steps")
        assert hits[q] / (S * N) <= q, (q, hits[q] / (S * N))
    # and it says something: a stream at 15x its rate for three windows is past the warning
    R15 = 0.0
    for x in rng.random(3 * W) < 15 * alpha:
        R15 += (x - R15) / W
    assert recent_rate_p(R15, alpha, W) < RATE_WARNING_P


def test_the_warning_level_is_about_ten_alarms_a_window_at_one_per_thousand():
    assert 0.0098 < warning_level(0.001, W) < 0.0100
    assert 0.0206 < warning_level(0.005, W) < 0.0210
    assert recent_rate_p(0.001, 0.001, W) == 1.0  # at (or below) the rate: nothing to say
    # the offline EWMA (fmguard evaluate's count) is the stream's own recursion
    x = np.random.default_rng(0).random(5000) < 0.02
    st = StreamState("s", StreamSpec(channels=1), "ar")
    online = []
    for a in x:
        st.count_alarm_rate(bool(a))
        online.append(st.recent_alarm_rate)
    np.testing.assert_allclose(ewma(x, W), online, rtol=1e-12, atol=1e-15)
    level = warning_level(0.001, W)
    np.testing.assert_array_equal(warned(x, 0.001, W), np.array(online) >= level)


def _measurements(n: int, m: int, bias_from: int | None = None, seed: int = 3, start: int = 0):
    rng = np.random.default_rng(seed)
    for k in range(start, start + n):
        y = np.sin(0.05 * k + np.arange(m)) + rng.normal(0, 0.05, m)
        if bias_from is not None and k >= bias_from and (k - bias_from) % 40 < 3:
            y = y + 2.0  # three samples off every 40: a burst of alarms, again and again
        yield decode(*encode_json(k, y), m=m)


def _run(st: StreamState, meas) -> None:
    ledger, ar = Ledger(), ARForecaster()
    for mz in meas:
        ((_, before, step),) = step_admitted([Admitted(st, mz, 0.0)], ar)
        account_step(st, StepRecord(st.id, mz.k, mz.t, 0.0, step), before, ledger, now=0.0)


def test_a_stream_warns_when_its_recent_alarms_are_implausible_and_not_before():
    m, L, T_c = 3, 40, 200
    spec = dict(channels=m, L=L, T_c=T_c, alpha_s=0.001)
    quiet = StreamState("quiet", StreamSpec(**spec), "ar")
    quiet.metrics = Metrics().for_stream("quiet")
    n = L + 1 + T_c + 3000
    _run(quiet, _measurements(n, m))
    d = quiet.status({"name": "ar"}).detection
    assert quiet.counters["online_steps"] > 2500
    assert d.recent_rate_p is not None and d.recent_rate_p > RATE_WARNING_P
    assert d.warning is None or "last 1000 online steps" not in d.warning

    loud = StreamState("loud", StreamSpec(**spec), "ar")
    loud.metrics = Metrics().for_stream("loud")
    _run(loud, _measurements(n, m, bias_from=n - 1000))
    d = loud.status({"name": "ar"}).detection
    assert loud.counters["online_alarms"] >= 25
    assert d.recent_rate_p < RATE_WARNING_P
    assert "alarms of about the last 1000 online steps came at" in d.warning
    assert "recalibrate" in d.warning
    # the operator recalibrates: no judgement while it calibrates, and the new calibration's
    # alarms start from 0 (the warning does not outlive the recalibration)
    loud.det.recalibrate()
    assert loud.status({}).detection.recent_rate_p is None
    _run(loud, _measurements(L + 1 + T_c + 50, m, seed=4, start=n))
    d = loud.status({}).detection
    assert loud.phase.value == "online" and d.recent_rate_p > RATE_WARNING_P
    assert d.warning is None or "last 1000 online steps" not in d.warning
    # before it is online the stream has no recent rate to judge
    fresh = StreamState("fresh", StreamSpec(**spec), "ar")
    assert fresh.status({}).detection.recent_rate_p is None
