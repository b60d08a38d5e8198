"""A jump that would stall the service while filling it, and a stream locked in alarm.

Measured before the fix: a jump filled up to L steps under the runtime lock (L=2048, m=34:
the service stalled 3.9 s); a stream locked in alarm wrote a full alarm row per step
(42.9 MB/min).
"""

from __future__ import annotations

import time

import httpx
import numpy as np
from fmguard.payloads import encode_json

RNG = np.random.default_rng(2)


def put(pub, k: int, m: int, bias: float = 0.0) -> None:
    y = np.sin(0.05 * k + np.arange(m)) + RNG.normal(0, 0.01, m) + bias
    p, e, _ = encode_json(k, y, time.time())
    pub.put(p, encoding=e)


def test_a_long_gap_fills_at_most_max_fill_per_round(
    service, zenoh_session, matched_publisher, latency_probe, paced, wait_for
):
    m, L = 34, 512
    svc = service(defaults={"L": L, "T_c": 700}, limits={"max_jump": 5000})
    probe = latency_probe(zenoh_session, "fmguard/small/estimates")
    small = paced(matched_publisher(zenoh_session, "fmguard/small/measurements"), 50.0, 2)
    pub = matched_publisher(zenoh_session, "fmguard/big/measurements")
    n0 = L + 1 + 700 + 20  # warmup, calibration, then online
    for k in range(n0):
        put(pub, k, m)
    http = httpx.Client(base_url=svc.url)
    wait_for(lambda: http.get("/streams/big/status").json()["samples"] == n0, 60, 0.1)
    assert http.get("/streams/big/status").json()["phase"] == "online"
    mark = probe.mark()
    for j in range(5):  # five jumps of 3000 missing samples each (L would be 512 fills each)
        put(pub, n0 + (j + 1) * 3001 - 1, m)
        time.sleep(0.3)
    time.sleep(0.5)
    small.stop()
    lat = probe.since(mark)
    st = http.get("/streams/big/status").json()
    rounds = svc.runtime.metrics.round_latency
    print(
        f"\n5 jumps of 3000 (L={L}, m={m}): filled {st['filled']}, missing {st['missing']}; "
        f"small stream p99 {np.percentile(lat, 99) * 1e3:.1f} ms, max {lat.max() * 1e3:.1f} ms "
        f"({len(lat)} samples); rounds {rounds._sum.get():.2f} s in all"
    )
    assert st["filled"] == 5 * 32 and st["missing"] == 5 * 3000 and st["gaps"] == 5
    assert len(lat) >= 60 and float(np.percentile(lat, 99)) < 0.25


def test_alarm_lock_writes_one_run_and_pages_are_capped(
    service, zenoh_session, matched_publisher, wait_for, tmp_path
):
    db = tmp_path / "lock.db"
    svc = service(db=db, queue_size=10_000, defaults={"L": 30, "T_c": 20, "profile": "paper"})
    pub = matched_publisher(zenoh_session, "fmguard/lock/measurements")
    for k in range(60):
        put(pub, k, 3)
    http = httpx.Client(base_url=svc.url)
    wait_for(lambda: http.get("/streams/lock/status").json()["samples"] == 60, 10)
    svc.store.checkpoint()
    size0 = svc.store.size_bytes()
    for k in range(60, 3060):
        put(pub, k, 3, bias=5.0)
    wait_for(lambda: http.get("/streams/lock/status").json()["samples"] == 3060, 30, 0.1)
    st = http.get("/streams/lock/status").json()
    log = http.get("/streams/lock/alarms", params={"since": 60}).json()
    assert st["alarms"] >= 3000 and log["count"] == 1
    (run,) = log["data"]
    # (a noise alarm just before the attack may open the run a step or two early)
    assert run["k"] <= 60 and run["last_k"] == 3059
    assert run["count"] == run["last_k"] - run["k"] + 1 >= 3000
    svc.store.checkpoint()  # the WAL (recycled at ~4 MB) into the file
    grown = svc.store.size_bytes() - size0
    print(f"\n3000 alarms in one run: 1 row; database grew {grown / 1e3:.0f} kB")
    assert grown < 200_000  # one full row per step: ~3000 x 200 bytes of vectors and keys
    assert svc.runtime.service_status()["alarm_log"]["runs"] >= 1
    assert http.get("/streams/lock/alarms", params={"limit": 1001}).status_code == 422
