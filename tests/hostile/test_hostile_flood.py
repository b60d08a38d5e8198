"""A flooding publisher: bounded queues, fair rounds, every sample counted exactly once.

Measured before the fix (37.8 k msg/s for 30 s): 992,095 ``queue_full``, ~12 % of the flood's
samples never counted, ``queue_full`` counted again as ``missing``, and an unrelated stream's
p50 latency 2.4 ms -> 1.37 s (each shed sample was answered on the errors key, BLOCK, by the
worker). Now a stream's shed samples are answered once per round, counted once.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]

#: the unrelated stream's p99 under the flood may be at most this multiple of its p99 before
#: (or FLOOR_S, whichever is larger: on a 2-core machine shared with others a few ms of
#: scheduling noise is a large multiple of a ~2 ms baseline). Measured here: see the report.
P99_MULTIPLE = 20.0
FLOOR_S = 0.25
#: samples/s of the flood: 20 k/s, 400x the quiet stream's 50 Hz. Above ~30 k/s from a BLOCK
#: publisher the Zenoh transport from the router to this (Python) service stalls and is closed
#: (field notes sec. 7), losing samples of every stream before the service sees them: that
#: limit is the transport's, to be bounded at the router (downsampling, ACL), not here.
FLOOD_RATE = 20_000.0


FLOODER = """
import sys, time
import numpy as np
import zenoh
from fmguard.payloads import encode_binary
from fmguard.zenoh_flags import make_config

endpoint, key, seconds, m = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
rate = float(sys.argv[5])  # samples per second, paced per millisecond
with zenoh.open(make_config("client", connect=[endpoint])) as s:
    pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    while not pub.matching_status.matching:
        time.sleep(0.01)
    time.sleep(0.2)
    print("ready", flush=True)
    y, k = np.zeros(m), 0
    sys.stdin.readline()  # go
    t0 = time.monotonic()
    while (now := time.monotonic()) < t0 + seconds:
        while k < (now - t0) * rate:
            p, e, a = encode_binary(k, y + (k % 7) * 0.01)
            pub.put(p, encoding=e, attachment=a)
            k += 1
        time.sleep(0.0005)
    print(k, flush=True)
"""


def start_flooder(endpoint: str, key: str, seconds: float, m: int, rate: float) -> subprocess.Popen:
    """A flooding publisher in a process of its own (a flooder in the test's own interpreter
    would compete with the service for the GIL, which a real one does not)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", FLOODER, endpoint, key, str(seconds), str(m), str(rate)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.parametrize("shed", ["drop-newest", "drop-oldest"])
def test_flood_is_shed_counted_once_and_does_not_delay_others(
    service, zenoh_router, zenoh_session, matched_publisher, latency_probe, paced, wait_for,
    shed,
):  # fmt: skip
    svc = service(queue_size=256, limits={"shed": shed}, defaults={"L": 20, "T_c": 40})
    probe = latency_probe(zenoh_session, "fmguard/quiet/estimates")
    quiet_pub = matched_publisher(zenoh_session, "fmguard/quiet/measurements")
    flooder = start_flooder(zenoh_router, "fmguard/flood/measurements", 5.0, 4, FLOOD_RATE)
    quiet = paced(quiet_pub, 50.0, 4)
    time.sleep(3.0)  # warmup + calibration of the quiet stream, then its baseline
    mark = probe.mark()
    time.sleep(2.0)
    base = probe.since(mark)
    mark = probe.mark()
    flooder.stdin.write("go\n")
    flooder.stdin.flush()
    n = int(flooder.stdout.readline())
    assert flooder.wait(10) == 0
    under = probe.since(mark)
    sent_quiet = quiet.stop()
    http = httpx.Client(base_url=svc.url)
    rt = svc.runtime
    # Zenoh delivers what it delivers (a flood can make it lose some in transit, before the
    # service sees them): the service counts every sample its subscriber was handed
    wait_for(lambda: rt.intake.arrived("flood") >= n or (time.sleep(2) or True), 10)
    assert rt.drain(30)
    arrived = rt.intake.arrived("flood")
    st = http.get("/streams/flood/status").json()
    # exactly once: each sample accepted or rejected with one reason; a shed one is no gap
    assert st["samples"] + st["rejected_total"] == st["received"] == arrived <= n
    assert set(st["rejected"]) <= {"queue_full"} and st["shed"] == st["rejected"].get(
        "queue_full", 0
    )
    # every k up to the last consumed is accounted once: stepped, shed, or missing (lost in
    # transit, never received); shed samples after the last consumed one wait in shed_pending
    pending = rt.streams["flood"].shed_pending
    assert st["samples"] + st["shed"] + st["missing"] == st["last_seq"] + 1 + pending
    assert st["missing"] == (n - arrived if n > st["last_seq"] else st["missing"])
    assert st["shed"] > 0  # it did flood its queue
    q = http.get("/streams/quiet/status").json()
    assert q["received"] == q["samples"] == sent_quiet and q["rejected"] == {}
    b99, u99 = float(np.percentile(base, 99)), float(np.percentile(under, 99))
    print(
        f"\n[{shed}] flood {n} samples in 5 s ({n / 5:.0f}/s), {n - arrived} lost in transit: "
        f"{st['samples']} stepped, "
        f"{st['shed']} shed; quiet p50/p99 {np.median(base) * 1e3:.1f}/{b99 * 1e3:.1f} ms before, "
        f"{np.median(under) * 1e3:.1f}/{u99 * 1e3:.1f} ms under the flood ({len(under)} samples)"
    )
    assert len(under) >= 200  # the quiet stream kept being served at 50 Hz
    assert u99 <= max(P99_MULTIPLE * b99, FLOOR_S), (b99, u99)
