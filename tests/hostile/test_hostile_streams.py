"""A publisher inventing stream ids: limits, admission, creation rate, idle removal.

Measured before the fix: 200 ids x 32 kB samples created 200 streams of 4096 channels
(+648 MB). Each refusal here is counted exactly, and costs no stream, queue or metric child.
"""

from __future__ import annotations

import httpx
import numpy as np
from fmguard.payloads import encode_json

TOKEN = "hostile-streams-token-0123"


def put_json(session, key: str, k: int, y) -> None:
    import zenoh

    p, e, _ = encode_json(k, y)
    session.put(key, p, encoding=e, congestion_control=zenoh.CongestionControl.BLOCK)


def wait_refused(svc, wait_for, n: int) -> dict:
    def got():
        st = svc.runtime.service_status()
        return st if sum(st["refused"].values()) >= n else None

    return wait_for(got, 20, 0.05, what=f"{n} refusals")


def test_invented_ids_beyond_max_streams_cost_nothing(
    service, zenoh_session, matched_publisher, wait_for
):
    svc = service(limits={"max_streams": 10, "new_streams_per_s": 1e6, "new_streams_burst": 1000})
    # one matched publisher keeps the first samples from being lost while the route forms
    matched_publisher(zenoh_session, "fmguard/warm/measurements")
    fat = np.zeros(4096)  # ~16-32 kB JSON: a 4096-channel stream before the fix
    for i in range(40):
        put_json(zenoh_session, f"fmguard/fat{i}/measurements", 0, fat)
    # 40 fat samples: too many channels (256 by default), counted, no stream, no queue (a fat
    # id holds one of the max_streams slots while its sample waits to be decoded, so some may
    # be refused as stream_limit already: each is counted once, under one of the two)
    fat_refused = wait_refused(svc, wait_for, 40)["refused"]
    assert sum(fat_refused.values()) == 40 and fat_refused["too_many_channels"] >= 10
    assert not svc.runtime.streams
    for i in range(60):
        put_json(zenoh_session, f"fmguard/id{i}/measurements", 0, [1.0, 2.0])
    st = wait_refused(svc, wait_for, 40 + 50)
    wait_for(lambda: len(svc.runtime.streams) == 10 and not svc.runtime.pending(), 10)
    rt = svc.runtime
    limit_refused = st["refused"]["stream_limit"] - fat_refused.get("stream_limit", 0)
    assert limit_refused == 50 and sum(st["refused"].values()) == 90, st["refused"]
    assert sorted(rt.streams) == sorted(f"id{i}" for i in range(10))
    assert rt.intake.heads()[1] == 10  # queues of the ten streams only
    assert rt.intake.submitted == 100
    metrics = httpx.get(svc.url + "/metrics").text
    children = {ln.split('stream="')[1].split('"')[0] for ln in metrics.splitlines()
                if ln.startswith("fmguard_rejected_total{")}  # fmt: skip
    assert children == {"*"}  # refused ids share one label
    # memory per stream is stated, and the service total is their sum
    one = httpx.get(svc.url + "/streams/id0/status").json()["memory_bytes"]
    assert 0 < one < 2e6 and rt.service_status()["memory_bytes"] == 10 * one


def test_creation_rate_limit(service, zenoh_session, matched_publisher, wait_for):
    svc = service(limits={"new_streams_per_s": 0.5, "new_streams_burst": 3})
    matched_publisher(zenoh_session, "fmguard/warm/measurements")
    for i in range(20):
        put_json(zenoh_session, f"fmguard/r{i}/measurements", 0, [1.0])
    st = wait_refused(svc, wait_for, 17)
    # the three admitted samples may still be in their round when the refusals are counted
    wait_for(lambda: len(svc.runtime.streams) == 3, 10, what="3 streams")
    assert st["refused"] == {"stream_rate": 17} and len(svc.runtime.streams) == 3


def test_token_means_only_configured_streams_are_admitted(
    service, zenoh_session, matched_publisher, wait_for
):
    svc = service(token=TOKEN)  # a token: admission defaults to "configured"
    assert svc.admit == "configured"
    http = httpx.Client(base_url=svc.url, headers={"Authorization": f"Bearer {TOKEN}"})
    assert http.put("/streams/ok", json={"channels": 2}).status_code == 201
    pub = matched_publisher(zenoh_session, "fmguard/ok/measurements")
    for k in range(5):
        put_json(zenoh_session, "fmguard/intruder/measurements", k, [1.0, 2.0])
        p, e, _ = encode_json(k, [1.0, 2.0])
        pub.put(p, encoding=e)
    wait_for(lambda: http.get("/streams/ok/status").json()["samples"] == 5, 10)
    st = wait_refused(svc, wait_for, 5)
    assert st["refused"] == {"not_admitted": 5} and sorted(svc.runtime.streams) == ["ok"]
    # a configuration beyond a limit is refused by the API (422), before any allocation
    r = http.put("/streams/huge", json={"channels": 4000, "T_c": 5000})
    assert r.status_code == 422 and "max-channels" in r.json()["detail"]


def test_pattern_admission_and_idle_removal(service, zenoh_session, matched_publisher, wait_for):
    svc = service(limits={"admit": "pattern", "admit_pattern": "plant-[0-9]+", "idle_timeout": 1.0})
    http = httpx.Client(base_url=svc.url)
    assert http.put("/streams/kept", json={"channels": 1}).status_code == 201
    matched_publisher(zenoh_session, "fmguard/warm/measurements")
    for sid in ("plant-1", "plant-x", "kept"):
        put_json(zenoh_session, f"fmguard/{sid}/measurements", 0, [1.0])
    wait_refused(svc, wait_for, 1)
    wait_for(lambda: "plant-1" in svc.runtime.streams, 10)
    assert svc.runtime.service_status()["refused"] == {"not_admitted": 1}
    assert http.get("/streams/plant-1/status").json()["auto_created"] is True
    # idle for more than a second: the auto-created stream goes, the configured one stays
    wait_for(lambda: "plant-1" not in svc.runtime.streams, 10, what="idle removal")
    assert sorted(svc.runtime.streams) == ["kept"] and svc.runtime.idle_removed == 1
    assert "plant-1" not in svc.store.streams()
