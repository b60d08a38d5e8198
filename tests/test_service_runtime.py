"""The runtime without a bus: micro-batching, sequence handling, bounded queues, restore."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fmguard.limits import Limits
from fmguard.payloads import encode_binary, encode_json
from fmguard.runtime import Runtime, StreamSpec, UnknownStream
from fmguard.store import Store


class ListSink:
    def __init__(self):
        self.estimates, self.alarms, self.errors = [], [], []

    def estimate(self, stream, payload):
        self.estimates.append((stream, json.loads(payload)))

    def alarm(self, stream, payload):
        self.alarms.append((stream, json.loads(payload)))

    def error(self, stream, payload):
        self.errors.append((stream, json.loads(payload)))

    def forget(self, stream):
        pass


def signal(k: int, s: int = 0) -> np.ndarray:
    return np.array([np.sin(0.1 * k + s), np.cos(0.13 * k + s), np.sin(0.07 * k - s)])


def feed(rt: Runtime, sid: str, ks, bias=0.0, enc=encode_json, s=0, rng=None):
    rng = rng or np.random.default_rng(0)
    for k in ks:
        y = signal(k, s) + rng.normal(0, 0.01, 3) + bias
        p, e, a = enc(k, y, None)
        rt.submit(sid, p, e, a)


def run_all(rt: Runtime) -> int:
    rounds = 0
    while rt.run_round():
        rounds += 1
    return rounds


@pytest.mark.parametrize("prefetch", [True, False])
def test_one_forecaster_call_per_round_for_all_streams(prefetch):
    sink = ListSink()
    rt = Runtime(None, sink, defaults={"L": 30, "T_c": 20}, prefetch=prefetch)
    for s in range(5):
        feed(rt, f"s{s}", range(60), s=s)
    rounds = run_all(rt)
    assert rounds == 60  # every round took one sample of each of the 5 streams
    fc = rt.forecaster("ar")
    # warmup rounds (T_w = 31) need no forecast; every later round is ONE call for 5 streams;
    # made ahead (prefetch), the calls run one round early, so the last round's is for a
    # sample still to come
    assert fc.calls == 60 - 31 + prefetch
    assert fc.last_batch == 5 * 3
    assert len(sink.estimates) == 300
    assert all(rt.status(f"s{s}")["phase"] == "online" for s in range(5))


class OrderLog:
    """One list of what a store committed and a sink published, in the order it happened."""

    def __init__(self, path):
        self.events: list[tuple[str, int]] = []
        log = self.events

        class LoggingStore(Store):
            def add_alarms(self, alarms, updates=()):
                ids = super().add_alarms(alarms, updates)
                log.extend(("commit", a.k) for a in alarms)  # a run's first alarm: a new row
                log.extend(("commit", u[1]) for u in updates)  # the run's row updated
                return ids

        class LoggingSink(ListSink):
            def alarm(self, stream, payload):
                super().alarm(stream, payload)
                log.append(("publish", json.loads(payload)["k"]))

        self.store, self.sink = LoggingStore(path), LoggingSink()


def test_bias_after_calibration_raises_alarms_and_logs_them_first(tmp_path):
    order = OrderLog(tmp_path / "a.db")
    store, sink = order.store, order.sink
    # Algorithm 1 as written: every biased sample is an alarm with g_s > tau_s
    rt = Runtime(store, sink, defaults={"L": 30, "T_c": 20, "profile": "paper"})
    feed(rt, "p", range(80))
    feed(rt, "p", range(80, 100), bias=0.5)
    run_all(rt)
    st = rt.status("p")
    assert st["alarms"] == 20 and st["alarm_rate"] > 0
    assert [a["k"] for _, a in sink.alarms] == list(range(80, 100))
    assert all(a["alarm"] and a["g_s"] > a["tau_s"] for _, a in sink.alarms)
    # every alarm was committed to the log before it was published
    for k in range(80, 100):
        assert order.events.index(("commit", k)) < order.events.index(("publish", k))
    # one row for the run of 20 alarms (not 20 rows)
    (run,) = store.alarms("p")[0]
    assert (run.k, run.last_k, run.count) == (80, 99, 20)
    assert run.g_s == max(a["g_s"] for _, a in sink.alarms)
    store.close()


def test_duplicates_out_of_order_and_gaps():
    sink = ListSink()
    rt = Runtime(None, sink, defaults={"L": 30, "T_c": 20})
    feed(rt, "g", range(40))
    feed(rt, "g", [39, 12])  # duplicate, out of order
    feed(rt, "g", [45, 46], enc=encode_binary)  # gap of 5 (40..44)
    run_all(rt)
    assert rt.status("g")["sequence_restarts"] == 0
    st = rt.status("g")
    assert st["rejected"] == {"duplicate": 1, "out_of_order": 1}
    assert st["gaps"] == 1 and st["missing"] == 5 and st["filled"] == 5
    assert st["samples"] == 42 and st["last_seq"] == 46
    # the buffer stays one value per step: 40 samples + 5 forecasts + 2 samples
    assert st["k"] == 47
    missing = [e for _, e in sink.estimates if e["missing"]]
    assert [e["k"] for e in missing] == [40, 41, 42, 43, 44]
    assert [e["reason"] for _, e in sink.errors] == ["duplicate", "out_of_order"]


def test_long_gap_fills_at_most_L_steps():
    limits = Limits(max_jump=10_000)  # a jump of 1000: a gap, not a suspected forgery
    rt = Runtime(None, ListSink(), defaults={"L": 30, "T_c": 20}, limits=limits)
    feed(rt, "g", range(60))
    feed(rt, "g", [1060])
    run_all(rt)
    st = rt.status("g")
    assert st["missing"] == 1000 and st["filled"] == 30 and st["k"] == 60 + 30 + 1


def test_full_queue_rejects_and_counts():
    sink = ListSink()
    rt = Runtime(None, sink, queue_size=10)
    feed(rt, "q", range(15))
    run_all(rt)
    st = rt.status("q")
    assert st["samples"] == 10 and st["rejected"] == {"queue_full": 5}
    # the five shed samples are answered once, in the round that found them
    (err,) = [e for _, e in sink.errors if e["reason"] == "queue_full"]
    assert err["detail"].startswith("5 sample(s) shed")
    assert st["missing"] == 0 and st["gaps"] == 0  # shed, so counted once: not also missing


def test_configure_validation_and_unknown_streams():
    rt = Runtime(None, ListSink())
    with pytest.raises(ValueError, match="T_c"):
        StreamSpec(channels=34, T_c=20)
    with pytest.raises(ValueError, match="forecaster"):
        StreamSpec(channels=3, forecaster="nope")
    spec = StreamSpec(channels=34)
    assert spec.T_c == 680 and spec.T_w == 51  # the default profile: max(500, 20 m)
    assert StreamSpec(channels=34, profile="paper").T_c == 102  # Algorithm 1: max(20, 3 m)
    _, created = rt.configure("c", spec)
    _, again = rt.configure("c", StreamSpec(channels=34))
    assert created and not again
    with pytest.raises(UnknownStream):
        rt.status("nope")
    feed(rt, "c", range(3))  # 3 channels into a 34-channel stream
    run_all(rt)
    assert rt.status("c")["rejected"] == {"wrong_length": 3}


def test_restore_resumes_phase_and_calibration(tmp_path):
    db = tmp_path / "r.db"
    with Store(db) as store:
        rt = Runtime(store, ListSink(), defaults={"L": 30, "T_c": 20})
        feed(rt, "r", range(70))
        run_all(rt)
        before = rt.status("r")
        assert before["phase"] == "online"
        rt.stop()
    with Store(db) as store:
        sink = ListSink()
        rt2 = Runtime(store, sink, defaults={"L": 30, "T_c": 20})
        assert rt2.restore() == 1
        after = rt2.status("r")
        assert after["phase"] == "online" and after["tau_s"] == before["tau_s"]
        assert after["calibration"]["sigma_hat_diag"] == before["calibration"]["sigma_hat_diag"]
        assert after["last_seq"] == 69
        feed(rt2, "r", range(80, 85))  # samples 70..79 were sent while it was down
        run_all(rt2)
        st = rt2.status("r")
        assert st["gaps"] == 1 and st["missing"] == 10 and st["phase"] == "online"
        assert len(store.calibrations("r")) == 1  # no recalibration


def test_restored_streams_are_forecast_ahead_at_start_with_the_same_estimates(tmp_path):
    """start() forecasts every restored stream's next step before the first sample (the
    forecaster's state is rebuilt then, not in the first rounds while samples wait); the
    estimates after the restart are the ones a runtime that did not do it publishes (to
    the ar update's round-off: forecast at start, the first round's fits are updated from
    the start's, not refitted; tests/unit/test_ar_incremental.py states 1e-9)."""
    db = tmp_path / "w.db"
    ids = ["a", "b", "c"]
    with Store(db) as store:
        rt = Runtime(store, ListSink(), defaults={"L": 30, "T_c": 20})
        for s, sid in enumerate(ids):
            feed(rt, sid, range(70), s=s)
        run_all(rt)
        feed(rt, "late", range(10))  # still in warmup: needs no forecast
        run_all(rt)
        rt.stop()
    outs = {}
    for at_start in (True, False):
        with Store(db) as store:
            sink = ListSink()
            rt2 = Runtime(store, sink, defaults={"L": 30, "T_c": 20})
            assert rt2.restore() == 4
            fc = rt2.forecaster("ar")
            if at_start:
                rt2.start()  # no sample queued: the worker thread stays idle
                rt2.stop()
                assert rt2.forecasts_ahead_at_start == 3 and fc.calls == 2  # ar: twice
                assert rt2.service_status()["forecasts_ahead_at_start"] == 3
                assert all(rt2.streams[sid].det.ahead is not None for sid in ids)
                assert rt2.streams["late"].det.ahead is None
                keys = fc.inner._index  # ar's fits exist for the restored streams
                assert all((rt2.streams[sid].det.series_key, 0) in keys for sid in ids)
            else:
                assert all(rt2.streams[sid].det.ahead is None for sid in ids)
            for s, sid in enumerate(ids):
                feed(rt2, sid, range(70, 90), s=s, rng=np.random.default_rng(s))
            run_all(rt2)
            assert all(rt2.status(sid)["online_steps"] > 0 for sid in ids)
            outs[at_start] = sorted(
                (sid, e["k"], e["alarm"], e["y_hat"]) for sid, e in sink.estimates
            )
    assert len(outs[True]) == 60
    assert [o[:3] for o in outs[True]] == [o[:3] for o in outs[False]]
    y_hat = {at: np.array([o[3] for o in outs[at]]) for at in outs}
    np.testing.assert_allclose(y_hat[True], y_hat[False], rtol=0, atol=1e-9)


def test_streams_get_their_own_stagger_and_keep_it_across_a_restore(tmp_path):
    """Streams that come online together do their detectors' periodic work in different
    rounds (StreamDetector.stagger, from the stream id), before and after a restart."""
    from fmguard.runtime.streams import stagger

    db = tmp_path / "s.db"
    ids = [f"grid{i}" for i in range(6)]
    assert len({stagger(i) % 100 for i in ids}) == 6  # spread, not all on one step
    with Store(db) as store:
        rt = Runtime(store, ListSink(), defaults={"L": 30, "T_c": 20})
        for s, sid in enumerate(ids):
            feed(rt, sid, range(70), s=s)
        run_all(rt)
        before = {sid: rt.streams[sid].det for sid in ids}
        assert all(d.stagger == stagger(sid) for sid, d in before.items())
        assert all(
            d._on.tracker.offset == stagger(sid) % d._on.tracker.refresh
            for sid, d in before.items()
        )
        rt.stop()
    with Store(db) as store:
        rt2 = Runtime(store, ListSink(), defaults={"L": 30, "T_c": 20})
        assert rt2.restore() == len(ids)
        for sid in ids:
            det = rt2.streams[sid].det
            assert det.phase.value == "online" and det.stagger == stagger(sid)
            assert det._on.tracker.offset == stagger(sid) % det._on.tracker.refresh
            assert det._on.replay.lead_at == stagger(sid) % det._on.replay.H


def test_periodic_snapshots_are_paced_over_the_interval(tmp_path):
    """Every stream that changed is snapshotted once per interval, at an even pace: not the
    whole fleet in the first rounds after the sweep (a burst every interval)."""
    import time

    n, interval = 20, 1.0
    with Store(tmp_path / "p.db") as store:
        rt = Runtime(store, ListSink(), defaults={"L": 30, "T_c": 20}, snapshot_interval=interval)
        written: list[tuple[float, int]] = []
        snapshot = rt._snapshot

        def counting(states, *, background=False):
            written.append((time.monotonic(), len(states)))
            snapshot(states, background=background)

        rt._snapshot = counting
        for s in range(n):
            feed(rt, f"p{s}", range(60), s=s)
        run_all(rt)  # online; phase changes snapshotted at once (not paced)
        rt._last_sweep = time.monotonic() - interval  # the next round sweeps
        written.clear()
        t0, k = time.monotonic(), 60
        while time.monotonic() - t0 < interval * 0.95:
            for s in range(n):
                feed(rt, f"p{s}", [k], s=s)
            k += 1
            rt.run_round()
            time.sleep(0.01)
        done = [(t, c) for t, c in written if c]  # (stop() snapshots them all once more)
        rt.stop()
    assert sum(c for _, c in done) == n  # each stream once in the interval
    assert max(c for _, c in done) <= 2, done  # about 0.3 a round at this pace, not a burst
    span = done[-1][0] - done[0][0]
    assert 0.5 * interval < span <= 0.9 * interval, span  # spread over 80 % of it


def test_sequence_restart_at_zero_is_counted_not_rejected():
    rt = Runtime(None, ListSink(), defaults={"L": 30, "T_c": 20})
    feed(rt, "z", range(60))
    feed(rt, "z", range(0, 5))  # the publisher restarted
    run_all(rt)
    st = rt.status("z")
    assert st["sequence_restarts"] == 1 and st["rejected"] == {} and st["gaps"] == 0
    assert st["samples"] == 65 and st["last_seq"] == 4 and st["phase"] == "online"


def test_readmit_after_is_configurable_and_consecutive_alarms_in_status():
    spec = StreamSpec(channels=3, readmit_after=25)
    assert spec.detector_config().readmit_after == 25
    with pytest.raises(ValueError):
        StreamSpec(channels=3, readmit_after=0)
    rt = Runtime(None, ListSink(), defaults={"L": 30, "T_c": 20})
    feed(rt, "a", range(60))
    feed(rt, "a", range(60, 70), bias=3.0)  # ten alarms in a row
    run_all(rt)
    status = rt.status("a")
    assert status["phase"] == "online"
    assert status["consecutive_alarms"] == 10
    assert status["config"]["readmit_after"] is None


def _samples(registry, name):
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for metric in registry.collect()
        for s in metric.samples
        if s.name.startswith(name) and not s.name.endswith("_created")
    }


def test_observe_many_counts_like_one_observe_per_value():
    from fmguard.runtime.metrics import observe_many
    from prometheus_client import CollectorRegistry, Histogram

    bounds = (0.001, 0.01, 0.1, 1.0)
    values = [0.0005, 0.001, 0.0010001, 0.05, 0.1, 3.0, 0.2, 0.01]  # on and between bounds
    regs = [CollectorRegistry(), CollectorRegistry()]
    one, many = (Histogram("lat", "x", buckets=bounds, registry=r) for r in regs)
    for v in values:
        one.observe(v)
    observe_many(many, values)
    observe_many(many, [])
    a, b = (_samples(r, "lat") for r in regs)
    assert a == b
    assert a[("lat_bucket", (("le", "0.01"),))] == 4 and a[("lat_count", ())] == 8


def test_lag_gauges_follow_the_streams_at_scrape_time():
    rt = Runtime(None, ListSink(), defaults={"L": 30, "T_c": 20})
    feed(rt, "a", range(5))
    feed(rt, "b", range(3))
    rt.run_round()  # a has 4 queued behind its sample, b 2
    lag = _samples(rt.metrics.registry, "fmguard_lag_samples")
    assert lag == {
        ("fmguard_lag_samples", (("stream", "a"),)): 4,
        ("fmguard_lag_samples", (("stream", "b"),)): 2,
    }
    run_all(rt)
    rt.delete("b")
    lag = _samples(rt.metrics.registry, "fmguard_lag_samples")
    assert lag == {("fmguard_lag_samples", (("stream", "a"),)): 0}
    hist = _samples(rt.metrics.registry, "fmguard_sample_to_publish_seconds_count")
    assert hist[("fmguard_sample_to_publish_seconds_count", ())] == 8


def test_recent_rate_gauges_cover_the_online_streams_and_match_their_status():
    rt = Runtime(None, ListSink(), defaults={"L": 30, "T_c": 20})
    feed(rt, "on", range(80))
    feed(rt, "loud", range(80))
    feed(rt, "loud", range(80, 120), bias=5.0)  # 40 samples off: a burst of alarms
    feed(rt, "warm", range(5))
    run_all(rt)
    p = _samples(rt.metrics.registry, "fmguard_recent_rate_p")
    rate = _samples(rt.metrics.registry, "fmguard_recent_alarm_rate")
    assert set(p) == {("fmguard_recent_rate_p", (("stream", s),)) for s in ("on", "loud")}
    for sid in ("on", "loud"):
        d = rt.status(sid)
        key = (("stream", sid),)
        assert rate[("fmguard_recent_alarm_rate", key)] == d["recent_alarm_rate"]
        assert p[("fmguard_recent_rate_p", key)] == d["detection"]["recent_rate_p"]
    assert p[("fmguard_recent_rate_p", (("stream", "loud"),))] < 1e-6  # the status warns
    assert "last 1000 online steps" in rt.status("loud")["detection"]["warning"]
    assert p[("fmguard_recent_rate_p", (("stream", "on"),))] > 1e-6


def test_calibration_fits_are_spread_over_rounds_and_idle_time_with_the_same_thresholds():
    """Streams whose windows complete in the same round are fitted after the round's steps
    while the budget lasts (at least one a round; here a budget that admits one), oldest
    first, then in the worker's idle time; each stream's thresholds are those of fits in
    the step (budget 0), its first tested sample a few samples later; counted in status."""
    n = 7
    runs = {}
    for budget_ms in (0.0, 1e-6):
        rt = Runtime(None, ListSink(), defaults={"L": 30, "T_c": 20},
                     calibration_budget_ms=budget_ms)  # fmt: skip
        for s in range(n):
            feed(rt, f"s{s}", range(54), s=s)  # windows complete at the 51st sample
        online_at: dict[str, int] = {}
        r = 0
        while rt.run_round():
            for s in range(n):
                if f"s{s}" not in online_at and rt.streams[f"s{s}"].det.phase.value == "online":
                    online_at[f"s{s}"] = r
            r += 1
        runs[budget_ms] = (rt, online_at, r)
    free, spread = runs[0.0], runs[1e-6]
    assert set(free[1].values()) == {50} and free[2] == 54  # all in one round, as before
    # one fit a round: after rounds 50-53 (samples), three in the idle rounds that follow
    assert [spread[1][f"s{s}"] for s in range(n)] == [50, 51, 52, 53, 54, 55, 56]
    assert spread[2] == 57  # the idle rounds fitted one each, then run_round said 0
    status = spread[0].service_status()
    assert status["calibrations_waiting"] == 0 and status["calibrations_deferred"] == n - 1
    assert free[0].service_status()["calibrations_deferred"] == 0
    for sid in free[1]:
        a, b = free[0].streams[sid], spread[0].streams[sid]
        assert a.det.tau_s == b.det.tau_s and np.array_equal(a.det.sigma_hat, b.det.sigma_hat)
        assert b.det.calibration_progress == 0 and not b.det.hold_calibration
        assert b.counters["calibrations"] == 1
        assert b.calibrated_at["seq"] == min(spread[1][sid], 53)  # idle: the last sample
    with pytest.raises(ValueError, match="calibration_budget_ms"):
        Runtime(None, ListSink(), calibration_budget_ms=-1.0)
