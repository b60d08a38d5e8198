"""Input and output models of the API (separate, as in full-stack-fastapi-template).

The status document and the alarm record are defined once, in :mod:`fmguard.models`; they are
re-exported here under the API's names.
"""

from __future__ import annotations

from pydantic import BaseModel

from ..models import AlarmRecord, Calibration, Lag, StreamStatus
from ..runtime import StreamSpec

__all__ = [
    "AlarmPublic",
    "AlarmsPublic",
    "Calibration",
    "Health",
    "Lag",
    "StreamConfig",
    "StreamStatus",
    "StreamSummary",
    "StreamsPublic",
]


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


class AlarmPublic(AlarmRecord):
    # the alarm record as served: always stored, so with its row id (no docstring: the
    # OpenAPI schema stays as it was)
    id: int


class AlarmsPublic(BaseModel):
    data: list[AlarmPublic]
    count: int


class Health(BaseModel):
    status: str
    streams: int
    rounds: int
    uptime_s: float
    pending: int
