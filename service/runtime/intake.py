"""Intake: bounded per-stream queues of raw samples, filled by bus threads, taken by rounds.

:meth:`Intake.submit` is called from Zenoh callback threads, so it does deque operations under
a short lock of its own and nothing else (never the runtime lock: a slow round must not stall
a Zenoh session). A full queue refuses the sample and remembers the stream, so the next round
answers it with ``queue_full``: nothing is dropped silently. :meth:`Intake.take` hands a round
the head of every non-empty queue.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class QueuedSample:
    """One raw sample as the bus delivered it (decoded by the round, not here)."""

    payload: bytes
    encoding: str
    attachment: bytes | None
    recv_t: float


@dataclass(frozen=True, slots=True)
class Taken:
    """The head of one stream's queue, with ``depth`` samples still queued behind it."""

    stream: str
    sample: QueuedSample
    depth: int


class Intake:
    """Per-stream queues of at most ``queue_size`` samples each."""

    def __init__(self, queue_size: int) -> None:
        self.queue_size = queue_size
        self._lock = threading.Lock()
        self._queues: dict[str, deque[QueuedSample]] = {}
        self._overflow: list[str] = []

    def submit(self, stream: str, sample: QueuedSample) -> bool:
        """Queue ``sample``; False (the stream is noted for ``queue_full``) if its queue is full."""
        with self._lock:
            q = self._queues.get(stream)
            if q is None:
                q = self._queues[stream] = deque()
            if len(q) >= self.queue_size:
                self._overflow.append(stream)
                return False
            q.append(sample)
            return True

    def take(self) -> tuple[list[Taken], list[str]]:
        """The next sample of every stream that has one, and the streams refused since the last
        call (one entry per refused sample)."""
        with self._lock:
            taken = [Taken(sid, q.popleft(), len(q)) for sid, q in self._queues.items() if q]
            overflow, self._overflow = self._overflow, []
        return taken, overflow

    def heads(self) -> tuple[list[float], int]:
        """Arrival times of the non-empty queues' heads, and the number of known streams."""
        with self._lock:
            return [q[0].recv_t for q in self._queues.values() if q], len(self._queues)

    def pending(self) -> int:
        """Samples queued or refused and not yet taken."""
        with self._lock:
            return sum(len(q) for q in self._queues.values()) + len(self._overflow)

    def forget(self, stream: str) -> None:
        """Drop a deleted stream's queue."""
        with self._lock:
            self._queues.pop(stream, None)
