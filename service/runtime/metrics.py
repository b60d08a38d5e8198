"""Prometheus metrics of one service (own registry, so several services can share a process).

The worker touches these once per round, not once per sample, where it can: the
sample-to-publish latencies of a round go into their histogram in one
:func:`observe_many`, and the per-stream lag gauges are read from the stream states at scrape
time (:class:`StreamGauges`) instead of being set for every stream in every round, as are
the recent alarm rate and its bound (online streams only).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily

_LATENCY_BUCKETS = (
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
)  # fmt: skip
_BATCH_BUCKETS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)

#: ``() -> [(stream, value of each family, ...)]``
StreamSource = Callable[[], Iterable[tuple[Any, ...]]]


class StreamGauges:
    """Per-stream gauges read from the stream states when scraped (``source``, set by the
    runtime), one family per ``(name, help)``: a row ``(stream, v_1, ..., v_n)`` sets each
    family's child for that stream; a stream that is gone has no row, and so no child."""

    def __init__(self, families: Sequence[tuple[str, str]]) -> None:
        self.families = tuple(families)
        self.source: StreamSource | None = None

    def describe(self):
        return [GaugeMetricFamily(n, h, labels=["stream"]) for n, h in self.families]

    def collect(self):
        out = self.describe()
        for sid, *values in self.source() if self.source is not None else ():
            for family, v in zip(out, values, strict=True):
                family.add_metric([sid], v)
        return out


def observe_many(hist: Histogram, values: Sequence[float]) -> None:
    """``hist.observe(v)`` for every ``v``, counted per bucket in one pass.

    Uses the (long-stable) internals of a prometheus-client histogram child (``_upper_bounds``,
    ``_buckets``, ``_sum``); falls back to one ``observe`` per value if they are not there.
    """
    if not len(values):
        return
    bounds = getattr(hist, "_upper_bounds", None)
    buckets = getattr(hist, "_buckets", None)
    total = getattr(hist, "_sum", None)
    if bounds is None or buckets is None or total is None or len(bounds) != len(buckets):
        for v in values:
            hist.observe(v)
        return
    arr = np.asarray(values, dtype=float)
    # observe() puts a value into the first bucket with value <= bound (the last is +Inf)
    counts = np.bincount(np.searchsorted(bounds, arr, side="left"), minlength=len(bounds))
    for i in np.flatnonzero(counts[: len(bounds)]):
        buckets[i].inc(int(counts[i]))
    total.inc(float(arr.sum()))


@dataclass(frozen=True, slots=True)
class StreamCounters:
    """One stream's labelled children of the per-stream counters (looked up once per stream,
    not once per sample): ``samples`` accepted, ``alarms`` raised, ``missing`` from gaps."""

    samples: Any
    alarms: Any
    missing: Any
    by_test: Any = None  # the labelled counter fmguard_alarms_by_test

    def alarms_by_test(self, test: str) -> Any:
        return self.by_test.labels(test)


class Metrics:
    """The service's counters, gauges and histograms (``/metrics`` exposes :attr:`registry`)."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.samples = Counter(
            "fmguard_samples", "samples accepted and processed", ["stream"], registry=r
        )
        self.alarms = Counter(
            "fmguard_alarms", "alarms raised (any test fired)", ["stream"], registry=r
        )
        self.alarms_by_test = Counter(
            "fmguard_alarms_by_test", "alarms raised, by the test that fired (several per alarm "
            "when several fired)", ["stream", "test"], registry=r,
        )  # fmt: skip
        self.rejected = Counter(
            "fmguard_rejected", "samples rejected, by reason", ["stream", "reason"], registry=r
        )
        self.missing = Counter(
            "fmguard_missing", "samples missing from a sequence gap", ["stream"], registry=r
        )
        self.batch_size = Histogram(
            "fmguard_batch_streams", "streams stepped per inference round", buckets=_BATCH_BUCKETS,
            registry=r,
        )  # fmt: skip
        self.forecast_latency = Histogram(
            "fmguard_forecast_seconds", "wall time of one batched forecaster call",
            ["forecaster"], buckets=_LATENCY_BUCKETS, registry=r,
        )  # fmt: skip
        self.round_latency = Histogram(
            "fmguard_round_seconds", "wall time of one inference round (decode to publish)",
            buckets=_LATENCY_BUCKETS, registry=r,
        )  # fmt: skip
        self.sample_to_publish = Histogram(
            "fmguard_sample_to_publish_seconds",
            "from a sample's arrival at the service to the publication of its estimate",
            buckets=_LATENCY_BUCKETS, registry=r,
        )  # fmt: skip
        #: per-stream gauges read at scrape time; the runtime sets their ``source``
        self.lag = StreamGauges([
            ("fmguard_lag_samples", "samples queued behind the one being processed"),
            ("fmguard_lag_seconds", "age of the sample being processed"),
        ])  # fmt: skip
        r.register(self.lag)
        self.recent = StreamGauges([
            ("fmguard_recent_alarm_rate", "EWMA of the online steps' alarms over about 1,000 "
             "steps since the stream's calibration ended"),
            ("fmguard_recent_rate_p", "bound on the probability of that recent rate for alarms "
             "at alpha_s (below 1e-6 the status warns; fmguard.engine.recent_rate)"),
        ])  # fmt: skip
        r.register(self.recent)
        self.streams = Gauge("fmguard_streams", "streams known to the service", registry=r)
        self.calibrations_waiting = Gauge(
            "fmguard_calibrations_waiting",
            "streams whose calibration window is complete and whose fit waits for the "
            "worker's calibration budget", registry=r,
        )  # fmt: skip
        self.calibrations_deferred = Counter(
            "fmguard_calibrations_deferred",
            "calibration fits run after the round that completed their window (budget)",
            registry=r,
        )

    def forget(self, sid: str) -> None:
        """Remove a deleted stream's labelled children (streams come and go: no leak)."""
        from ..payloads import REASONS

        for counter in (self.samples, self.alarms, self.missing):
            try:
                counter.remove(sid)
            except KeyError:
                pass
        for reason in REASONS:
            try:
                self.rejected.remove(sid, reason)
            except KeyError:
                pass
        with self.alarms_by_test._lock:
            for key in [k for k in self.alarms_by_test._metrics if k[0] == sid]:
                del self.alarms_by_test._metrics[key]

    def for_stream(self, sid: str) -> StreamCounters:
        """The per-stream counters of ``sid``."""
        by_test = _Bound(self.alarms_by_test, sid)
        return StreamCounters(
            self.samples.labels(sid), self.alarms.labels(sid), self.missing.labels(sid), by_test
        )


class _Bound:
    """A two-label counter with its first label (the stream) bound: ``.labels(test)``."""

    def __init__(self, counter: Any, sid: str) -> None:
        self.counter, self.sid = counter, sid

    def labels(self, test: str) -> Any:
        return self.counter.labels(self.sid, test)
