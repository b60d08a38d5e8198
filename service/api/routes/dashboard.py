"""The operators' live dashboard: the page and its two Server-Sent Events feeds.

Routes::

    GET /, /dashboard                 the page (service/api/static/index.html)
    GET /dashboard/static/{name}      its CSS/JS (StaticFiles, mounted by the app factory)
    GET /events                       SSE: the stream list (phase, alarm state, alarm rate, lag,
                                      forecaster), one ``streams`` message per tick (2/s default)
    GET /streams/{id}/events          SSE: one stream's live view, one ``update`` message per tick
                                      (at most ``rate`` per second, 10 by default)

The data comes from the app's :class:`~fmguard.api.hub.DashboardHub`
(``app.state.dashboard_hub``, started and stopped by the app's lifespan); the messages are
those of :mod:`fmguard.api.wire`. sse-starlette does the protocol: the reconnection delay
(``retry``), keep-alive comments every ``HEARTBEAT_S`` seconds, the end of a feed when its
client disconnects, and on a SIGTERM the end of every feed. A service stopped from its own
code (:meth:`fmguard.serve.Service.stop`) sets ``app.state.stopping`` first, which every feed
polls, so open dashboards never hold a shutdown up.

At most ``--max-sse-clients`` feeds are open at once (:class:`FeedSlots`, in
``app.state.feed_slots``); one more is 503 with ``Retry-After``. Reads are open, like
``GET /streams``; the page's controls call the token-guarded API
(``POST /streams/{id}/recalibrate``, ``PUT /streams/{id}``) with the operator's token.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import FileResponse
from sse_starlette import EventSourceResponse

from ...forecasters import NAMES as FORECASTERS
from ...runtime import Runtime, UnknownStream
from ..deps import RuntimeDep, StreamIdDep
from ..hub import MAX_PLOTTED_CHANNELS, DashboardHub, decimate
from ..wire import logged_alarm_point, message, point, primary_point, stream_rows

log = logging.getLogger("fmguard.dashboard")

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
STATIC_PATH = "/dashboard/static"
#: seconds between keep-alive comments on an idle feed
HEARTBEAT_S = 10.0
#: the browser's reconnection delay after a feed ends
SSE_RETRY_MS = 500
#: a feed checks this often whether the service is stopping
STOP_POLL_S = 0.2
STATUS_EVERY_S = 0.5

router = APIRouter(tags=["dashboard"])


def get_hub(request: Request) -> DashboardHub:
    hub = getattr(request.app.state, "dashboard_hub", None)
    if hub is None:  # an app whose lifespan did not run (a TestClient used without ``with``)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail="dashboard not started")
    return hub


def get_stopping(request: Request) -> threading.Event:
    return request.app.state.stopping


HubDep = Annotated[DashboardHub, Depends(get_hub)]
StoppingDep = Annotated[threading.Event, Depends(get_stopping)]


async def _pause(seconds: float, stopping: threading.Event) -> bool:
    """Sleep ``seconds``, or less if the service stops meanwhile; True when it is stopping."""
    end = time.monotonic() + seconds
    while not stopping.is_set():
        left = end - time.monotonic()
        if left <= 0:
            return False
        await asyncio.sleep(min(left, STOP_POLL_S))
    return True


class FeedSlots:
    """How many Server-Sent Events feeds are open, at most ``limit`` (each one ticks, reading
    the runtime and the hub: 1,000 feeds took a core)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.open = 0
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            if self.open >= self.limit:
                return False
            self.open += 1
            return True

    def give_back(self) -> None:
        with self._lock:
            self.open -= 1


class _SlotFeed(EventSourceResponse):
    """A feed that gives its slot back when its response ends, however it ends."""

    def __init__(self, gen, slots: FeedSlots) -> None:
        super().__init__(gen, ping=HEARTBEAT_S, headers={"Cache-Control": "no-cache"})
        self._slots = slots

    async def __call__(self, scope, receive, send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._slots.give_back()


def _feed(request: Request, gen) -> EventSourceResponse:
    slots: FeedSlots = request.app.state.feed_slots
    if not slots.take():
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            detail=f"too many live feeds open (at most {slots.limit}, --max-sse-clients)",
            headers={"Retry-After": "5"},
        )
    return _SlotFeed(gen, slots)


def _logged_alarms(runtime: Runtime, sid: str, since: int, limit: int, ch: int) -> list:
    """Alarms from the service's SQLite log (those from before the hub saw them)."""
    if runtime.store is None:
        return []
    try:
        rows, _ = runtime.store.alarms(sid, since=since, limit=limit)
    except Exception:  # the live view goes on without them
        log.exception("reading the alarm log of %s", sid)
        return []
    return [logged_alarm_point(r, ch) for r in rows]


@router.get("/", include_in_schema=False)
@router.get("/dashboard", summary="the operators' dashboard (HTML)")
async def dashboard_page() -> FileResponse:
    return FileResponse(
        STATIC_DIR / "index.html",
        media_type="text/html; charset=utf-8",
        headers={"Cache-Control": "no-cache"},
    )


@router.get("/events", summary="SSE: the stream list (phase, alarm state, rate, lag)")
async def streams_events(
    request: Request,
    runtime: RuntimeDep,
    hub: HubDep,
    stopping: StoppingDep,
    rate: Annotated[float, Query(gt=0, le=10, description="messages per second")] = 2.0,
) -> EventSourceResponse:
    async def gen():
        retry: int | None = SSE_RETRY_MS
        while True:
            rows = await asyncio.to_thread(stream_rows, runtime, hub)
            msg = message("streams", {"streams": rows, "count": len(rows),
                                      "server_time": time.time()})  # fmt: skip
            msg.retry, retry = retry, None
            yield msg
            if await _pause(1.0 / rate, stopping):
                return

    return _feed(request, gen())


@router.get(
    "/streams/{sid}/events",
    summary="SSE: one stream's live view (decimated)",
    dependencies=[StreamIdDep],
)
async def stream_events(
    sid: str,
    request: Request,
    runtime: RuntimeDep,
    hub: HubDep,
    stopping: StoppingDep,
    channel: Annotated[int, Query(ge=0, description="channel of y~, y^ and the estimate")] = 0,
    n: Annotated[int, Query(ge=10, le=600, description="steps of history sent first")] = 300,
    rate: Annotated[float, Query(gt=0, le=20, description="updates per second (max)")] = 10.0,
    points: Annotated[int, Query(ge=1, le=500, description="steps per update (max)")] = 10,
) -> EventSourceResponse:
    """Live view of one stream: at most ``rate`` ``update`` messages per second.

    The first message (``history``) holds the last ``n`` steps (decimated to ``n`` points),
    every alarm among them, the primary detector's points and the status. Each ``update`` holds
    at most ``points`` decimated steps (:func:`~fmguard.api.hub.decimate`), every alarm since
    the previous one (never decimated), new primary points, and the status twice a second.
    """
    try:
        first_status = await asyncio.to_thread(runtime.status, sid)
    except UnknownStream:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown stream {sid!r}") from None
    m = first_status.get("config", {}).get("channels")
    if m is not None and channel >= min(m, MAX_PLOTTED_CHANNELS):
        plotted = f", the dashboard plots the first {MAX_PLOTTED_CHANNELS}"
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=f"channel {channel} out of range: stream {sid!r} has {m} channel(s)"
            + (plotted if m > MAX_PLOTTED_CHANNELS else ""),
        )

    async def gen():
        cur, hist = hub.cursor_at_end(sid, n)
        alarms = [point(r, channel) for r in hist.alarms]
        seen = {a["k"] for a in alarms}
        first_k = (
            hist.steps[0].seq if hist.steps else max(0, (first_status.get("last_seq") or 0) - n)
        )
        logged = await asyncio.to_thread(_logged_alarms, runtime, sid, first_k, n + 16, channel)
        first = message(
            "history",
            {
                "stream": sid,
                "channel": channel,
                "rate": rate,
                "points_max": points,
                "points": [point(r, channel) for r in decimate(hist.steps, n)],
                "alarms": alarms + [a for a in logged if a["k"] not in seen],
                "primary": [primary_point(p) for p in hist.primary],
                "status": first_status,
                "forecasters": list(FORECASTERS),
            },
        )
        first.retry = SSE_RETRY_MS
        yield first
        next_status = time.monotonic() + STATUS_EVERY_S
        gone = False
        while not await _pause(1.0 / rate, stopping):
            b = hub.read(sid, cur)
            msg: dict[str, Any] = {}
            if b.steps:
                msg["points"] = [point(r, channel) for r in decimate(b.steps, points)]
                msg["n"] = len(b.steps)
            if b.alarms:
                msg["alarms"] = [point(r, channel) for r in b.alarms]
            if b.primary:
                msg["primary"] = [primary_point(p) for p in b.primary]
            if b.steps_skipped:
                msg["steps_skipped"] = b.steps_skipped
            if b.alarms_skipped:
                msg["alarms_skipped"] = b.alarms_skipped
            now = time.monotonic()
            if now >= next_status:
                next_status = now + STATUS_EVERY_S
                try:
                    msg["status"] = await asyncio.to_thread(runtime.status, sid)
                    msg["alarm_state"] = hub.alarm_state(sid)
                    gone = False
                except UnknownStream:
                    if not gone:
                        msg["gone"] = True
                    gone = True
            if msg:
                yield message("update", msg)

    return _feed(request, gen())
