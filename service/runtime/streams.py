"""Per-stream configuration (:class:`StreamSpec`) and state (:class:`StreamState`)."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..engine import DetectorConfig, Phase, StreamDetector
from ..forecasters import NAMES as FORECASTERS
from ..models import Calibration, Lag, StreamStatus
from ..payloads import MAX_CHANNELS
from .metrics import StreamCounters


def default_T_c(m: int) -> int:
    """Documented default calibration window: ``max(20, 3 m)`` residuals.

    Algorithm 1 needs ``T_c > m`` for a non-singular ``sigma_hat`` (line 7); three residuals
    per channel keep the estimate usable while the exact (F) threshold accounts for its error.
    """
    return max(20, 3 * m)


class StreamSpec(BaseModel):
    """A stream's configuration: Algorithm 1's hyper-parameters plus its forecaster.

    Defaults (for ``PUT`` without them, and for a stream first seen on the bus, where
    ``channels`` is the length of its first valid sample): ``L=50``, ``T_w=L+1``,
    ``T_c=max(20, 3*channels)``, ``alpha_s=0.005``, ``theta=0.8``, ``threshold="exact"``,
    ``readmit_after=None`` (the buffer stays protected for as long as the alarms last),
    ``forecaster`` = the service's ``--forecaster`` (``ar``).
    """

    model_config = ConfigDict(extra="forbid")

    channels: int = Field(ge=1, le=MAX_CHANNELS, description="m, channels per sample")
    L: int = Field(default=50, ge=2, le=16384, description="context length")
    T_w: int | None = Field(default=None, ge=2, description="warmup samples (default L+1)")
    T_c: int | None = Field(
        default=None, ge=2, description="calibration residuals (default max(20, 3*channels))"
    )
    alpha_s: float = Field(default=0.005, gt=0.0, lt=1.0, description="nominal false-alarm rate")
    theta: float = Field(default=0.8, ge=0.0, le=1.0, description="buffer blend (line 12)")
    threshold: Literal["exact", "chi2"] = "exact"
    readmit_after: int | None = Field(
        default=None,
        ge=1,
        description="write measurements to the buffer again after this many alarms in a row",
    )
    forecaster: str | None = Field(default=None, description=f"one of {', '.join(FORECASTERS)}")

    @model_validator(mode="after")
    def _fill_and_check(self) -> StreamSpec:
        if self.T_w is None:
            self.T_w = self.L + 1
        if self.T_c is None:
            self.T_c = default_T_c(self.channels)
        if self.forecaster is not None and self.forecaster not in FORECASTERS:
            raise ValueError(
                f"forecaster {self.forecaster!r} is not one of {', '.join(FORECASTERS)}"
            )
        try:
            self.detector_config()  # DetectorConfig's own checks (e.g. T_c > m) -> 422
        except ValidationError as exc:
            msgs = "; ".join(e["msg"] for e in exc.errors(include_url=False))
            raise ValueError(msgs) from None
        return self

    def detector_config(self) -> DetectorConfig:
        # every Algorithm 1 field passes through by name (DetectorConfig forbids extras)
        return DetectorConfig(
            m=self.channels, **self.model_dump(exclude={"channels", "forecaster"})
        )


class StreamState:
    """Everything the service keeps about one stream (mutated by the worker under the lock)."""

    def __init__(self, sid: str, spec: StreamSpec, forecaster: str) -> None:
        self.id = sid
        self.spec = spec
        self.forecaster = forecaster
        self.det = StreamDetector(spec.detector_config())
        self.last_seq: int | None = None
        self.counters: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.last_g_s: float | None = None
        self.recent_alarm_rate = 0.0  # EWMA over ~RATE_WINDOW online steps
        self.lag_samples = 0
        self.lag_s = 0.0
        self.max_lag_s = 0.0
        self.max_queued = 0
        self.calibrated_at: dict[str, Any] | None = None
        self.snapshot_seq: int | None = None
        self.snapshot_phase: str | None = None
        self.snapshot_at: float | None = None
        self.dirty = False
        #: this stream's labelled metric children, set by the runtime
        self.metrics: StreamCounters | None = None

    RATE_WINDOW = 1000

    @property
    def m(self) -> int:
        return self.spec.channels

    @property
    def phase(self) -> Phase:
        return self.det.phase

    def count_alarm_rate(self, alarm: bool) -> None:
        a = 1.0 / self.RATE_WINDOW
        self.recent_alarm_rate += a * (float(alarm) - self.recent_alarm_rate)

    def counters_state(self) -> dict[str, Any]:
        return {
            "counters": dict(self.counters),
            "rejected": dict(self.rejected),
            "last_g_s": self.last_g_s,
            "recent_alarm_rate": self.recent_alarm_rate,
            "max_lag_s": self.max_lag_s,
            "calibrated_at": self.calibrated_at,
        }

    def restore_counters(self, d: dict[str, Any]) -> None:
        self.counters.update(d.get("counters", {}))
        self.rejected.update(d.get("rejected", {}))
        self.last_g_s = d.get("last_g_s")
        self.recent_alarm_rate = float(d.get("recent_alarm_rate", 0.0))
        self.max_lag_s = float(d.get("max_lag_s", 0.0))
        self.calibrated_at = d.get("calibrated_at")

    def status(self, forecaster_info: dict[str, Any]) -> StreamStatus:
        """The status document shared by ``GET /streams/{id}/status`` and the Zenoh queryable."""
        det, c = self.det, self.counters
        sigma = det.sigma_hat
        online = c["online_steps"]
        rejected_total = sum(self.rejected.values())
        return StreamStatus(
            id=self.id,
            phase=det.phase.value,
            k=det.k,
            last_seq=self.last_seq,
            samples=c["accepted"],
            received=c["accepted"] + rejected_total,
            rejected=dict(sorted(self.rejected.items())),
            rejected_total=rejected_total,
            gaps=c["gaps"],
            missing=c["missing"],
            filled=c["filled"],
            sequence_restarts=c["sequence_restarts"],
            alarms=c["alarms"],
            online_steps=online,
            alarm_rate=(c["online_alarms"] / online) if online else None,
            recent_alarm_rate=self.recent_alarm_rate if online else None,
            last_g_s=self.last_g_s,
            tau_s=det.tau_s,
            consecutive_alarms=det.consecutive_alarms,
            calibration=Calibration(
                T_c=det.config.T_c,
                progress=det.calibration_progress,
                tau_s=det.tau_s,
                threshold=det.config.threshold,
                sigma_hat_diag=None if sigma is None else [float(v) for v in sigma.diagonal()],
                sigma_hat_logdet=None if sigma is None else _finite_or_none(_logdet(sigma)),
                calibrations=c["calibrations"],
                at=self.calibrated_at,
                error=det.calibration_error,
            ),
            lag=Lag(
                queued=self.lag_samples,
                lag_s=self.lag_s,
                max_lag_s=self.max_lag_s,
                max_queued=self.max_queued,
            ),
            forecaster=forecaster_info,
            config=self.spec.model_dump(),
            snapshot={
                "seq": self.snapshot_seq,
                "phase": self.snapshot_phase,
                "at": self.snapshot_at,
            },
        )


def _logdet(a: Any) -> float:
    import numpy as np

    sign, ld = np.linalg.slogdet(a)
    return float(ld) if sign > 0 else math.nan


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
