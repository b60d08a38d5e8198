"""Host and Origin checks, the token before the body, the rate limit: in the app (TestClient).

Before issue 12, without a token, ``POST /streams/x/recalibrate`` answered 200 and ``DELETE``
204 to ``Origin: http://evil.example`` and to ``Host: attacker...`` (a cross-site page, or a
DNS-rebinding one, could drive the API of a service on loopback).
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from fmguard.api.config import Settings
from fmguard.api.guard import RateLimiter, same_origin, split_host
from fmguard.api.main import create_app
from fmguard.runtime import NullSink, Runtime
from fmguard.store import Store

TOKEN = "hostile-origin-token-01"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EVIL = "http://evil.example"


@pytest.fixture
def runtime():
    store = Store(":memory:")
    rt = Runtime(store, NullSink(), defaults={"L": 20, "T_c": 10})
    rt.configure("x", rt._default_spec(2))
    yield rt
    store.close()


def app_client(runtime, **settings) -> TestClient:
    settings.setdefault("db", ":memory:")
    settings.setdefault("http_port", 8000)
    return TestClient(create_app(runtime, Settings(**settings)), base_url="http://127.0.0.1:8000")


MUTATIONS = [
    ("POST", "/streams/x/recalibrate", None),
    ("DELETE", "/streams/x", None),
    ("PUT", "/streams/x", {"channels": 2, "L": 20, "T_c": 10}),
]


@pytest.mark.parametrize(("method", "path", "body"), MUTATIONS)
def test_cross_origin_mutations_are_403_without_a_token(runtime, method, path, body):
    with app_client(runtime) as c:
        r = c.request(method, path, json=body, headers={"Origin": EVIL})
        assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
        assert "x" in runtime.streams and runtime.streams["x"].det.k == 0
        for origin in ("null", "http://127.0.0.1:9999", "http://localhost:8000", "garbage"):
            assert c.request(method, path, json=body, headers={"Origin": origin}).status_code == 403
        # the page's own origin, and a client that sends no Origin (curl, httpx): allowed
        r = c.request(method, path, json=body, headers={"Origin": "http://127.0.0.1:8000"})
        assert r.status_code < 300, r.text


@pytest.mark.parametrize(("method", "path", "body"), MUTATIONS)
def test_cross_origin_mutations_are_403_even_with_the_token(runtime, method, path, body):
    with app_client(runtime, token=TOKEN) as c:
        r = c.request(method, path, json=body, headers={**AUTH, "Origin": EVIL})
        assert r.status_code == 403 and "cross-origin" in r.text
        assert c.request(method, path, json=body, headers={**AUTH}).status_code < 300


def test_listed_cors_origins_may_call_with_the_token(runtime):
    with app_client(runtime, token=TOKEN, cors_origins="http://ops.example:3000") as c:
        ok = {**AUTH, "Origin": "http://ops.example:3000"}
        r = c.post("/streams/x/recalibrate", headers=ok)
        assert r.status_code == 200
        assert r.headers["access-control-allow-origin"] == "http://ops.example:3000"
        pre = c.options(
            "/streams/x/recalibrate",
            headers={"Origin": "http://ops.example:3000", "Access-Control-Request-Method": "POST",
                     "Access-Control-Request-Headers": "authorization"},
        )  # fmt: skip
        assert pre.status_code == 200 and "POST" in pre.headers["access-control-allow-methods"]
        assert c.post("/streams/x/recalibrate", headers={**AUTH, "Origin": EVIL}).status_code == 403
        assert (
            c.post(
                "/streams/x/recalibrate", headers={"Origin": "http://ops.example:3000"}
            ).status_code
            == 401
        )


@pytest.mark.parametrize(
    "host", ["attacker.example", "attacker.example:8000", "127.0.0.1.attacker.example", "", "[::1"]
)
def test_foreign_host_headers_are_400(runtime, host):
    with app_client(runtime) as c:
        for method, path, body in [
            *MUTATIONS,
            ("GET", "/streams", None),
            ("GET", "/healthz", None),
        ]:
            r = c.request(method, path, json=body, headers={"Host": host})
            assert r.status_code == 400 and r.json()["detail"] == "invalid Host header"
        assert "x" in runtime.streams


def test_accepted_hosts(runtime):
    with app_client(runtime, allowed_hosts="fmguard.internal,*.ops.example") as c:
        for host in ("127.0.0.1:8000", "localhost", "LOCALHOST:8000", "[::1]:8000",
                     "fmguard.internal:8000", "a.ops.example"):  # fmt: skip
            assert c.get("/healthz", headers={"Host": host}).status_code == 200, host
        for host in ("ops.example", "fmguard.internal.evil", "evil.example"):
            assert c.get("/healthz", headers={"Host": host}).status_code == 400, host


def test_token_is_checked_before_the_body_is_parsed(runtime):
    with app_client(runtime, token=TOKEN) as c:
        # not JSON at all: 401/403 from the guard, never a 422 from the parser
        assert (
            c.put(
                "/streams/y", content=b"{not json", headers={"Content-Type": "application/json"}
            ).status_code
            == 401
        )
        assert (
            c.put(
                "/streams/y", content=b"{not json", headers={"Authorization": "Bearer wrong"}
            ).status_code
            == 403
        )
        r = c.put(
            "/streams/y", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"}
        )
        assert r.status_code == 422


def test_body_over_the_limit_is_413(runtime):
    with app_client(runtime, token=TOKEN, max_body_bytes=1000) as c:
        body = b'{"channels": 2, "pad": "' + b"x" * 2000 + b'"}'
        r = c.put("/streams/y", content=body, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 413 and "1000 bytes" in r.text

        def chunks():  # no Content-Length: chunked
            for _ in range(10):
                yield b"x" * 200

        r = c.put("/streams/y", content=chunks(), headers=AUTH)
        assert r.status_code == 413
        assert "y" not in runtime.streams


def test_mutations_are_rate_limited_per_client(runtime):
    with app_client(runtime, token=TOKEN, rate_limit_per_s=1, rate_limit_burst=5) as c:
        codes = [c.post("/streams/x/recalibrate", headers=AUTH).status_code for _ in range(8)]
        assert codes[:5] == [200] * 5 and codes[5:] == [429] * 3
        r = c.post("/streams/x/recalibrate", headers=AUTH)
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert c.get("/streams/x/status").status_code == 200  # reads are not limited


def test_rate_limiter_refills_and_forgets():
    rl = RateLimiter(2.0, 3, max_clients=2)
    assert [rl.wait("a", now=0.0) for _ in range(4)] == [0.0, 0.0, 0.0, 0.5]
    assert rl.wait("a", now=0.5) == 0.0  # one token back after 1/rate s
    rl.wait("b", now=0.5), rl.wait("c", now=0.5)  # "a" is forgotten: a full bucket again
    assert [rl.wait("a", now=0.5) for _ in range(3)] == [0.0, 0.0, 0.0]


def test_host_and_origin_parsing():
    assert split_host("[::1]:8000") == ("::1", 8000)
    assert split_host("Example.ORG") == ("example.org", None)
    assert split_host("a:b") is None and split_host("") is None
    assert same_origin("http://127.0.0.1:8000", ("127.0.0.1", 8000))
    assert same_origin("https://ops.example", ("ops.example", None))
    assert not same_origin("http://127.0.0.1", ("127.0.0.1", 8000))
    assert not same_origin("null", ("127.0.0.1", 8000))
