"""clients/: the httpx clients (sync, async) against a real service over real HTTP, the Zenoh
alarm listener, and the ``fmguard status`` / ``streams`` / ``watch`` commands."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

import pytest
from fmguard.api.schemas import AlarmsPublic, StreamsPublic, StreamStatus
from fmguard.cli import main as fmguard
from fmguard.clients.client import AsyncClient, Client, ServiceError
from fmguard.clients.listener import AlarmEvent, AlarmListener
from fmguard.payloads import encode_json
from pydantic import ValidationError

CFG = {"L": 20, "T_w": 21, "T_c": 10, "theta": 0.8, "alpha_s": 0.005}


def feed(pub, start: int, n: int, *, bias_from: int | None = None, seed: int = 0) -> None:
    """Mass-spring-like samples k = start..start+n-1 (a big bias from ``bias_from`` on)."""
    from fmguard.simulators.lti import MassSpring

    plant = MassSpring(seed=seed)
    for k in range(start + n):
        y = plant.step()
        if k < start:
            continue
        if bias_from is not None and k >= bias_from:
            y = y + 1.0
        payload, enc, _ = encode_json(k, y)
        pub.put(payload, encoding=enc)


def test_sync_client_round_trip_typed(service, zenoh_session, matched_publisher, wait_for):
    svc = service()
    with Client(svc.url) as c:
        assert c.health().status == "ok"
        created = c.configure("c-1", channels=3, **CFG)
        assert isinstance(created, StreamStatus)
        assert created.phase == "warmup" and created.config["L"] == 20
        pub = matched_publisher(zenoh_session, "fmguard/c-1/measurements")
        feed(pub, 0, 60, bias_from=45)
        wait_for(lambda: c.status("c-1").samples == 60, 10, what="60 samples")
        st = c.status("c-1")
        assert st.phase == "online" and st.tau_s is not None and st.alarms > 0
        streams = c.streams()
        assert isinstance(streams, StreamsPublic)
        assert streams.count == 1 and streams.data[0].id == "c-1"
        assert streams.data[0].alarms == st.alarms
        alarms = c.alarms("c-1")
        # runs of consecutive alarms, which hold every alarm
        assert isinstance(alarms, AlarmsPublic) and sum(a.count for a in alarms.data) == st.alarms
        assert all(a.k >= 45 and a.g_s > a.tau_s for a in alarms.data)
        later = c.alarms("c-1", since=alarms.data[-1].last_k)
        assert later.count == 1
        re = c.recalibrate("c-1")
        assert re.phase == "calibration" and re.calibration.progress == 0
        c.delete("c-1")
        with pytest.raises(ServiceError) as err:
            c.status("c-1")
        assert err.value.status_code == 404 and "c-1" in str(err.value.detail)


def test_bad_config_fails_locally_before_any_request(service):
    svc = service()
    with Client(svc.url) as c:
        with pytest.raises(ValidationError, match="must exceed m"):
            c.configure("bad", channels=30, L=20, T_c=10)
        with pytest.raises(ValidationError):
            c.configure("bad", channels=3, alpha_s=2.0)
        assert c.streams().count == 0  # nothing reached the service


def test_token_is_sent_and_enforced(service):
    svc = service(token="s3cret-0123456789ab")
    with Client(svc.url) as anon:
        with pytest.raises(ServiceError) as err:
            anon.configure("t", channels=3)
        assert err.value.status_code == 401
        assert anon.streams().count == 0  # reading needs no token
    with Client(svc.url, token="wrong") as bad:
        with pytest.raises(ServiceError) as err:
            bad.configure("t", channels=3)
        assert err.value.status_code == 403
    with Client(svc.url, token="s3cret-0123456789ab") as ok:
        assert ok.configure("t", channels=3).id == "t"


def test_async_client(service):
    svc = service()

    async def go():
        async with AsyncClient(svc.url) as c:
            st = await c.configure("a-1", channels=2, **CFG)
            st2, streams = await asyncio.gather(c.status("a-1"), c.streams())
            await c.recalibrate("a-1")
            alarms = await c.alarms("a-1", limit=5)
            await c.delete("a-1")
            with pytest.raises(ServiceError):
                await c.status("a-1")
            return st, st2, streams, alarms

    st, st2, streams, alarms = asyncio.run(go())
    assert st.id == st2.id == "a-1" and st2.config["channels"] == 2
    assert streams.count == 1 and alarms.count == 0


def test_alarm_listener_iterator_and_callback_see_every_alarm(
    service, zenoh_router, zenoh_session, matched_publisher, wait_for
):
    svc = service()
    with Client(svc.url) as c:
        c.configure("l-1", channels=3, **CFG)
    got_cb: list[AlarmEvent] = []
    cb = AlarmListener(endpoint=zenoh_router, stream="l-1", callback=got_cb.append)
    it = AlarmListener(session=zenoh_session, stream="*")
    try:
        time.sleep(0.3)  # let both subscriptions propagate to the router
        pub = matched_publisher(zenoh_session, "fmguard/l-1/measurements")
        feed(pub, 0, 60, bias_from=50)
        with Client(svc.url) as c:
            wait_for(lambda: c.status("l-1").samples == 60, 10, what="60 samples")
            n = c.status("l-1").alarms
        assert n > 0
        events = list(it.iter(timeout=1.0))
        wait_for(lambda: len(got_cb) >= n, 5, what="callback alarms")
        assert len(events) == n == len(got_cb)
        assert [e.k for e in events] == [e.k for e in got_cb]
        assert all(e.alarm and e.stream == "l-1" and e.g_s > e.tau_s for e in events)
        assert it.bad == 0
        with pytest.raises(RuntimeError):
            cb.get(0.1)
    finally:
        cb.close()
        it.close()
    assert not zenoh_session.is_closed()  # a listener on your session leaves it open
    with pytest.raises(ValueError):
        AlarmListener(stream="x")


def test_status_and_streams_commands(service, capsys):
    svc = service()
    with Client(svc.url) as c:
        c.configure("cli-1", channels=3, **CFG)
    assert fmguard(["streams", "--url", svc.url]) == 0
    out = capsys.readouterr().out
    assert "cli-1" in out and "1 stream(s)" in out
    assert fmguard(["status", "cli-1", "--url", svc.url]) == 0
    out = capsys.readouterr().out
    assert "phase       warmup" in out and "calibration 0/10" in out
    assert fmguard(["status", "cli-1", "--url", svc.url, "--json"]) == 0
    assert '"id": "cli-1"' in capsys.readouterr().out
    assert fmguard(["status", "nope", "--url", svc.url]) == 1
    assert "404" in capsys.readouterr().err
    assert fmguard(["streams", "--url", "http://127.0.0.1:9"]) == 1  # nothing listens there


def test_watch_command_shows_g_s_against_tau_s_and_alarms(
    service, zenoh_router, zenoh_session, matched_publisher
):
    from fmguard.simulators.processes.launch import REPO

    svc = service()
    with Client(svc.url) as c:
        c.configure("w-1", channels=3, **CFG)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fmguard.cli", "watch", "w-1", "--count", "40",
         "-m", "client", "-e", zenoh_router],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    try:
        assert proc.stdout.readline().startswith("watching fmguard/w-1")
        time.sleep(0.5)
        pub = matched_publisher(zenoh_session, "fmguard/w-1/measurements")
        feed(pub, 0, 40, bias_from=35)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert len(lines) == 40
    assert "warmup" in lines[0] and "online" in lines[-1]
    assert any("ALARM" in ln for ln in lines[35:])
    g, tau = (float(x) for x in lines[-1].split("g_s")[1].split("[")[0].split("/"))
    assert g > tau and lines[-1].rstrip().endswith("ALARM")


def test_bar_marks_the_threshold():
    from fmguard.clients.cli import bar

    assert bar(0.0, 1.0, 10) == "[.....|....]"  # '|' is tau, the bar's full scale is 2 tau
    assert bar(1.0, 1.0, 10) == "[#####|....]"
    assert bar(2.0, 1.0, 10) == "[##########]"
    assert bar(5.0, 1.0, 10) == "[##########>"
    assert bar(None, 1.0, 10).strip() == ""
