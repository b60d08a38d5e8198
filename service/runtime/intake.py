"""Intake: bounded per-stream queues of raw samples, filled by bus threads, taken by rounds.

:meth:`Intake.submit` is called from Zenoh callback threads, so it does deque operations under
a short lock of its own and nothing else (never the runtime lock: a slow round must not stall
a Zenoh session).

Every sample handed to :meth:`submit` ends in exactly one place: queued (and later taken by a
round), *shed* by its stream's full queue, or *refused* by the gate before any queue exists.

* **Gate.** A stream id without a queue gets one only if ``gate(id, pending_new)`` returns
  None (the runtime's admission: policy, stream limit, creation rate); otherwise the sample is
  counted under the gate's reason in :attr:`refused` (one counter for all such ids: nothing is
  allocated per refused id). ``pending_new`` is the number of queues opened for ids that are
  not streams yet (:meth:`settle` closes the books on one).
* **Shedding.** A full queue sheds by ``shed``: ``drop-newest`` refuses the new sample,
  ``drop-oldest`` drops the queue's oldest to make room. Either way one sample is counted as
  shed for its stream, and the next round answers the count with ``queue_full`` (one answer
  per stream per round, however many were shed).

:meth:`take` hands a round the head of every non-empty queue (so each round does one
sample's work per stream: a flooding stream cannot take more than its share).
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

#: ``gate(stream, pending_new) -> None`` (admit) or the rejection reason
Gate = Callable[[str, int], "str | None"]

SHED_POLICIES = ("drop-newest", "drop-oldest")


@dataclass(slots=True)
class QueuedSample:
    """One raw sample as the bus delivered it (decoded by the round, not here). A value, not
    frozen: one is built per sample in a Zenoh callback thread, under the GIL the worker
    needs (see :class:`fmguard.engine.Step`)."""

    payload: bytes
    encoding: str
    attachment: bytes | None
    recv_t: float


@dataclass(slots=True)
class Taken:
    """The head of one stream's queue, with ``depth`` samples still queued behind it (a
    value, not frozen: one per sample per round, see :class:`fmguard.engine.Step`)."""

    stream: str
    sample: QueuedSample
    depth: int


class Intake:
    """Per-stream queues of at most ``queue_size`` samples each (module docstring)."""

    def __init__(
        self, queue_size: int, *, shed: str = "drop-newest", gate: Gate | None = None
    ) -> None:
        if shed not in SHED_POLICIES:
            raise ValueError(f"shed must be one of {SHED_POLICIES}, not {shed!r}")
        self.queue_size = queue_size
        self.shed = shed
        self.gate = gate
        self._lock = threading.Lock()
        self._queues: dict[str, deque[QueuedSample]] = {}
        self._shed: dict[str, int] = {}
        self._new: set[str] = set()
        #: samples refused by the gate, by reason (never per id)
        self.refused: Counter[str] = Counter()
        #: samples handed to :meth:`submit`, in all
        self.submitted = 0
        #: samples handed to :meth:`submit` per stream with a queue (queued or shed)
        self._arrived: dict[str, int] = {}

    def submit(self, stream: str, sample: QueuedSample) -> bool:
        """Queue ``sample``; False if it was refused by the gate or shed (drop-newest)."""
        with self._lock:
            self.submitted += 1
            q = self._queues.get(stream)
            if q is None:
                if self.gate is not None:
                    reason = self.gate(stream, len(self._new))
                    if reason is not None:
                        self.refused[reason] += 1
                        return False
                    self._new.add(stream)
                q = self._queues[stream] = deque()
            self._arrived[stream] = self._arrived.get(stream, 0) + 1
            if len(q) >= self.queue_size:
                self._shed[stream] = self._shed.get(stream, 0) + 1
                if self.shed == "drop-newest":
                    return False
                q.popleft()
            q.append(sample)
            return True

    def take(self) -> tuple[list[Taken], dict[str, int]]:
        """The next sample of every stream that has one, and the samples shed per stream since
        the last call."""
        with self._lock:
            taken = [Taken(sid, q.popleft(), len(q)) for sid, q in self._queues.items() if q]
            shed, self._shed = self._shed, {}
        return taken, shed

    def heads(self) -> tuple[list[float], int]:
        """Arrival times of the non-empty queues' heads, and the number of known streams."""
        with self._lock:
            return [q[0].recv_t for q in self._queues.values() if q], len(self._queues)

    def pending(self) -> int:
        """Samples queued or shed and not yet taken."""
        with self._lock:
            return sum(len(q) for q in self._queues.values()) + sum(self._shed.values())

    def arrived(self, stream: str) -> int:
        """Samples of ``stream`` handed to :meth:`submit` since its queue was opened."""
        with self._lock:
            return self._arrived.get(stream, 0)

    def queued(self, stream: str) -> int:
        with self._lock:
            q = self._queues.get(stream)
            return 0 if q is None else len(q)

    def settle(self, stream: str) -> None:
        """``stream`` became a stream (or was forgotten): it no longer counts as pending new."""
        with self._lock:
            self._new.discard(stream)

    def forget_if_empty(self, stream: str) -> bool:
        """Drop the queue of an id that never became a stream, if nothing is queued."""
        with self._lock:
            q = self._queues.get(stream)
            if q is None or q or stream in self._shed:
                return False
            del self._queues[stream]
            self._arrived.pop(stream, None)
            self._new.discard(stream)
            return True

    def forget(self, stream: str) -> None:
        """Drop a deleted stream's queue."""
        with self._lock:
            self._queues.pop(stream, None)
            self._shed.pop(stream, None)
            self._arrived.pop(stream, None)
            self._new.discard(stream)
