"""The Zenoh shell of the service: one subscriber, per-stream publishers, a status queryable.

Intake: the subscriber hands samples to a Zenoh FIFO channel (``intake_channel`` samples,
held by Zenoh outside the interpreter) that a thread of its own drains in batches into the
runtime's per-stream queues (``intake_channel=0``: a callback per sample, as before).

Keys (``prefix`` defaults to ``fmguard``)::

    <prefix>/<id>/measurements   in   samples (see fmguard.payloads); --keys narrows/splits it
    <prefix>/<id>/estimates      out  every step (JSON, or binary with estimates_encoding;
                                      congestion control DROP, priority DATA_LOW)
    <prefix>/<id>/alarms         out  every alarm (JSON, BLOCK, priority DATA_HIGH, express)
    <prefix>/<id>/errors         out  every rejected sample with its reason (JSON, BLOCK);
                                      a stream's shed samples answered once per round
    <prefix>/<id>/status         queryable: the same document as GET /streams/{id}/status
    <prefix>/<id>/primary        in   the operator's primary detector, for the dashboard
                                      (:meth:`Bus.subscribe_primary`)

The stream id is the chunk before ``measurements``. Pitfalls handled here (field notes, sec. 4):
the sample callback only enqueues (``Runtime.submit``); so does the queryable callback, and a
thread of its own answers (a status reply waits for the runtime lock, which must never stall a
Zenoh callback), each query inside ``with query:`` so it is released at once; every
publisher sets its encoding; the session is closed by its owner.

Slow subscribers (field notes, sec. 7: a BLOCK publisher waits for its slowest subscriber, and
one taking 10 ms a sample pushed other streams' p99 to 4.8 s):

* estimates are DROP by default (``estimates_block=True`` restores BLOCK): a subscriber that
  cannot keep up loses estimates, the service does not wait for it. They go at priority
  DATA_LOW, in a queue of their own, so they never wait behind alarms either;
* alarms and errors are BLOCK, but never put from the worker: :meth:`Bus.alarm` and
  :meth:`Bus.error` only enqueue to an *outbox* (bounded, ``outbox_size``) that a thread of
  its own drains. A put slower than ``block_timeout_s`` is counted in :attr:`Bus.slow_puts`; an
  outbox that is full drops the message, counted in :attr:`Bus.dropped` (alarms are in the
  durable log before they are enqueued). Zenoh itself bounds a BLOCK put by
  ``transport/link/tx/queue/congestion_control/block/wait_before_close`` (5 s by default,
  after which it closes the transport).
* errors of ids that are not streams are put without declaring a publisher (no per-id state).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .keys import check_stream_id, stream_id, stream_key
from .payloads import JSON_ENCODING
from .runtime import Runtime, UnknownStream

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("fmguard.bus")


class Bus:
    """Connects a :class:`Runtime` to a Zenoh session (the session's owner closes it)."""

    def __init__(
        self,
        session: zenoh.Session,
        runtime: Runtime,
        *,
        prefix: str = "fmguard",
        keys: str | None = None,
        estimates_block: bool = False,
        estimates_encoding: str = "json",
        block_timeout_s: float = 1.0,
        outbox_size: int = 10_000,
        intake_channel: int = 65_536,
    ) -> None:
        import zenoh

        self._z = zenoh
        self.session = session
        self.runtime = runtime
        self.prefix = prefix.rstrip("/")
        self.keys = keys or stream_key(self.prefix, "*", "measurements")
        self._cc_estimates = (
            zenoh.CongestionControl.BLOCK if estimates_block else zenoh.CongestionControl.DROP
        )
        self._estimates_encoding = (
            zenoh.Encoding.APPLICATION_OCTET_STREAM
            if estimates_encoding == "binary"
            else zenoh.Encoding.APPLICATION_JSON
        )
        self._pubs: dict[tuple[str, str], Any] = {}
        self._pub_lock = threading.Lock()
        self._sub = None
        self._queryable = None
        self._query_thread: threading.Thread | None = None
        self._queries: queue.Queue = queue.Queue()  # the queryable callback only enqueues
        self._primary_subs: list[Any] = []
        self.bad_keys = 0
        self.primary_errors = 0
        self.block_timeout_s = block_timeout_s
        #: samples Zenoh holds for the intake thread (0: a callback per sample instead)
        self.intake_channel = intake_channel
        self._intake_thread: threading.Thread | None = None
        #: alarms and errors waiting for their BLOCK put (the worker never waits for one)
        self._outbox: queue.Queue = queue.Queue(maxsize=outbox_size)
        self._outbox_thread: threading.Thread | None = None
        #: BLOCK puts slower than ``block_timeout_s``, and messages dropped by a full outbox
        self.slow_puts: dict[str, int] = {"alarm": 0, "error": 0}
        self.dropped: dict[str, int] = {"alarm": 0, "error": 0}
        self.max_put_s = 0.0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Bus:
        if self.intake_channel > 0:
            handler = self._z.handlers.FifoChannel(self.intake_channel)
            self._sub = self.session.declare_subscriber(self.keys, handler)
            self._intake_thread = threading.Thread(
                target=self._pull, args=(self._sub.handler,), name="fmguard-intake", daemon=True
            )
            self._intake_thread.start()
        else:
            self._sub = self.session.declare_subscriber(self.keys, self._on_sample)
        self._queryable = self.session.declare_queryable(
            stream_key(self.prefix, "*", "status"), self._queries.put
        )
        self._query_thread = threading.Thread(
            target=self._serve_queries, name="fmguard-status", daemon=True
        )
        self._query_thread.start()
        self._outbox_thread = threading.Thread(
            target=self._drain_outbox, name="fmguard-outbox", daemon=True
        )
        self._outbox_thread.start()
        log.info("subscribed to %s; status queryable on %s/*/status", self.keys, self.prefix)
        return self

    def stop_intake(self) -> None:
        """Undeclare the subscriber and the queryable (publishers stay, for the last round)."""
        for ent in (self._sub, self._queryable):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # session already closed
                    pass
        self._sub = self._queryable = None
        if self._intake_thread is not None:
            self._intake_thread.join(5.0)
            self._intake_thread = None
        if self._query_thread is not None:
            self._queries.put(None)
            self._query_thread.join(5.0)
            self._query_thread = None

    def close(self) -> None:
        """Undeclare everything this bus declared (the session stays open)."""
        self.stop_intake()
        if self._outbox_thread is not None:  # the last round's alarms and errors go out first
            self._outbox.put(None)
            self._outbox_thread.join(10.0)
            self._outbox_thread = None
        for sub in list(self._primary_subs):
            self._undeclare_primary(sub)
        with self._pub_lock:
            for pub in self._pubs.values():
                try:
                    pub.undeclare()
                except Exception:
                    pass
            self._pubs.clear()

    # ------------------------------------------------------------------ intake
    def _pull(self, channel: Any) -> None:
        """The intake thread: wait for a sample (GIL released), then take what else is there
        in one go (up to 4096): one GIL hand-over per batch, not per sample, so a flood on
        the bus does not starve the worker of the interpreter (a callback per sample did:
        at 20 k msg/s the worker got the GIL only every few ms)."""
        while True:
            try:
                sample = channel.recv()  # the handler, not the subscriber: undeclare may run
            except Exception:  # undeclared: the channel is closed
                return
            self._on_sample(sample)
            for _ in range(4095):
                try:
                    sample = channel.try_recv()
                except Exception:
                    return
                if sample is None:
                    break
                self._on_sample(sample)

    def _safe_id(self, sample: zenoh.Sample) -> str | None:
        """The stream id of ``sample``'s key if it is one safe key chunk
        (:func:`fmguard.keys.check_stream_id`), else None and ``bad_keys`` counted: such a
        sample is dropped (not answered on its errors key, which would be unsafe too)."""
        sid = stream_id(str(sample.key_expr))
        if sid is not None:
            try:
                return check_stream_id(sid)
            except ValueError:
                pass
        self.bad_keys += 1
        return None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: extract bytes and enqueue, nothing else."""
        recv_t = time.time()
        sid = self._safe_id(sample)
        if sid is None:
            return
        att = sample.attachment
        self.runtime.submit(
            sid,
            sample.payload.to_bytes(),
            str(sample.encoding),
            None if att is None else att.to_bytes(),
            recv_t,
        )

    # ------------------------------------------------------------------ the primary feed
    def subscribe_primary(self, callback: Callable[[str, bytes], None]) -> Callable[[], None]:
        """Call ``callback(stream_id, payload)`` for every ``<prefix>/<id>/primary`` sample (the
        operator's model-based detector); returns the function that unsubscribes.

        ``callback`` runs in a Zenoh thread: it must be quick; an exception it raises is logged
        and counted in ``primary_errors``, never passed to Zenoh.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            sid = self._safe_id(sample)
            if sid is None:
                return
            try:
                callback(sid, sample.payload.to_bytes())
            except Exception:  # a Zenoh callback must never raise
                log.exception("primary sample of %s failed", sid)
                self.primary_errors += 1

        key = f"{self.prefix}/*/primary"
        sub = self.session.declare_subscriber(key, on_sample)
        self._primary_subs.append(sub)
        log.info("subscribed to %s", key)
        return lambda: self._undeclare_primary(sub)

    def _undeclare_primary(self, sub: Any) -> None:
        if sub in self._primary_subs:
            self._primary_subs.remove(sub)
            try:
                sub.undeclare()
            except Exception:  # session already closed
                pass

    # ------------------------------------------------------------------ status queryable
    def _serve_queries(self) -> None:
        while True:
            query = self._queries.get()
            if query is None:
                return
            with query:
                try:
                    self._answer(query)
                except Exception as exc:  # a bad query must not end the thread
                    log.exception("status query failed")
                    query.reply_err(str(exc).encode(), encoding=JSON_ENCODING)

    def _answer(self, query: zenoh.Query) -> None:
        z = self._z
        target = z.KeyExpr(str(query.key_expr))
        with self.runtime.lock:
            ids = list(self.runtime.streams)
        matched = 0
        for sid in ids:
            try:  # a stream restored from an older database may carry an unsafe id
                check_stream_id(sid)
            except ValueError:
                continue
            key = stream_key(self.prefix, sid, "status")
            if not target.intersects(z.KeyExpr(key)):
                continue
            try:
                status = self.runtime.status(sid)
            except UnknownStream:
                continue  # deleted meanwhile
            query.reply(key, json.dumps(status).encode(), encoding=JSON_ENCODING)
            matched += 1
        if not matched:
            query.reply_err(
                json.dumps({"detail": f"no stream matches {query.key_expr}"}).encode(),
                encoding=JSON_ENCODING,
            )

    # ------------------------------------------------------------------ publishing (Sink)
    def _pub(self, sid: str, kind: str) -> Any:
        pub = self._pubs.get((sid, kind))
        if pub is None:
            z = self._z
            if kind == "estimates":
                opts = dict(
                    encoding=self._estimates_encoding, congestion_control=self._cc_estimates,
                    priority=z.Priority.DATA_LOW,
                )  # fmt: skip
            elif kind == "alarms":
                opts = dict(
                    encoding=z.Encoding.APPLICATION_JSON, priority=z.Priority.DATA_HIGH,
                    congestion_control=z.CongestionControl.BLOCK, express=True,
                )  # fmt: skip
            else:
                opts = dict(
                    encoding=z.Encoding.APPLICATION_JSON,
                    congestion_control=z.CongestionControl.BLOCK,
                )
            with self._pub_lock:
                pub = self._pubs.get((sid, kind))
                if pub is None:
                    pub = self.session.declare_publisher(stream_key(self.prefix, sid, kind), **opts)
                    self._pubs[(sid, kind)] = pub
        return pub

    def estimate(self, stream: str, payload: bytes) -> None:
        self._pub(stream, "estimates").put(payload)

    def alarm(self, stream: str, payload: bytes) -> None:
        self._enqueue("alarm", stream, payload)

    def error(self, stream: str, payload: bytes) -> None:
        self._enqueue("error", stream, payload)

    def _enqueue(self, what: str, stream: str, payload: bytes) -> None:
        if self._outbox_thread is None:  # not started (or closed): put at once
            self._put(what, stream, payload)
            return
        try:
            self._outbox.put_nowait((what, stream, payload))
        except queue.Full:
            self.dropped[what] += 1
            if self.dropped[what] in (1, 10, 100) or self.dropped[what] % 1000 == 0:
                log.warning("outbox full: %d %s message(s) dropped", self.dropped[what], what)

    def _put(self, what: str, stream: str, payload: bytes) -> None:
        t0 = time.perf_counter()
        if what == "alarm":
            self._pub(stream, "alarms").put(payload)
        elif stream in self.runtime.streams:
            self._pub(stream, "errors").put(payload)
        else:  # an id that is not a stream: no publisher declared for it
            z = self._z
            self.session.put(
                stream_key(self.prefix, stream, "errors"), payload,
                encoding=z.Encoding.APPLICATION_JSON, congestion_control=z.CongestionControl.DROP,
            )  # fmt: skip
        dt = time.perf_counter() - t0
        self.max_put_s = max(self.max_put_s, dt)
        if dt > self.block_timeout_s:
            self.slow_puts[what] += 1
            log.warning("stream %s: a %s put took %.2f s (slow subscriber?)", stream, what, dt)

    def _drain_outbox(self) -> None:
        while True:
            item = self._outbox.get()
            if item is None:
                return
            what, stream, payload = item
            try:
                self._put(what, stream, payload)
            except Exception as exc:  # a closed session, an undeclared publisher
                level = logging.ERROR if what == "alarm" else logging.WARNING
                log.log(level, "stream %s: publishing its %s failed: %s", stream, what, exc)

    def publish_status(self) -> dict[str, Any]:
        """The outbox and the puts it made: queued, dropped, slow (for status and bench)."""
        return {
            "estimates": "block"
            if self._cc_estimates == self._z.CongestionControl.BLOCK
            else "drop",
            "outbox_queued": self._outbox.qsize(),
            "dropped": dict(self.dropped),
            "slow_puts": dict(self.slow_puts),
            "max_put_s": self.max_put_s,
            "block_timeout_s": self.block_timeout_s,
        }

    def forget(self, stream: str) -> None:
        with self._pub_lock:
            for kind in ("estimates", "alarms", "errors"):
                pub = self._pubs.pop((stream, kind), None)
                if pub is not None:
                    pub.undeclare()
