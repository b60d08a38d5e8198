"""A forger on a stream's measurement key: sequence numbers that would mute it.

Measured before the fix: one sample with k = 10**15 made every later genuine sample
``out_of_order`` (and survived a restart, being in the snapshot); k >= 2**63 broke every
snapshot sweep (SQLite INTEGER is int64).
"""

from __future__ import annotations

import json

import httpx
import numpy as np
from fmguard.payloads import encode_json

RNG = np.random.default_rng(5)


def put(pub, k: int, m: int = 2) -> None:
    p, e, _ = encode_json(k, np.sin(0.1 * k + np.arange(m)) + RNG.normal(0, 0.01, m))
    pub.put(p, encoding=e)


def test_one_forged_k_does_not_mute_the_stream_nor_break_snapshots(
    service, zenoh_session, matched_publisher, collector, wait_for, tmp_path
):
    db = tmp_path / "forge.db"
    svc = service(db=db, snapshot_interval=0.2, defaults={"L": 20, "T_c": 20})
    errors = collector(zenoh_session, "fmguard/s/errors")
    pub = matched_publisher(zenoh_session, "fmguard/s/measurements")
    for k in range(50):
        put(pub, k)
    pub.put(b'{"k": 1000000000000000, "y": [0.0, 0.0]}', encoding="application/json")
    pub.put(b'{"k": 9223372036854775808, "y": [0.0, 0.0]}', encoding="application/json")
    for k in range(50, 100):
        put(pub, k)
    http = httpx.Client(base_url=svc.url)
    wait_for(lambda: http.get("/streams/s/status").json()["samples"] == 100, 10)
    st = http.get("/streams/s/status").json()
    assert st["last_seq"] == 99 and st["rejected"] == {"suspected_forgery": 1, "wrong_type": 1}
    assert st["gaps"] == 0 and st["missing"] == 0
    wait_for(lambda: len(errors) == 2, 5)
    reasons = sorted(e["reason"] for e in errors.snapshot())
    assert reasons == ["suspected_forgery", "wrong_type"]
    # the snapshot sweeps keep working (k is an int64), and a restart resumes at k = 99
    wait_for(lambda: svc.store.snapshots().get("s", {}).get("seq") == 99, 5, what="snapshot")
    svc.stop()
    svc2 = service(db=db, defaults={"L": 20, "T_c": 20})
    pub2 = matched_publisher(zenoh_session, "fmguard/s/measurements")
    put(pub2, 100)
    http2 = httpx.Client(base_url=svc2.url)
    wait_for(lambda: http2.get("/streams/s/status").json()["last_seq"] == 100, 10)
    assert "out_of_order" not in http2.get("/streams/s/status").json()["rejected"]


def test_a_publisher_that_really_jumped_is_followed_after_resync(
    service, zenoh_session, matched_publisher, wait_for
):
    svc = service(limits={"max_jump": 100, "forgery_resync": 5}, defaults={"L": 20, "T_c": 20})
    pub = matched_publisher(zenoh_session, "fmguard/j/measurements")
    for k in range(30):
        put(pub, k)
    for k in range(10_000, 10_010):  # a real jump (e.g. the publisher's counter was reset up)
        put(pub, k)
    http = httpx.Client(base_url=svc.url)
    wait_for(lambda: http.get("/streams/j/status").json()["last_seq"] == 10_009, 10)
    st = http.get("/streams/j/status").json()
    # 4 rejected while the run built up, the 5th resynchronised, the next 5 accepted
    assert st["rejected"] == {"suspected_forgery": 4} and st["sequence_resyncs"] == 1
    assert st["samples"] == 30 + 6 and st["filled"] == 0  # nothing filled across the jump
    assert st["samples"] + st["rejected_total"] == st["received"] == 40


def test_interleaved_forger_cannot_resync(service, zenoh_session, matched_publisher, wait_for):
    """A forger's consistent run is broken by every genuine sample in between."""
    svc = service(limits={"max_jump": 100, "forgery_resync": 3}, defaults={"L": 20, "T_c": 20})
    pub = matched_publisher(zenoh_session, "fmguard/i/measurements")
    for k in range(200):
        put(pub, k)
        if k >= 30:
            put(pub, 10**12 + k)  # forged, each one ahead of the forger's previous
    http = httpx.Client(base_url=svc.url)
    wait_for(lambda: http.get("/streams/i/status").json()["received"] == 200 + 170, 10)
    st = http.get("/streams/i/status").json()
    assert st["last_seq"] == 199 and st["samples"] == 200 and st["sequence_resyncs"] == 0
    assert st["rejected"] == {"suspected_forgery": 170}
    assert json.dumps(st)


def test_restart_policy(service, zenoh_session, matched_publisher, wait_for):
    svc = service(limits={"allow_restart": False}, defaults={"L": 20, "T_c": 20})
    pub = matched_publisher(zenoh_session, "fmguard/r/measurements")
    for k in [*range(10), 0]:
        put(pub, k)
    http = httpx.Client(base_url=svc.url)
    wait_for(lambda: http.get("/streams/r/status").json()["received"] == 11, 10)
    st = http.get("/streams/r/status").json()
    assert st["rejected"] == {"restart_refused": 1} and st["sequence_restarts"] == 0
