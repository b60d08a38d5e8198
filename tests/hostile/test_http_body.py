"""Request bodies against a real ``fmguard serve`` (uvicorn, raw sockets on loopback).

Before issue 12 bodies were parsed before the token was checked and had no size limit: 8
concurrent unauthenticated 50 MB PUTs grew the service by 650 MB. Now the token and the size
are checked before a byte of the body is read (413 on ``Content-Length``, or as soon as a
chunked body passes the limit; 401/403 without reading it), and the connection is closed.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

TOKEN = "hostile-body-token-0123"
MB = 1 << 20


def rss_kib(pid: int, field: str = "VmRSS") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def raw_request(port: int, head: str, body=(), *, timeout: float = 10.0) -> dict:
    """Send ``head`` (CRLF-joined lines) then ``body`` chunks until the server answers or
    closes; the status code, bytes of body sent and seconds to the answer."""
    sent = 0
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(head.encode() + b"\r\n\r\n")
        s.setblocking(False)
        reply = b""
        try:
            for chunk in body:
                try:
                    reply += s.recv(65536)
                except BlockingIOError:
                    pass
                if reply:
                    break
                s.setblocking(True)
                s.sendall(chunk)
                s.setblocking(False)
                sent += len(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        s.setblocking(True)
        s.settimeout(timeout)
        closed = False
        try:  # the answer, then whether the server closes the connection after it
            while True:
                data = s.recv(65536)
                if not data:
                    closed = True
                    break
                reply += data
                if b"\r\n\r\n" in reply:
                    s.settimeout(2.0)
        except (ConnectionResetError, BrokenPipeError):
            closed = True
        except TimeoutError:
            pass
    status = int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/1.1 ") else None
    return {"status": status, "sent": sent, "s": time.monotonic() - t0, "closed": closed,
            "reply": reply}  # fmt: skip


def put_head(length: int | None, token: str | None = None, path: str = "/streams/big") -> str:
    lines = [f"PUT {path} HTTP/1.1", "Host: 127.0.0.1", "Content-Type: application/json"]
    lines.append(
        f"Content-Length: {length}" if length is not None else "Transfer-Encoding: chunked"
    )
    if token:
        lines.append(f"Authorization: Bearer {token}")
    return "\r\n".join(lines)


def chunked(n: int, size: int):
    for _ in range(n):
        yield f"{size:x}\r\n".encode() + b"x" * size + b"\r\n"


@pytest.fixture(scope="module")
def serve(zenoh_router, tmp_path_factory, service_process_class):
    """``fmguard serve`` (a subprocess) with a token and the default limits."""
    p = service_process_class(tmp_path_factory.mktemp("body") / "s.db", zenoh_router, token=TOKEN)
    p.wait_ready()
    yield p
    p.kill()


def test_oversized_content_length_is_413_before_the_body(serve):
    r = raw_request(serve.port, put_head(50 * MB, TOKEN))  # headers only, no body sent
    assert r["status"] == 413 and b"65536 bytes" in r["reply"] and r["s"] < 2.0
    assert r["closed"]


def test_unauthenticated_bodies_are_refused_before_reading(serve):
    r = raw_request(serve.port, put_head(1000))  # a small body announced, never sent
    assert r["status"] == 401 and r["s"] < 2.0 and r["closed"]
    r = raw_request(serve.port, put_head(1000, "wrong-token-wrong-token"))
    assert r["status"] == 403 and r["s"] < 2.0 and r["closed"]


def test_chunked_body_is_cut_at_the_limit(serve):
    r = raw_request(serve.port, put_head(None, TOKEN), chunked(50 * 64, 16 * 1024))
    assert r["status"] == 413 and r["closed"]
    assert r["sent"] < 16 * MB  # answered and closed with most of 50 MB unsent


def test_a_slow_body_is_408(zenoh_router, tmp_path, service_process_class):
    p = service_process_class(tmp_path / "s.db", zenoh_router, "--body-timeout", "1", token=TOKEN)
    try:
        p.wait_ready()
        r = raw_request(p.port, put_head(100, TOKEN))  # 100 bytes announced, none sent
        assert r["status"] == 408 and 0.9 < r["s"] < 3.0 and r["closed"]
    finally:
        p.kill()


def test_concurrent_50mb_puts_do_not_grow_the_service(serve):
    """The measured attack: 8 concurrent 50 MB PUTs without a token (+650 MB before), then the
    same with the token; the service's peak RSS grows by less than 20 MB."""
    pid = serve.proc.pid
    before = rss_kib(pid, "VmHWM")
    results: list[dict] = []

    def attack(token):
        results.append(raw_request(serve.port, put_head(50 * MB, token), chunks_of(50 * MB)))

    def chunks_of(total):
        block = b"x" * MB
        for _ in range(total // MB):
            yield block

    for token in (None, TOKEN):
        threads = [threading.Thread(target=attack, args=(token,)) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    after = rss_kib(pid, "VmHWM")
    print(f"peak RSS {before} -> {after} KiB; most sent {max(r['sent'] for r in results)} B")
    assert sorted(r["status"] for r in results) == [401] * 8 + [413] * 8
    assert max(r["sent"] for r in results) < 50 * MB
    assert after - before < 20 * 1024, f"peak RSS grew {after - before} KiB"
