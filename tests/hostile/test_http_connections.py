"""Connections against a real service (uvicorn in a thread, raw sockets and httpx on loopback).

Before issue 12: no header or idle timeout (50 slowloris connections stayed open 82 s), no
connection cap, and 1,000 Server-Sent Events clients all accepted (service CPU 104 %).
"""

from __future__ import annotations

import contextlib
import socket
import time

import httpx
import pytest
from fmguard.api.config import Settings

HEADER_TIMEOUT = 2.0
KEEP_ALIVE = 1


def closed_after(sockets: list[socket.socket], limit: float, dribble: bool) -> list[float]:
    """Seconds until the server closed each socket (``limit`` + 1 if it did not); with
    ``dribble`` a header byte goes out on each open socket every 0.5 s (slowloris)."""
    t0 = time.monotonic()
    closed: dict[int, float] = {}
    for s in sockets:
        s.settimeout(0.01)
    while len(closed) < len(sockets) and time.monotonic() - t0 < limit + 1:
        for i, s in enumerate(sockets):
            if i in closed:
                continue
            try:
                if s.recv(1024) == b"":
                    closed[i] = time.monotonic() - t0
            except TimeoutError:
                pass
            except OSError:
                closed[i] = time.monotonic() - t0
        if dribble:
            for i, s in enumerate(sockets):
                if i not in closed:
                    with contextlib.suppress(OSError):
                        s.send(b"a")
        time.sleep(0.5 if dribble else 0.05)
    return [closed.get(i, limit + 1) for i in range(len(sockets))]


@pytest.fixture
def svc(service):
    return service(header_timeout=HEADER_TIMEOUT, timeout_keep_alive=KEEP_ALIVE)


def port_of(svc) -> int:
    return svc.settings.http_port


def test_slowloris_connections_are_closed_at_the_header_timeout(svc):
    socks = []
    for _ in range(50):
        s = socket.create_connection(("127.0.0.1", port_of(svc)))
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        socks.append(s)
    try:
        times = closed_after(socks, HEADER_TIMEOUT, dribble=True)
    finally:
        for s in socks:
            s.close()
    assert max(times) <= HEADER_TIMEOUT + 0.8, times
    assert min(times) >= HEADER_TIMEOUT - 0.6, times  # the timer, not something sooner
    assert httpx.get(svc.url + "/healthz").status_code == 200  # the service is unharmed


def test_silent_connections_are_closed_at_the_header_timeout(svc):
    socks = [socket.create_connection(("127.0.0.1", port_of(svc))) for _ in range(20)]
    try:
        times = closed_after(socks, HEADER_TIMEOUT, dribble=False)
    finally:
        for s in socks:
            s.close()
    assert max(times) <= HEADER_TIMEOUT + 0.5, times


def test_idle_keep_alive_and_a_slow_second_request_are_closed(svc):
    s = socket.create_connection(("127.0.0.1", port_of(svc)))
    with s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 200")
        (t,) = closed_after([s], KEEP_ALIVE, dribble=False)  # idle after a response
        assert t <= KEEP_ALIVE + 0.5
    s = socket.create_connection(("127.0.0.1", port_of(svc)))
    with s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 200")
        s.sendall(b"GET /healthz HTTP/1.1\r\n")  # the next request, then a byte at a time
        (t,) = closed_after([s], HEADER_TIMEOUT, dribble=True)
        assert t <= HEADER_TIMEOUT + 0.8


def test_oversized_headers_are_refused(svc):
    big = "X-Big: " + "a" * 20_000
    with socket.create_connection(("127.0.0.1", port_of(svc)), timeout=5) as s:
        s.sendall(f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n{big}\r\n\r\n".encode())
        assert s.recv(4096).startswith(b"HTTP/1.1 431")  # arrived whole: the guard
    with socket.create_connection(("127.0.0.1", port_of(svc)), timeout=5) as s:
        s.sendall(f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n{big}".encode())
        assert s.recv(4096).startswith(b"HTTP/1.1 400")  # still incomplete: h11


def test_the_33rd_sse_client_gets_503(service):
    svc = service()
    assert svc.settings.max_sse_clients == 32
    limits = httpx.Limits(max_connections=40, max_keepalive_connections=40)
    with (
        httpx.Client(base_url=svc.url, timeout=5, limits=limits) as c,
        contextlib.ExitStack() as st,
    ):
        feeds = []
        for _ in range(32):
            r = st.enter_context(c.stream("GET", "/events"))
            assert r.status_code == 200
            feeds.append(r)
        r = c.get("/events")
        assert r.status_code == 503 and "--max-sse-clients" in r.text
        assert r.headers["retry-after"] == "5"
        assert c.get("/healthz").status_code == 200  # other requests still served
        feeds[0].close()  # a feed that ends gives its slot back
        deadline = time.monotonic() + 5
        while svc.app.state.feed_slots.open >= 32 and time.monotonic() < deadline:
            time.sleep(0.05)
        with c.stream("GET", "/events") as again:
            assert again.status_code == 200
    deadline = time.monotonic() + 5
    while svc.app.state.feed_slots.open and time.monotonic() < deadline:
        time.sleep(0.05)
    assert svc.app.state.feed_slots.open == 0


def test_concurrency_limit_is_503(service):
    svc = service(limit_concurrency=4)
    socks = []
    try:
        for _ in range(4):  # four open keep-alive connections fill the limit
            s = socket.create_connection(("127.0.0.1", svc.settings.http_port), timeout=5)
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            s.recv(4096)
            socks.append(s)
        assert httpx.get(svc.url + "/healthz").status_code == 503
    finally:
        for s in socks:
            s.close()


def test_default_connection_limits():
    s = Settings()
    assert (s.header_timeout, s.body_timeout, s.timeout_keep_alive) == (10.0, 10.0, 5)
    assert (s.limit_concurrency, s.max_header_bytes, s.max_sse_clients) == (128, 16384, 32)
    assert (s.max_body_bytes, s.rate_limit_per_s, s.rate_limit_burst) == (65536, 20.0, 40)
    assert (s.max_L, s.max_T_w, s.max_T_c) == (512, 10_000, 20_000)  # fmguard.limits
