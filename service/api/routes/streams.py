"""``/streams``: list, status, configure, recalibrate, delete, alarm log. Unknown ids are 404;
an id that is not one safe Zenoh key chunk is 422 (:func:`fmguard.keys.check_stream_id`)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query, Response, status

from ...limits import INT64_MAX, INT64_MIN, window_excess
from ...runtime import UnknownStream
from ..deps import RuntimeDep, SettingsDep, StoreDep, StreamIdDep, TokenDep
from ..schemas import AlarmPublic, AlarmsPublic, StreamConfig, StreamsPublic, StreamStatus

router = APIRouter(prefix="/streams", tags=["streams"], dependencies=[StreamIdDep])


def _unprocessable(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=detail)


def _not_found(sid: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown stream {sid!r}")


@router.get("", response_model=StreamsPublic)
def list_streams(runtime: RuntimeDep) -> StreamsPublic:
    data = runtime.list_streams()
    return StreamsPublic(data=data, count=len(data))


@router.get("/{sid}/status", response_model=StreamStatus)
def stream_status(sid: str, runtime: RuntimeDep) -> dict:
    try:
        return runtime.status(sid)
    except UnknownStream:
        raise _not_found(sid) from None


@router.put("/{sid}", response_model=StreamStatus, dependencies=[TokenDep])
def configure_stream(
    sid: str, config: StreamConfig, runtime: RuntimeDep, settings: SettingsDep, response: Response
) -> dict:
    """Create or reconfigure a stream (201 when created; a changed config restarts warmup)."""
    if (why := window_excess(config, settings)) is not None:
        raise _unprocessable(why)
    try:
        _, created = runtime.configure(sid, StreamConfig.model_validate(config.model_dump()))
    except ValueError as exc:  # e.g. a forecaster that cannot be built
        raise _unprocessable(str(exc)) from None
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    return runtime.status(sid)


@router.post("/{sid}/recalibrate", response_model=StreamStatus, dependencies=[TokenDep])
def recalibrate_stream(sid: str, runtime: RuntimeDep) -> dict:
    try:
        runtime.recalibrate(sid)
        return runtime.status(sid)
    except UnknownStream:
        raise _not_found(sid) from None


@router.delete("/{sid}", status_code=status.HTTP_204_NO_CONTENT, dependencies=[TokenDep])
def delete_stream(sid: str, runtime: RuntimeDep) -> Response:
    try:
        runtime.delete(sid)
    except UnknownStream:
        raise _not_found(sid) from None
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{sid}/alarms", response_model=AlarmsPublic)
def stream_alarms(
    sid: str,
    runtime: RuntimeDep,
    store: StoreDep,
    since: int | None = Query(default=None, description="only alarms with sequence k >= since"),
    limit: int = Query(default=1000, ge=1, le=1000),
) -> AlarmsPublic:
    """The durable alarm log (oldest first); ``count`` is the total matching ``since``."""
    if since is not None and not INT64_MIN <= since <= INT64_MAX:
        raise _unprocessable(f"since={since} is outside int64 (sequence numbers are int64)")
    if sid not in runtime.streams:
        raise _not_found(sid)
    if store is None:
        return AlarmsPublic(data=[], count=0)
    rows, total = store.alarms(sid, since=since, limit=limit)
    data = [AlarmPublic.model_validate(r, from_attributes=True) for r in rows]
    return AlarmsPublic(data=data, count=total)
