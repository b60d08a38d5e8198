"""The service says which test fired: in the estimate and alarm messages, the durable alarm
log, the status document's detection section and Prometheus (a real Runtime and SQLite store,
no bus: the sink collects what would be published)."""

from __future__ import annotations

import json

import numpy as np
from fmguard.payloads import BINARY_ENCODING, decode_estimate, encode_json
from fmguard.runtime import Runtime, StreamSpec
from fmguard.store import Store
from prometheus_client import generate_latest


class ListSink:
    def __init__(self):
        self.estimates, self.alarms, self.errors = [], [], []

    def estimate(self, stream, payload):
        self.estimates.append(json.loads(payload))

    def alarm(self, stream, payload):
        self.alarms.append(json.loads(payload))

    def error(self, stream, payload):
        self.errors.append(json.loads(payload))

    def forget(self, stream):
        pass


def test_alarms_name_their_tests_everywhere(tmp_path):
    sink = ListSink()
    store = Store(tmp_path / "t.db")
    rt = Runtime(store, sink)
    rt.configure("g", StreamSpec(channels=3, L=30, T_c=200, alpha_s=0.005))
    rng = np.random.default_rng(0)
    k_a, n = 400, 460
    ys = [np.array([np.sin(0.1 * k), np.cos(0.13 * k), np.sin(0.07 * k)]) for k in range(n)]
    ys = [y + rng.normal(0, 0.01, 3) for y in ys]
    for k in range(k_a, n):
        ys[k] = ys[k_a - 1]  # a frozen sensor vector from k_a on
    for k, y in enumerate(ys):
        rt.submit("g", *encode_json(k, y, None)[:2])
        rt.run_round()
    # 170 nominal online steps at alpha_s = 0.005: about one false alarm is the stated rate
    assert len([a for a in sink.alarms if a["k"] < k_a]) <= 2
    assert len([a for a in sink.alarms if a["k"] >= k_a]) >= 10
    assert all(a["test"] for a in sink.alarms)
    fired = {t for a in sink.alarms if a["k"] >= k_a for t in a["test"].split("+")}
    assert fired & {"lower", "replay"}  # a freeze: the lower tail or the fingerprint
    assert all(e["test"] is None for e in sink.estimates if not e["alarm"])
    logged, _ = store.alarms("g")
    # the log keeps runs of alarms: the first alarm's k, every test that fired in the run
    assert logged and logged[0].k == sink.alarms[0]["k"]
    in_runs = {t for r in logged for t in r.test.split("+")}
    assert {t for a in sink.alarms for t in a["test"].split("+")} <= in_runs
    det = rt.status("g")["detection"]
    assert det["profile"] == "default" and "lower" in det["tests"]
    assert sum(det["alarms_by_test"].values()) >= len(sink.alarms)
    metrics = generate_latest(rt.metrics.registry).decode()
    assert 'fmguard_alarms_by_test_total{stream="g",test="' in metrics
    store.close()


def test_parity_is_published_by_name_with_its_drop_event(tmp_path):
    """The opt-in parity test through the runtime: its learning progress in status, a bias on
    one constrained channel published as ``parity``, and the run guard's ``parity_relearn``
    event in the estimates once the violation outlasts ``parity_max_run``."""
    sink = ListSink()
    store = Store(tmp_path / "p.db")
    rt = Runtime(store, sink)
    spec = StreamSpec(channels=4, L=20, T_c=200, alpha_s=0.02, parity_learn=1500,
                      parity_window=25, parity_max_run=150,
                      tests=["step", "cusum", "lower", "replay", "parity"])  # fmt: skip
    rt.configure("p", spec)
    rng = np.random.default_rng(5)
    n, k_a = 3400, 2800
    A = rng.normal(size=(2, 4))
    Y = np.cumsum(rng.normal(size=(n, 2)), axis=0) @ A + 0.3 * rng.normal(size=(n, 4))
    Y[k_a:, 0] += 3.0  # 10 noise sd on one channel: off its constraints with the others
    learning = None
    for k, y in enumerate(Y):
        rt.submit("p", *encode_json(k, y, None)[:2])
        rt.run_round()
        if k == 600:
            learning = rt.status("p")["detection"]["tests_off"].get("parity")
    assert learning is not None and learning.startswith("learning")
    fired = [a for a in sink.alarms if "parity" in a["test"].split("+")]
    assert fired and min(a["k"] for a in fired) >= k_a
    assert any("parity_relearn" in (e.get("events") or []) for e in sink.estimates)
    det = rt.status("p")["detection"]
    assert det["alarms_by_test"]["parity"] >= 100
    assert "(relearn 1)" in det["parity"]  # learning again, on top of its sums
    store.close()


class BinarySink(ListSink):
    def estimate(self, stream, payload):
        self.estimates.append(decode_estimate(payload, BINARY_ENCODING))


def _slip_feed(n: int, k_a: int) -> np.ndarray:
    """Noisy sinusoids whose first channel slips 1.6 rad of phase over 40 steps from k_a
    (tests/unit/test_horizon.py: only the horizon test sees it)."""
    rng = np.random.default_rng(2)
    k = np.arange(n)
    y = np.sin(0.2 * k[:, None] + np.arange(3)) + 0.05 * rng.normal(size=(n, 3))
    y[:, 0] += np.sin(0.2 * k - 0.04 * np.clip(k - k_a, 0, 40)) - np.sin(0.2 * k)
    return y


def test_the_horizon_test_is_published_by_name_and_survives_a_restart(tmp_path):
    """The opt-in horizon test through the runtime, with binary estimates: the forecasts it
    waits for are made in the round's one forecaster call (and ahead of time), and are kept
    in the snapshot: a restart in the middle of the run publishes the same alarms."""
    spec = StreamSpec(channels=3, L=40, T_c=300, alpha_s=0.005,
                      tests=["step", "cusum", "lower", "replay", "horizon"])  # fmt: skip
    n, k_a, cut = 1000, 800, 806  # cut: in the slip, its forecasts made before the restart
    Y = _slip_feed(n, k_a)

    def run(db, ks, sink=None):
        sink = sink or BinarySink()
        store = Store(db)
        rt = Runtime(store, sink, estimates_encoding="binary")
        if rt.restore() == 0:
            rt.configure("h", spec)
        for k in ks:
            rt.submit("h", *encode_json(k, Y[k], None)[:2])
            rt.run_round()
        status = rt.status("h")
        metrics = generate_latest(rt.metrics.registry).decode()
        rt.stop()  # snapshots every changed stream
        store.close()
        return sink, status, metrics

    whole, status, metrics = run(tmp_path / "a.db", range(n))
    fired = [e for e in whole.estimates if e["test"] and "horizon" in e["test"].split("+")]
    assert len(fired) >= 10 and min(e["k"] for e in fired) >= k_a
    assert len([a for a in whole.alarms if a["k"] < k_a]) <= 3  # nominal: 460 steps at 0.5 %
    assert status["detection"]["alarms_by_test"]["horizon"] == len(fired)
    assert (
        status["detection"]["horizon_factor"] >= 1.0 and "horizon" in status["detection"]["tests"]
    )
    assert 'fmguard_alarms_by_test_total{stream="h",test="horizon"}' in metrics
    # how near each test is to its alarm at the last step (fmguard.engine.margins)
    margins = status["detection"]["margins"]
    assert set(margins) == {"step", "cusum", "lower", "replay", "horizon"}, margins
    assert 0.0 < margins["step"] < 1.0 and all(0.0 <= v < 1.0 for v in margins.values())
    # the same stream restarted at cut from its snapshot: the same alarms after it
    first, _, _ = run(tmp_path / "b.db", range(cut))
    second, _, _ = run(tmp_path / "b.db", range(cut, n))
    assert [(e["k"], e["test"]) for e in second.estimates if e["alarm"]] == [
        (e["k"], e["test"]) for e in whole.estimates if e["alarm"] and e["k"] >= cut
    ]


def feed_both_encodings(tmp_path, spec, Y):
    """Feeds ``Y`` to stream ``s`` through a Runtime publishing JSON and then binary
    estimates (one SQLite store each); yields ``(encoding, sink, runtime, restart)`` after
    the last sample, ``restart()`` stopping the runtime (it snapshots its streams) and
    returning the status of ``s`` restored from the snapshot in a new Runtime."""
    for encoding, sink in (("json", ListSink()), ("binary", BinarySink())):
        db = tmp_path / f"{encoding}.db"
        rt = Runtime(Store(db), sink, estimates_encoding=encoding)
        rt.configure("s", spec)
        for k, y in enumerate(Y):
            rt.submit("s", *encode_json(k, y, None)[:2])
            rt.run_round()

        def restart(rt=rt, db=db):
            rt.stop()  # snapshots every changed stream
            rt.store.close()
            again = Runtime(Store(db), ListSink())
            assert again.restore() == 1
            status = again.status("s")
            again.stop()
            again.store.close()
            return status

        yield encoding, sink, rt, restart


def test_a_level_shift_is_published_as_an_event_and_counted_in_status(tmp_path):
    """A plant's abrupt level change through the runtime (``resync_level``): the estimates
    carry ``level_shift`` beside ``resync`` (JSON and binary), the alarm is the onset's,
    status counts it, and a restart from the snapshot keeps the count."""
    rng = np.random.default_rng(2)
    n, k_a = 900, 700
    a = np.exp(-1 / 200)
    x = np.zeros((n, 3))
    for k in range(1, n):
        x[k] = a * x[k - 1] + 0.005 * rng.normal(size=3)  # a slow plant, sampled fast
    Y = x + 0.01 * rng.normal(size=(n, 3))
    Y[k_a:, 1] += 0.5  # 50 noise sd on one channel, for good
    spec = StreamSpec(channels=3, L=30, T_c=300, alpha_s=0.005)
    for encoding, sink, rt, restart in feed_both_encodings(tmp_path, spec, Y):
        shifted = [e for e in sink.estimates if "level_shift" in (e.get("events") or [])]
        assert all("resync" in e["events"] for e in shifted), encoding
        # an abrupt onset whose next sample holds the new level re-synchronises there
        # (``resync_jump``): the onset is the one alarm
        assert [e["k"] for e in shifted if e["k"] >= k_a] == [k_a + 1]
        assert len([al for al in sink.alarms if al["k"] >= k_a]) == 1
        count = len(shifted)
        assert rt.status("s")["detection"]["level_shifts"] == count
        assert restart()["detection"]["level_shifts"] == count


def run_feeds(db, spec, feeds, names, sink=None):
    """Feeds ``{name: samples}`` through a Runtime on the SQLite store ``db``, one round per
    sample index (streams configured with ``spec`` unless restored from ``db``), then the
    status of each of ``names``; the runtime stops and the store closes (its snapshots kept)."""
    store = Store(db)
    rt = Runtime(store, ListSink() if sink is None else sink)
    if rt.restore() == 0:
        for name in feeds:
            rt.configure(name, spec)
    for k in range(max((len(Y) for Y in feeds.values()), default=0)):
        for name, Y in feeds.items():
            if k < len(Y):
                rt.submit(name, *encode_json(k, Y[k], None)[:2])
        rt.run_round()
    status = {name: rt.status(name) for name in names}
    rt.stop()
    store.close()
    return status


def test_status_names_the_tests_whose_correction_engaged_its_warm_start(tmp_path):
    """A feed calibrated on Gaussian noise whose online samples have a far heavier tail
    (Student-t(2.5) of the same scale: the calibration window misjudged it): its step test's
    alarms come implausibly often for its rate, the correction engages its warm start
    (``fmguard.engine.adaptive``) and status says so, before and after a restart; a feed like
    its calibration window engages nothing."""
    spec = StreamSpec(channels=3, L=30, T_c=300, alpha_s=0.02, tests=["step"])
    rng = np.random.default_rng(4)
    warm = 31 + 300
    heavy = np.vstack([rng.normal(size=(warm, 3)), rng.standard_t(2.5, (1500, 3))])
    calm = rng.normal(size=(warm + 1500, 3))

    def run(db, feeds):
        status = run_feeds(db, spec, feeds, ("heavy", "calm"))
        return {name: st["detection"] for name, st in status.items()}

    db = tmp_path / "w.db"
    first = run(db, {"heavy": heavy, "calm": calm})
    assert first["heavy"]["warm_start"] == ["step"] and first["calm"]["warm_start"] == []
    assert first["heavy"]["threshold_factor"] > 1.0
    again = run(db, {})  # restored from the snapshots, no new samples
    assert again["heavy"]["warm_start"] == ["step"] and again["calm"]["warm_start"] == []


def test_a_stream_calibrated_on_a_loud_window_recalibrates_itself_and_says_so(tmp_path):
    """A feed whose calibration window held jumps (6 sd on one channel in 5 % of its
    samples: a plant's switches) and whose online samples are quiet: its step correction
    sits at its floor with implausibly few alarms, so the stream calibrates again by itself
    (``fmguard.engine.detector``, 9.): the estimate of that step carries the ``recalibrate``
    event, the stream goes back to calibration and online again, and status counts it
    (``low_recalibrations``), before and after a restart; a feed like its window does not."""
    spec = StreamSpec(channels=3, L=10, T_c=300, alpha_s=0.02)
    rng = np.random.default_rng(27)
    warm = 11 + 300
    loud = rng.normal(size=(warm + 9000, 3))
    jumps = rng.random(warm) < 0.05
    loud[np.flatnonzero(jumps), rng.integers(3, size=int(jumps.sum()))] += 6.0
    calm = rng.normal(size=(warm + 9000, 3))

    db, sink = tmp_path / "r.db", ListSink()
    first = run_feeds(db, spec, {"loud": loud, "calm": calm}, ("loud", "calm"), sink)
    recal = [e for e in sink.estimates if "recalibrate" in (e.get("events") or [])]
    assert len(recal) == 1 and recal[0]["stream"] == "loud", recal
    assert first["loud"]["detection"]["low_recalibrations"] == 1
    assert first["calm"]["detection"]["low_recalibrations"] == 0
    assert first["loud"]["phase"] == "online"  # calibrated again, and tested since
    after = [e for e in sink.estimates if e["stream"] == "loud" and e["k"] > recal[0]["k"]]
    assert sum(e["alarm"] for e in after) > 0.5 * 0.02 * (len(after) - 300)
    again = run_feeds(db, spec, {}, ("loud", "calm"))  # restored from the snapshots
    assert again["loud"]["detection"]["low_recalibrations"] == 1


def test_holds_a_stream_learned_are_published_as_an_event_and_kept_in_status(tmp_path):
    """A feed whose vector holds for 40 samples in every 200 (a coarse or stalling sensor,
    ``repeat_learn``): as its third hold ends the stream learns holds of twice that length
    (``fmguard.engine.detector``, 5.), the estimate of that step carries the
    ``repeats_learned`` event (JSON and binary), status says how long, and a restart from
    the snapshot keeps it."""
    spec = StreamSpec(channels=3, L=10, T_c=300, alpha_s=0.01)
    rng = np.random.default_rng(5)
    warm = 11 + 300
    Y = rng.normal(size=(warm + 1400, 3))
    for start in range(warm + 100, len(Y), 200):
        Y[start : start + 40] = Y[start]  # 39 exact repeats of the hold's first sample
    for encoding, sink, rt, restart in feed_both_encodings(tmp_path, spec, Y):
        learned = [e["k"] for e in sink.estimates if "repeats_learned" in (e.get("events") or [])]
        assert learned == [warm + 100 + 2 * 200 + 40], (encoding, learned)  # the third one ends
        assert rt.status("s")["detection"]["learned_repeats"] == 2 * 39
        assert restart()["detection"]["learned_repeats"] == 2 * 39


def test_a_spike_in_the_calibration_window_is_counted_in_status(tmp_path):
    """One 40-sd spike on one channel of a calibration window (bad data): the stream sets
    it aside (``calibration_guard``, ``fmguard.engine.detector``, 10.) and status says so,
    before and after a restart; its step threshold is that of the window without it."""
    spec = StreamSpec(channels=2, L=20, T_c=400, alpha_s=0.01)
    rng = np.random.default_rng(8)
    Y = rng.normal(size=(21 + 400 + 50, 2))
    clean = Y.copy()
    Y[21 + 200, 1] += 40.0
    taus = []
    for feed in (clean, Y):
        for _, _, rt, restart in feed_both_encodings(tmp_path / str(len(taus)), spec, feed):
            det = rt.status("s")["detection"]
            taus.append(rt.status("s")["tau_s"])
            spikes = 0 if feed is clean else 1
            assert det["calibration_spikes"] == spikes
            assert restart()["detection"]["calibration_spikes"] == spikes
            break
    assert abs(taus[1] / taus[0] - 1) < 0.1, taus
