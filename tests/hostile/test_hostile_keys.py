"""Stream ids from the bus are checked as one safe key chunk (fmguard.keys.check_stream_id):
a sample on an unsafe id is dropped and counted, creates nothing, and the status queryable
answers every valid stream."""

from __future__ import annotations

import json

import httpx
import numpy as np


def test_unsafe_ids_on_the_bus_are_dropped_and_counted(service, zenoh_session, wait_for):
    svc = service(defaults={"L": 10, "T_c": 20})
    y = [1.0, 2.0]
    for sid in ("bad id", "caf\u00e9", "a@b", "ok-1", "ok.2"):
        for k in range(3):
            payload = json.dumps({"k": k, "y": list(np.add(y, 0.01 * k))})
            zenoh_session.put(f"fmguard/{sid}/measurements", payload)
    wait_for(lambda: sorted(svc.runtime.streams) == ["ok-1", "ok.2"], 10, what="the two safe ids")
    wait_for(lambda: svc.bus.bad_keys == 9, 10, what="9 unsafe samples counted")
    replies = list(zenoh_session.get("fmguard/*/status", timeout=5))
    keys = sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
    assert keys == ["fmguard/ok-1/status", "fmguard/ok.2/status"]
    assert all(r.ok is not None for r in replies)  # no error reply
    listed = httpx.get(f"{svc.url}/streams", timeout=5).json()
    assert sorted(s["id"] for s in listed["data"]) == ["ok-1", "ok.2"]
