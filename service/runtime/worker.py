"""The detector runtime: bounded per-stream queues and one micro-batching inference worker.

Data path (one round, :meth:`Runtime.run_round`; each part is a module of its own)::

    Zenoh callback --submit()--> intake (bounded per-stream queues)         intake.py
      --> decode (payloads.decode: the only validation of a sample)       payloads.py
      --> sequence checks, gap plan (sequence())                          sequencing.py
      --> gap fills, then the samples, grouped by forecaster: ONE
          step_batch per forecaster for every stream with a sample        stepping.py
      --> counters, alarm records, rejections (a Ledger)                  accounting.py
      --> alarm log commit (SQLite), then publish errors / alarms /
          estimates and call listeners                                    publishing.py

``submit`` only appends raw bytes under a short lock (never the runtime lock), so a slow round
never stalls a Zenoh session. Each round takes the next sample of every stream that has one.

Sequence numbers (``k`` of the payload, :mod:`fmguard.runtime.sequencing`): a repeated ``k``
is rejected as ``duplicate``, an older one as ``out_of_order``, a jump of more than
``limits.max_jump`` as ``suspected_forgery`` (until ``limits.forgery_resync`` consistent
samples confirm it), except ``k = 0``, which marks a publisher that restarted its sequence
(counted as ``sequence_restarts``; refused with ``allow_restart`` off).
A gap of ``G`` missing samples is counted (``gaps``, ``missing``; samples the stream's queue
shed are counted once, as ``queue_full``, not again as missing) and handled explicitly: the
last ``min(G, max_gap_fill, limits.max_fill_per_round)`` missing steps are stepped with
:meth:`StreamDetector.skip`, so the forecast stands in and the buffer keeps one value per step
(``max_gap_fill`` defaults to the stream's ``L``: beyond ``L`` forecasts the buffer would hold
nothing but forecasts anyway; ``max_fill_per_round`` bounds what one stream's jump costs a
round, which holds the runtime lock). Each filled step is published as an estimate with
``"missing": true``.

Every sample is counted exactly once: accepted (``samples``), or rejected with one reason. A
full queue sheds by ``limits.shed`` (``drop-newest`` or ``drop-oldest``), counted as
``queue_full`` and answered once per stream per round on the errors key. Ids refused before
they have a queue (admission, ``max_streams``, ``new_streams_per_s``) are counted for the
service as a whole (:meth:`Runtime.service_status`, metric label ``stream="*"``), costing
nothing per id. Lag (queued samples, age of the sample being processed) is in status and
metrics. Streams created by the bus (``auto_created``) idle for ``limits.idle_timeout`` are
removed; configured ones never are.
"""

from __future__ import annotations

import gc
import logging
import queue
import re
import threading
import time
from collections import Counter, deque
from typing import Any

from ..engine import DetectorError, Phase, StepFailed, StreamDetector, prefetch
from ..forecasters import Forecaster, make_forecaster
from ..limits import LimitError, Limits, memory_bytes, window_excess
from ..payloads import PayloadError, decode
from ..store import Store
from .accounting import (
    Ledger,
    account_fill,
    account_online,
    account_step,
    count_lag,
    count_rejection,
    count_sequence,
)
from .events import Rejection, StepRecord
from .intake import Intake, QueuedSample, Taken
from .metrics import Metrics, observe_many
from .publishing import Listener, Publisher, Sink
from .sequencing import sequence
from .stepping import Admitted, GapFill, fill_layers, group_by, step_admitted, step_missing
from .streams import StreamSpec, StreamState
from .warmup import warm_up

__all__ = ["Runtime", "Sink", "UnknownStream"]

log = logging.getLogger("fmguard.runtime")


class UnknownStream(KeyError):
    """No stream with this id."""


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

    def forecast(self, contexts, horizon: int = 1, keys=None):
        """The inner forecaster's call, timed; the rows' ``keys`` pass through (``ar`` keeps
        a sliding-window fit per key)."""
        t0 = time.perf_counter()
        out = self.inner.forecast(contexts, horizon, keys=keys)
        dt = time.perf_counter() - t0
        self.hist.observe(dt)
        self.recent.append(dt)
        self.calls += 1
        self.last_batch = len(contexts)
        return out

    def describe(self) -> dict:
        return self.inner.describe()


#: shortest interval between two ``gc.freeze()`` calls of the worker (seconds)
GC_FREEZE_INTERVAL_S = 10.0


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
        at most this many snapshots are written per round (spreads the cost). The periodic
        ones are also paced over 80 % of ``snapshot_interval`` (all the streams that
        changed, taken in one sweep, at an even rate), so a service whose streams came up
        together does not write them in one burst of rounds every interval.
    max_gap_fill
        most missing steps filled with forecasts per gap (``None``: the stream's ``L``).
    estimates_encoding
        ``"json"`` (default) or ``"binary"`` (:func:`fmguard.payloads.encode_estimate_binary`);
        alarms are always JSON.
    estimates_burst_bytes
        after every this many bytes of a round's estimates, a pause of
        :data:`fmguard.runtime.publishing.PAUSE_S` for Zenoh's transmit thread, which would
        otherwise drop what overflows its estimates queue (0: never pause; module
        :mod:`fmguard.runtime.publishing`).
    limits
        :class:`fmguard.limits.Limits` (``None``: the defaults); ``max_payload_bytes``, if
        given, overrides ``limits.max_payload_bytes``.
    admit
        admission of streams first seen on the bus: ``any``, ``configured`` or ``pattern``
        (``None``: ``limits.admit``, else ``any``; the service resolves it with
        :func:`fmguard.limits.admission`).
    batch_wait_s
        when > 0, a round waits up to this long after its oldest sample arrived for every known
        stream to have a sample, so one forecaster call serves them all (worth it when a call
        is expensive, e.g. TimesFM; a silent stream then delays every round by this much).
    prefetch
        forecast the next step of every stream stepped in a round right after the round is
        published (:func:`fmguard.engine.prefetch`), so the next sample's round does not wait
        for its forecaster call (the same forecasts, made earlier; default on).
    calibration_budget_ms
        the worker's time per round for calibration fits (lines 6-7; 0: each fit runs in its
        stream's step, as it did). A fit is the one step of a stream that costs milliseconds
        (a 34-channel stream's 6.3 ms here, against about 20 us for an online step), and
        streams started together complete their windows in the same round: 100 of them
        stalled every stream of the service for 0.6-0.8 s (``benchmarks/calibration_burst.py``).
        With a budget, a completed window's fit is held (:attr:`StreamDetector.hold_calibration`)
        and run after the round's steps, oldest first, while the budget lasts (at least one a
        round, so every stream gets there), and in the worker's idle time between rounds.
        Each stream's thresholds are the same (the fit uses the window's first ``T_c``
        residuals); a deferred stream tests from a few samples later, its samples meanwhile
        treated as calibration samples (line 5), so which sample a stream first tests on
        depends on the worker's load (0 makes it depend on the samples only).
        ``calibrations_waiting`` and ``calibrations_deferred`` in :meth:`service_status`,
        ``/healthz`` and ``/metrics``.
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
        max_payload_bytes: int | None = None,
        batch_wait_s: float = 0.0,
        prefetch: bool = True,
        estimates_encoding: str = "json",
        limits: Limits | None = None,
        admit: str | None = None,
        calibration_budget_ms: float = 5.0,
        estimates_burst_bytes: int = 0,
    ) -> None:
        if not calibration_budget_ms >= 0:
            raise ValueError(f"calibration_budget_ms must be >= 0, got {calibration_budget_ms}")
        self.limits = limits = limits if limits is not None else Limits()
        self.admit = admit or limits.admit or "any"
        if self.admit not in ("any", "configured", "pattern"):
            raise ValueError(f"admit must be any, configured or pattern, not {self.admit!r}")
        if self.admit == "pattern" and not limits.admit_pattern:
            raise ValueError("admit=pattern needs limits.admit_pattern")
        self._admit_re = re.compile(limits.admit_pattern) if limits.admit_pattern else None
        self.store = store
        self.default_forecaster = forecaster
        self.forecaster_options = forecaster_options or {}
        self.defaults = dict(defaults or {})
        self.snapshot_interval = snapshot_interval
        self.snapshots_per_round = snapshots_per_round
        self.max_gap_fill = max_gap_fill
        self.max_payload_bytes = (
            limits.max_payload_bytes if max_payload_bytes is None else max_payload_bytes
        )
        self.batch_wait_s = batch_wait_s
        self.prefetch = prefetch
        self.calibration_budget_s = calibration_budget_ms / 1e3
        #: streams whose calibration fit is held, oldest first, with the round that held it
        self._fits: dict[str, tuple[StreamState, int]] = {}
        #: fits that ran after the round in which their window completed
        self.calibrations_deferred = 0
        #: streams forecast ahead by :meth:`start` (restored streams, before the first sample)
        self.forecasts_ahead_at_start = 0
        #: encodes and puts each round's output on the sink (:attr:`sink`)
        self.publisher = Publisher(sink, estimates_encoding, burst_bytes=estimates_burst_bytes)
        self.metrics = Metrics()
        #: guards ``streams`` and every detector (worker rounds, API calls, status queries)
        self.lock = threading.RLock()
        self.streams: dict[str, StreamState] = {}
        self.metrics.lag.source = self._lags
        self.metrics.recent.source = self._recent_rates
        self._forecasters: dict[str, _TimedForecaster] = {}
        #: raw samples per stream, guarded by a lock of its own held only for deque operations
        self.intake = Intake(queue_size, shed=limits.shed, gate=self._gate)
        #: stream creations left in the token bucket (``new_streams_per_s``), and when filled
        self._tokens = float(limits.new_streams_burst)
        self._tokens_t = time.monotonic()
        #: samples of ids that are not streams, by reason (admission, limits, never valid)
        self.refused: Counter[str] = Counter()
        self.idle_removed = 0
        self._last_idle_sweep = time.monotonic()
        self._last_prune = 0.0
        self._last_gc_freeze = time.monotonic()
        self._writer: threading.Thread | None = None
        self._snap_rows: queue.Queue[list | None] = queue.Queue()
        self._gc_pending = False  # streams changed phase since the last gc.freeze()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listeners: list[Listener] = []
        self._snapshot_due: deque[str] = deque()
        self._snapshot_urgent: deque[str] = deque()
        self._last_sweep = time.monotonic()
        #: the periodic snapshots' pace: due snapshots per second and the allowance so far
        self._snapshot_rate = 0.0
        self._snapshot_allowance = 0.0
        self._last_snapshot_tick = self._last_sweep
        self.rounds = 0
        #: rejections of streams never seen with a valid sample (no state to count them in)
        self._orphan_rejects: dict[str, Counter[str]] = {}
        self.started_at = time.time()

    @property
    def sink(self) -> Sink | None:
        """Where rounds publish; may be set after construction (the service's bus)."""
        return self.publisher.sink

    @sink.setter
    def sink(self, sink: Sink | None) -> None:
        self.publisher.sink = sink

    @property
    def estimates_encoding(self) -> str:
        return self.publisher.encoding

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
        """Queue one raw sample; returns False if it was shed by a full queue (counted as
        ``queue_full``) or refused by the admission gate (counted in :attr:`refused`).

        Called from Zenoh callback threads: only deque operations under a short lock.
        """
        recv_t = time.time() if recv_t is None else recv_t
        ok = self.intake.submit(stream, QueuedSample(payload, encoding, attachment, recv_t))
        # appended before the check: a worker that clears the flag after we saw it set still
        # finds this sample in its next round
        if not self._wake.is_set():
            self._wake.set()
        return ok

    def _lags(self) -> list[tuple[str, int, float]]:
        """Per-stream lag for the metrics (read at scrape time, under the lock)."""
        with self.lock:
            return [(s.id, s.lag_samples, s.lag_s) for s in self.streams.values()]

    def _recent_rates(self) -> list[tuple[str, float, float]]:
        """Per online stream: its recent alarm rate and that rate's bound at alpha_s (read at
        scrape time, under the lock; :meth:`StreamState.recent_rate_bound`)."""
        with self.lock:
            return [
                (s.id, s.recent_alarm_rate, p)
                for s in self.streams.values()
                if (p := s.recent_rate_bound()) is not None
            ]

    def pending(self) -> int:
        return self.intake.pending()

    def _gate(self, sid: str, pending_new: int) -> str | None:
        """Whether an id without a queue may get one (called under the intake lock from a bus
        thread: reads only, never the runtime lock). Streams that exist always may."""
        if sid in self.streams:
            return None
        if self.admit == "configured":
            return "not_admitted"
        if self.admit == "pattern" and not (self._admit_re and self._admit_re.fullmatch(sid)):
            return "not_admitted"
        if len(self.streams) + pending_new >= self.limits.max_streams:
            return "stream_limit"
        now = time.monotonic()
        rate, burst = self.limits.new_streams_per_s, self.limits.new_streams_burst
        self._tokens = min(burst, self._tokens + (now - self._tokens_t) * rate)
        self._tokens_t = now
        if self._tokens < 1.0:
            return "stream_rate"
        self._tokens -= 1.0
        return None

    @property
    def calibrations_waiting(self) -> int:
        """Streams whose calibration fit waits for the budget (``calibration_budget_ms``)."""
        return len(self._fits)

    def service_status(self) -> dict[str, Any]:
        """What the limits cost and refused, for the service as a whole."""
        with self.lock:
            refused = self.refused + self.intake.refused
            mem = sum(s.memory_bytes or 0 for s in self.streams.values())
            shed = sum(s.rejected.get("queue_full", 0) for s in self.streams.values())
            out = {
                "streams": len(self.streams),
                "auto_created": sum(s.auto for s in self.streams.values()),
                "admit": self.admit,
                "refused": dict(sorted(refused.items())),
                "shed": shed,
                "idle_removed": self.idle_removed,
                "calibrations_waiting": self.calibrations_waiting,
                "calibrations_deferred": self.calibrations_deferred,
                "forecasts_ahead_at_start": self.forecasts_ahead_at_start,
                "publish_pauses": self.publisher.pauses,
                "memory_bytes": mem,
                "submitted": self.intake.submitted,
                "limits": self.limits.model_dump(),
            }
        if self.store is not None:
            out["alarm_log"] = self.store.alarm_stats()
        return out

    # ------------------------------------------------------------------ listeners
    def add_listener(self, fn: Listener) -> None:
        """Call ``fn(event)`` in the worker thread after every published step (keep it fast)."""
        self._listeners = [*self._listeners, fn]

    def remove_listener(self, fn: Listener) -> None:
        self._listeners = [f for f in self._listeners if f is not fn]

    # ------------------------------------------------------------------ lifecycle
    def restore(self) -> int:
        """Load configs and snapshots from the store; returns the number of streams restored."""
        if self.store is None:
            return 0
        snaps = self.store.snapshots()
        with self.lock:
            for sid, cfg in self.store.streams().items():
                auto = bool(cfg.pop("_auto", False))
                spec = StreamSpec(**cfg)
                st = self._new_state(sid, spec, check=False)  # restored even if beyond a limit
                st.auto = auto
                st.last_seen = time.monotonic()
                snap = snaps.get(sid)
                if snap is not None:
                    det = StreamDetector.from_state(snap["state"])
                    if det.config == st.det.config:
                        det.stagger = st.det.stagger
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
        # the engine's compiled kernels loaded or compiled now, not in the first online round
        # (a fresh install compiles them in about a second: fmguard.runtime.warmup)
        warm_up()
        if self.prefetch:
            self.forecasts_ahead_at_start = self._prefetch_restored()
        gc.freeze()  # what start-up built (imports, restored streams) is never scanned again
        if self.store is not None and self._writer is None:
            self._writer = threading.Thread(
                target=self._write_snapshots, name="fmguard-snapshots", daemon=True
            )
            self._writer.start()
        self._thread = threading.Thread(target=self._loop, name="fmguard-worker", daemon=True)
        self._thread.start()

    def _prefetch_restored(self) -> int:
        """The next step's forecast of every stream that needs one, before the first sample
        (:meth:`start`, with ``prefetch``); returns how many streams got one.

        After a restart every restored stream's forecaster state is gone (``ar`` keeps its
        fits per stream: the first call refits every row from its window), so the first
        rounds forecast everything from scratch while samples queue behind them: measured at
        S = 100 x 34 at 50 Hz (``benchmarks/round_trace.py``), the first three rounds took 16,
        34 and 13 ms and the oldest samples they took were 31 ms old, the largest lag of
        the run (5 ms in the 30 s after them). Forecast here, those rounds use the forecasts
        made ahead and the next ones update the fits. The same forecasts as the first step
        would make (the buffers are unchanged until then; :func:`fmguard.engine.prefetch`).

        A keyed forecaster is called twice: ``ar`` gives a series its sliding-window state
        the second time it sees it at one length (its warm-up rule, a growing context is not
        worth state), so after one call the first round's forecast ahead would still refit
        every row; after two it updates them."""
        with self.lock:
            states = [st for st in self.streams.values() if st.det.needs_forecast]
            done = self._forecast_ahead(states, keyed_twice=True)
        if done:
            log.info("forecast ahead for %d restored stream(s)", done)
        return done

    def _write_snapshots(self) -> None:
        """The snapshot writer: the periodic snapshots' SQLite writes, off the worker (a
        commit and its WAL checkpoint took up to ~100 ms at S=100, the p99 of
        sample-to-publish when the worker did them). ``None`` stops it."""
        while True:
            rows = self._snap_rows.get()
            try:
                if rows is None:
                    return
                assert self.store is not None  # the writer runs only with a store
                self.store.put_snapshots(rows)
            except Exception:  # a failed write must not stop the next ones
                log.exception("snapshot write failed")
            finally:
                self._snap_rows.task_done()

    def flush_snapshots(self) -> None:
        """Wait until the snapshot writer has written everything handed to it."""
        if self._writer is not None:
            self._snap_rows.join()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the worker after its current round and snapshot every changed stream."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        with self.lock:
            self._snapshot([s for s in self.streams.values() if s.dirty])
        if self._writer is not None:
            self._snap_rows.put(None)
            self._writer.join(timeout)
            self._writer = None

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
    def check_limits(self, spec: StreamSpec, *, new: bool = True) -> None:
        """Raise :class:`LimitError` if ``spec`` (a new stream when ``new``) exceeds a limit."""
        lim = self.limits
        if spec.channels > lim.max_channels:
            raise LimitError(
                f"channels={spec.channels} exceeds this service's limit {lim.max_channels} "
                "(--max-channels)"
            )
        if (why := window_excess(spec, lim)) is not None:
            raise LimitError(why)
        if new and len(self.streams) >= lim.max_streams:
            raise LimitError(f"{len(self.streams)} streams: the limit is {lim.max_streams}")

    def _new_state(self, sid: str, spec: StreamSpec, *, check: bool = True) -> StreamState:
        if check:
            self.check_limits(spec, new=sid not in self.streams)
        name = spec.forecaster or self.default_forecaster
        self.forecaster(name)  # build it now: an unusable forecaster fails the config
        st = StreamState(sid, spec, name)
        st.rejected.update(self._orphan_rejects.pop(sid, {}))  # rejected before it existed
        cfg = st.det.config
        st.memory_bytes = memory_bytes(
            cfg.m, cfg.L, cfg.calibration_length, history=cfg.replay_history,
            queue_size=self.intake.queue_size,
            parity_learn=cfg.parity_learn if "parity" in cfg.test_names else 0,
            horizon=cfg.horizon if "horizon" in cfg.test_names else 0,
        )  # fmt: skip
        m = self.metrics
        st.metrics = m.for_stream(sid)
        self.streams[sid] = st
        self.intake.settle(sid)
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
            st.last_seen = time.monotonic()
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

    def delete(self, sid: str, *, idle: bool = False) -> None:
        """Remove stream ``sid`` (``idle``: the housekeeping's removal of an idle
        auto-created stream, counted in ``idle_removed`` before the stream goes, so that
        whoever sees it gone sees it counted)."""
        with self.lock:
            self.get(sid)
            if idle:
                self.idle_removed += 1
            del self.streams[sid]
            self.intake.forget(sid)
            if self.store is not None:
                self.flush_snapshots()  # a queued snapshot must not bring the stream back
                self.store.delete_stream(sid)
            if self.sink is not None:
                self.sink.forget(sid)
            self.metrics.forget(sid)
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
            doc = st.status(self._forecasters[st.forecaster].describe()).model_dump()
        if self.store is not None:  # how much of the alarm log is this stream's
            doc["alarm_log"] = self.store.alarm_stats(sid)
        return doc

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
    def run_round(self) -> int:
        """Process the next sample of every stream that has one; returns how many were taken.

        intake -> decode and sequence checks (:meth:`_admit`) -> gap fills (:meth:`_fill`) ->
        one step per sample, one forecaster call per forecaster (:meth:`_step`) -> alarm log
        commit -> publish -> snapshots.
        """
        if self.batch_wait_s > 0:
            self._wait_for_batch()
        taken, shed = self.intake.take()
        if not taken and not shed:
            fitted = self._idle_fits() if self._fits else 0
            self._snapshot_tick()  # a stream that went quiet is snapshotted all the same
            self._housekeeping()
            return fitted  # more than 0: the worker comes back at once
        t_start = time.perf_counter()
        ledger = Ledger()
        with self.lock:
            self.rounds += 1
            for sid, n in shed.items():  # shed before the heads taken now were queued
                st = self.streams.get(sid)
                if st is not None:
                    st.shed_pending += n
            admitted, gaps = self._admit(taken, ledger, now=time.time())
            for sid, n in shed.items():  # after admission, which may have created the stream
                detail = (
                    f"{n} sample(s) shed ({self.intake.shed}): the queue of "
                    f"{self.intake.queue_size} samples is full, the service is behind"
                )
                self._reject(
                    self.streams.get(sid), Rejection(sid, "queue_full", detail, count=n), ledger
                )
            for item in taken:  # ids that did not become streams keep no queue
                if item.stream not in self.streams and self.intake.forget_if_empty(item.stream):
                    self.refused.update(self._orphan_rejects.pop(item.stream, {}))
            self._hold_calibrations(admitted)
            self._fill(gaps, ledger)
            self._step(admitted, ledger)
            if self._fits:
                self._fit_calibrations(ledger, time.time())
            self.metrics.batch_size.observe(len(ledger.records))
            # the alarm log is committed before any alarm leaves the process
            if self.store is not None and (ledger.alarms or ledger.alarm_updates):
                ids = self.store.add_alarms(ledger.alarms, ledger.alarm_updates)
                for st, row in zip(ledger.run_states, ids, strict=True):
                    if st.alarm_run is not None:
                        st.alarm_run[0] = row
            self._snapshot_urgent.extend(ledger.phase_changes)
            self._gc_pending |= bool(ledger.phase_changes)
        latencies = self.publisher.publish(ledger.records, ledger.rejections, self._listeners)
        observe_many(self.metrics.sample_to_publish, latencies)  # one pass per round
        self.metrics.round_latency.observe(time.perf_counter() - t_start)
        if self.prefetch:
            self._prefetch(admitted, gaps)
        self._snapshot_tick()
        self._housekeeping()
        return len(taken) + sum(shed.values())

    def _freeze_gc(self, now: float) -> None:
        """Move every live object to the collector's permanent generation (``gc.freeze``).

        A stream's learned state (calibration, tests, buffers) is long-lived; left in the
        collected generations, every full collection scans it with the rest of the process
        (measured at S=100 x 34: three gen-2 collections of 64-101 ms in 20 s, the p99 of
        sample-to-publish). Frozen after start-up and, at most every
        ``GC_FREEZE_INTERVAL_S``, after streams changed phase; what a deleted stream leaves
        in the frozen set is freed by reference counting (the engine builds no cycles)."""
        gc.collect()
        gc.freeze()
        self._last_gc_freeze = now
        self._gc_pending = False

    def _housekeeping(self) -> None:
        """Once a second: remove auto-created streams idle for ``limits.idle_timeout``; once a
        minute: prune the alarm log by age and rows."""
        now = time.monotonic()
        if now - self._last_idle_sweep < 1.0:
            return
        self._last_idle_sweep = now
        if self._gc_pending and now - self._last_gc_freeze >= GC_FREEZE_INTERVAL_S:
            self._freeze_gc(now)
        timeout = self.limits.idle_timeout
        if timeout > 0:
            with self.lock:
                idle = [
                    s.id for s in self.streams.values()
                    if s.auto and now - s.last_seen > timeout and not self.intake.queued(s.id)
                ]  # fmt: skip
            for sid in idle:
                log.info("stream %s: idle for %.0f s, removed (auto-created)", sid, timeout)
                try:
                    self.delete(sid, idle=True)
                except UnknownStream:
                    pass
        lim = self.limits
        if self.store is not None and now - self._last_prune >= 60.0:
            self._last_prune = now
            n = self.store.prune_alarms(
                max_age_s=lim.alarm_retention_days * 86400.0, max_rows=lim.alarm_retention_rows
            )
            if n:
                log.info("alarm log: %d run(s) pruned (retention)", n)

    def _admit(
        self, taken: list[Taken], ledger: Ledger, *, now: float
    ) -> tuple[list[Admitted], list[GapFill]]:
        """Decode each sample (its only validation) and check its sequence number; a stream
        first seen with a valid sample is created. Returns the samples to step and the gaps
        to fill before them."""
        admitted: list[Admitted] = []
        gaps: list[GapFill] = []
        lim = self.limits
        mono = time.monotonic()
        for item in taken:
            sid, s = item.stream, item.sample
            st = self.streams.get(sid)
            if st is not None:
                st.last_seen = mono
            try:
                meas = decode(
                    s.payload, s.encoding, s.attachment,
                    m=None if st is None else st.m, max_bytes=self.max_payload_bytes,
                    max_channels=lim.max_channels,
                )  # fmt: skip
            except PayloadError as exc:
                self._reject(st, Rejection(sid, exc.reason, exc.detail, exc.k), ledger)
                continue
            if st is None:
                try:
                    st = self._new_state(sid, self._default_spec(meas.y.size))
                except LimitError as exc:
                    self._reject(None, Rejection(sid, "stream_limit", str(exc), meas.k), ledger)
                    continue
                st.auto, st.last_seen = True, mono
                if self.store is not None:
                    self.store.put_stream(sid, {**st.spec.model_dump(), "_auto": True})
                self.metrics.streams.set(len(self.streams))
            last = st.last_seq
            if last is not None and meas.k == last + 1 and st.shed_pending >= 0:
                # the steady state: the next sample in sequence. sequence() says ACCEPT here
                # (no restart, duplicate, jump or gap) and count_sequence() then only ends a
                # jump run and moves last_seq: the same, without the decision object
                st.jump_run = None
                st.last_seq = meas.k
                count_lag(st, item.depth, now - s.recv_t)
                admitted.append(Admitted(st, meas, s.recv_t))
                continue
            d = sequence(
                last, meas.k,
                max_fill=min(self.max_gap_fill or st.det.config.L, lim.max_fill_per_round),
                max_jump=lim.max_jump, resync=lim.forgery_resync, run=st.jump_run,
                allow_restart=lim.allow_restart, shed=st.shed_pending,
            )  # fmt: skip
            if not d.accepted:
                if d.verdict.value == "suspected_forgery":
                    st.jump_run = d.run
                self._reject(st, Rejection(sid, d.verdict.value, d.detail, meas.k), ledger)
                continue
            count_sequence(st, d)
            if d.fill:
                gaps.append(GapFill(st, d.first_filled, d.fill))
            count_lag(st, item.depth, now - s.recv_t)
            admitted.append(Admitted(st, meas, s.recv_t))
        return admitted, gaps

    def _hold_calibrations(self, admitted: list[Admitted]) -> None:
        """Hold the fit of every window this round's samples complete (with a budget:
        ``calibration_budget_ms`` of the constructor); :meth:`_fit_calibrations` runs them."""
        if not self.calibration_budget_s:
            return
        held = False
        for a in admitted:
            det = a.state.det
            if not det.hold_calibration and det.calibration_due:
                det.hold_calibration = held = True
                self._fits[a.state.id] = (a.state, self.rounds)
        if held:
            self.metrics.calibrations_waiting.set(len(self._fits))

    def _fit_calibrations(self, ledger: Ledger, now: float, *, idle: bool = False) -> int:
        """The held fits, oldest first, while the round's budget lasts (at least one);
        returns how many ran."""
        t0 = time.perf_counter()
        fitted = 0
        while self._fits and (not fitted or time.perf_counter() - t0 < self.calibration_budget_s):
            sid = next(iter(self._fits))
            st, held_in = self._fits.pop(sid)
            if self.streams.get(sid) is not st:  # deleted or replaced since
                continue
            det = st.det
            det.hold_calibration = False
            if not det.fit_calibration():  # its step failed, or it was recalibrated
                continue
            fitted += 1
            if idle or held_in != self.rounds:
                self.calibrations_deferred += 1
                self.metrics.calibrations_deferred.inc()
            if det.phase is Phase.ONLINE:  # (not where calibration found it ill-conditioned)
                account_online(st, st.last_seq, now=now)
                ledger.phase_changes.append(sid)
            st.dirty = True
        self.metrics.calibrations_waiting.set(len(self._fits))
        return fitted

    def _idle_fits(self) -> int:
        """Held fits in the worker's idle time (no sample queued), within one budget."""
        ledger = Ledger()
        with self.lock:
            fitted = self._fit_calibrations(ledger, time.time(), idle=True)
            self._snapshot_urgent.extend(ledger.phase_changes)
            self._gc_pending |= bool(ledger.phase_changes)
        return fitted

    def _fill(self, gaps: list[GapFill], ledger: Ledger) -> None:
        """Step the last missing samples of each gap with forecasts (module docstring)."""
        for layer in fill_layers(gaps):
            for name, items in group_by(layer, lambda item: item[0].forecaster).items():
                for st, seq, step in step_missing(items, self.forecaster(name)):
                    if isinstance(step, StepFailed):  # a defect: logged, the gap not filled
                        log.error("stream %s: filling k=%s failed", st.id, seq,
                                  exc_info=step.__cause__)  # fmt: skip
                    if isinstance(step, DetectorError):  # a non-finite forecast: not filled
                        continue
                    account_fill(st, StepRecord(st.id, seq, None, None, step), ledger)

    def _step(self, admitted: list[Admitted], ledger: Ledger) -> None:
        """One step of every admitted sample: one forecaster call per forecaster."""
        for name, items in group_by(admitted, lambda a: a.state.forecaster).items():
            results = step_admitted(items, self.forecaster(name))
            now = time.time()
            for a, before, step in results:
                st, meas = a.state, a.meas
                if isinstance(step, StepFailed):  # a defect: logged, this sample answered
                    log.error("stream %s: the step of k=%s failed", st.id, meas.k,
                              exc_info=step.__cause__)  # fmt: skip
                    self._reject(st, Rejection(st.id, "step_failed", str(step), meas.k), ledger)
                    continue
                if isinstance(step, DetectorError):  # decoded samples are valid: the forecast
                    rej = Rejection(st.id, "forecast_failed", str(step), meas.k)
                    self._reject(st, rej, ledger)
                    continue
                rec = StepRecord(st.id, meas.k, meas.t, a.recv_t, step)
                account_step(st, rec, before, ledger, now=now)

    def _prefetch(self, admitted: list[Admitted], gaps: list[GapFill]) -> None:
        """The next step's forecast of every stream stepped this round, now (one forecaster
        call per forecaster; ``prefetch`` of the constructor). A failure costs nothing but
        the head start: the step forecasts again."""
        states = {a.state.id: a.state for a in admitted}
        states.update((g.state.id, g.state) for g in gaps)
        with self.lock:
            self._forecast_ahead([st for sid, st in states.items() if self.streams.get(sid) is st])

    def _forecast_ahead(self, states: list[StreamState], *, keyed_twice: bool = False) -> int:
        """:func:`fmguard.engine.prefetch` of ``states``' detectors, one call per forecaster
        (twice for a keyed one with ``keyed_twice``: :meth:`_prefetch_restored`); returns how
        many got a forecast. The caller holds the lock. A failure costs nothing but the head
        start: the step forecasts (and reports) it again."""
        done = 0
        for name, group in group_by(states, lambda st: st.forecaster).items():
            fc = self.forecaster(name)
            dets = [st.det for st in group]
            try:
                if keyed_twice and getattr(fc.inner, "keyed", False):
                    prefetch(dets, fc)
                done += prefetch(dets, fc)
            except Exception:
                log.exception("forecasting ahead with %s failed", name)
        return done

    def _reject(self, st: StreamState | None, rej: Rejection, ledger: Ledger) -> None:
        """Count a rejection in its stream (or, for a stream never seen with a valid sample,
        until it is created) and queue its answer on the errors key."""
        if st is not None:
            count_rejection(st.rejected, self.metrics, rej, ledger)
        else:  # an id with a queue (admitted) but no stream yet: one label for all such ids
            rejected = self._orphan_rejects.setdefault(rej.stream, Counter())
            count_rejection(rejected, self.metrics, rej, ledger, label="*")

    def _default_spec(self, m: int) -> StreamSpec:
        spec = StreamSpec(channels=m, **self.defaults)
        self.check_limits(spec, new=False)
        return spec

    def _wait_for_batch(self) -> None:
        """Wait up to ``batch_wait_s`` after the oldest queued sample for every known stream to
        have one (constructor docstring)."""
        deadline = None
        while True:
            heads, known = self.intake.heads()
            if not heads or len(heads) == known:
                return
            if deadline is None:
                deadline = min(heads) + self.batch_wait_s
            if time.time() >= deadline:
                return
            time.sleep(0.0005)

    # ------------------------------------------------------------------ snapshots
    def _snapshot(self, states: list[StreamState], *, background: bool = False) -> None:
        """Snapshot ``states`` now (their state is taken in this thread); with ``background``
        the write goes to the snapshot writer (:meth:`_write_snapshots`), else it is done
        before returning."""
        if self.store is None or not states:
            return
        rows = []
        for st in states:
            rows.append((st.id, st.last_seq, st.det.to_state(), st.counters_state()))
        if background and self._writer is not None:
            self._snap_rows.put(rows)
        else:
            self.flush_snapshots()  # in order: what the writer holds goes first
            self.store.put_snapshots(rows)
        now = time.time()
        for st in states:
            if st.det.phase is Phase.ONLINE and st.snapshot_phase != Phase.ONLINE.value:
                assert st.det.tau_s is not None and st.det.sigma_hat is not None  # online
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
        elapsed, self._last_snapshot_tick = now - self._last_snapshot_tick, now
        if not self._snapshot_due and now - self._last_sweep >= self.snapshot_interval:
            self._last_sweep = now
            with self.lock:
                self._snapshot_due.extend(s.id for s in self.streams.values() if s.dirty)
            # paced over 80 % of the interval, so the next sweep finds the queue empty
            self._snapshot_rate = len(self._snapshot_due) / (0.8 * self.snapshot_interval)
            self._snapshot_allowance = 1.0
        if not self._snapshot_urgent and not self._snapshot_due:
            return
        self._snapshot_allowance = min(
            self._snapshot_allowance + elapsed * self._snapshot_rate, self.snapshots_per_round
        )
        with self.lock:
            todo: list[StreamState] = []
            seen: set[str] = set()
            for q in (self._snapshot_urgent, self._snapshot_due):
                paced = q is self._snapshot_due
                while q and len(todo) < self.snapshots_per_round:
                    if paced and self._snapshot_allowance < 1.0:
                        break
                    self._snapshot_allowance -= paced
                    sid = q.popleft()
                    st = self.streams.get(sid)
                    if st is not None and sid not in seen:
                        seen.add(sid)
                        todo.append(st)
            self._snapshot(todo, background=True)
