"""The operators' live dashboard: ``GET /`` (and ``/dashboard``), its static files, and two
Server-Sent Events feeds.

Routes::

    GET /, /dashboard                 the page (service/api/static/index.html)
    GET /dashboard/static/{name}      its CSS/JS (hand-written, no build step, no CDN)
    GET /events                       SSE: the stream list (phase, alarm state, alarm rate, lag,
                                      forecaster), one ``streams`` message per tick (2/s default)
    GET /streams/{id}/events          SSE: one stream's live view, one ``update`` message per tick
                                      (at most ``rate`` per second, 10 by default)

Where the data comes from. A :class:`DashboardHub` is registered as a listener of the
service's runtime (:meth:`fmguard.runtime.Runtime.add_listener`, called in the inference worker
thread after each step is published). Per stream it keeps the last ``history`` steps and,
separately, the last ``alarm_history`` alarms, in bounded deques: an append under a short lock,
nothing else, so the worker is never held up. Each SSE client reads from the hub on its own
clock, so the per-client push rate is bounded whatever the stream's sample rate.

Decimation (server side). A 50 Hz stream viewed at 10 updates/s gives 5 new steps per update;
above ``points`` new steps per update (a faster stream, or a client that fell behind), the new
steps are cut into ``points`` equal buckets and each bucket is represented by its step with the
largest ``g_s`` (:func:`decimate`), so peaks of the test statistic are never hidden. Alarms are
never decimated: every alarm step since the previous update is sent in ``alarms``, in full,
whatever the decimation; a client that fell more than ``alarm_history`` alarms behind is told
how many it missed (``alarms_skipped``) rather than shown a silently thinned view.

The operator's primary detector (``<prefix>/<id>/primary``, JSON
``{"k": int, "g_p": float, "tau_p": float, "alarm": bool}``) is subscribed to on the service's
own Zenoh session (``runtime.sink.session``, the :class:`fmguard.bus.Bus`); payloads that do not
validate, and those of streams this service does not have (with ``--keys`` several instances
split a feed), are counted by reason in :attr:`DashboardHub.primary_rejected`, never raised.

The hub is created on the first request to any dashboard route (the service runs uvicorn with
``lifespan="off"``, so a router lifespan would never run), or by :func:`install` called from
the app factory; history starts then, and alarms from before come from the durable alarm log.

Reads are open, like ``GET /streams``; the page's controls call the token-guarded API
(``POST /streams/{id}/recalibrate``, ``PUT /streams/{id}``) with the operator's token.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.responses import FileResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ...engine import Step
from ...forecasters import NAMES as FORECASTERS
from ...keys import stream_id
from ...runtime import EstimateEvent, Runtime, UnknownStream

log = logging.getLogger("fmguard.dashboard")

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
#: the files the page is made of (anything else under static/ is not served)
STATIC_FILES: dict[str, str] = {
    "dashboard.css": "text/css; charset=utf-8",
    "dashboard.js": "text/javascript; charset=utf-8",
    "plot.js": "text/javascript; charset=utf-8",
}
SSE_HEADERS = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
#: an alarm keeps the stream's indicator on for this long (a single alarm at 50 Hz lasts 20 ms)
ALARM_HOLD_S = 5.0
HEARTBEAT_S = 10.0
#: an SSE response ends after this long (the browser reconnects after ``SSE_RETRY_MS`` and gets
#: the history again), so a service shutting down never waits long for an open dashboard:
#: uvicorn waits for running responses before it exits, unless its ``timeout_graceful_shutdown``
#: is set (then it cancels them after that many seconds)
SSE_LIFETIME_S = 8.0
SSE_RETRY_MS = 500
STATUS_EVERY_S = 0.5
MAX_TRACKS = 10_000
#: the hub keeps channel values of streams with at most this many channels
MAX_PLOTTED_CHANNELS = 256

router = APIRouter(tags=["dashboard"])


# --------------------------------------------------------------------------- the primary feed
class PrimaryEstimate(BaseModel):
    """``<prefix>/<id>/primary``: the operator's model-based detector (g_p against tau_p)."""

    model_config = ConfigDict(extra="ignore")

    k: Annotated[int, Field(ge=0, strict=True)]
    g_p: Annotated[float, Field(allow_inf_nan=False)]
    tau_p: Annotated[float, Field(allow_inf_nan=False)]
    alarm: bool


# --------------------------------------------------------------------------- the hub
@dataclass(eq=False)
class _Track:
    """What the hub keeps about one stream (every field guarded by ``lock``)."""

    history: int
    alarm_history: int
    steps: deque = field(init=False)  # (idx, Rec)
    alarms: deque = field(init=False)  # (idx, Rec)
    primary: deque = field(init=False)  # (idx, (k, g_p, tau_p, alarm))
    n_steps: int = 0
    n_alarms: int = 0
    n_primary: int = 0
    last_alarm_mono: float | None = None
    last_alarm_seq: int | None = None
    last_step_mono: float | None = None
    last_step_alarm: bool = False
    last_primary_alarm_mono: float | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.steps = deque(maxlen=self.history)
        self.alarms = deque(maxlen=self.alarm_history)
        self.primary = deque(maxlen=self.history)


@dataclass
class Cursor:
    """How far one client has read a track (counts of steps, alarms, primary points)."""

    steps: int = 0
    alarms: int = 0
    primary: int = 0


@dataclass
class Batch:
    steps: list = field(default_factory=list)  # Rec, oldest first
    alarms: list = field(default_factory=list)  # Rec, oldest first
    primary: list = field(default_factory=list)  # (k, g_p, tau_p, alarm), oldest first
    steps_skipped: int = 0
    alarms_skipped: int = 0


def _tail(dq: deque, total: int, since: int) -> tuple[list, int]:
    """Entries of ``dq`` (the last ``len(dq)`` of ``total`` appended) after number ``since``,
    oldest first, without their index; and how many of them fell off the deque already."""
    new = total - since
    if new <= 0:
        return [], 0
    have = min(new, len(dq))
    items = [it[1] for it in islice(reversed(dq), have)]
    items.reverse()
    return items, new - have


class DashboardHub:
    """Per-stream recent steps, alarms and primary-detector points for the dashboard.

    Call it with an :class:`~fmguard.runtime.EstimateEvent` (it is a runtime listener); read
    with :meth:`read`. Thread-safe: the worker appends, the event loop reads.
    """

    def __init__(
        self,
        runtime: Runtime,
        *,
        prefix: str = "fmguard",
        history: int = 600,
        alarm_history: int = 5000,
        alarm_hold_s: float = ALARM_HOLD_S,
    ) -> None:
        self.runtime = runtime
        self.prefix = prefix.rstrip("/")
        self.history = history
        self.alarm_history = alarm_history
        self.alarm_hold_s = alarm_hold_s
        self._tracks: dict[str, _Track] = {}
        self._tracks_lock = threading.Lock()
        self._primary_sub: Any = None
        self._primary_session: Any = None
        self.primary_rejected: dict[str, int] = {}
        self.primary_received = 0

    # ------------------------------------------------------------------ lifecycle
    def attach(self) -> DashboardHub:
        self.runtime.add_listener(self)
        self.ensure_primary()
        return self

    def close(self) -> None:
        self.runtime.remove_listener(self)
        sub, self._primary_sub = self._primary_sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # the session is already closed
                pass

    def ensure_primary(self) -> bool:
        """Subscribe to ``<prefix>/*/primary`` on the service's session once it has one."""
        session = getattr(getattr(self.runtime, "sink", None), "session", None)
        if session is None:
            return False
        if self._primary_sub is not None and session is self._primary_session:
            return True
        try:
            self._primary_sub = session.declare_subscriber(
                f"{self.prefix}/*/primary", self._on_primary
            )
            self._primary_session = session
        except Exception:  # a closed session: try again on the next tick
            log.exception("cannot subscribe to %s/*/primary", self.prefix)
            self._primary_sub = None
            return False
        log.info("dashboard subscribed to %s/*/primary", self.prefix)
        return True

    # ------------------------------------------------------------------ writers
    def _track(self, sid: str) -> _Track | None:
        tr = self._tracks.get(sid)
        if tr is None:
            with self._tracks_lock:
                tr = self._tracks.get(sid)
                if tr is None:
                    if len(self._tracks) >= MAX_TRACKS:
                        return None
                    tr = self._tracks[sid] = _Track(self.history, self.alarm_history)
        return tr

    def __call__(self, event: EstimateEvent) -> None:
        """Runtime listener (worker thread): append the step, nothing else."""
        tr = self._track(event.stream)
        if tr is None:
            return
        rec = record(event.seq, event.step)
        now = time.monotonic()
        with tr.lock:
            tr.n_steps += 1
            tr.steps.append((tr.n_steps, rec))
            tr.last_step_mono, tr.last_step_alarm = now, rec.alarm
            if rec.alarm:
                tr.n_alarms += 1
                tr.alarms.append((tr.n_alarms, rec))
                tr.last_alarm_mono = now
                tr.last_alarm_seq = event.seq

    def _reject_primary(self, reason: str) -> None:
        self.primary_rejected[reason] = self.primary_rejected.get(reason, 0) + 1

    def _on_primary(self, sample: Any) -> None:
        """Zenoh callback for ``<prefix>/<id>/primary``: validate, append, never raise."""
        try:
            sid = stream_id(str(sample.key_expr))
            if not sid:
                self._reject_primary("bad_key")
                return
            try:
                p = PrimaryEstimate.model_validate_json(sample.payload.to_bytes())
            except ValidationError:
                self._reject_primary("invalid")
                return
            if sid not in self.runtime.streams:  # another instance's stream, or not yet seen
                self._reject_primary("unknown_stream")
                return
            tr = self._track(sid)
            if tr is None:
                self._reject_primary("too_many_streams")
                return
            with tr.lock:
                tr.n_primary += 1
                tr.primary.append((tr.n_primary, (p.k, p.g_p, p.tau_p, p.alarm)))
                if p.alarm:
                    tr.last_primary_alarm_mono = time.monotonic()
            self.primary_received += 1
        except Exception:  # a Zenoh callback must never raise
            log.exception("primary sample failed")
            self._reject_primary("error")

    # ------------------------------------------------------------------ readers
    def cursor_at_end(self, sid: str, back_steps: int) -> tuple[Cursor, Batch]:
        """A cursor at the end of the track and the last ``back_steps`` steps before it."""
        tr = self._track(sid)
        cur = Cursor()
        if tr is None:
            return cur, Batch()
        with tr.lock:
            cur = Cursor(tr.n_steps, tr.n_alarms, tr.n_primary)
            steps, _ = _tail(tr.steps, tr.n_steps, max(0, tr.n_steps - back_steps))
            first = steps[0].seq if steps else None
            alarms = [r for _, r in tr.alarms if first is not None and r.seq >= first]
            primary, _ = _tail(tr.primary, tr.n_primary, max(0, tr.n_primary - back_steps))
        return cur, Batch(steps=steps, alarms=alarms, primary=primary)

    def read(self, sid: str, cur: Cursor) -> Batch:
        """Everything appended after ``cur`` (which is advanced)."""
        tr = self._tracks.get(sid)
        if tr is None:
            return Batch()
        with tr.lock:
            steps, s_skip = _tail(tr.steps, tr.n_steps, cur.steps)
            alarms, a_skip = _tail(tr.alarms, tr.n_alarms, cur.alarms)
            primary, _ = _tail(tr.primary, tr.n_primary, cur.primary)
            cur.steps, cur.alarms, cur.primary = tr.n_steps, tr.n_alarms, tr.n_primary
        return Batch(steps, alarms, primary, s_skip, a_skip)

    def alarm_state(self, sid: str, now: float | None = None) -> dict[str, Any]:
        """Whether the stream's alarm indicator is on: its latest step alarmed, or one did in
        the last ``alarm_hold_s`` seconds (so a one-step alarm at 50 Hz is seen, and a stream
        that went silent in alarm stays in alarm); ``idle_s``: seconds since its last step."""
        tr = self._tracks.get(sid)
        now = time.monotonic() if now is None else now
        if tr is None:
            return {"alarm_active": False, "last_alarm_k": None, "last_alarm_age_s": None,
                    "idle_s": None, "primary": False, "primary_alarm_active": False}  # fmt: skip
        with tr.lock:
            last, seq, n_p = tr.last_alarm_mono, tr.last_alarm_seq, tr.n_primary
            p_last = tr.last_primary_alarm_mono
            step_t, step_alarm = tr.last_step_mono, tr.last_step_alarm
        age = None if last is None else now - last
        return {
            "alarm_active": step_alarm or (age is not None and age <= self.alarm_hold_s),
            "last_alarm_k": seq,
            "last_alarm_age_s": age,
            "idle_s": None if step_t is None else now - step_t,
            "primary": n_p > 0,
            "primary_alarm_active": p_last is not None and now - p_last <= self.alarm_hold_s,
        }

    def forget_missing(self) -> None:
        """Drop the tracks of streams the runtime no longer has (deleted)."""
        with self._tracks_lock:
            known = self.runtime.streams
            for sid in [s for s in self._tracks if s not in known]:
                del self._tracks[sid]


# --------------------------------------------------------------------------- pure helpers
class Rec(NamedTuple):
    """One published step as the hub keeps it: scalars, plus ``vec`` = [y~, y^, estimate]
    (float32, ``3 m`` values, NaN where there is none) when ``m <= MAX_PLOTTED_CHANNELS``.

    A compact copy, not the :class:`~fmguard.engine.Step`: a step's ``y_hat`` is a view of its
    round's whole batched forecast, which holding the step would keep alive.
    """

    seq: int
    k: int
    phase: str
    g_s: float | None
    tau_s: float | None
    alarm: bool
    missing: bool
    m: int
    vec: np.ndarray | None


def _vec(v: np.ndarray | None, m: int) -> np.ndarray:
    return np.full(m, np.nan) if v is None else v


def record(seq: int, step: Step) -> Rec:
    """The hub's compact copy of one step (worker thread: a few microseconds)."""
    m = 0 if step.y_tilde is None else len(step.y_tilde)
    vec = None
    if 0 < m <= MAX_PLOTTED_CHANNELS:
        parts = (step.y_tilde, _vec(step.y_hat, m), _vec(step.estimate, m))
        with np.errstate(over="ignore"):  # beyond float32's range: inf, drawn as a gap
            vec = np.concatenate(parts).astype(np.float32)
    return Rec(
        seq, step.k, step.phase.value, step.g_s, step.tau_s, bool(step.alarm),
        bool(step.missing), m, vec,
    )  # fmt: skip


def decimate(entries: list, max_points: int) -> list:
    """At most ``max_points`` of ``entries`` (:class:`Rec`, oldest first), order kept.

    Equal buckets, each represented by its step with the largest ``g_s`` (a step with no
    ``g_s``, in warmup, counts as the smallest), so the peaks of the test statistic survive.
    """
    n = len(entries)
    if n <= max_points:
        return list(entries)
    out = []
    for b in range(max_points):
        lo, hi = (b * n) // max_points, ((b + 1) * n) // max_points
        best = max(
            range(lo, hi),
            key=lambda i: -math.inf if entries[i].g_s is None else entries[i].g_s,
        )
        out.append(entries[best])
    return out


def _num(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _chan(v: Any, ch: int) -> float | None:
    if v is None or ch >= len(v):
        return None
    return _num(v[ch])


def point(r: Rec, ch: int) -> dict[str, Any]:
    """One step as the page plots it (``y``/``f``/``e``: channel ``ch`` of y~, y^, estimate)."""
    v, m = r.vec, r.m
    have = v is not None and ch < m
    return {
        "k": r.seq,
        "s": r.k,
        "p": r.phase,
        "g": _num(r.g_s),
        "t": _num(r.tau_s),
        "a": r.alarm,
        "m": r.missing,
        "y": _num(v[ch]) if have else None,
        "f": _num(v[m + ch]) if have else None,
        "e": _num(v[2 * m + ch]) if have else None,
    }


def primary_point(p: tuple[int, float, float, bool]) -> dict[str, Any]:
    k, g_p, tau_p, alarm = p
    return {"k": k, "g": g_p, "t": tau_p, "a": alarm}


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def sse(event: str, data: Any) -> bytes:
    """One Server-Sent Event (strict JSON: NaN/inf become null)."""
    try:
        body = json.dumps(data, separators=(",", ":"), allow_nan=False)
    except ValueError:
        body = json.dumps(_clean(data), separators=(",", ":"), allow_nan=False)
    return f"event: {event}\ndata: {body}\n\n".encode()


# --------------------------------------------------------------------------- wiring
_hub_lock = threading.Lock()


def install(app: Any) -> DashboardHub:
    """The app's hub (``app.state.dashboard_hub``), created and registered with the runtime on
    first use. Routes call it lazily; an app factory may call it right after building the app
    so that history is recorded before the dashboard is first opened."""
    hub = getattr(app.state, "dashboard_hub", None)
    if hub is None:
        with _hub_lock:
            hub = getattr(app.state, "dashboard_hub", None)
            if hub is None:
                settings = getattr(app.state, "settings", None)
                prefix = getattr(settings, "prefix", "fmguard")
                hub = DashboardHub(app.state.runtime, prefix=prefix).attach()
                app.state.dashboard_hub = hub
    return hub


def get_hub(request: Request) -> DashboardHub:
    return install(request.app)


def stream_rows(runtime: Runtime, hub: DashboardHub) -> list[dict[str, Any]]:
    """The stream list: one row per stream (runs in a thread: it takes the runtime lock)."""
    rows = []
    now = time.monotonic()
    with runtime.lock:
        states = sorted(runtime.streams.values(), key=lambda s: s.id)
        for st in states:
            c = st.counters
            online = c["online_steps"]
            rows.append(
                {
                    "id": st.id,
                    "phase": st.det.phase.value,
                    "k": st.det.k,
                    "last_seq": st.last_seq,
                    "channels": st.m,
                    "alarms": c["alarms"],
                    "alarm_rate": (c["online_alarms"] / online) if online else None,
                    "recent_alarm_rate": st.recent_alarm_rate if online else None,
                    "lag_s": st.lag_s,
                    "queued": st.lag_samples,
                    "forecaster": st.forecaster,
                    "last_g_s": st.last_g_s,
                    "tau_s": st.det.tau_s,
                    "calibration_progress": st.det.calibration_progress,
                    "T_c": st.det.config.T_c,
                }
            )
    for row in rows:
        row.update(hub.alarm_state(row["id"], now))
    hub.forget_missing()
    return rows


def _durable_alarms(
    runtime: Runtime, sid: str, since: int, limit: int, ch: int
) -> list[dict[str, Any]]:
    """Alarms from the service's SQLite log (those from before the hub existed)."""
    store = getattr(runtime, "store", None)
    if store is None:
        return []
    try:
        rows, _ = store.alarms(sid, since=since, limit=limit)
    except Exception:
        log.exception("reading the alarm log of %s", sid)
        return []
    return [
        {
            "k": r.k,
            "s": r.step,
            "p": "online",
            "g": _num(r.g_s),
            "t": _num(r.tau_s),
            "a": True,
            "m": False,
            "y": _chan(r.y_tilde, ch),
            "f": _chan(r.y_hat, ch),
            "e": _chan(r.y_hat, ch),  # on an alarm the mitigated estimate is the forecast
            "durable": True,
        }
        for r in rows
    ]


# --------------------------------------------------------------------------- routes
@router.get("/", include_in_schema=False)
@router.get("/dashboard", summary="the operators' dashboard (HTML)")
async def dashboard_page(request: Request) -> FileResponse:
    get_hub(request)  # start recording history as soon as the page is opened
    return FileResponse(
        STATIC_DIR / "index.html",
        media_type="text/html; charset=utf-8",
        headers={"Cache-Control": "no-cache"},
    )


@router.get("/dashboard/static/{name}", include_in_schema=False)
async def dashboard_static(name: str) -> FileResponse:
    media = STATIC_FILES.get(name)
    if media is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no static file {name!r}")
    return FileResponse(STATIC_DIR / name, media_type=media, headers={"Cache-Control": "no-cache"})


@router.get("/events", summary="SSE: the stream list (phase, alarm state, rate, lag)")
async def streams_events(
    request: Request,
    rate: Annotated[float, Query(gt=0, le=10, description="messages per second")] = 2.0,
    lifetime: Annotated[float, Query(ge=1, le=300, description="seconds before reconnect")] = (
        SSE_LIFETIME_S
    ),
) -> StreamingResponse:
    hub = get_hub(request)
    runtime: Runtime = request.app.state.runtime

    async def gen():
        period = 1.0 / rate
        end = time.monotonic() + lifetime
        yield f"retry: {SSE_RETRY_MS}\n\n".encode()
        while True:
            if time.monotonic() >= end:
                yield sse("bye", {"reconnect": True})
                return
            hub.ensure_primary()
            rows = await asyncio.to_thread(stream_rows, runtime, hub)
            yield sse("streams", {"streams": rows, "count": len(rows), "server_time": time.time()})
            await asyncio.sleep(period)
            if await request.is_disconnected():
                return

    return StreamingResponse(gen(), media_type="text/event-stream", headers=SSE_HEADERS)


@router.get("/streams/{sid}/events", summary="SSE: one stream's live view (decimated)")
async def stream_events(
    sid: str,
    request: Request,
    channel: Annotated[int, Query(ge=0, description="channel of y~, y^ and the estimate")] = 0,
    n: Annotated[int, Query(ge=10, le=600, description="steps of history sent first")] = 300,
    rate: Annotated[float, Query(gt=0, le=20, description="updates per second (max)")] = 10.0,
    points: Annotated[int, Query(ge=1, le=500, description="steps per update (max)")] = 10,
    lifetime: Annotated[float, Query(ge=1, le=300, description="seconds before reconnect")] = (
        SSE_LIFETIME_S
    ),
) -> StreamingResponse:
    """Live view of one stream: at most ``rate`` ``update`` messages per second.

    The first message (``history``) holds the last ``n`` steps (decimated to ``n`` points),
    every alarm among them, the primary detector's points and the status. Each ``update`` holds
    at most ``points`` decimated steps (:func:`decimate`), every alarm since the previous one
    (never decimated), new primary points, and the status twice a second. The response ends
    after ``lifetime`` seconds with a ``bye`` message; the browser's EventSource reconnects and
    gets the history again.
    """
    runtime: Runtime = request.app.state.runtime
    try:
        first_status = await asyncio.to_thread(runtime.status, sid)
    except UnknownStream:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown stream {sid!r}") from None
    hub = get_hub(request)
    m = first_status.get("config", {}).get("channels")
    if m is not None and channel >= min(m, MAX_PLOTTED_CHANNELS):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=f"channel {channel} out of range: stream {sid!r} has {m} channel(s)"
            + (f", the dashboard plots the first {MAX_PLOTTED_CHANNELS}" if m > 256 else ""),
        )

    async def gen():
        period = 1.0 / rate
        cur, hist = hub.cursor_at_end(sid, n)
        alarms = [point(r, channel) for r in hist.alarms]
        seen = {a["k"] for a in alarms}
        if hist.steps:
            first_k = hist.steps[0].seq
        else:
            first_k = max(0, (first_status.get("last_seq") or 0) - n)
        logged = await asyncio.to_thread(_durable_alarms, runtime, sid, first_k, n + 16, channel)
        durable = [a for a in logged if a["k"] not in seen]
        yield f"retry: {SSE_RETRY_MS}\n\n".encode()
        yield sse(
            "history",
            {
                "stream": sid,
                "channel": channel,
                "rate": rate,
                "points_max": points,
                "points": [point(r, channel) for r in decimate(hist.steps, n)],
                "alarms": alarms + durable,
                "primary": [primary_point(p) for p in hist.primary],
                "status": first_status,
                "forecasters": list(FORECASTERS),
            },
        )
        next_status = time.monotonic() + STATUS_EVERY_S
        last_sent = time.monotonic()
        end = last_sent + lifetime
        gone = False
        while True:
            await asyncio.sleep(period)
            if await request.is_disconnected():
                return
            if time.monotonic() >= end:
                yield sse("bye", {"reconnect": True})
                return
            b = hub.read(sid, cur)
            msg: dict[str, Any] = {}
            now = time.monotonic()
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
                yield sse("update", msg)
                last_sent = now
            elif now - last_sent >= HEARTBEAT_S:
                yield b": keep-alive\n\n"
                last_sent = now

    return StreamingResponse(gen(), media_type="text/event-stream", headers=SSE_HEADERS)
