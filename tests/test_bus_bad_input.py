"""Over 10,000 malformed payloads mixed with good samples, over a real Zenoh router.

The service must survive all of them, count each by its reason (status, errors key, metrics)
and still process every good sample.
"""

from __future__ import annotations

import json
import logging
import math
import struct
from collections import Counter

import httpx
import numpy as np
from fmguard.payloads import BINARY_ENCODING, JSON_ENCODING, encode_binary, encode_json

M = 4
STREAMS = 10
GOOD = 120  # per stream: warmup 21 + calibration 20, then online
BAD_PER_GOOD = 9  # -> 10 * 120 * 9 = 10,800 bad payloads


def good(k: int, s: int, rng) -> np.ndarray:
    return np.sin(0.1 * k + np.arange(M) + s) + rng.normal(0, 0.01, M)


def att(k: int) -> bytes:
    return struct.pack("<qd", k, math.nan)


# (reason, payload, encoding, attachment) makers; k is the next good sequence number
BAD_KINDS = [
    ("non_finite", lambda k: (b'{"k":%d,"y":[1,NaN,2,3]}' % k, JSON_ENCODING, None)),
    ("non_finite", lambda k: (b'{"k":%d,"y":[Infinity,1,2,3]}' % k, JSON_ENCODING, None)),
    ("non_finite", lambda k: (struct.pack("<4d", 1, math.inf, 0, 0), BINARY_ENCODING, att(k))),
    ("non_finite", lambda k: (struct.pack("<4d", math.nan, 1, 0, 0), BINARY_ENCODING, att(k))),
    ("wrong_length", lambda k: (b'{"k":%d,"y":[1,2,3]}' % k, JSON_ENCODING, None)),
    ("wrong_length", lambda k: (struct.pack("<5d", 1, 2, 3, 4, 5), BINARY_ENCODING, att(k))),
    ("wrong_type", lambda k: (b'{"k":%d,"y":"1,2,3,4"}' % k, JSON_ENCODING, None)),
    ("wrong_type", lambda k: (b'{"k":"%d","y":[1,2,3,4]}' % k, JSON_ENCODING, None)),
    ("wrong_type", lambda k: (b'{"k":%d,"y":[1,2,true,4]}' % k, JSON_ENCODING, None)),
    ("truncated_binary", lambda k: (struct.pack("<4d", 1, 2, 3, 4)[:-3], BINARY_ENCODING, att(k))),
    ("bad_attachment", lambda k: (struct.pack("<4d", 1, 2, 3, 4), BINARY_ENCODING, None)),
    ("bad_attachment", lambda k: (struct.pack("<4d", 1, 2, 3, 4), BINARY_ENCODING, b"\x00" * 5)),
    ("empty", lambda k: (b"", JSON_ENCODING, None)),
    ("invalid_json", lambda k: (b'{"k":%d,"y":[1,2' % k, JSON_ENCODING, None)),
    ("invalid_json", lambda k: (b"\x00\x01garbage", JSON_ENCODING, None)),
    ("unknown_field", lambda k: (b'{"k":%d,"y":[1,2,3,4],"evil":1}' % k, JSON_ENCODING, None)),
    ("missing_field", lambda k: (b'{"y":[1,2,3,4]}', JSON_ENCODING, None)),
    ("not_an_object", lambda k: (b"[1,2,3,4]", JSON_ENCODING, None)),
    ("unsupported_encoding", lambda k: (b'{"k":%d,"y":[1,2,3,4]}' % k, "image/png", None)),
    ("unsupported_encoding", lambda k: (b"1,2,3,4", "text/plain", None)),  # a default, not JSON
    ("duplicate", None),  # the previous good sample again
]
OVERSIZED = b'{"k":1,"y":[' + b"1.0," * 80_000 + b"1.0]}"  # ~320 kB > 256 kB limit


def test_ten_thousand_bad_payloads(
    service, zenoh_session, collector, matched_publisher, wait_for, caplog
):
    caplog.set_level(logging.WARNING)
    svc = service(queue_size=100_000, defaults={"L": 20, "T_c": 20})
    errors = collector(zenoh_session, "fmguard/*/errors")
    est = collector(zenoh_session, "fmguard/*/estimates")
    rng = np.random.default_rng(7)
    pubs = [
        matched_publisher(zenoh_session, f"fmguard/bad{s}/measurements") for s in range(STREAMS)
    ]
    sent: dict[str, Counter] = {f"bad{s}": Counter() for s in range(STREAMS)}
    n_bad = 0
    for k in range(GOOD):
        for s, pub in enumerate(pubs):
            p, e, a = (encode_binary if k % 2 else encode_json)(k, good(k, s, rng), None)
            pub.put(p, encoding=e, attachment=a)
            if k == 0:
                continue  # first sample good, so every stream exists with m = 4
            for j in range(BAD_PER_GOOD):
                reason, make = BAD_KINDS[(k * BAD_PER_GOOD + j + s) % len(BAD_KINDS)]
                if make is None:
                    p, e, a = (encode_binary if k % 2 else encode_json)(k, good(k, s, rng), None)
                else:
                    p, e, a = make(k + 1)
                pub.put(p, encoding=e, attachment=a)
                sent[f"bad{s}"][reason] += 1
                n_bad += 1
        if k % 40 == 1:  # a few oversized payloads too (each ~320 kB)
            pubs[0].put(OVERSIZED, encoding=JSON_ENCODING)
            sent["bad0"]["oversized"] += 1
            n_bad += 1
    assert n_bad >= 10_000
    wait_for(lambda: len(errors) == n_bad, 120, 0.1, what=f"{n_bad} error answers")
    wait_for(lambda: len(est) == STREAMS * GOOD, 30, 0.1, what="every good sample's estimate")

    http = httpx.Client(base_url=svc.url, timeout=10)
    assert http.get("/healthz").status_code == 200
    answered: dict[str, Counter] = {sid: Counter() for sid in sent}
    for e in errors.snapshot():
        answered[e["stream"]][e["reason"]] += 1
    assert answered == sent
    for sid, counts in sent.items():
        st = http.get(f"/streams/{sid}/status").json()
        assert st["rejected"] == dict(counts)
        assert st["samples"] == GOOD and st["last_seq"] == GOOD - 1 and st["gaps"] == 0
        assert st["phase"] == "online"
    by_stream = Counter(e["stream"] for e in est.snapshot())
    assert by_stream == {sid: GOOD for sid in sent}
    metrics = http.get("/metrics").text
    total = sum(
        float(line.rsplit(" ", 1)[1])
        for line in metrics.splitlines()
        if line.startswith("fmguard_rejected_total{")
    )
    assert total == n_bad
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], "worker errors logged"
    assert svc.runtime._thread is not None and svc.runtime._thread.is_alive()
    json.dumps(st)  # status stays JSON-able
