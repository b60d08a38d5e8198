"""Accounting: a round's counters, alarm records and rejections, kept apart from I/O.

Each function updates one stream's :class:`StreamState` (counters, metric children, lag) and
appends what the round owes the outside world to a :class:`Ledger`: the step records to
publish, the alarms to commit to the log *before* anything is published, the rejections to
answer on the errors key, and the streams whose phase changed (snapshotted first). The clock
is an argument (``now``), so every function is tested without one.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

from ..engine import Phase
from ..models import AlarmRecord
from .events import Rejection, StepRecord
from .metrics import Metrics
from .sequencing import SeqDecision, Verdict
from .streams import StreamState

log = logging.getLogger("fmguard.runtime")


@dataclass(slots=True)
class Ledger:
    """What one round produced, in the order it happened."""

    records: list[StepRecord] = field(default_factory=list)
    #: alarm runs that started this round (new rows of the log), with their stream's state
    alarms: list[AlarmRecord] = field(default_factory=list)
    run_states: list[StreamState] = field(default_factory=list)
    #: alarm runs that went on: ``(row id, last k, count, max g_s, tests, at)``
    alarm_updates: list[tuple] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)
    phase_changes: list[str] = field(default_factory=list)


def count_rejection(
    rejected: Counter[str],
    metrics: Metrics,
    rej: Rejection,
    ledger: Ledger,
    label: str | None = None,
) -> None:
    """Count ``rej`` (``rej.count`` samples) in ``rejected`` (a stream's, or the runtime's for
    a stream not yet known) and in the metrics (under ``label``, default the stream: ids that
    are not streams share one label, so they add no metric child each), and queue its
    answer."""
    rejected[rej.reason] += rej.count
    metrics.rejected.labels(rej.stream if label is None else label, rej.reason).inc(rej.count)
    ledger.rejections.append(rej)


def count_sequence(st: StreamState, d: SeqDecision) -> None:
    """Restarts, resyncs and gaps of an accepted sample; ``st.last_seq`` becomes ``d.k``, the
    jump run (if any) ends, and the samples shed inside the gap are settled (counted once, as
    ``queue_full``, never again as ``missing``)."""
    if d.verdict is Verdict.RESTART:
        st.counters["sequence_restarts"] += 1
    elif d.verdict is Verdict.RESYNC:
        st.counters["sequence_resyncs"] += 1
        log.warning("stream %s: sequence resynchronised from k=%s to k=%d", st.id, d.last, d.k)
    elif d.verdict is Verdict.GAP and d.missing:
        st.counters["gaps"] += 1
        st.counters["missing"] += d.missing
        st.metrics.missing.inc(d.missing)
    st.shed_pending -= d.shed  # the shed samples inside this gap are settled
    st.jump_run = None
    st.last_seq = d.k


def count_lag(st: StreamState, depth: int, lag_s: float) -> None:
    """``depth`` samples queued behind the one taken, which arrived ``lag_s`` seconds ago."""
    st.lag_samples = depth
    st.max_queued = max(st.max_queued, depth)
    st.lag_s = lag_s
    st.max_lag_s = max(st.max_lag_s, lag_s)


def account_fill(st: StreamState, rec: StepRecord, ledger: Ledger) -> None:
    """A missing sample stepped with its forecast."""
    st.counters["filled"] += 1
    st.dirty = True
    ledger.records.append(rec)


def account_step(
    st: StreamState, rec: StepRecord, before: Phase, ledger: Ledger, *, now: float
) -> None:
    """A sample stepped in phase ``before``: counters, the alarm record if it alarmed online,
    and the phase change it caused (calibration finished)."""
    step, c = rec.step, st.counters
    c["accepted"] += 1
    st.metrics.samples.inc()
    st.dirty = True
    if step.g_s is not None:
        st.last_g_s = step.g_s
        st.last_threshold = step.tau_s
    if before is Phase.ONLINE:
        c["online_steps"] += 1
        st.count_alarm_rate(step.alarm)
        if step.alarm:
            c["alarms"] += 1
            c["online_alarms"] += 1
            st.metrics.alarms.inc()
            for test in step.tests:
                st.metrics.alarms_by_test(test).inc()
            account_alarm_run(st, rec, ledger, now=now)
        else:
            st.alarm_run = None  # the run (if any) ended
    ledger.records.append(rec)
    after = st.det.phase
    if after is not before:
        if after is Phase.ONLINE:
            account_online(st, rec.seq, now=now)
        ledger.phase_changes.append(st.id)


def account_online(st: StreamState, seq: int | None, *, now: float) -> None:
    """The stream's calibration fit ran (in its step, or later for the round's budget) and
    it tests from its next sample."""
    st.counters["calibrations"] += 1
    st.calibrated_at = {"step": st.det.k, "seq": seq, "t": now}
    # the recent rate judges the alarms under this calibration's thresholds, not the last's
    # (fmguard.engine.recent_rate: its warning would otherwise outlive the recalibration)
    st.recent_alarm_rate = 0.0
    log.info("stream %s online at k=%d: tau_s=%.4g", st.id, st.det.k, st.det.tau_s)


def account_alarm_run(st: StreamState, rec: StepRecord, ledger: Ledger, *, now: float) -> None:
    """One row of the alarm log per run of consecutive alarms: the first alarm of a run is a
    new row (its ``k``, vectors and test); each further one updates it (``last_k``, ``count``,
    the largest ``g_s``, the union of the tests, ``last_at``). ``st.alarm_run`` holds
    ``[row id, count, last k, max g_s, tests]``; the row id is set once the store committed
    the row (the next round at the earliest), and a run without a stored row (no store) is
    counted in memory only."""
    step = rec.step
    assert step.g_s is not None  # an online alarm has its statistic
    run = st.alarm_run
    if run is None:
        st.alarm_run = [None, 1, rec.seq, float(step.g_s), list(step.tests)]
        ledger.alarms.append(alarm_record(rec, at=now))
        ledger.run_states.append(st)
        return
    run[1] += 1
    run[2] = rec.seq
    run[3] = max(run[3], float(step.g_s))
    run[4].extend(t for t in step.tests if t not in run[4])
    if run[0] is not None:
        ledger.alarm_updates.append((run[0], run[2], run[1], run[3], "+".join(run[4]), now))


def alarm_record(rec: StepRecord, *, at: float) -> AlarmRecord:
    """The alarm log's row for the first alarm of a run (``k`` the sequence number, ``step``
    the detector's; ``last_k``, ``count``, ``last_at`` grow while the run lasts)."""
    step = rec.step
    # an online alarm has its statistic, threshold, sample and forecast
    assert step.g_s is not None and step.tau_s is not None
    assert step.y_tilde is not None and step.y_hat is not None
    return AlarmRecord(
        stream=rec.stream,
        k=rec.seq,
        step=step.k,
        t=rec.t,
        g_s=float(step.g_s),
        tau_s=float(step.tau_s),
        y_tilde=step.y_tilde.tolist(),
        y_hat=step.y_hat.tolist(),
        at=at,
        test=step.test,
        last_k=rec.seq,
        count=1,
        last_at=at,
    )
