"""Alarm listener on Zenoh: a callback or an iterator over ``<prefix>/<id>/alarms``.

    from fmguard.clients.listener import AlarmListener
    with AlarmListener(endpoint="tcp/127.0.0.1:7447", stream="grid") as alarms:
        for a in alarms.iter(timeout=5.0):     # stops after 5 s without an alarm
            print(a.stream, a.k, a.g_s, a.tau_s)

    AlarmListener(session=s, callback=lambda a: ...)   # on an existing session

The service publishes every alarm with congestion control BLOCK (never dropped). The Zenoh
callback only decodes and enqueues (or calls ``callback`` from the queue's thread): a slow
consumer never stalls the session. A message that does not parse is counted (``bad``).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

from fmguard.keys import stream_key
from fmguard.models import EstimateMessage
from pydantic import ValidationError

#: one alarm (or estimate) message of the service: :class:`fmguard.models.EstimateMessage`
AlarmEvent = EstimateMessage


_STOP = object()


class AlarmListener:
    """Subscribe to the alarms of one stream (``stream="*"``: all) on ``prefix``.

    Give either ``session`` (kept open: yours) or ``endpoint`` (a client session is opened
    and closed by the listener). With ``callback`` every alarm is passed to it from a worker
    thread; without, use :meth:`iter` or :meth:`get`.
    """

    def __init__(
        self,
        *,
        session: Any = None,
        endpoint: str | None = None,
        stream: str = "*",
        prefix: str = "fmguard",
        callback: Callable[[AlarmEvent], None] | None = None,
        kind: str = "alarms",
    ) -> None:
        import zenoh
        from fmguard.zenoh_flags import make_config

        if (session is None) == (endpoint is None):
            raise ValueError("give exactly one of session or endpoint")
        if kind not in ("alarms", "estimates"):
            raise ValueError(f"kind must be 'alarms' or 'estimates', got {kind!r}")
        self._own = session is None
        self.session = (
            zenoh.open(make_config("client", connect=[endpoint])) if self._own else session
        )
        self.key = stream_key(prefix, stream, kind)
        self.bad = 0
        self.received = 0
        self._q: queue.Queue = queue.Queue()
        self._callback = callback
        self._thread: threading.Thread | None = None
        self._sub = self.session.declare_subscriber(self.key, self._on_sample)
        if callback is not None:
            self._thread = threading.Thread(target=self._dispatch, name="alarm-listener")
            self._thread.daemon = True
            self._thread.start()

    def _on_sample(self, sample) -> None:
        try:
            event = EstimateMessage.model_validate_json(sample.payload.to_bytes())
        except ValidationError:
            self.bad += 1
            return
        self.received += 1
        self._q.put(event)

    def _dispatch(self) -> None:
        while True:
            item = self._q.get()
            if item is _STOP:
                return
            try:
                self._callback(item)  # type: ignore[misc]
            except Exception:  # a failing callback must not end the listener
                import logging

                logging.getLogger("fmguard.listener").exception("alarm callback failed")

    def get(self, timeout: float | None = None) -> AlarmEvent | None:
        """The next alarm, or None after ``timeout`` seconds (not with a callback)."""
        if self._callback is not None:
            raise RuntimeError("this listener delivers to its callback")
        try:
            item = self._q.get(timeout=timeout)
        except queue.Empty:
            return None
        return None if item is _STOP else item

    def iter(self, timeout: float | None = None) -> Iterator[AlarmEvent]:
        """Alarms as they come; ends after ``timeout`` s without one, or on :meth:`close`."""
        while True:
            item = self.get(timeout)
            if item is None:
                return
            yield item

    __iter__ = iter

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        self._q.put(_STOP)
        if self._thread is not None:
            self._thread.join(5)
        if self._own:
            self.session.close()

    def __enter__(self) -> AlarmListener:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
