"""Thread-to-asyncio fan-out of per-step estimates (for Server-Sent Events and dashboards).

Zenoh has no asyncio API and the inference worker is a plain thread, so each subscriber gets an
:class:`asyncio.Queue` fed through ``loop.call_soon_threadsafe``. A slow subscriber never blocks
the worker: when its queue is full the oldest event is dropped and counted in ``dropped``.

Usage (inside an ``async`` route)::

    sub = fanout.subscribe(asyncio.get_running_loop(), streams={"plant"})
    try:
        while True:
            event = await sub.queue.get()  # EstimateEvent
    finally:
        fanout.unsubscribe(sub)
"""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass, field

from .events import EstimateEvent


@dataclass(eq=False)
class Subscription:
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue
    streams: frozenset[str] | None
    dropped: int = field(default=0)


class Fanout:
    """A runtime listener (``runtime.add_listener(fanout)``) that copies events to subscribers."""

    def __init__(self, maxsize: int = 1000) -> None:
        self.maxsize = maxsize
        self._subs: list[Subscription] = []
        self._lock = threading.Lock()

    def subscribe(
        self, loop: asyncio.AbstractEventLoop, streams: set[str] | None = None
    ) -> Subscription:
        sub = Subscription(
            loop, asyncio.Queue(self.maxsize), frozenset(streams) if streams else None
        )
        with self._lock:
            self._subs = [*self._subs, sub]
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s is not sub]

    @property
    def subscribers(self) -> int:
        return len(self._subs)

    @staticmethod
    def _put(sub: Subscription, event: EstimateEvent) -> None:
        if sub.queue.full():
            sub.queue.get_nowait()
            sub.dropped += 1
        sub.queue.put_nowait(event)

    def __call__(self, event: EstimateEvent) -> None:
        for sub in self._subs:  # copy-on-write list: no lock needed to read
            if sub.streams is not None and event.stream not in sub.streams:
                continue
            try:
                sub.loop.call_soon_threadsafe(self._put, sub, event)
            except RuntimeError:  # loop closed: the subscriber is gone
                self.unsubscribe(sub)
