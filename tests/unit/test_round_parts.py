"""The worker round's parts, each on its own: no threads, no clock, no bus.

intake (queues) -> sequencing (accept / duplicate / out of order / restart / gap) -> stepping
(grouping, gap layers, validated step_batch) -> accounting (counters, alarm records) ->
publishing (encode + sink, listeners).
"""

from __future__ import annotations

import doctest
import json
from collections import Counter

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, Phase, Step, StreamDetector, step_batch
from fmguard.forecasters.ar import ARForecaster
from fmguard.payloads import BINARY_ENCODING, decode, decode_estimate, encode_json
from fmguard.runtime import StepRecord, StreamSpec, StreamState, sequencing, stepping
from fmguard.runtime.accounting import (
    Ledger,
    account_fill,
    account_step,
    count_lag,
    count_rejection,
    count_sequence,
)
from fmguard.runtime.events import Rejection
from fmguard.runtime.intake import Intake, QueuedSample
from fmguard.runtime.metrics import Metrics
from fmguard.runtime.publishing import Publisher
from fmguard.runtime.sequencing import Verdict, sequence
from fmguard.runtime.stepping import Admitted, GapFill, fill_layers, group_by, step_admitted


@pytest.mark.parametrize("module", [sequencing, stepping])
def test_doctests(module):
    assert doctest.testmod(module).failed == 0


# ------------------------------------------------------------------ intake
def sample(t: float = 0.0) -> QueuedSample:
    return QueuedSample(b"{}", "application/json", None, t)


def test_intake_takes_one_head_per_stream_and_reports_depth():
    q = Intake(queue_size=3)
    for i in range(3):
        assert q.submit("a", sample(i))
    assert q.submit("b", sample(10.0))
    assert q.heads() == ([0.0, 10.0], 2)
    taken, overflow = q.take()
    assert [(t.stream, t.sample.recv_t, t.depth) for t in taken] == [("a", 0.0, 2), ("b", 10.0, 0)]
    assert overflow == {} and q.pending() == 2
    assert q.heads() == ([1.0], 2)  # b is known but empty


def test_intake_full_queue_sheds_and_counts_each_shed_sample():
    q = Intake(queue_size=1)
    assert q.submit("a", sample())
    assert not q.submit("a", sample()) and not q.submit("a", sample())
    assert q.pending() == 3  # one queued, two shed samples to answer
    taken, overflow = q.take()
    assert len(taken) == 1 and overflow == {"a": 2}
    assert q.take() == ([], {})
    q.submit("a", sample())
    q.forget("a")
    assert q.pending() == 0


# ------------------------------------------------------------------ sequencing
@pytest.mark.parametrize(
    ("last", "k", "verdict", "missing", "fill"),
    [
        (None, 0, Verdict.ACCEPT, 0, 0),
        (None, 17, Verdict.ACCEPT, 0, 0),  # first sample: any k
        (4, 5, Verdict.ACCEPT, 0, 0),
        (4, 4, Verdict.DUPLICATE, 0, 0),
        (4, 2, Verdict.OUT_OF_ORDER, 0, 0),
        (0, 0, Verdict.DUPLICATE, 0, 0),  # k=0 twice is no restart
        (9, 0, Verdict.RESTART, 0, 0),
        (4, 8, Verdict.GAP, 3, 3),
        (4, 105, Verdict.GAP, 100, 30),  # at most max_fill filled
    ],
)
def test_sequence_decisions(last, k, verdict, missing, fill):
    d = sequence(last, k, max_fill=30)
    assert (d.verdict, d.missing, d.fill) == (verdict, missing, fill)
    assert d.accepted == (verdict not in (Verdict.DUPLICATE, Verdict.OUT_OF_ORDER))
    assert d.reason == (None if d.accepted else verdict.value)
    if fill:
        assert d.first_filled == k - fill  # the last missing samples are the ones filled


def test_rejection_details_name_the_sequence_numbers():
    assert sequence(4, 4, max_fill=1).detail == "k=4 already processed"
    assert sequence(4, 2, max_fill=1).detail == "k=2 after k=4"


# ------------------------------------------------------------------ grouping and gap layers
def test_group_by_keeps_first_seen_order():
    groups = group_by(["ar:1", "tfm:2", "ar:3"], lambda s: s.split(":")[0])
    assert groups == {"ar": ["ar:1", "ar:3"], "tfm": ["tfm:2"]}


def test_fill_layers_step_each_gap_once_per_layer():
    a, b, c = "a", "b", "c"
    layers = fill_layers([GapFill(a, 40, 3), GapFill(b, 7, 1), GapFill(c, 0, 2)])
    assert layers == [[(a, 40), (b, 7), (c, 0)], [(a, 41), (c, 1)], [(a, 42)]]
    assert fill_layers([]) == []


# ------------------------------------------------------------------ stepping
def state(sid: str, L: int = 10, T_c: int = 8, m: int = 2) -> StreamState:
    st = StreamState(sid, StreamSpec(channels=m, L=L, T_c=T_c), "ar")
    st.metrics = Metrics().for_stream(sid)
    return st


def measurements(n: int, m: int = 2, bias: float = 0.0):
    rng = np.random.default_rng(1)
    for k in range(n):
        y = np.sin(0.2 * k + np.arange(m)) + rng.normal(0, 0.01, m) + bias
        yield decode(*encode_json(k, y), m=m)


def test_decoded_samples_are_what_validate_returns():
    det = StreamDetector(DetectorConfig(m=2, L=10, T_w=11, T_c=8))
    meas = next(measurements(1))
    assert meas.y.dtype == np.float64 and meas.y.shape == (2,)
    np.testing.assert_array_equal(det.validate(meas.y), meas.y)


def test_validated_step_batch_matches_the_checked_path():
    ar = ARForecaster(order=2)
    cfg = DetectorConfig(m=2, L=10, T_w=11, T_c=8)
    checked, trusted = StreamDetector(cfg), StreamDetector(cfg)
    for meas in measurements(40):
        (a,) = step_batch([(checked, meas.y)], ar)
        (b,) = step_batch([(trusted, meas.y)], ar, validated=True)
        assert a.to_dict() == b.to_dict()
    assert trusted.phase is Phase.ONLINE


def test_step_admitted_reports_the_phase_each_sample_was_stepped_in():
    st = state("s")
    ar = ARForecaster(order=2)
    phases = []
    for meas in measurements(30):
        ((adm, before, step),) = step_admitted([Admitted(st, meas, 0.0)], ar)
        assert adm.meas is meas and isinstance(step, Step)
        phases.append((before, step.phase))
    assert all(before is after for before, after in phases)
    assert [p for p, _ in phases[10:12]] == [Phase.WARMUP, Phase.CALIBRATION]
    assert phases[-1][0] is Phase.ONLINE


# ------------------------------------------------------------------ accounting
def online_state() -> tuple[StreamState, Ledger, ARForecaster]:
    st, ledger, ar = state("p"), Ledger(), ARForecaster(order=2)
    for meas in measurements(20):
        ((_, before, step),) = step_admitted([Admitted(st, meas, 0.0)], ar)
        account_step(st, StepRecord("p", meas.k, meas.t, 0.0, step), before, ledger, now=5.0)
    return st, ledger, ar


def test_account_step_counts_and_notes_the_phase_changes():
    st, ledger, _ = online_state()
    c = st.counters
    assert c["accepted"] == 20 and c["calibrations"] == 1 and c["online_steps"] == 1
    assert ledger.phase_changes == ["p", "p"]  # warmup -> calibration -> online
    assert st.calibrated_at == {"step": 19, "seq": 18, "t": 5.0}
    assert [r.seq for r in ledger.records] == list(range(20)) and ledger.alarms == []
    assert st.dirty and st.metrics.samples._value.get() == 20


def test_an_online_alarm_becomes_an_alarm_record():
    st, _, ar = online_state()
    ledger = Ledger()
    y = np.array([5.0, -5.0])
    ((_, before, step),) = step_admitted([Admitted(st, decode(*encode_json(20, y)), 0.0)], ar)
    assert before is Phase.ONLINE and step.alarm
    account_step(st, StepRecord("p", 20, 1.5, 0.0, step), before, ledger, now=7.0)
    (rec,) = ledger.alarms
    assert (rec.stream, rec.k, rec.step, rec.t, rec.at) == ("p", 20, step.k, 1.5, 7.0)
    assert rec.g_s == step.g_s > rec.tau_s and rec.y_tilde == [5.0, -5.0]
    assert st.counters["alarms"] == 1 and st.last_g_s == step.g_s
    assert st.metrics.alarms._value.get() == 1


def test_sequence_lag_fill_and_rejection_counters():
    st, ledger, metrics = state("g"), Ledger(), Metrics()
    count_sequence(st, sequence(None, 4, max_fill=10))
    count_sequence(st, sequence(4, 9, max_fill=2))
    count_sequence(st, sequence(9, 0, max_fill=2))
    c = st.counters
    assert (c["gaps"], c["missing"], c["sequence_restarts"], st.last_seq) == (1, 4, 1, 0)
    assert st.metrics.missing._value.get() == 4
    count_lag(st, 3, 0.25)
    count_lag(st, 1, 0.05)
    assert (st.lag_samples, st.max_queued, st.lag_s, st.max_lag_s) == (1, 3, 0.05, 0.25)
    fill = Step(5, Phase.ONLINE, None, np.zeros(2), None, None, 1.0, False, np.zeros(2), True)
    account_fill(st, StepRecord("g", 7, None, None, fill), ledger)
    assert c["filled"] == 1 and ledger.records[0].seq == 7
    orphans: Counter[str] = Counter()
    count_rejection(orphans, metrics, Rejection("x", "invalid_json", "bad"), ledger)
    assert orphans == {"invalid_json": 1} and ledger.rejections[-1].stream == "x"
    assert metrics.rejected.labels("x", "invalid_json")._value.get() == 1


# ------------------------------------------------------------------ publishing
class RecordingSink:
    def __init__(self):
        self.puts: list[tuple[str, str, bytes]] = []

    def estimate(self, stream, payload):
        self.puts.append(("estimate", stream, payload))

    def alarm(self, stream, payload):
        self.puts.append(("alarm", stream, payload))

    def error(self, stream, payload):
        self.puts.append(("error", stream, payload))

    def forget(self, stream):
        pass


Y = np.array([1.0, 2.0])
QUIET = Step(30, Phase.ONLINE, Y, Y, Y * 0, 0.5, 9.0, False, Y)
ALARM = Step(31, Phase.ONLINE, Y + 9, Y, Y * 0 + 9, 90.0, 9.0, True, Y)


@pytest.mark.parametrize("encoding", ["json", "binary"])
def test_publish_errors_first_then_alarm_and_estimate_per_step(encoding):
    sink, events = RecordingSink(), []
    pub = Publisher(sink, encoding, clock=lambda: 100.0)
    records = [StepRecord("a", 7, 1.0, 99.5, QUIET), StepRecord("b", 8, None, 99.0, ALARM)]
    latencies = pub.publish(records, [Rejection("a", "duplicate", "k=6 again", 6)], [events.append])
    assert [(w, s) for w, s, _ in sink.puts] == [
        ("error", "a"), ("estimate", "a"), ("alarm", "b"), ("estimate", "b"),
    ]  # fmt: skip
    assert json.loads(sink.puts[0][2]) == {
        "stream": "a", "k": 6, "reason": "duplicate", "detail": "k=6 again",
    }  # fmt: skip
    alarm = json.loads(sink.puts[2][2])  # alarms are always JSON
    assert alarm["k"] == 8 and alarm["step"] == 31 and alarm["alarm"]
    est = decode_estimate(sink.puts[3][2], BINARY_ENCODING if encoding == "binary" else "")
    assert est["k"] == 8 and est["g_s"] == 90.0
    assert latencies == [0.5, 1.0]
    assert [(e.stream, e.seq, e.t, e.recv_t, e.pub_t) for e in events] == [
        ("a", 7, 1.0, 99.5, 100.0), ("b", 8, None, 99.0, 100.0),
    ]  # fmt: skip
    assert events[1].step is ALARM and events[1].payload == sink.puts[3][2]


def test_a_round_pauses_after_each_burst_of_estimates():
    """After every ``burst_bytes`` of a round's estimates the worker pauses for Zenoh's
    transmit thread (fmguard.runtime.publishing); the count restarts every round, a round
    below the burst never pauses, and alarms do not count towards it."""
    sink, pauses = RecordingSink(), []
    pub = Publisher(sink, "binary", burst_bytes=1000, pause=pauses.append)
    size = len(Publisher(None, "binary")._encode("a", 1, QUIET, None))  # one estimate
    n = 10
    records = [StepRecord("a", k, None, None, ALARM if k == 3 else QUIET) for k in range(n)]
    pub.publish(records)
    per = -(-1000 // size)  # estimates per burst
    assert pauses == [0.0005] * (n // per) and pub.pauses == n // per
    assert [w for w, _, _ in sink.puts].count("estimate") == n
    pub.publish(records[: per - 1])  # a round below the burst
    assert pub.pauses == n // per
    with pytest.raises(ValueError, match="burst_bytes"):
        Publisher(None, burst_bytes=-1)


def test_publish_survives_a_failing_sink_and_listener():
    class Broken(RecordingSink):
        def estimate(self, stream, payload):
            raise RuntimeError("publisher undeclared")

    def bad_listener(event):
        raise ValueError("listener bug")

    pub = Publisher(Broken(), clock=lambda: 1.0)
    filled = StepRecord("a", 3, None, None, QUIET)  # a filled gap: no latency
    assert pub.publish([filled], listeners=[bad_listener]) == []
    with pytest.raises(ValueError, match="json or binary"):
        Publisher(None, "cbor")


# ------------------------------------------------------------------ the round composed
def test_a_step_that_raises_fails_its_sample_only():
    """A defect in one stream's step (here its detector made to raise LinAlgError, as the
    tracker's refresh did on a singular sigma) is that sample's ``step_failed``, logged; the
    other stream of the same round is stepped and published, and the round goes on."""
    from fmguard.runtime import Runtime

    sink = RecordingSink()
    rt = Runtime(None, sink, defaults={"L": 10, "T_c": 8})
    for meas in measurements(6):
        for sid in ("ok", "bad"):
            rt.submit(sid, *encode_json(meas.k, meas.y), recv_t=0.0)
    while rt.run_round():
        pass
    bad = rt.streams["bad"].det

    def broken(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")

    bad.advance = broken  # type: ignore[method-assign]
    for meas in list(measurements(8))[6:]:
        for sid in ("ok", "bad"):
            rt.submit(sid, *encode_json(meas.k, meas.y), recv_t=0.0)
    while rt.run_round():
        pass
    assert rt.status("ok")["samples"] == 8 and rt.status("ok")["rejected"] == {}
    st = rt.status("bad")
    assert st["samples"] == 6 and st["rejected"] == {"step_failed": 2}
    errs = [json.loads(p) for what, sid, p in sink.puts if what == "error"]
    assert [(e["reason"], e["k"]) for e in errs] == [("step_failed", 6), ("step_failed", 7)]
    assert "LinAlgError" in errs[0]["detail"]
    estimates = [sid for what, sid, _ in sink.puts if what == "estimate"]
    assert estimates.count("ok") == 8 and estimates.count("bad") == 6


def test_a_non_finite_forecast_is_answered_as_forecast_failed():
    from fmguard.forecasters.base import Forecast, Forecaster
    from fmguard.runtime import Runtime

    class NaNForecaster(Forecaster):
        name = "ar"

        def _forecast(self, contexts, horizon):
            return Forecast(point=np.full((len(contexts), horizon), np.nan))

    sink = RecordingSink()
    rt = Runtime(None, sink, defaults={"L": 10, "T_c": 8})
    rt.register_forecaster("ar", NaNForecaster())
    for meas in measurements(12):
        rt.submit("s", *encode_json(meas.k, meas.y), recv_t=0.0)
    while rt.run_round():
        pass
    status = rt.status("s")
    assert status["k"] == 11 and status["phase"] == "calibration"  # untouched by sample 11
    assert status["rejected"] == {"forecast_failed": 1} and status["samples"] == 11
    (err,) = [json.loads(p) for what, _, p in sink.puts if what == "error"]
    assert err["reason"] == "forecast_failed" and err["k"] == 11
