"""Input and output models of the API (separate, as in full-stack-fastapi-template)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict

from ..runtime import StreamSpec


class StreamConfig(StreamSpec):
    """``PUT /streams/{id}`` body: ``channels`` (m) plus optional Algorithm 1 parameters."""


class StreamSummary(BaseModel):
    id: str
    phase: str
    k: int
    channels: int
    alarms: int
    forecaster: str


class StreamsPublic(BaseModel):
    data: list[StreamSummary]
    count: int


class Calibration(BaseModel):
    T_c: int
    progress: int
    tau_s: float | None
    threshold: str
    sigma_hat_diag: list[float] | None
    sigma_hat_logdet: float | None
    calibrations: int
    at: dict[str, Any] | None
    error: str | None


class Lag(BaseModel):
    queued: int
    lag_s: float
    max_lag_s: float
    max_queued: int


class StreamStatus(BaseModel):
    """The status document (the Zenoh queryable ``<prefix>/<id>/status`` returns the same)."""

    model_config = ConfigDict(extra="allow")

    id: str
    phase: str
    k: int
    last_seq: int | None
    samples: int
    received: int
    rejected: dict[str, int]
    rejected_total: int
    gaps: int
    missing: int
    filled: int
    sequence_restarts: int
    alarms: int
    online_steps: int
    alarm_rate: float | None
    recent_alarm_rate: float | None
    last_g_s: float | None
    tau_s: float | None
    consecutive_alarms: int
    calibration: Calibration
    lag: Lag
    forecaster: dict[str, Any]
    config: dict[str, Any]
    snapshot: dict[str, Any]


class AlarmPublic(BaseModel):
    id: int
    stream: str
    k: int
    step: int
    t: float | None
    g_s: float
    tau_s: float
    y_tilde: list[float] | None
    y_hat: list[float] | None
    at: float


class AlarmsPublic(BaseModel):
    data: list[AlarmPublic]
    count: int


class Health(BaseModel):
    status: str
    streams: int
    rounds: int
    uptime_s: float
    pending: int
