"""End to end over a real Zenoh router on loopback, with the service's real uvicorn server."""

from __future__ import annotations

import json

import httpx
import numpy as np
from fmguard.payloads import encode_binary, encode_json

TOKEN = "s3cret-0123456789ab"


def plant(k: int, rng) -> np.ndarray:
    return np.array([np.sin(0.1 * k), np.cos(0.13 * k), np.sin(0.07 * k)]) + rng.normal(0, 0.01, 3)


def publish(pub, ks, rng, bias=0.0, binary=False):
    for k in ks:
        p, e, a = (encode_binary if binary else encode_json)(k, plant(k, rng) + bias, None)
        pub.put(p, encoding=e, attachment=a)


def query_status(session, selector: str) -> list[dict]:
    out = []
    for reply in session.get(selector, timeout=5):
        assert reply.ok is not None, reply.err.payload.to_bytes()
        out.append(json.loads(reply.ok.payload.to_bytes()))
    return out


def test_estimates_alarms_and_status_agree(
    service, zenoh_session, collector, matched_publisher, wait_for
):
    # Algorithm 1 as written: each biased sample alarms with g_s > tau_s
    # a token makes admission default to "configured": this test lets the bus create streams
    svc = service(
        token=TOKEN, defaults={"L": 30, "T_c": 20, "profile": "paper"}, limits={"admit": "any"}
    )
    est = collector(zenoh_session, "fmguard/plant/estimates")
    alarms = collector(zenoh_session, "fmguard/plant/alarms")
    pub = matched_publisher(zenoh_session, "fmguard/plant/measurements")
    rng = np.random.default_rng(3)
    # warmup 31 + calibration 20, then 49 clean online steps, then a bias attack
    publish(pub, range(100), rng, binary=True)
    publish(pub, range(100, 130), rng, bias=0.5)
    wait_for(lambda: len(est) == 130, 20, what="130 estimates")
    wait_for(lambda: len(alarms) >= 30, 10, what="30 alarms")
    items = est.snapshot()
    assert [e["k"] for e in items] == list(range(130))
    phases = [e["phase"] for e in items]
    assert phases[30] == "warmup" and phases[31] == "calibration" and phases[51] == "online"
    # the attacked samples are all alarms; the mitigated estimate is the forecast, not y~
    assert [a["k"] for a in alarms.snapshot()] == list(range(100, 130))
    for e in items[100:]:
        assert e["alarm"] and e["estimate"] == e["y_hat"]
    clean_alarms = sum(e["alarm"] for e in items[51:100])
    assert clean_alarms <= 2  # nominal FAR 0.5 % over 49 clean steps

    http = httpx.Client(base_url=svc.url, timeout=5)
    status = http.get("/streams/plant/status").json()
    assert status["phase"] == "online" and status["samples"] == 130
    assert status["alarms"] == 30 + clean_alarms and status["tau_s"] > 0
    assert status["forecaster"]["name"] == "ar"
    (zstatus,) = query_status(zenoh_session, "fmguard/plant/status")
    assert zstatus == status
    log = http.get("/streams/plant/alarms", params={"since": 100}).json()
    # the log holds runs of alarms: the attack is one run of 30 (clean alarms before it may be
    # runs of their own, but end before k=100)
    assert log["count"] == 1
    (run,) = log["data"]
    assert (run["k"], run["last_k"], run["count"]) == (100, 129, 30)


def test_errors_key_wildcard_status_and_unknown(
    service, zenoh_session, collector, matched_publisher, wait_for
):
    service()
    errors = collector(zenoh_session, "fmguard/*/errors")
    est = collector(zenoh_session, "fmguard/*/estimates")
    rng = np.random.default_rng(0)
    for sid in ("a", "b"):
        pub = matched_publisher(zenoh_session, f"fmguard/{sid}/measurements")
        publish(pub, range(5), rng)
        pub.put(b'{"k": 9, "y": [1, 2]}', encoding="application/json")  # wrong length
        pub.put(b"{", encoding="application/json")
    wait_for(lambda: len(errors) == 4 and len(est) == 10, 10, what="errors and estimates")
    reasons = sorted((e["stream"], e["reason"]) for e in errors.snapshot())
    assert reasons == [("a", "invalid_json"), ("a", "wrong_length")] * 1 + [
        ("b", "invalid_json"),
        ("b", "wrong_length"),
    ]
    statuses = query_status(zenoh_session, "fmguard/*/status")
    assert sorted(s["id"] for s in statuses) == ["a", "b"]
    assert all(s["rejected"] == {"invalid_json": 1, "wrong_length": 1} for s in statuses)
    replies = list(zenoh_session.get("fmguard/zzz/status", timeout=5))
    assert len(replies) == 1 and replies[0].err is not None


def test_key_expression_splits_a_feed(
    service, zenoh_session, collector, matched_publisher, wait_for
):
    a = service(keys="fmguard/sub-a$*/measurements", prefix="fmguard")
    b = service(keys="fmguard/sub-b$*/measurements", prefix="fmguard")
    est = collector(zenoh_session, "fmguard/*/estimates")
    rng = np.random.default_rng(0)
    for sid in ("sub-a1", "sub-b1", "sub-b2"):
        publish(matched_publisher(zenoh_session, f"fmguard/{sid}/measurements"), range(3), rng)
    wait_for(lambda: len(est) == 9, 10, what="9 estimates")
    assert sorted(a.runtime.streams) == ["sub-a1"]
    assert sorted(b.runtime.streams) == ["sub-b1", "sub-b2"]
