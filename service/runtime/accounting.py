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
    alarms: list[AlarmRecord] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)
    phase_changes: list[str] = field(default_factory=list)


def count_rejection(
    rejected: Counter[str], metrics: Metrics, rej: Rejection, ledger: Ledger
) -> None:
    """Count ``rej`` in ``rejected`` (a stream's, or the runtime's for a stream not yet known)
    and in the metrics, and queue its answer."""
    rejected[rej.reason] += 1
    metrics.rejected.labels(rej.stream, rej.reason).inc()
    ledger.rejections.append(rej)


def count_sequence(st: StreamState, d: SeqDecision) -> None:
    """Restarts and gaps of an accepted sample; ``st.last_seq`` becomes ``d.k``."""
    if d.verdict is Verdict.RESTART:
        st.counters["sequence_restarts"] += 1
    elif d.verdict is Verdict.GAP:
        st.counters["gaps"] += 1
        st.counters["missing"] += d.missing
        st.metrics.missing.inc(d.missing)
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
    if before is Phase.ONLINE:
        c["online_steps"] += 1
        st.count_alarm_rate(step.alarm)
        if step.alarm:
            c["alarms"] += 1
            c["online_alarms"] += 1
            st.metrics.alarms.inc()
            for test in step.tests:
                st.metrics.alarms_by_test(test).inc()
            ledger.alarms.append(alarm_record(rec, at=now))
    ledger.records.append(rec)
    after = st.det.phase
    if after is not before:
        if after is Phase.ONLINE:
            c["calibrations"] += 1
            st.calibrated_at = {"step": st.det.k, "seq": rec.seq, "t": now}
            log.info("stream %s online at k=%d: tau_s=%.4g", st.id, st.det.k, st.det.tau_s)
        ledger.phase_changes.append(st.id)


def alarm_record(rec: StepRecord, *, at: float) -> AlarmRecord:
    """The alarm log's row for an alarming step (``k`` the sequence number, ``step`` the
    detector's)."""
    step = rec.step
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
    )
