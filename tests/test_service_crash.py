"""Crash test: ``fmguard serve`` SIGKILLed while online, restarted on the same database.

The stream must come back online with the same ``tau_s`` and ``sigma_hat`` (no
recalibration), every alarm seen on the bus before the kill must be in the durable log, and
the samples sent while it was down must show up as a gap.
"""

from __future__ import annotations

import signal
import threading
import time

import httpx
import numpy as np
from fmguard.payloads import encode_binary


class Feeder(threading.Thread):
    """Publishes a 3-channel stream at ~rate Hz; once attacked, about one sample in 7, at
    random, carries a bias of 100 noise sd. (At random, not every 7th: a periodic pattern is
    forecastable once the quarantine re-admits it, its stated leakage, and the test needs
    alarms, not a detection claim: with every 7th sample the stream raised 8-10 alarms in
    2,400 steps, depending on the detector's tuning.)"""

    def __init__(self, pub, rate: float = 200.0) -> None:
        super().__init__(daemon=True)
        self.pub, self.period = pub, 1.0 / rate
        self.k = 0
        self.attack = threading.Event()
        self.halt = threading.Event()
        self.rng = np.random.default_rng(11)
        self.hits = np.random.default_rng(5)  # which samples carry the bias

    def run(self) -> None:
        t_next = time.perf_counter()
        while not self.halt.is_set():
            k = self.k
            y = np.array([np.sin(0.1 * k), np.cos(0.13 * k), np.sin(0.07 * k)])
            y += self.rng.normal(0, 0.01, 3)
            if self.attack.is_set() and self.hits.random() < 1 / 7:
                y += 1.0
            p, e, a = encode_binary(k, y, time.time())
            self.pub.put(p, encoding=e, attachment=a)
            self.k += 1
            t_next += self.period
            time.sleep(max(0.0, t_next - time.perf_counter()))


def test_sigkill_and_restart_resumes_online(
    tmp_path, service_process, zenoh_session, collector, matched_publisher, wait_for
):
    db = tmp_path / "crash.db"
    # --max-jump: the downtime must read as a gap however long the restart takes here (at
    # 200 Hz the default 1000 is 5 s; beyond it the jump is a counted resync, which this
    # durability test is not about)
    args = ("--L", "20", "--T-c", "20", "--snapshot-interval", "0.5", "--max-jump", "100000")
    svc = service_process(db, *args).wait_ready()
    alarms = collector(zenoh_session, "fmguard/crash/alarms")
    pub = matched_publisher(zenoh_session, "fmguard/crash/measurements")
    feeder = Feeder(pub)
    feeder.start()
    try:
        http = httpx.Client(base_url=svc.url, timeout=5)

        def online_and_persisted():
            r = http.get("/streams/crash/status")
            if r.status_code != 200:
                return None
            st = r.json()
            ok = st["phase"] == "online" and st["snapshot"]["phase"] == "online"
            return st if ok else None

        before = wait_for(online_and_persisted, 30, 0.05, what="online and snapshotted")
        feeder.attack.set()
        wait_for(lambda: len(alarms) >= 10, 30, what="10 alarms on the bus")
        assert svc.kill(signal.SIGKILL) == -signal.SIGKILL
        seen = sorted(a["k"] for a in alarms.snapshot())  # nothing arrives after the kill
        k_killed = feeder.k
        # samples keep coming while the service is down: at least 30 of them
        wait_for(lambda: feeder.k >= k_killed + 30, 30, what="30 samples while down")
        k_down = feeder.k

        svc2 = service_process(db, *args).wait_ready()
        http2 = httpx.Client(base_url=svc2.url, timeout=5)
        after = http2.get("/streams/crash/status").json()
        assert after["phase"] == "online"
        assert after["tau_s"] == before["tau_s"]
        assert after["calibration"]["sigma_hat_diag"] == before["calibration"]["sigma_hat_diag"]
        assert after["calibration"]["sigma_hat_logdet"] == before["calibration"]["sigma_hat_logdet"]
        assert after["calibration"]["calibrations"] == 1

        log = http2.get("/streams/crash/alarms", params={"limit": 1000}).json()
        logged = {k for a in log["data"] for k in range(a["k"], a["last_k"] + 1)}  # runs
        assert set(seen) <= logged, f"alarms published but not logged: {set(seen) - logged}"

        wait_for(
            lambda: http2.get("/streams/crash/status").json()["last_seq"] > k_down, 30,
            what="samples after the restart",
        )  # fmt: skip
        st = http2.get("/streams/crash/status").json()
        assert st["phase"] == "online" and st["calibration"]["calibrations"] == 1
        # the downtime is a gap: at least the samples sent while no service was up
        assert st["gaps"] >= 1 and st["missing"] >= k_down - k_killed - 2, (st, k_killed, k_down)
    finally:
        feeder.halt.set()
        feeder.join(5)
    assert svc2.kill(signal.SIGTERM) == 0  # clean exit on SIGTERM
