"""The dashboard's wire format: what its Server-Sent Events carry (strict JSON, readable keys).

``GET /events``, one ``streams`` message per tick::

    {"streams": [StreamRow, ...], "count": int, "server_time": float}

``GET /streams/{id}/events``: first one ``history`` message, then ``update`` messages::

    history  {"stream", "channel", "rate", "points_max", "points": [Point], "alarms": [Point],
              "primary": [PrimaryPoint], "status": <GET /streams/{id}/status>,
              "forecasters": [str]}
    update   {"points"?, "n"?, "alarms"?, "primary"?, "steps_skipped"?, "alarms_skipped"?,
              "status"?, "alarm_state"?, "gone"?}   (only the keys that have news)

A :class:`Point` is one step of one channel, keyed like the alarm log (``k`` the sample's
sequence number, ``step`` the detector's step); a :class:`PrimaryPoint` is the operator's
``<prefix>/<id>/primary`` message as published. NaN and infinities are sent as ``null``.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any, TypedDict

from sse_starlette import ServerSentEvent

from ..runtime import Runtime
from .hub import DashboardHub, PrimaryEstimate, Rec


class Point(TypedDict, total=False):
    k: int  # sequence number of the sample
    step: int  # the detector's step k (Algorithm 1)
    phase: str  # warmup | calibration | online
    g_s: float | None
    tau_s: float | None
    alarm: bool
    missing: bool  # a gap filled with the forecast
    y: float | None  # y~ (the received measurement), the viewed channel
    y_hat: float | None  # the forecast
    estimate: float | None  # the mitigated estimate
    durable: bool  # from the durable alarm log (before the hub saw it)


class PrimaryPoint(TypedDict):
    k: int
    g_p: float
    tau_p: float
    alarm: bool


def _num(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _chan(v: Any, ch: int) -> float | None:
    if v is None or ch >= len(v):
        return None
    return _num(v[ch])


def point(r: Rec, ch: int) -> Point:
    """One step as the page plots it (``y``/``y_hat``/``estimate``: channel ``ch``)."""
    v, m = r.vec, r.m
    have = v is not None and ch < m
    return {
        "k": r.seq,
        "step": r.k,
        "phase": r.phase,
        "g_s": _num(r.g_s),
        "tau_s": _num(r.tau_s),
        "alarm": r.alarm,
        "missing": r.missing,
        "test": r.test,
        "y": _num(v[ch]) if have else None,
        "y_hat": _num(v[m + ch]) if have else None,
        "estimate": _num(v[2 * m + ch]) if have else None,
    }


def logged_alarm_point(a: Any, ch: int) -> Point:
    """One row of the durable alarm log (:class:`fmguard.store.AlarmRecord`) as a point."""
    return {
        "k": a.k,
        "step": a.step,
        "phase": "online",
        "g_s": _num(a.g_s),
        "tau_s": _num(a.tau_s),
        "alarm": True,
        "missing": False,
        "test": a.test,
        "y": _chan(a.y_tilde, ch),
        "y_hat": _chan(a.y_hat, ch),
        "estimate": _chan(a.y_hat, ch),  # on an alarm the mitigated estimate is the forecast
        "durable": True,
    }


def primary_point(p: PrimaryEstimate) -> PrimaryPoint:
    return {"k": p.k, "g_p": p.g_p, "tau_p": p.tau_p, "alarm": p.alarm}


def stream_rows(runtime: Runtime, hub: DashboardHub) -> list[dict[str, Any]]:
    """The stream list: one row per stream (call it in a thread: it takes the runtime lock)."""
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


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def dumps(data: Any) -> str:
    """Strict JSON (NaN and infinities become null), compact."""
    try:
        return json.dumps(data, separators=(",", ":"), allow_nan=False)
    except ValueError:
        return json.dumps(_clean(data), separators=(",", ":"), allow_nan=False)


def message(event: str, data: Any) -> ServerSentEvent:
    """One Server-Sent Event named ``event`` carrying ``data`` as strict JSON."""
    return ServerSentEvent(data=dumps(data), event=event)
