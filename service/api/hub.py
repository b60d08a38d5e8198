"""The dashboard hub: in-process fan-out of per-step results to the dashboard's feeds.

A :class:`DashboardHub` is a listener of the service's runtime
(:meth:`fmguard.runtime.Runtime.add_listener`, called in the inference worker thread after each
step is published) and a consumer of the operator's primary-detector feed (handed to it as a
plain callback, :meth:`DashboardHub.on_primary`, by :meth:`fmguard.bus.Bus.subscribe_primary`:
the hub does no Zenoh I/O). Per stream it keeps the last ``history`` steps and, separately, the
last ``alarm_history`` alarms, in bounded deques: an append under a short lock, nothing else, so
the worker is never held up. Each feed reads with a :class:`Cursor` on its own clock
(:meth:`DashboardHub.read`), so the per-client push rate is bounded whatever the stream's rate.

Decimation (:func:`decimate`): above ``points`` new steps per update the steps are cut into
``points`` equal buckets, each represented by its step with the largest ``g_s``, so peaks of the
test statistic are never hidden. Alarms are never decimated: a read returns every alarm since
the cursor, in full; a reader more than ``alarm_history`` alarms behind is told how many it
missed (``alarms_skipped``) rather than given a silently thinned view.

The app's lifespan (:func:`fmguard.api.main.create_app`) creates the hub, registers it with the
runtime and subscribes it to the primary feed on start, and undoes both on stop.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from itertools import islice
from typing import Annotated, Any, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..engine import Step
from ..runtime import EstimateEvent, Runtime

log = logging.getLogger("fmguard.dashboard")

#: an alarm keeps the stream's indicator on for this long (a single alarm at 50 Hz lasts 20 ms)
ALARM_HOLD_S = 5.0
MAX_TRACKS = 10_000
#: the hub keeps channel values of streams with at most this many channels
MAX_PLOTTED_CHANNELS = 256


class PrimaryEstimate(BaseModel):
    """``<prefix>/<id>/primary``: the operator's model-based detector (g_p against tau_p)."""

    model_config = ConfigDict(extra="ignore")

    k: Annotated[int, Field(ge=0, strict=True)]
    g_p: Annotated[float, Field(allow_inf_nan=False)]
    tau_p: Annotated[float, Field(allow_inf_nan=False)]
    alarm: bool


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
    test: str | None = None  # the tests that fired (Step.test)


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
        bool(step.missing), m, vec, step.test,
    )  # fmt: skip


def decimate(entries: list[Rec], max_points: int) -> list[Rec]:
    """At most ``max_points`` of ``entries`` (oldest first), order kept.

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


@dataclass(eq=False)
class _Track:
    """What the hub keeps about one stream (every field guarded by ``lock``)."""

    history: int
    alarm_history: int
    steps: deque = field(init=False)  # (idx, Rec)
    alarms: deque = field(init=False)  # (idx, Rec)
    primary: deque = field(init=False)  # (idx, PrimaryEstimate)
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
    """How far one reader has read a track (counts of steps, alarms, primary points)."""

    steps: int = 0
    alarms: int = 0
    primary: int = 0


@dataclass
class Batch:
    steps: list[Rec] = field(default_factory=list)  # oldest first
    alarms: list[Rec] = field(default_factory=list)  # oldest first, never decimated
    primary: list[PrimaryEstimate] = field(default_factory=list)  # oldest first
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

    Write by calling it with an :class:`~fmguard.runtime.EstimateEvent` (it is a runtime
    listener) and through :meth:`on_primary`; read with :meth:`cursor_at_end` and :meth:`read`.
    Thread-safe: the worker and the bus append, the event loop reads.
    """

    def __init__(
        self,
        runtime: Runtime,
        *,
        history: int = 600,
        alarm_history: int = 5000,
        alarm_hold_s: float = ALARM_HOLD_S,
    ) -> None:
        self.runtime = runtime
        self.history = history
        self.alarm_history = alarm_history
        self.alarm_hold_s = alarm_hold_s
        self._tracks: dict[str, _Track] = {}
        self._tracks_lock = threading.Lock()
        self.primary_rejected: dict[str, int] = {}
        self.primary_received = 0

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

    def on_primary(self, sid: str, payload: bytes) -> None:
        """One ``<prefix>/<sid>/primary`` payload: validate, append; counts rejections by
        reason in :attr:`primary_rejected` (``invalid``, ``unknown_stream``: another instance's
        stream or one not seen yet, ``too_many_streams``), never raises."""
        try:
            p = PrimaryEstimate.model_validate_json(payload)
        except ValidationError:
            self._reject_primary("invalid")
            return
        if sid not in self.runtime.streams:
            self._reject_primary("unknown_stream")
            return
        tr = self._track(sid)
        if tr is None:
            self._reject_primary("too_many_streams")
            return
        with tr.lock:
            tr.n_primary += 1
            tr.primary.append((tr.n_primary, p))
            if p.alarm:
                tr.last_primary_alarm_mono = time.monotonic()
        self.primary_received += 1

    # ------------------------------------------------------------------ readers
    def cursor_at_end(self, sid: str, back_steps: int) -> tuple[Cursor, Batch]:
        """A cursor at the end of the track and the last ``back_steps`` steps before it (with
        every alarm and primary point among them)."""
        tr = self._track(sid)
        if tr is None:
            return Cursor(), Batch()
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
