"""Input and output models of the API (separate, as in full-stack-fastapi-template).

The status document and the alarm record are defined once, in :mod:`fmguard.models`; they are
re-exported here under the API's names.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from ..engine import DetectorParams
from ..engine.detector import TestName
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
    """``PUT /streams/{id}`` body: ``channels`` (m) plus optional Algorithm 1 parameters.

    Stricter than the runtime's :class:`~fmguard.runtime.StreamSpec`: integers must be JSON
    integers (not ``true``, ``3.0``, ``1e30`` or ``"3"``), numbers finite (no ``NaN`` or
    ``Infinity``); each is 422 with the field named. The windows' upper limits
    (``--max-L``, ``--max-T-w``, ``--max-T-c``) are the service's settings, checked by the route.
    """

    model_config = ConfigDict(strict=True, allow_inf_nan=False)

    # a JSON list is a valid tuple of test names (strict mode would want a Python tuple)
    tests: tuple[TestName, ...] | None = Field(
        default=None, strict=False, description=DetectorParams.model_fields["tests"].description
    )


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
    #: streams whose calibration fit waits for the worker's budget (``calibration_budget_ms``)
    calibrations_waiting: int = 0
