"""Shared fixtures: free ports, a Zenoh router on loopback, client sessions, fmguard services.

Real parts only: a real Zenoh router (the Python package in router mode), real client sessions,
the real service in a thread or in a subprocess, real HTTP via httpx, real SQLite files.

Fixtures
--------
``free_port()``          a function returning a free TCP port on 127.0.0.1
``zenoh_router``         endpoint string ``tcp/127.0.0.1:PORT`` of a router session (module scope)
``zenoh_session``        a client session connected to the router (closed afterwards)
``service``              factory: ``service(db=..., token=..., limits={...}, **settings)`` ->
                         running in-thread :class:`fmguard.serve.Service` (stopped
                         afterwards), HTTP base ``.url``; ``limits``: :class:`fmguard.limits.Limits`
                         fields
``service_process``      factory: ``service_process(db, *extra_args)`` -> :class:`ServiceProcess`
                         (``fmguard serve`` as a subprocess; killed afterwards)
``collector``            factory: ``collector(session, key_expr)`` -> :class:`Collector`
``wait_for(cond, timeout=10, interval=0.02, what="")`` polls until ``cond()`` is truthy.
``matched_publisher(session, key, **kw)`` declares a publisher and waits until it matches.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fmguard.simulators.processes.launch import JsonCollector as Collector
from fmguard.simulators.processes.launch import free_port as _free_port
from fmguard.simulators.processes.launch import wait_until as wait_for

REPO = Path(__file__).resolve().parents[1]


def matched_publisher(session, key: str, timeout: float = 10.0, **kw):
    """A publisher that has a matching subscriber (the first message after matching can be
    lost, field notes sec. 4, so this also waits a short settle time)."""
    import zenoh

    kw.setdefault("congestion_control", zenoh.CongestionControl.BLOCK)
    pub = session.declare_publisher(key, **kw)
    wait_for(lambda: pub.matching_status.matching, timeout, what=f"a subscriber matching {key}")
    time.sleep(0.2)
    return pub


@pytest.fixture(name="free_port", scope="session")
def free_port_fixture() -> Callable[[], int]:
    return _free_port


@pytest.fixture(name="wait_for", scope="session")
def wait_for_fixture():
    return wait_for


@pytest.fixture(name="matched_publisher", scope="session")
def matched_publisher_fixture():
    return matched_publisher


@pytest.fixture(scope="module")
def zenoh_router():
    """A Zenoh router on a free loopback port; yields its endpoint."""
    import zenoh
    from fmguard.zenoh_flags import make_config

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(make_config("router", listen=[endpoint])):  # closed on exit
        yield endpoint


@pytest.fixture
def zenoh_session(zenoh_router):
    import zenoh
    from fmguard.zenoh_flags import make_config

    with zenoh.open(make_config("client", connect=[zenoh_router])) as session:
        yield session


@pytest.fixture
def collector():
    made: list[Collector] = []

    def make(session, key_expr: str) -> Collector:
        c = Collector(session, key_expr)
        made.append(c)
        return c

    yield make
    for c in made:
        try:
            c.close()
        except Exception:
            pass


@pytest.fixture
def service(zenoh_router, tmp_path):
    """Factory of in-thread services connected (client mode) to the test router."""
    from fmguard.api.config import Settings
    from fmguard.serve import Service
    from fmguard.zenoh_flags import make_config

    started: list[Service] = []

    def make(
        *,
        db: str | Path | None = None,
        defaults: dict | None = None,
        limits: dict | None = None,
        **settings: Any,
    ) -> Service:
        from fmguard.limits import Limits

        settings.setdefault("http_port", _free_port())
        s = Settings(db=str(db or tmp_path / f"svc{len(started)}.db"), **settings)
        conf = make_config("client", connect=[zenoh_router])
        svc = Service(s, conf, defaults=defaults, limits=Limits(**(limits or {})))
        svc.start()
        started.append(svc)
        svc.url = f"http://127.0.0.1:{s.http_port}"
        if s.http:
            wait_for(lambda: svc.server.started, 10, what="uvicorn start")
        return svc

    yield make
    for svc in started:
        svc.stop()


class ServiceProcess:
    """``fmguard serve`` in a subprocess (own process group), with its HTTP base ``url``."""

    def __init__(self, db: Path, zenoh_endpoint: str, *args: str, token: str | None = None):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = Path(str(db) + f".{self.port}.log")
        cmd = [
            sys.executable, "-m", "fmguard.cli", "serve", "-m", "client", "-e", zenoh_endpoint,
            "--db", str(db), "--http-port", str(self.port), *args,
        ]  # fmt: skip
        if token:
            cmd += ["--token", token]
        env = dict(os.environ, PYTHONPATH=str(REPO), FMGUARD_LOG="INFO")
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip

    def wait_ready(self, timeout: float = 30.0) -> ServiceProcess:
        import httpx

        def ready():
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}:\n{self.log()}")
            try:
                return httpx.get(self.url + "/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, timeout, 0.1, what="fmguard serve /healthz")
        return self

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def kill(self, sig: int = signal.SIGKILL) -> int:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)
        rc = self.proc.wait(30)
        self._log.close()
        return rc


@pytest.fixture(scope="session")
def service_process_class():
    """:class:`ServiceProcess` itself, for module-scoped fixtures of test folders that have
    a conftest of their own (``from conftest import`` would find theirs)."""
    return ServiceProcess


@pytest.fixture
def service_process(zenoh_router):
    made: list[ServiceProcess] = []

    def make(db: Path, *args: str, token: str | None = None) -> ServiceProcess:
        p = ServiceProcess(db, zenoh_router, *args, token=token)
        made.append(p)
        return p

    yield make
    for p in made:
        if p.proc.poll() is None:
            p.kill()
