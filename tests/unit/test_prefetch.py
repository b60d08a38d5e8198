"""Forecasting ahead (:func:`fmguard.engine.prefetch`): the same steps, estimates and alarms as
forecasting when the sample arrives, through warm-up, calibration, alarms (quarantine: the raw
buffer's forecast too), missing samples and recalibration; a forecast made ahead is dropped
when the buffer changes and never used by another forecaster."""

from __future__ import annotations

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector, prefetch, step_batch
from fmguard.forecasters.ar import ARForecaster
from fmguard.payloads import encode_binary
from fmguard.runtime import Runtime


class Counting(ARForecaster):
    """``ar``, counting the context rows it is asked to forecast."""

    def __init__(self) -> None:
        super().__init__()
        self.rows = 0

    def forecast(self, contexts, horizon=1, keys=None):
        self.rows += len(contexts)
        return super().forecast(contexts, horizon, keys=keys)


def samples(S: int, m: int, n: int, seed: int = 0) -> np.ndarray:
    """``n`` steps of ``S`` streams: noisy sinusoids with a burst of outliers (alarms and
    quarantine) and a bias late in the run."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)[:, None, None]
    y = np.sin(0.2 * k + np.arange(m)) + 0.05 * rng.normal(size=(n, S, m))
    y[700:706, ::2] += 3.0  # alarms on every other stream
    y[900:, 1] += 0.5
    return y


def run(S: int, m: int, n: int, ahead: bool) -> tuple[list, Counting]:
    cfg = DetectorConfig(m=m, L=20, T_c=200)
    dets = [StreamDetector(cfg) for _ in range(S)]
    fc = Counting()
    out = []
    y = samples(S, m, n)
    for t in range(n):
        pairs = [(d, None if (t % 97 == 5 and s == 0) else y[t, s]) for s, d in enumerate(dets)]
        if t == 800:
            dets[2].recalibrate()
        steps = step_batch(pairs, fc)
        out.append([(st.k, st.alarm, st.tests, st.g_s, None if st.estimate is None else
                     st.estimate.tobytes()) for st in steps])  # fmt: skip
        if ahead:
            prefetch(dets, fc)
    return out, fc


def test_forecasting_ahead_gives_the_same_steps():
    S, m, n = 4, 3, 1000
    now, fc_now = run(S, m, n, ahead=False)
    early, fc_early = run(S, m, n, ahead=True)
    assert early == now  # bit for bit: g_s, alarms, tests, estimates
    alarms = sum(st[1] for row in now for st in row)
    assert alarms >= 10  # the run went through alarm runs (quarantine)
    # the same forecasts, made earlier: no more rows than one prefetch per step beyond
    assert fc_now.rows <= fc_early.rows <= fc_now.rows + 2 * S * m * 3


def test_a_forecast_made_ahead_is_dropped_when_the_buffer_changes_and_kept_per_forecaster():
    cfg = DetectorConfig(m=2, L=10, T_c=50)
    det = StreamDetector(cfg)
    a, b = Counting(), Counting()
    rng = np.random.default_rng(1)
    for _ in range(cfg.T_w + 5):
        step_batch([(det, rng.normal(size=2))], a)
    assert prefetch([det], a) == 1 and det.ahead is not None
    before = a.rows
    step_batch([(det, rng.normal(size=2))], a)
    assert a.rows == before and det.ahead is None  # used, then dropped by the push
    prefetch([det], a)
    step_batch([(det, rng.normal(size=2))], b)  # another forecaster: forecasts itself
    assert b.rows == 2
    prefetch([det], a)
    det.skip(np.zeros(2))  # a missing sample pushed something else: the forecast is stale
    assert det.ahead is None


def test_the_runtime_publishes_the_same_estimates_with_and_without_prefetch():
    S, m, n = 3, 2, 500
    y = samples(S, m, n, seed=2)
    outs = {}
    for ahead in (False, True):
        # fits in their steps: with a time budget, the sample a stream first tests on
        # depends on how long the fits took (its thresholds do not)
        rt = Runtime(None, None, defaults={"L": 20, "T_c": 100}, prefetch=ahead,
                     estimates_encoding="binary", calibration_budget_ms=0.0)  # fmt: skip
        got: list = []

        def listen(ev, got=got):
            got.append((ev.record.stream, ev.record.seq, ev.payload))

        rt._listeners.append(listen)
        for t in range(n):
            for s in range(S):
                if t == 300 and s == 1:
                    continue  # a gap: filled with the forecast
                p, e, a = encode_binary(t, y[t, s], 0.0)
                rt.submit(f"s{s}", p, e, a)
            rt.run_round()
        outs[ahead] = got
        assert rt.status("s0")["phase"] == "online"
        # with prefetch on, the next step's forecast is already there after each round
        assert all((st.det.ahead is not None) == ahead for st in rt.streams.values())
    assert len(outs[True]) >= S * (n - 200)
    assert outs[True] == outs[False]


def test_forecasts_made_ahead_wait_through_rounds_of_other_streams():
    """Rounds of a service take the streams whose samples have arrived: here two groups in
    turn, each forecast ahead after its own round, so each group's forecasts wait through the
    other group's round (and its forecaster call) before they are used."""
    S, m, n = 4, 3, 700
    y = samples(S, m, n, seed=3)
    cfg = DetectorConfig(m=m, L=20, T_c=200)
    out = {}
    for ahead in (False, True):
        dets = [StreamDetector(cfg) for _ in range(S)]
        fc = Counting()
        got = []
        for t in range(n):
            for group in ((0, 1), (2, 3)):
                steps = step_batch([(dets[s], y[t, s]) for s in group], fc)
                got += [(st.alarm, st.g_s, st.estimate.tobytes()) for st in steps]
                if ahead:
                    prefetch([dets[s] for s in group], fc)
        out[ahead] = got
    assert out[True] == out[False]
