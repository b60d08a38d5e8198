"""Prometheus metrics of one service (own registry, so several services can share a process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
)  # fmt: skip
_BATCH_BUCKETS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)


class Metrics:
    """The service's counters, gauges and histograms (``/metrics`` exposes :attr:`registry`)."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.samples = Counter(
            "fmguard_samples", "samples accepted and processed", ["stream"], registry=r
        )
        self.alarms = Counter(
            "fmguard_alarms", "alarms raised (g_s > tau_s)", ["stream"], registry=r
        )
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
        self.lag_samples = Gauge(
            "fmguard_lag_samples", "samples queued behind the one being processed", ["stream"],
            registry=r,
        )  # fmt: skip
        self.lag_seconds = Gauge(
            "fmguard_lag_seconds", "age of the sample being processed", ["stream"], registry=r
        )
        self.streams = Gauge("fmguard_streams", "streams known to the service", registry=r)
