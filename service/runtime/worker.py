"""The detector runtime: bounded per-stream queues and one micro-batching inference worker.

Data path::

    Zenoh callback --submit()--> per-stream deque (bounded) --run_round()--> decode, sequence
    checks --> engine.step_batch (ONE forecaster call for every stream with a sample) -->
    alarm log commit (SQLite) --> publish alarms / estimates / errors --> listeners

``submit`` only appends raw bytes under a short lock (never the runtime lock), so a slow round
never stalls a Zenoh session. Each round takes the next sample of every stream that has one.

Sequence numbers (``k`` of the payload): a repeated ``k`` is rejected as ``duplicate``, an older
one as ``out_of_order``, except ``k = 0``, which marks a publisher that restarted its sequence
(counted as ``sequence_restarts``; the detector carries on with its buffer and calibration).
A gap of ``G`` missing samples is counted (``gaps``, ``missing``) and handled explicitly: the
last ``min(G, max_gap_fill)`` missing steps are stepped with :meth:`StreamDetector.skip`, so
the forecast stands in and the buffer keeps one value per step
(``max_gap_fill`` defaults to the stream's ``L``: beyond ``L`` forecasts the buffer would hold
nothing but forecasts anyway). Each filled step is published as an estimate with
``"missing": true``.

A full queue rejects the new sample with reason ``queue_full`` (counted, answered on the errors
key): nothing is ever dropped silently. Lag (queued samples, age of the sample being processed)
is in status and metrics.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, Protocol

from ..engine import DetectorError, Phase, Step, StreamDetector, step_batch
from ..forecasters import Forecaster, make_forecaster
from ..payloads import (
    PayloadError,
    decode,
    encode_error,
    encode_estimate,
    encode_estimate_binary,
)
from ..store import AlarmRecord, Store
from .events import EstimateEvent
from .metrics import Metrics, observe_many
from .streams import StreamSpec, StreamState

log = logging.getLogger("fmguard.runtime")


class UnknownStream(KeyError):
    """No stream with this id."""


class Sink(Protocol):
    """Where the runtime publishes (the Zenoh bus; a list in unit tests)."""

    def estimate(self, stream: str, payload: bytes) -> None: ...
    def alarm(self, stream: str, payload: bytes) -> None: ...
    def error(self, stream: str, payload: bytes) -> None: ...
    def forget(self, stream: str) -> None: ...


class _TimedForecaster:
    """Proxy that times each batched call into the forecast-latency histogram."""

    def __init__(self, inner: Forecaster, hist: Any) -> None:
        self.inner = inner
        self.hist = hist
        self.name = inner.name
        self.calls = 0
        self.last_batch = 0
        #: wall time of the most recent calls (seconds), for benchmarks
        self.recent: deque[float] = deque(maxlen=10_000)

    def forecast(self, contexts, horizon: int = 1):
        t0 = time.perf_counter()
        out = self.inner.forecast(contexts, horizon)
        dt = time.perf_counter() - t0
        self.hist.observe(dt)
        self.recent.append(dt)
        self.calls += 1
        self.last_batch = len(contexts)
        return out

    def describe(self) -> dict:
        return self.inner.describe()


class Runtime:
    """All streams of one service and the worker thread that steps them.

    Parameters
    ----------
    store
        durable state (configs, calibrations, alarm log, snapshots); ``None`` keeps nothing.
    sink
        publisher of estimates, alarms and errors; ``None`` publishes nothing.
    forecaster
        default forecaster name for streams that do not choose one.
    forecaster_options
        ``{name: kwargs}`` passed to :func:`make_forecaster`.
    defaults
        :class:`StreamSpec` fields (except ``channels``) for streams first seen on the bus.
    queue_size
        bound of each stream's queue.
    snapshot_interval
        seconds between detector snapshots of a stream that changed.
    snapshots_per_round
        at most this many snapshots are written per round (spreads the cost).
    max_gap_fill
        most missing steps filled with forecasts per gap (``None``: the stream's ``L``).
    estimates_encoding
        ``"json"`` (default) or ``"binary"`` (:func:`fmguard.payloads.encode_estimate_binary`);
        alarms are always JSON.
    batch_wait_s
        when > 0, a round waits up to this long after its oldest sample arrived for every known
        stream to have a sample, so one forecaster call serves them all (worth it when a call
        is expensive, e.g. TimesFM; a silent stream then delays every round by this much).
    """

    def __init__(
        self,
        store: Store | None = None,
        sink: Sink | None = None,
        *,
        forecaster: str = "ar",
        forecaster_options: dict[str, dict[str, Any]] | None = None,
        defaults: dict[str, Any] | None = None,
        queue_size: int = 1024,
        snapshot_interval: float = 5.0,
        snapshots_per_round: int = 4,
        max_gap_fill: int | None = None,
        max_payload_bytes: int = 256 * 1024,
        batch_wait_s: float = 0.0,
        estimates_encoding: str = "json",
    ) -> None:
        self.store = store
        self.sink = sink
        self.default_forecaster = forecaster
        self.forecaster_options = forecaster_options or {}
        self.defaults = dict(defaults or {})
        self.queue_size = queue_size
        self.snapshot_interval = snapshot_interval
        self.snapshots_per_round = snapshots_per_round
        self.max_gap_fill = max_gap_fill
        self.max_payload_bytes = max_payload_bytes
        self.batch_wait_s = batch_wait_s
        if estimates_encoding not in ("json", "binary"):
            raise ValueError(
                f"estimates_encoding must be json or binary, not {estimates_encoding!r}"
            )
        self.estimates_encoding = estimates_encoding
        self.metrics = Metrics()
        #: guards ``streams`` and every detector (worker rounds, API calls, status queries)
        self.lock = threading.RLock()
        self.streams: dict[str, StreamState] = {}
        self.metrics.lag.source = self._lags
        self._forecasters: dict[str, _TimedForecaster] = {}
        # intake: raw samples per stream, guarded by a lock held only for deque operations
        self._intake_lock = threading.Lock()
        self._queues: dict[str, deque] = {}
        self._overflow: list[tuple[str, float]] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listeners: list[Callable[[EstimateEvent], None]] = []
        self._snapshot_due: deque[str] = deque()
        self._snapshot_urgent: deque[str] = deque()
        self._last_sweep = time.monotonic()
        self.rounds = 0
        #: rejections of streams never seen with a valid sample (no state to count them in)
        self._orphan_rejects: dict[str, Counter[str]] = {}
        self.started_at = time.time()
        # test hook: called inside the worker after each alarm commit, before publishing
        self.after_alarm_commit: Callable[[list[AlarmRecord]], None] | None = None

    # ------------------------------------------------------------------ forecasters
    def register_forecaster(self, name: str, forecaster: Forecaster) -> None:
        """Use an already built forecaster for ``name`` (e.g. TimesFM on random weights)."""
        self._forecasters[name] = _TimedForecaster(
            forecaster, self.metrics.forecast_latency.labels(name)
        )

    def forecaster(self, name: str | None = None) -> _TimedForecaster:
        name = name or self.default_forecaster
        f = self._forecasters.get(name)
        if f is None:
            inner = make_forecaster(name, **self.forecaster_options.get(name, {}))
            f = _TimedForecaster(inner, self.metrics.forecast_latency.labels(name))
            self._forecasters[name] = f
        return f

    # ------------------------------------------------------------------ intake (bus threads)
    def submit(
        self,
        stream: str,
        payload: bytes,
        encoding: str,
        attachment: bytes | None = None,
        recv_t: float | None = None,
    ) -> bool:
        """Queue one raw sample; returns False (and counts ``queue_full``) if the queue is full.

        Called from Zenoh callback threads: only deque operations under a short lock.
        """
        recv_t = time.time() if recv_t is None else recv_t
        with self._intake_lock:
            q = self._queues.get(stream)
            if q is None:
                q = self._queues[stream] = deque()
            if len(q) >= self.queue_size:
                self._overflow.append((stream, recv_t))
                ok = False
            else:
                q.append((payload, encoding, attachment, recv_t))
                ok = True
        # appended before the check: a worker that clears the flag after we saw it set still
        # finds this sample in its next round
        if not self._wake.is_set():
            self._wake.set()
        return ok

    def _lags(self) -> list[tuple[str, int, float]]:
        """Per-stream lag for the metrics (read at scrape time, under the lock)."""
        with self.lock:
            return [(s.id, s.lag_samples, s.lag_s) for s in self.streams.values()]

    def pending(self) -> int:
        with self._intake_lock:
            return sum(len(q) for q in self._queues.values()) + len(self._overflow)

    # ------------------------------------------------------------------ listeners
    def add_listener(self, fn: Callable[[EstimateEvent], None]) -> None:
        """Call ``fn(event)`` in the worker thread after every published step (keep it fast)."""
        self._listeners = [*self._listeners, fn]

    def remove_listener(self, fn: Callable[[EstimateEvent], None]) -> None:
        self._listeners = [f for f in self._listeners if f is not fn]

    # ------------------------------------------------------------------ lifecycle
    def restore(self) -> int:
        """Load configs and snapshots from the store; returns the number of streams restored."""
        if self.store is None:
            return 0
        snaps = self.store.snapshots()
        with self.lock:
            for sid, cfg in self.store.streams().items():
                spec = StreamSpec(**cfg)
                st = self._new_state(sid, spec)
                snap = snaps.get(sid)
                if snap is not None:
                    det = StreamDetector.from_state(snap["state"])
                    if det.config == st.det.config:
                        st.det = det
                        st.last_seq = snap["seq"]
                        st.restore_counters(snap["counters"])
                        st.snapshot_seq, st.snapshot_at = snap["seq"], snap["at"]
                        st.snapshot_phase = det.phase.value
                    else:
                        log.warning("stream %s: snapshot config differs, starting fresh", sid)
                log.info(
                    "restored stream %s: phase %s, k=%d, last seq %s, tau_s %s",
                    sid, st.det.phase.value, st.det.k, st.last_seq, st.det.tau_s,
                )  # fmt: skip
            self.metrics.streams.set(len(self.streams))
            return len(self.streams)

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="fmguard-worker", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the worker after its current round and snapshot every changed stream."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        with self.lock:
            self._snapshot([s for s in self.streams.values() if s.dirty])

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                n = self.run_round()
            except Exception:  # a bug must not kill the service: log it, keep serving
                log.exception("inference round failed")
                n = 0
            if n == 0:
                self._wake.wait(0.05)
                self._wake.clear()

    def drain(self, timeout: float = 30.0) -> bool:
        """Wait until every queued sample is processed (tests, benchmarks)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.pending() == 0:
                with self.lock:  # the round that took the last samples has finished
                    return True
            time.sleep(0.005)
        return False

    # ------------------------------------------------------------------ streams (API)
    def _new_state(self, sid: str, spec: StreamSpec) -> StreamState:
        name = spec.forecaster or self.default_forecaster
        self.forecaster(name)  # build it now: an unusable forecaster fails the config
        st = StreamState(sid, spec, name)
        st.rejected.update(self._orphan_rejects.pop(sid, {}))  # rejected before it existed
        m = self.metrics
        st.metrics = m.for_stream(sid)
        self.streams[sid] = st
        return st

    def configure(self, sid: str, spec: StreamSpec) -> tuple[StreamState, bool]:
        """Create or reconfigure a stream; returns ``(state, created)``.

        An unchanged configuration keeps the stream as it is; a changed one restarts its
        detector from warmup (a new ``L``, ``m`` or threshold invalidates buffer and calibration).
        """
        with self.lock:
            old = self.streams.get(sid)
            if old is not None and old.spec == spec:
                return old, False
            st = self._new_state(sid, spec)
            if old is not None:
                st.last_seq = old.last_seq
            if self.store is not None:
                self.store.put_stream(sid, spec.model_dump())
                self._snapshot([st])
            self.metrics.streams.set(len(self.streams))
            return st, old is None

    def recalibrate(self, sid: str) -> StreamState:
        with self.lock:
            st = self.get(sid)
            st.det.recalibrate()
            st.dirty = True
            self._snapshot([st])
            return st

    def delete(self, sid: str) -> None:
        with self.lock:
            self.get(sid)
            del self.streams[sid]
            with self._intake_lock:
                self._queues.pop(sid, None)
            if self.store is not None:
                self.store.delete_stream(sid)
            if self.sink is not None:
                self.sink.forget(sid)
            self.metrics.streams.set(len(self.streams))

    def get(self, sid: str) -> StreamState:
        st = self.streams.get(sid)
        if st is None:
            raise UnknownStream(sid)
        return st

    def status(self, sid: str) -> dict[str, Any]:
        """The status document of ``sid`` (:class:`fmguard.models.StreamStatus`) as a dict."""
        with self.lock:
            st = self.get(sid)
            return st.status(self._forecasters[st.forecaster].describe()).model_dump()

    def list_streams(self) -> list[dict[str, Any]]:
        with self.lock:
            return [
                {
                    "id": s.id,
                    "phase": s.det.phase.value,
                    "k": s.det.k,
                    "channels": s.m,
                    "alarms": s.counters["alarms"],
                    "forecaster": s.forecaster,
                }
                for s in sorted(self.streams.values(), key=lambda s: s.id)
            ]

    # ------------------------------------------------------------------ the round
    def _reject(self, st: StreamState | None, sid: str, reason: str, detail: str, k, out) -> None:
        if st is not None:
            st.rejected[reason] += 1
        else:
            self._orphan_rejects.setdefault(sid, Counter())[reason] += 1
        self.metrics.rejected.labels(sid, reason).inc()
        out.append((sid, encode_error(sid, reason, detail, k)))

    def _default_spec(self, m: int) -> StreamSpec:
        return StreamSpec(channels=m, **self.defaults)

    def _wait_for_batch(self) -> None:
        deadline = None
        while True:
            with self._intake_lock:
                heads = [q[0][3] for q in self._queues.values() if q]
                if not heads or len(heads) == len(self._queues):
                    return
                if deadline is None:
                    deadline = min(heads) + self.batch_wait_s
            if time.time() >= deadline:
                return
            time.sleep(0.0005)

    def run_round(self) -> int:
        """Process the next sample of every stream that has one; returns how many were taken."""
        if self.batch_wait_s > 0:
            self._wait_for_batch()
        with self._intake_lock:
            batch = []
            for sid, q in self._queues.items():
                if q:
                    batch.append((sid, q.popleft(), len(q)))
            overflow, self._overflow = self._overflow, []
        if not batch and not overflow:
            return 0
        t_start = time.perf_counter()
        errors: list[tuple[str, bytes]] = []
        published: list[tuple[StreamState, int, Step, float | None, float]] = []
        alarms: list[AlarmRecord] = []
        with self.lock:
            self.rounds += 1
            groups: dict[str, list[tuple[StreamState, Any, float]]] = {}
            gaps: list[tuple[StreamState, int, int]] = []  # (state, first seq filled, count)
            now = time.time()
            for sid, (payload, enc, att, recv_t), depth in batch:
                st = self.streams.get(sid)
                try:
                    meas = decode(
                        payload, enc, att,
                        m=None if st is None else st.m, max_bytes=self.max_payload_bytes,
                    )  # fmt: skip
                except PayloadError as exc:
                    self._reject(st, sid, exc.reason, exc.detail, exc.k, errors)
                    continue
                if st is None:
                    st = self._new_state(sid, self._default_spec(meas.y.size))
                    if self.store is not None:
                        self.store.put_stream(sid, st.spec.model_dump())
                    self.metrics.streams.set(len(self.streams))
                k = meas.k
                if k == 0 and st.last_seq:
                    # the publisher restarted its sequence: counted, not a gap or a reject
                    st.counters["sequence_restarts"] += 1
                    st.last_seq = None
                if st.last_seq is not None:
                    if k == st.last_seq:
                        self._reject(st, sid, "duplicate", f"k={k} already processed", k, errors)
                        continue
                    if k < st.last_seq:
                        self._reject(
                            st, sid, "out_of_order", f"k={k} after k={st.last_seq}", k, errors
                        )
                        continue
                    G = k - st.last_seq - 1
                    if G > 0:
                        st.counters["gaps"] += 1
                        st.counters["missing"] += G
                        st.metrics.missing.inc(G)
                        fill = min(G, self.max_gap_fill or st.det.config.L)
                        gaps.append((st, k - fill, fill))
                st.last_seq = k
                st.lag_samples = depth
                st.max_queued = max(st.max_queued, depth)
                st.lag_s = now - recv_t
                st.max_lag_s = max(st.max_lag_s, st.lag_s)
                groups.setdefault(st.forecaster, []).append((st, meas, recv_t))

            for sid, _recv in overflow:  # after the batch, which may have created the stream
                self._reject(
                    self.streams.get(sid), sid, "queue_full",
                    f"queue of {self.queue_size} samples is full: the service is behind", None,
                    errors,
                )  # fmt: skip
            if gaps:
                self._fill_gaps(gaps, published)
            for name, items in groups.items():
                pairs = [(st.det, meas.y) for st, meas, _ in items]
                phases = [st.det.phase for st, _, _ in items]
                steps = step_batch(pairs, self.forecaster(name))
                for (st, meas, recv_t), before, step in zip(items, phases, steps, strict=True):
                    if isinstance(step, DetectorError):  # validated above; kept for safety
                        self._reject(st, st.id, "wrong_length", str(step), meas.k, errors)
                        continue
                    self._account(st, step, before, meas.k, meas.t, alarms)
                    published.append((st, meas.k, step, meas.t, recv_t))
            self.metrics.batch_size.observe(len(published))
            # the alarm log is committed before any alarm leaves the process
            if alarms and self.store is not None:
                self.store.add_alarms(alarms)
            if alarms and self.after_alarm_commit is not None:
                self.after_alarm_commit(alarms)
        self._publish(published, errors)
        self.metrics.round_latency.observe(time.perf_counter() - t_start)
        self._snapshot_tick()
        return len(batch) + len(overflow)

    def _fill_gaps(self, gaps, published) -> None:
        """Step the last missing samples of each gap with forecasts (module docstring)."""
        depth = max(n for _, _, n in gaps)
        for j in range(depth):
            by_fc: dict[str, list[tuple[StreamState, int]]] = {}
            for st, first, n in gaps:
                if j < n:
                    by_fc.setdefault(st.forecaster, []).append((st, first + j))
            for name, items in by_fc.items():
                steps = step_batch([(st.det, None) for st, _ in items], self.forecaster(name))
                for (st, seq), step in zip(items, steps, strict=True):
                    if isinstance(step, DetectorError):
                        continue
                    st.counters["filled"] += 1
                    st.dirty = True
                    published.append((st, seq, step, None, None))

    def _account(
        self, st: StreamState, step: Step, before: Phase, seq: int, t: float | None, alarms
    ) -> None:
        c = st.counters
        c["accepted"] += 1
        st.metrics.samples.inc()
        st.dirty = True
        if step.g_s is not None:
            st.last_g_s = step.g_s
        if before is Phase.ONLINE:
            c["online_steps"] += 1
            st.count_alarm_rate(step.alarm)
            if step.alarm:
                c["alarms"] += 1
                c["online_alarms"] += 1
                st.metrics.alarms.inc()
                alarms.append(
                    AlarmRecord(
                        stream=st.id,
                        k=seq,
                        step=step.k,
                        t=t,
                        g_s=float(step.g_s),
                        tau_s=float(step.tau_s),
                        y_tilde=step.y_tilde.tolist(),
                        y_hat=step.y_hat.tolist(),
                        at=time.time(),
                    )  # fmt: skip
                )
        after = st.det.phase
        if after is not before:
            if after is Phase.ONLINE:
                c["calibrations"] += 1
                st.calibrated_at = {"step": st.det.k, "seq": seq, "t": time.time()}
                log.info("stream %s online at k=%d: tau_s=%.4g", st.id, st.det.k, st.det.tau_s)
            self._snapshot_urgent.append(st.id)

    def _publish(self, published, errors) -> None:
        sink = self.sink
        listeners = self._listeners
        for sid, payload in errors:
            if sink is not None:
                self._put(sink.error, sid, payload, "error")
        binary = self.estimates_encoding == "binary"
        encode = encode_estimate_binary if binary else encode_estimate
        latencies: list[float] = []
        for st, seq, step, t, recv_t in published:
            payload = encode(st.id, seq, step, t)
            if sink is not None:
                if step.alarm:
                    alarm = encode_estimate(st.id, seq, step, t) if binary else payload
                    self._put(sink.alarm, st.id, alarm, "alarm")
                self._put(sink.estimate, st.id, payload, "estimate")
            pub_t = time.time()
            if recv_t is not None:
                latencies.append(pub_t - recv_t)
            for fn in listeners:
                try:
                    fn(EstimateEvent(st.id, seq, step, payload, t, recv_t, pub_t))
                except Exception:
                    log.exception("estimate listener failed")
        observe_many(self.metrics.sample_to_publish, latencies)  # one pass per round

    @staticmethod
    def _put(fn, sid: str, payload: bytes, what: str) -> None:
        """Publish; a failure (e.g. the stream's publisher undeclared by a concurrent DELETE, or
        a closed session) is logged, never fatal: alarms are in the durable log already."""
        try:
            fn(sid, payload)
        except Exception as exc:
            level = logging.ERROR if what == "alarm" else logging.WARNING
            log.log(level, "stream %s: publishing its %s failed: %s", sid, what, exc)

    # ------------------------------------------------------------------ snapshots
    def _snapshot(self, states: list[StreamState]) -> None:
        if self.store is None or not states:
            return
        rows = []
        for st in states:
            rows.append((st.id, st.last_seq, st.det.to_state(), st.counters_state()))
        self.store.put_snapshots(rows)
        now = time.time()
        for st in states:
            if st.det.phase is Phase.ONLINE and st.snapshot_phase != Phase.ONLINE.value:
                self.store.add_calibration(
                    st.id, step=st.det.k, seq=st.last_seq, tau_s=float(st.det.tau_s),
                    sigma_hat=st.det.sigma_hat.tolist(),
                )  # fmt: skip
            st.snapshot_seq, st.snapshot_phase, st.snapshot_at = (
                st.last_seq, st.det.phase.value, now,
            )  # fmt: skip
            st.dirty = False

    def _snapshot_tick(self) -> None:
        """Write at most ``snapshots_per_round`` snapshots: phase changes first, then due ones."""
        if self.store is None:
            self._snapshot_urgent.clear()
            return
        now = time.monotonic()
        if not self._snapshot_due and now - self._last_sweep >= self.snapshot_interval:
            self._last_sweep = now
            with self.lock:
                self._snapshot_due.extend(s.id for s in self.streams.values() if s.dirty)
        if not self._snapshot_urgent and not self._snapshot_due:
            return
        with self.lock:
            todo: list[StreamState] = []
            seen: set[str] = set()
            for q in (self._snapshot_urgent, self._snapshot_due):
                while q and len(todo) < self.snapshots_per_round:
                    sid = q.popleft()
                    st = self.streams.get(sid)
                    if st is not None and sid not in seen:
                        seen.add(sid)
                        todo.append(st)
            self._snapshot(todo)
