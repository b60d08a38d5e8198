"""End to end with several processes per role: sharding streams across two services by key
expression, and the service surviving the death of the plant and of the attacker.

Real subprocesses on loopback (a router fixture, ``fmguard serve`` twice, ``fmguard plant`` x4,
``fmguard attack``); counts are read both on the bus and through the HTTP client.
"""

from __future__ import annotations

import signal
import time

import pytest
from fmguard.clients.client import Client
from fmguard.simulators.processes.common import Keys, wait_alive
from fmguard.simulators.processes.launch import Proc

pytestmark = pytest.mark.slow

STEPS = 60


def test_two_services_split_four_streams_by_key_expression(
    zenoh_router, zenoh_session, service_process, collector, tmp_path
):
    z = ["-m", "client", "-e", zenoh_router]
    svc_a = service_process(tmp_path / "a.db", "--keys", "fmguard/a-$*/measurements")
    svc_b = service_process(tmp_path / "b.db", "--keys", "fmguard/b-$*/measurements")
    svc_a.wait_ready(60)
    svc_b.wait_ready(60)
    streams = ["a-1", "a-2", "b-1", "b-2"]
    est = {sid: collector(zenoh_session, f"fmguard/{sid}/estimates") for sid in streams}
    plants = [
        Proc(
            f"plant-{sid}",
            [
                "plant",
                *z,
                "--stream",
                sid,
                "--model",
                "mass-spring",
                "--direct",
                "--lockstep",
                "--seed",
                str(i),
                "--steps",
                str(STEPS),
            ],
            tmp_path,
        )  # fmt: skip
        for i, sid in enumerate(streams)
    ]
    try:
        for p in plants:
            assert p.wait(90) == 0, p.log()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(len(c) < STEPS for c in est.values()):
            time.sleep(0.05)
        with Client(svc_a.url) as ca, Client(svc_b.url) as cb:
            ids_a = [s.id for s in ca.streams().data]
            ids_b = [s.id for s in cb.streams().data]
            assert ids_a == ["a-1", "a-2"] and ids_b == ["b-1", "b-2"]
            for sid in streams:
                owner = ca if sid.startswith("a-") else cb
                st = owner.status(sid)
                # each stream handled exactly once: one estimate per sample on the bus, and the
                # owner's status counts the same samples
                ks = sorted(d["k"] for d in est[sid].snapshot())
                assert ks == list(range(STEPS)), sid
                assert st.samples == STEPS and st.k == STEPS and st.rejected_total == 0
                assert st.alarms == sum(d["alarm"] for d in est[sid].snapshot())
    finally:
        for p in plants:
            p.stop(5)
    assert svc_a.kill(signal.SIGTERM) == 0
    assert svc_b.kill(signal.SIGTERM) == 0


def test_killing_plant_or_attacker_does_not_take_the_service_down(
    zenoh_router, zenoh_session, service_process, collector, wait_for, tmp_path
):
    z = ["-m", "client", "-e", zenoh_router]
    svc = service_process(tmp_path / "s.db").wait_ready(60)
    sid = "ms-kill"
    est = collector(zenoh_session, f"fmguard/{sid}/estimates")
    meas = collector(zenoh_session, f"fmguard/{sid}/measurements")  # what the relay sent
    attack = Proc(
        "attack", ["attack", *z, "--stream", sid, "--kind", "bias", "--start", "500"], tmp_path
    )
    wait_alive(zenoh_session, Keys("fmguard", sid), ["attack"], timeout=60)
    plant = Proc(
        "plant",
        ["plant", *z, "--stream", sid, "--model", "mass-spring", "--rate", "100", "--seed", "3"],
        tmp_path,
    )
    try:
        wait_for(lambda: len(est) >= 40, 60, what="40 estimates")
        attack.send(signal.SIGKILL)  # the man in the middle dies mid-run
        assert attack.wait(10) == -signal.SIGKILL
        # The service may still hold a backlog (on a loaded machine it lags the 100 Hz plant):
        # wait until it has processed the last sample the relay sent and that sample's
        # estimate is out, on two polls in a row (a sample still in the router's hands would
        # reach both the service and the test's subscriber in between).
        with Client(svc.url) as c:
            seen: list[tuple] = []

            def drained() -> bool:
                last = (
                    max(d["k"] for d in meas.snapshot()),
                    c.status(sid).last_seq,
                    max(d["k"] for d in est.snapshot()),
                )
                seen.append(last)
                return len(set(last)) == 1 and seen[-2:] == [last, last]

            wait_for(drained, 60, interval=0.1, what="the service to drain its backlog")
            n, n_sent, st = len(est), len(meas), c.status(sid)
            assert c.health().status == "ok"
            assert st.samples >= n
        # nothing relayed any more: no new sample on the bus, none received, none estimated
        with Client(svc.url) as c:
            assert c.status(sid).received == st.received
        assert (len(meas), len(est)) == (n_sent, n)
        plant.send(signal.SIGKILL)
        assert plant.wait(10) == -signal.SIGKILL
        # a new relay and plant resume the same stream on the same service
        attack2 = Proc(
            "attack2", ["attack", *z, "--stream", sid, "--kind", "bias", "--start", "0"], tmp_path
        )
        wait_alive(zenoh_session, Keys("fmguard", sid), ["attack"], timeout=60)
        with Client(svc.url) as c:
            before = c.status(sid)
        assert svc.proc.poll() is None
        assert attack2.stop(15) == 0 and not attack2.killed
        with Client(svc.url) as c:
            assert c.health().status == "ok"
            assert c.status(sid).samples == before.samples
    finally:
        plant.stop(5)
        attack.stop(5)
    assert svc.kill(signal.SIGTERM) == 0, svc.log()[-2000:]


def test_plant_attack_operator_exit_zero_on_sigterm_and_sigint(
    zenoh_router, zenoh_session, tmp_path
):
    """Idle and busy: each process exits 0 on SIGTERM and on SIGINT by itself (not killed)."""
    z = ["-m", "client", "-e", zenoh_router]
    sid = "ms-sig"
    for sig in (signal.SIGTERM, signal.SIGINT):
        procs = [
            Proc("operator", ["operator", *z, "--stream", sid, "--model", "ieee14"], tmp_path),
            Proc(
                "attack",
                [
                    "attack",
                    *z,
                    "--stream",
                    sid,
                    "--kind",
                    "replay",
                    "--start",
                    "20",
                    "--wait-subscriber",
                    "0.5",
                ],
                tmp_path,
            ),  # fmt: skip
        ]
        wait_alive(zenoh_session, Keys("fmguard", sid), ["operator", "attack"], timeout=60)
        procs.append(
            Proc(
                "plant",
                ["plant", *z, "--stream", sid, "--model", "ieee14", "--rate", "50"],
                tmp_path,
            )
        )
        wait_alive(zenoh_session, Keys("fmguard", sid), ["plant"], timeout=60)
        time.sleep(1.0)  # let it run: plant -> attack -> operator
        for p in procs:
            # stop() kills a process still running after 10 s: exit 0 and not killed = it
            # exited on the signal by itself
            assert p.stop(timeout=10, sig=sig) == 0, p.log()[-2000:]
            assert not p.killed
        assert "operator:" in procs[0].log()  # its final summary line
