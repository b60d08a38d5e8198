"""A slow subscriber: it must not stall the service for other streams.

Measured before the fix: estimates were published with congestion control BLOCK, and one
subscriber taking 10 ms per sample pushed another stream's p99 to 4.8 s. Now estimates are
DROP (priority DATA_LOW) and alarms/errors, still BLOCK, leave the worker through an outbox
thread (slow puts and a full outbox are counted).
"""

from __future__ import annotations

import time

import httpx
import numpy as np
from fmguard.payloads import encode_json

#: bound on the unrelated stream's p99 while a subscriber sleeps 10 ms per sample (generous:
#: measured here, see the report; before the fix 4.8 s)
P99_BOUND_S = 0.25


def test_slow_subscriber_of_estimates_and_alarms_does_not_delay_other_streams(
    service, zenoh_session, second_session, matched_publisher, latency_probe, paced, wait_for
):
    svc = service(defaults={"L": 20, "T_c": 20, "profile": "paper"})
    assert svc.bus.publish_status()["estimates"] == "drop"
    slow_seen = []

    def slow(sample) -> None:  # 10 ms per sample, in its own session
        time.sleep(0.01)
        slow_seen.append(str(sample.key_expr))

    sub = second_session.declare_subscriber("fmguard/slow/**", slow)
    probe = latency_probe(zenoh_session, "fmguard/other/estimates")
    other = paced(matched_publisher(zenoh_session, "fmguard/other/measurements"), 50.0, 3)
    slow_pub = matched_publisher(zenoh_session, "fmguard/slow/measurements")
    time.sleep(2.0)
    mark = probe.mark()
    # 300 samples/s for 4 s, biased after calibration: every online step alarms (paper profile)
    rng = np.random.default_rng(1)
    k, t_end = 0, time.monotonic() + 4.0
    while time.monotonic() < t_end:
        for _ in range(3):
            y = np.sin(0.1 * k + np.arange(2)) + rng.normal(0, 0.01, 2) + (5.0 if k > 60 else 0)
            p, e, _ = encode_json(k, y, time.time())
            slow_pub.put(p, encoding=e)
            k += 1
        time.sleep(0.01)
    under = probe.since(mark)
    other.stop()
    sub.undeclare()
    http = httpx.Client(base_url=svc.url)
    wait_for(lambda: http.get("/streams/slow/status").json()["samples"] == k, 20, 0.1)
    st = http.get("/streams/slow/status").json()
    log = http.get("/streams/slow/alarms").json()
    pub = svc.bus.publish_status()
    u50, u99 = float(np.median(under)), float(np.percentile(under, 99))
    print(
        f"\nslow subscriber: {k} samples on the slow stream, {st['alarms']} alarms, "
        f"{len(slow_seen)} reached the slow subscriber; other stream p50/p99 "
        f"{u50 * 1e3:.1f}/{u99 * 1e3:.1f} ms ({len(under)} samples); publishing {pub}"
    )
    assert st["alarms"] > 0.8 * (k - 61 - 20)  # locked in alarm
    assert sum(r["count"] for r in log["data"]) == st["alarms"]  # every alarm in the log
    assert len(under) >= 150 and u99 <= P99_BOUND_S, (u50, u99)
