"""JSON published with Zenoh's default encodings, over a real Zenoh router on loopback.

A plain ``session.put(key, json_text)`` carries ``zenoh/bytes``; ``zenoh/string`` and
``text/plain`` are as common. The service reads the JSON form under any of them and still
rejects, with its reason, what it cannot read.
"""

from __future__ import annotations

import json
import struct

import httpx
import numpy as np
import zenoh

KEY = "fmguard/plain/measurements"


def sample(k: int) -> str:
    y = [float(np.sin(0.1 * k + c)) for c in range(3)]
    return json.dumps({"k": k, "y": y})


def test_json_with_default_encodings_is_accepted(
    service, zenoh_session, collector, matched_publisher, wait_for
):
    svc = service(defaults={"L": 10, "T_c": 10})
    est = collector(zenoh_session, "fmguard/plain/estimates")
    errors = collector(zenoh_session, "fmguard/plain/errors")
    pub = matched_publisher(zenoh_session, KEY)  # a publisher declared without an encoding
    pub.put(sample(0))  # str payload, default encoding
    pub.put(sample(1).encode())  # bytes payload, default encoding
    pub.put(sample(2), encoding=zenoh.Encoding.ZENOH_STRING)
    pub.put(sample(3), encoding=zenoh.Encoding.ZENOH_BYTES)
    pub.put(sample(4), encoding=zenoh.Encoding.TEXT_PLAIN)
    pub.put(sample(5), encoding=zenoh.Encoding.TEXT_PLAIN.with_schema("utf-8"))
    zenoh_session.put(KEY, sample(6))  # the plainest put there is
    # what it cannot read: binary floats without their encoding, text that is not JSON
    pub.put(struct.pack("<3d", 1, 2, 3), attachment=struct.pack("<qd", 7, 0.0))
    pub.put("1.0,2.0,3.0", encoding=zenoh.Encoding.TEXT_PLAIN)
    pub.put(sample(7), encoding="application/cbor")
    wait_for(lambda: len(est) == 7 and len(errors) == 3, 10, what="7 estimates, 3 errors")
    assert [e["k"] for e in est.snapshot()] == list(range(7))
    errs = errors.snapshot()
    assert [e["reason"] for e in errs] == ["unsupported_encoding"] * 3
    assert "zenoh/bytes" in errs[0]["detail"] and "not JSON" in errs[0]["detail"]
    assert "text/plain" in errs[1]["detail"]
    status = httpx.get(f"{svc.url}/streams/plain/status", timeout=5).json()
    assert status["samples"] == 7 and status["rejected"] == {"unsupported_encoding": 3}
