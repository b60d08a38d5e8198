"""Publishing: a round's rejections and step records encoded and handed to the sink, then to
in-process listeners.

Order within a round: every rejection's answer (errors key), then each step record's alarm
(if it alarmed; always JSON) and estimate (JSON or binary). The runtime commits the round's
alarms to the store *before* calling :meth:`Publisher.publish`, so an alarm seen on the bus is
always in the log. A failed put is logged, never fatal (the alarm is in the log already).

Bursts: estimates are put with congestion control DROP into Zenoh's queue for their priority,
which holds 16 batches (the most Zenoh allows; ``fmguard.zenoh_flags.SERVICE_TRANSPORT``) of
48 KiB on a TCP link here, 768 KiB: about 500 JSON estimates of 34 channels (1.5 KB each), 1,300
binary ones. A round of 1,000 such streams puts 1.5 MB of JSON in 10-30 ms; whatever Zenoh's
transmit thread has not sent by then is dropped, and on two cores that thread waits for a core
while the worker puts (``fmguard bench service --restore-online --streams 1000 --rate 5``,
2026-12-24: 281-1,051 of 200,000 estimates dropped in each of 20 runs of 40 s). So after every
``burst_bytes`` of estimates in a round the worker pauses for :data:`PAUSE_S` (``pauses``
counts them), which hands its core to the transmit thread; a round smaller than
``burst_bytes`` never pauses (S = 100: 150 KB of JSON a round).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from ..payloads import encode_error, encode_estimate, encode_estimate_binary
from .events import EstimateEvent, Rejection, StepRecord

log = logging.getLogger("fmguard.runtime")

Listener = Callable[[EstimateEvent], None]

#: the pause after each ``burst_bytes`` of a round's estimates (module docstring), s
PAUSE_S = 0.0005


class Sink(Protocol):
    """Where the runtime publishes (the Zenoh bus; a list in unit tests)."""

    def estimate(self, stream: str, payload: bytes) -> None: ...
    def alarm(self, stream: str, payload: bytes) -> None: ...
    def error(self, stream: str, payload: bytes) -> None: ...
    def forget(self, stream: str) -> None: ...


class NullSink:
    """A :class:`Sink` that publishes nothing (in-process benchmarks and tests)."""

    def estimate(self, stream: str, payload: bytes) -> None:
        pass

    alarm = error = estimate

    def forget(self, stream: str) -> None:
        pass


class Publisher:
    """Encodes with ``encoding`` (``"json"`` or ``"binary"`` estimates) and puts on ``sink``
    (``None``: listeners only), pausing ``pause(PAUSE_S)`` after every ``burst_bytes`` of a
    round's estimates (0: never; module docstring). ``clock`` stamps ``pub_t``
    (``time.time``; fixed in tests)."""

    def __init__(
        self,
        sink: Sink | None,
        encoding: str = "json",
        clock: Callable[[], float] = time.time,
        *,
        burst_bytes: int = 0,
        pause: Callable[[float], None] = time.sleep,
    ) -> None:
        if encoding not in ("json", "binary"):
            raise ValueError(f"estimates_encoding must be json or binary, not {encoding!r}")
        if burst_bytes < 0:
            raise ValueError(f"burst_bytes must be >= 0, got {burst_bytes}")
        self.sink = sink
        self.encoding = encoding
        self.clock = clock
        self.burst_bytes = burst_bytes
        self.pause = pause
        #: pauses made (:attr:`burst_bytes`)
        self.pauses = 0
        self._encode = encode_estimate_binary if encoding == "binary" else encode_estimate

    def publish(
        self,
        records: Sequence[StepRecord],
        rejections: Sequence[Rejection] = (),
        listeners: Sequence[Listener] = (),
    ) -> list[float]:
        """Publish a round; returns the sample-to-publish latency of every received sample."""
        sink, encode, clock = self.sink, self._encode, self.clock
        binary = self.encoding == "binary"
        if sink is not None:
            for rej in rejections:
                payload = encode_error(rej.stream, rej.reason, rej.detail, rej.k)
                _put(sink.error, rej.stream, payload, "error")
        latencies: list[float] = []
        burst, put = self.burst_bytes, 0
        for rec in records:
            step = rec.step
            payload = encode(rec.stream, rec.seq, step, rec.t)
            if sink is not None:
                if step.alarm:
                    alarm = encode_estimate(rec.stream, rec.seq, step, rec.t) if binary else payload
                    _put(sink.alarm, rec.stream, alarm, "alarm")
                _put(sink.estimate, rec.stream, payload, "estimate")
                if burst:
                    put += len(payload)
                    if put >= burst:  # the transmit thread's turn (module docstring)
                        put = 0
                        self.pauses += 1
                        self.pause(PAUSE_S)
            pub_t = clock()
            if rec.recv_t is not None:
                latencies.append(pub_t - rec.recv_t)
            if listeners:
                event = EstimateEvent(rec, payload, pub_t)
                for fn in listeners:
                    try:
                        fn(event)
                    except Exception:
                        log.exception("estimate listener failed")
        return latencies


def _put(fn: Callable[[str, bytes], None], sid: str, payload: bytes, what: str) -> None:
    """Publish; a failure (e.g. the stream's publisher undeclared by a concurrent DELETE, or a
    closed session) is logged, never fatal: alarms are in the durable log already."""
    try:
        fn(sid, payload)
    except Exception as exc:
        level = logging.ERROR if what == "alarm" else logging.WARNING
        log.log(level, "stream %s: publishing its %s failed: %s", sid, what, exc)
