"""Helpers of the hostile-publisher tests: a second client session (a flooder or a slow
subscriber must not share the session whose latency is measured), a latency probe on a
stream's estimates, and a paced publisher thread.

Latency is measured end to end: each sample carries ``t`` = its send time (``time.time()``),
the estimate echoes it, and the probe's callback subtracts it from its own clock (one host).
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from fmguard.payloads import encode_json


@pytest.fixture
def second_session(zenoh_router):
    import zenoh
    from fmguard.zenoh_flags import make_config

    with zenoh.open(make_config("client", connect=[zenoh_router])) as session:
        yield session


class LatencyProbe:
    """Send-to-estimate latency of every estimate on ``key`` (``lat``: seconds, by arrival)."""

    def __init__(self, session, key: str) -> None:
        self._lock = threading.Lock()
        self.lat: list[float] = []
        self.ks: list[int] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        now = time.time()
        d = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.ks.append(d["k"])
            if d.get("t") is not None and not d.get("missing"):
                self.lat.append(now - d["t"])

    def mark(self) -> int:
        with self._lock:
            return len(self.lat)

    def since(self, mark: int) -> np.ndarray:
        with self._lock:
            return np.asarray(self.lat[mark:])

    def close(self) -> None:
        self.sub.undeclare()


@pytest.fixture
def latency_probe():
    made: list[LatencyProbe] = []

    def make(session, key: str) -> LatencyProbe:
        p = LatencyProbe(session, key)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def signal_value(k: int, m: int) -> np.ndarray:
    return np.sin(0.1 * k + np.arange(m)) + 0.01 * np.cos(1.7 * k * (1 + np.arange(m)))


class Paced(threading.Thread):
    """Publishes ``y(k)`` (with ``t`` = send time) at ``rate`` Hz from ``k0`` until halted."""

    def __init__(self, pub, rate: float, m: int, k0: int = 0) -> None:
        super().__init__(daemon=True)
        self.pub, self.rate, self.m, self.k = pub, rate, m, k0
        self.halt = threading.Event()
        self.sent = 0

    def run(self) -> None:
        period, nxt = 1.0 / self.rate, time.monotonic()
        while not self.halt.is_set():
            p, e, _ = encode_json(self.k, signal_value(self.k, self.m), time.time())
            self.pub.put(p, encoding=e)
            self.k += 1
            self.sent += 1
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))

    def stop(self) -> int:
        self.halt.set()
        self.join(5)
        return self.sent


@pytest.fixture
def paced():
    made: list[Paced] = []

    def make(pub, rate: float, m: int, k0: int = 0) -> Paced:
        p = Paced(pub, rate, m, k0)
        made.append(p)
        p.start()
        return p

    yield make
    for p in made:
        p.stop()
