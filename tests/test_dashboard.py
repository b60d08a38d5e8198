"""The operators' dashboard: a real service fed over Zenoh, read by a real headless Chromium.

Real parts only: the service (``conftest.service``: uvicorn, runtime, SQLite) connected to a
Zenoh router on loopback; a feeder thread publishing the paper's mass-spring plant
(:class:`fmguard.simulators.lti.MassSpring`) with its Luenberger primary detector
(:class:`~fmguard.simulators.observer.LuenbergerObserver`, published on
``<prefix>/<id>/primary``) and a bias attack (:class:`~fmguard.simulators.attacks.bias.BiasAttack`)
over its own Zenoh session; Debian's
``chromium`` driven by Playwright for Python (``FMGUARD_CHROMIUM`` overrides the path). No
browser means a failure saying how to install it, not a skip.

Set ``FMGUARD_DASHBOARD_SCREENSHOTS=DIR`` to also copy the screenshots to ``DIR``.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fmguard.api.hub import Rec, decimate, record
from fmguard.api.routes.dashboard import STATIC_DIR
from fmguard.api.wire import point
from fmguard.engine import Phase, Step
from fmguard.payloads import encode_json

TOKEN = "dash-t0ken-0123456789"
CHROMIUM = os.environ.get("FMGUARD_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
#: small windows so a test reaches online quickly: T_w = 31 samples, then T_c = 20 residuals
#: Algorithm 1 as written (the paper profile): its per-step test alarms on every biased sample
DEFAULTS = {"L": 30, "T_c": 20, "alpha_s": 0.001, "profile": "paper"}


# --------------------------------------------------------------------------- the feed
class Feeder(threading.Thread):
    """Publishes a mass-spring plant on ``<prefix>/<sid>/measurements`` at ``rate`` Hz.

    With ``primary=True`` the operator's Luenberger detector runs on the same (attacked)
    measurements and its ``{"k", "g_p", "tau_p", "alarm"}`` goes to ``<prefix>/<sid>/primary``.
    ``attack(b)`` starts a bias attack at the next sample; ``pattern(k) -> bool`` (optional)
    switches a bias of ``b`` on and off by sample number instead.
    """

    def __init__(
        self, session, publisher, prefix: str, sid: str, *, rate: float = 50.0,
        primary: bool = True, seed: int = 0, pattern=None, b=(0.5, 0.0, 0.0),
    ) -> None:  # fmt: skip
        super().__init__(name=f"feeder-{sid}", daemon=True)
        import zenoh
        from fmguard.simulators.attacks.bias import BiasAttack
        from fmguard.simulators.lti import MassSpring
        from fmguard.simulators.observer import LuenbergerObserver

        self._bias_cls = BiasAttack
        self.plant = MassSpring(seed=seed)
        self.observer = LuenbergerObserver(
            self.plant.A, self.plant.C, Sigma_v=self.plant.Sigma_v, x_hat0=self.plant.x0
        )
        self.meas = publisher
        self.prim = (
            session.declare_publisher(
                f"{prefix}/{sid}/primary",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )  # fmt: skip
            if primary
            else None
        )
        self.rate, self.pattern, self.b = rate, pattern, np.asarray(b, dtype=float)
        self.bias = None
        self.k = 0
        self.attack_k: int | None = None
        self._lock = threading.Lock()
        self._stop_ev = threading.Event()
        self.error: BaseException | None = None

    def attack(self, b=None) -> int:
        """Start a bias attack at the next sample; returns its k_a."""
        with self._lock:
            self.attack_k = self.k + 1
            self.bias = self._bias_cls(self.b if b is None else b, k_a=self.attack_k)
            return self.attack_k

    def run(self) -> None:
        period, t_next = 1.0 / self.rate, time.monotonic()
        try:
            while not self._stop_ev.is_set():
                with self._lock:
                    k, bias = self.k, self.bias
                    self.k += 1
                y = self.plant.step()
                if self.pattern is not None:
                    y = y + self.b if self.pattern(k) else y
                elif bias is not None:
                    y = bias.apply(k, y)
                payload, encoding, _ = encode_json(k, y, time.time())
                self.meas.put(payload, encoding=encoding)
                if self.prim is not None:
                    _, _, g_p = self.observer.update(y)
                    msg = {"k": k, "g_p": float(g_p), "tau_p": self.observer.tau_p,
                           "alarm": bool(self.observer.alarm(g_p))}  # fmt: skip
                    self.prim.put(json.dumps(msg))
                t_next += period
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    t_next = time.monotonic()
        except BaseException as exc:  # reported by the test, not lost in the thread
            self.error = exc

    def stop(self) -> None:
        self._stop_ev.set()
        self.join(5)
        prim, self.prim = self.prim, None
        if prim is not None:
            prim.undeclare()
        assert self.error is None, f"feeder failed: {self.error!r}"


@pytest.fixture
def feed(zenoh_session, matched_publisher):
    """Factory: ``feed(svc, sid, **kw)`` -> a started :class:`Feeder` (stopped afterwards)."""
    made: list[Feeder] = []

    def make(svc, sid: str = "plant", **kw) -> Feeder:
        prefix = svc.settings.prefix
        pub = matched_publisher(zenoh_session, f"{prefix}/{sid}/measurements")
        f = Feeder(zenoh_session, pub, prefix, sid, **kw)
        made.append(f)
        f.start()
        return f

    yield make
    for f in made:
        f.stop()
        f.meas.undeclare()


_prefixes = iter(range(10_000))


@pytest.fixture
def dash_service(service):
    """A service with a token, small detector windows and a prefix of its own."""
    return service(
        token=TOKEN, defaults=DEFAULTS, prefix=f"dash{next(_prefixes)}-{os.getpid()}",
        limits={"admit": "any"},  # a token makes admission default to "configured"
    )  # fmt: skip


# --------------------------------------------------------------------------- the browser
@pytest.fixture(scope="module")
def browser():
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.fail(
            f"no Chromium at {CHROMIUM}: run 'sudo apt-get update && sudo apt-get install -y "
            "chromium' (make test does it as root) or point FMGUARD_CHROMIUM at one"
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


class Page:
    """A Playwright page that records every request and every page error."""

    def __init__(self, browser, base: str) -> None:
        self.base = base
        self.ctx = browser.new_context(viewport={"width": 1400, "height": 1000})
        self.page = self.ctx.new_page()
        self.page.set_default_timeout(20_000)
        self.requests: list[str] = []
        self.errors: list[str] = []
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))

    def attr(self, selector: str, name: str) -> str | None:
        return self.page.get_attribute(selector, name)

    def wait_js(self, expr: str, timeout: float = 20_000):
        return self.page.wait_for_function(expr, timeout=timeout)

    def screenshot(self, path: Path) -> Path:
        self.page.screenshot(path=str(path), full_page=True)
        out = os.environ.get("FMGUARD_DASHBOARD_SCREENSHOTS")
        if out:
            os.makedirs(out, exist_ok=True)
            shutil.copy(path, Path(out) / path.name)
        return path

    def close(self) -> None:
        self.ctx.close()


@pytest.fixture
def open_page(browser):
    made: list[Page] = []

    def make(base: str) -> Page:
        p = Page(browser, base)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def _canvas_is_drawn(page, selector: str) -> bool:
    """The canvas has more than a background: some pixels differ from its first pixel."""
    return page.page.evaluate(
        """(sel) => { const c = document.querySelector(sel);
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 0; i < d.length; i += 4 * 7)
              if (d[i] !== d[0] || d[i + 1] !== d[1] || d[i + 2] !== d[2]) n++;
            return n > 500; }""",
        selector,
    )


# --------------------------------------------------------------------------- browser tests
@pytest.fixture
def bus_processes(zenoh_router, zenoh_session, tmp_path):
    """Factory: ``bus_processes(svc, sid, attack_args)`` starts ``fmguard operator`` and
    ``fmguard attack`` (the relay ``raw -> measurements``), waits until both are alive, then
    ``fmguard plant --rate 50``; returns the :class:`Proc` objects. SIGTERM afterwards."""
    from fmguard.simulators.processes.common import Keys, wait_alive
    from fmguard.simulators.processes.launch import Proc

    made: dict[str, Proc] = {}

    def start(svc, sid: str, attack_args: list[str]) -> dict[str, Proc]:
        prefix = svc.settings.prefix
        common = ["-m", "client", "-e", zenoh_router, "--stream", sid, "--prefix", prefix]
        made["operator"] = Proc("operator", ["operator", *common, "--model", "mass-spring"],
                                tmp_path)  # fmt: skip
        made["attack"] = Proc("attack", ["attack", *common, *attack_args], tmp_path)
        wait_alive(zenoh_session, Keys(prefix, sid), ["operator", "attack"], timeout=60)
        made["plant"] = Proc(
            "plant", ["plant", *common, "--model", "mass-spring", "--rate", "50", "--seed", "0"],
            tmp_path,
        )  # fmt: skip
        return made

    yield start
    for p in made.values():
        p.stop(timeout=10)


def test_browser_stream_online_plot_updates_and_attack_raises_alarm(
    dash_service, bus_processes, feed, open_page, tmp_path, wait_for
):
    """The must-show, with the real bus processes: ``fmguard plant`` (mass-spring, 50 Hz) ->
    ``fmguard attack`` (bias 0.5 on every channel from k_a = 400, i.e. 8 s in, well after the
    stream is online at k = 51) -> the service; ``fmguard operator`` publishes g_p. The stream
    appears, reaches online, the plot updates, the indicator is NORMAL, then the attack turns
    it (and the stream's row) to ALARM."""
    svc = dash_service
    K_A = 400
    page = open_page(svc.url)
    page.page.goto(svc.url + "/")  # before the feed: the page shows the empty state first
    assert page.page.is_visible("#no-streams")
    procs = bus_processes(svc, "plant", ["--kind", "bias", "--bias", "0.5", "--start", str(K_A)])
    feed(svc, "plant-b", rate=50.0, primary=False, seed=1)  # a second, unattacked stream

    row = 'tr[data-stream="plant"]'
    page.page.wait_for_selector(row, timeout=30_000)
    page.page.wait_for_selector(f'{row}[data-phase="online"]', timeout=30_000)
    page.page.click(row)
    page.page.wait_for_selector("#live:not([hidden])")
    assert page.page.inner_text("#live-title") == "plant"

    # the plot fills and keeps moving (pushed, not reloaded)
    page.wait_js("Number(document.getElementById('gs-plot').dataset.points) >= 30")
    k1 = int(page.attr("#gs-plot", "data-last-k"))
    page.wait_js(f"Number(document.getElementById('gs-plot').dataset.lastK) >= {k1 + 25}")
    assert _canvas_is_drawn(page, "#gs-plot") and _canvas_is_drawn(page, "#ch-plot")
    assert page.page.inner_text("#live-phase").lower() == "online"
    # nominal, before k_a: the indicator shows NORMAL
    page.page.wait_for_selector('#alarm-indicator[data-alarm="off"]', timeout=15_000)
    assert "NORMAL" in page.page.inner_text("#alarm-indicator")
    assert int(page.attr("#gs-plot", "data-last-k")) < K_A, "the attack began before NORMAL"
    # the operator's primary detector (the operator process) is drawn beside it
    page.wait_js("Number(document.getElementById('gp-plot').dataset.points) >= 20")
    # the calibration summary reports what the service calibrated
    status = httpx.get(f"{svc.url}/streams/plant/status").json()
    assert status["phase"] == "online"
    cal = dict(
        page.page.evaluate(
            "[...document.querySelectorAll('#calibration tr')]"
            ".map(r => [r.cells[0].textContent, r.cells[1].textContent])"
        )
    )
    assert abs(float(cal["τ_s"]) - status["tau_s"]) < 1e-3
    assert cal["threshold"].startswith(status["config"]["threshold"])  # empirical by default
    assert cal["margins (> 1 fires)"].startswith("step ")  # how near each test is to alarm
    assert "step rate" not in cal  # the paper profile: one test, no budget to hand over
    page.screenshot(tmp_path / "dashboard-online.png")

    # the attack (from the attacker process at k_a)
    page.page.wait_for_selector('#alarm-indicator[data-alarm="on"]', timeout=20_000)
    page.page.wait_for_selector(f'{row}[data-alarm="1"]', timeout=10_000)
    assert "ALARM" in page.page.inner_text("#alarm-indicator")
    page.wait_js(
        f"window.fmguard.pts.filter(p => p.alarm && p.k >= {K_A}).length >= 40", timeout=20_000
    )
    time.sleep(0.5)  # one more status tick so the tables show the attack too
    shot = page.screenshot(tmp_path / "dashboard-attack.png")
    assert shot.stat().st_size > 20_000

    # every alarm the page marks is in the service's durable alarm log
    shown = page.page.evaluate("window.fmguard.pts.filter(p => p.alarm).map(p => p.k)")
    logged = httpx.get(f"{svc.url}/streams/plant/alarms", params={"since": 0}).json()
    assert set(shown) <= {k for a in logged["data"] for k in range(a["k"], a["last_k"] + 1)}
    # the primary detector sees the bias too, and the page shows it
    wait_for(
        lambda: page.page.evaluate(f"window.fmguard.prim.some(p => p.alarm && p.k >= {K_A})"),
        10, what="primary alarm drawn",
    )  # fmt: skip

    # no request left the service, no script error; every process exits 0 on SIGTERM
    assert page.requests and all(u.startswith(svc.url + "/") for u in page.requests), page.requests
    assert page.errors == []
    codes = {name: p.stop(timeout=10) for name, p in procs.items()}
    assert codes == {"operator": 0, "attack": 0, "plant": 0}, {n: p.log() for n, p in procs.items()}


def test_browser_shows_the_step_rate_of_a_default_profile_stream(dash_service, feed, open_page):
    """A stream on the default profile: the detection table shows the rate its step test
    targets now (``step_rate``, the budget handover), between its share and ``alpha_s``."""
    svc = dash_service
    r = httpx.put(f"{svc.url}/streams/budget", headers={"Authorization": f"Bearer {TOKEN}"},
                  json={"channels": 3, "L": 30, "T_c": 60, "alpha_s": 0.01})  # fmt: skip
    assert r.status_code == 201, r.text
    feed(svc, "budget", rate=100.0, primary=False)
    page = open_page(svc.url)
    page.page.goto(svc.url + "/#/stream/budget")
    page.page.wait_for_selector('#live-phase:text-is("online")', timeout=30_000)
    page.page.wait_for_selector('#calibration tr:has-text("step rate")', timeout=10_000)
    cal = dict(
        page.page.evaluate(
            "[...document.querySelectorAll('#calibration tr')]"
            ".map(r => [r.cells[0].textContent, r.cells[1].textContent])"
        )
    )
    assert 0.005 <= float(cal["step rate"].split()[0]) <= 0.01
    assert "held channels" not in cal and page.errors == []


def test_browser_controls_honour_the_token(dash_service, feed, open_page, tmp_path):
    """Recalibrate and configure from the page: 401 without a token, 403 with a wrong one."""
    svc = dash_service
    feed(svc, "plant", rate=50.0, primary=False)
    page = open_page(svc.url)
    page.page.goto(svc.url + "/#/stream/plant")
    page.page.wait_for_selector('#live-phase:text-is("online")', timeout=30_000)
    result = "#result"
    # the feed keeps plotting
    page.wait_js("window.fmguard.connects >= 1")
    k1 = int(page.attr("#gs-plot", "data-last-k"))
    page.wait_js(f"Number(document.getElementById('gs-plot').dataset.lastK) >= {k1 + 50}")
    assert page.attr("#conn", "data-state") == "live"

    page.page.click("#recalibrate")
    page.page.wait_for_selector(f'{result}[data-status="401"]')
    assert "401" in page.page.inner_text(result) and "token" in page.page.inner_text(result)
    assert "err" in page.attr(result, "class")

    page.page.fill("#token", "not-the-token")
    page.page.click("#recalibrate")
    page.page.wait_for_selector(f'{result}[data-status="403"]')
    assert "403" in page.page.inner_text(result)
    assert httpx.get(f"{svc.url}/streams/plant/status").json()["calibration"]["calibrations"] == 1
    page.screenshot(tmp_path / "dashboard-403.png")

    page.page.fill("#token", TOKEN)
    page.page.click("#recalibrate")
    page.page.wait_for_selector(f'{result}[data-status="200"]')
    assert "Recalibrating" in page.page.inner_text(result)
    st = httpx.get(f"{svc.url}/streams/plant/status").json()
    assert st["calibration"]["calibrations"] >= 1 and st["phase"] in ("calibration", "online")
    page.page.wait_for_function(
        "fetch('/streams/plant/status').then(r => r.json()).then(s => s.calibration.calibrations)"
        " .then(n => n === 2)"
    )

    # the token survives a reload (sessionStorage), and configure uses it
    page.page.reload()
    assert page.page.input_value("#token") == TOKEN
    page.page.wait_for_selector('#live-phase:text-is("online")', timeout=30_000)
    page.page.fill('#configure input[name="T_c"]', "2")  # T_c must exceed m = 3
    page.page.click('[data-testid="configure-submit"]')
    page.page.wait_for_selector(f'{result}[data-status="422"]')
    assert "T_c" in page.page.inner_text(result)
    page.page.fill('#configure input[name="T_c"]', "25")
    page.page.fill('#configure input[name="L"]', "40")
    page.page.fill('#configure input[name="T_w"]', "41")
    page.page.select_option('#configure select[name="forecaster"]', "persistence")
    page.page.click('[data-testid="configure-submit"]')
    page.page.wait_for_selector(f'{result}[data-status="200"]')
    cfg = httpx.get(f"{svc.url}/streams/plant/status").json()["config"]
    assert (cfg["L"], cfg["T_w"], cfg["T_c"], cfg["forecaster"]) == (40, 41, 25, "persistence")
    cell = 'tr[data-stream="plant"] td[data-col="forecaster"]'
    page.page.wait_for_selector(f'{cell}:text-is("persistence")')  # the list follows
    assert page.errors == []


# --------------------------------------------------------------------------- SSE, over HTTP
def _sse_messages(resp, until: float):
    """Parse ``(event, data)`` pairs off a streaming httpx response until ``until``."""
    event, data = None, []
    for line in resp.iter_lines():
        if line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())
        elif line == "" and data:
            yield event, json.loads("\n".join(data)), time.monotonic()
            event, data = None, []
        if time.monotonic() > until:
            return


def test_stream_events_are_rate_bounded_and_keep_every_alarm(dash_service, feed, wait_for):
    """A 250 Hz stream viewed at rate=5, points=3: each update aggregates many steps into <= 3
    points, and every alarm of the durable log inside the viewed span is in the decimated
    view. (The updates-per-second figure is printed, not asserted: it is wall-clock.)"""
    svc = dash_service
    # an intermittent bias after the stream is online (T_w + T_c = 51 samples): on for 3
    # samples every 40, so alarms and quiet steps interleave
    feed(svc, "burst", rate=250.0, primary=False, pattern=lambda k: k >= 120 and k % 40 < 3)
    wait_for(lambda: httpx.get(f"{svc.url}/streams/burst/status").status_code == 200, 10)
    rate, points = 5.0, 3
    updates, alarms, n_steps, seen_k = [], set(), 0, []
    with httpx.stream(
        "GET", f"{svc.url}/streams/burst/events",
        params={"rate": rate, "points": points, "n": 50, "lifetime": 120}, timeout=10,
    ) as resp:  # fmt: skip
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/event-stream")
        t0 = time.monotonic()
        # read until enough has been seen (an event count, not a duration); 90 s is a guard
        for event, d, t in _sse_messages(resp, t0 + 90):
            if event == "history":
                assert d["stream"] == "burst" and d["points_max"] == points
                continue
            assert event == "update"
            updates.append(t)
            pts = d.get("points", [])
            assert len(pts) <= points
            n_steps += d.get("n", 0)
            seen_k += [p["k"] for p in pts]
            alarms |= {a["k"] for a in d.get("alarms", [])}
            assert "alarms_skipped" not in d
            if len(updates) >= 10 and len(alarms) > 20:
                break
        elapsed = time.monotonic() - t0
    print(f"{len(updates)} updates in {elapsed:.2f} s at rate={rate}")
    assert len(updates) >= 10 and len(alarms) > 20, (len(updates), len(alarms))
    assert n_steps > points * len(updates)  # decimation happened: more steps than points
    assert seen_k == sorted(seen_k)
    # every logged alarm between the first and last step the client was sent is in its view
    lo, hi = min(seen_k), max(seen_k)
    viewed = {k for k in alarms if lo <= k <= hi}

    def logged_in_span() -> set[int]:
        logged = httpx.get(
            f"{svc.url}/streams/burst/alarms", params={"since": lo, "limit": 1000}
        ).json()["data"]
        runs = (range(a["k"], a["last_k"] + 1) for a in logged)  # the log holds alarm runs
        return {k for r in runs for k in r if k <= hi}

    # the durable log is written behind the live view: wait until it holds the viewed span
    logged_k = wait_for(lambda: (got := logged_in_span()) >= viewed and got, 20, what="the log")
    assert len(logged_k) > 20  # the intermittent attack alarmed
    assert hi - lo + 1 > 3 * len(logged_k)  # ... between quiet steps, which were decimated
    assert logged_k <= alarms, sorted(logged_k - alarms)[:10]


def test_service_stops_with_dashboards_open(dash_service, feed, wait_for):
    """Open feeds (both kinds) end as the service stops: no wait for uvicorn's 2 s cap."""
    svc = dash_service
    feed(svc, "plant", rate=50.0, primary=False)
    wait_for(lambda: httpx.get(f"{svc.url}/streams/plant/status").status_code == 200, 10)
    got: dict[str, list[str]] = {"/events": [], "/streams/plant/events": []}
    ended: dict[str, BaseException | None] = {}

    def reader(path: str) -> None:
        try:
            with httpx.stream("GET", svc.url + path, timeout=30) as resp:
                for event, _, _ in _sse_messages(resp, time.monotonic() + 30):
                    got[path].append(event)
            ended[path] = None
        except httpx.HTTPError as exc:
            ended[path] = exc

    threads = [threading.Thread(target=reader, args=(p,), daemon=True) for p in got]
    for t in threads:
        t.start()
    wait_for(lambda: all(got.values()), 5, what="the first message of each feed")
    t0 = time.monotonic()
    svc.stop()
    assert time.monotonic() - t0 < 1.5
    assert not svc._http_thread.is_alive()  # uvicorn really finished
    for t in threads:
        t.join(5)
    assert ended == {"/events": None, "/streams/plant/events": None}  # clean ends of stream
    assert got["/streams/plant/events"][0] == "history"


def _rows(url: str) -> dict:
    with httpx.stream("GET", url + "/events", timeout=10) as resp:
        for event, d, _ in _sse_messages(resp, time.monotonic() + 5):
            assert event == "streams"
            return {r["id"]: r for r in d["streams"]}
    raise AssertionError("no stream-list message")


def test_alarm_state_holds_and_follows_the_latest_step(dash_service, feed, wait_for):
    """A stream that went silent in alarm stays in alarm (and is idle); a one-step alarm is
    held for ``alarm_hold_s`` then clears."""
    svc = dash_service
    assert httpx.get(svc.url + "/dashboard").status_code == 200
    hub = svc.app.state.dashboard_hub
    hub.alarm_hold_s = 0.5
    # the blip stream at a tiny alpha_s, so no false alarm clears or re-arms the hold
    r = httpx.put(f"{svc.url}/streams/blip", headers={"Authorization": f"Bearer {TOKEN}"},
                  json={"channels": 3, "L": 30, "T_c": 20, "alpha_s": 1e-6})  # fmt: skip
    assert r.status_code == 201, r.text
    attacked = feed(svc, "attacked", rate=100.0, primary=False)
    blip = feed(svc, "blip", rate=100.0, primary=False, pattern=lambda k: k == 90, seed=2)
    wait_for(lambda: all(
        httpx.get(f"{svc.url}/streams/{s}/status").json().get("phase") == "online"
        for s in ("attacked", "blip")), 15, what="both online")  # fmt: skip
    attacked.attack()
    wait_for(lambda: _rows(svc.url)["attacked"]["alarm_active"], 10, what="attack alarm")
    attacked.stop()  # silent, its latest step an alarm
    wait_for(lambda: httpx.get(f"{svc.url}/streams/blip/alarms").json()["count"] >= 1, 10)

    def held_out(rows: dict) -> bool:
        """The blip's one-step alarm has left its hold, and so has the attacked stream's last
        alarm (its age is past the hold)."""
        a, b = rows["attacked"], rows["blip"]
        return (
            b["last_alarm_k"] is not None
            and not b["alarm_active"]
            and a["last_alarm_age_s"] is not None
            and a["last_alarm_age_s"] > hub.alarm_hold_s
        )

    def rows_when(pred):
        def cond():
            r = _rows(svc.url)
            return r if pred(r) else None

        return cond

    rows = wait_for(rows_when(held_out), 30, what="both holds over")
    # the silent stream whose latest step alarmed stays in alarm past the hold
    assert rows["attacked"]["alarm_active"]
    # ... and is silent, while the blip stream keeps streaming (its k advances)
    later = wait_for(rows_when(lambda r: r["blip"]["k"] > rows["blip"]["k"]), 30)
    assert later["attacked"]["k"] == rows["attacked"]["k"] and later["attacked"]["alarm_active"]
    blip.stop()


def test_primary_feed_is_validated_counted_and_served(
    dash_service, feed, zenoh_session, matched_publisher, wait_for
):
    import zenoh

    svc = dash_service
    prefix = svc.settings.prefix
    hub = svc.app.state.dashboard_hub  # started with the app (its lifespan)
    feed(svc, "plant", rate=100.0, primary=False)
    wait_for(lambda: httpx.get(f"{svc.url}/streams/plant/status").status_code == 200, 10)
    pub = matched_publisher(
        zenoh_session, f"{prefix}/plant/primary", encoding=zenoh.Encoding.APPLICATION_JSON
    )
    good = [{"k": k, "g_p": 1.0 + k, "tau_p": 12.838, "alarm": k == 2} for k in range(3)]
    bad = [b"{not json", b'{"k": 1, "g_p": NaN, "tau_p": 1, "alarm": false}',
           b'{"k": -1, "g_p": 1, "tau_p": 1, "alarm": false}', b'{"k": 3}']  # fmt: skip
    for msg in [*(json.dumps(g).encode() for g in good), *bad]:
        pub.put(msg)
    ghost = matched_publisher(
        zenoh_session, f"{prefix}/ghost/primary", encoding=zenoh.Encoding.APPLICATION_JSON
    )
    ghost.put(json.dumps(good[0]).encode())  # a stream this service does not have
    wait_for(lambda: hub.primary_received == 3 and sum(hub.primary_rejected.values()) == 5, 10)
    assert hub.primary_rejected == {"invalid": 4, "unknown_stream": 1}
    pub.undeclare()
    ghost.undeclare()
    with httpx.stream("GET", f"{svc.url}/streams/plant/events", timeout=10) as resp:
        event, d, _ = next(_sse_messages(resp, time.monotonic() + 5))
    assert event == "history"
    assert d["primary"] == good  # as published
    rows = None
    with httpx.stream("GET", f"{svc.url}/events", timeout=10) as resp:
        for event, d, _ in _sse_messages(resp, time.monotonic() + 5):
            assert event == "streams"
            rows = {r["id"]: r for r in d["streams"]}
            break
    assert rows["plant"]["primary"] is True and rows["plant"]["primary_alarm_active"] is True


def test_dashboard_routes_and_errors(dash_service, feed, wait_for):
    svc = dash_service
    for path in ("/", "/dashboard"):
        r = httpx.get(svc.url + path)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "fmguard" in r.text and "/dashboard/static/dashboard.js" in r.text
    for name, ctype in (("dashboard.js", "text/javascript"), ("plot.js", "text/javascript"),
                        ("dashboard.css", "text/css")):  # fmt: skip
        r = httpx.get(f"{svc.url}/dashboard/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(ctype)
    for bad in ("index.html.bak", "..%2Fdashboard.py", "nope.js"):
        assert httpx.get(f"{svc.url}/dashboard/static/{bad}").status_code == 404
    assert httpx.get(f"{svc.url}/streams/ghost/events").status_code == 404
    hub = svc.app.state.dashboard_hub  # started with the app, recording from the start
    feed(svc, "plant", rate=100.0, primary=False)
    wait_for(lambda: httpx.get(f"{svc.url}/streams/plant/status").status_code == 200, 10)
    wait_for(lambda: len(hub.cursor_at_end("plant", 20)[1].steps) == 20, 10, what="history")
    r = httpx.get(f"{svc.url}/streams/plant/events", params={"channel": 3})  # m = 3
    assert r.status_code == 422 and "channel 3" in r.json()["detail"]
    assert httpx.get(f"{svc.url}/streams/plant/events", params={"rate": 50}).status_code == 422
    # the page asks nothing of the internet: no absolute URL in any static file
    for f in STATIC_DIR.iterdir():
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", f.read_text()), f.name


# --------------------------------------------------------------------------- pure
def _rec(k: int, g: float | None, alarm: bool = False) -> Rec:
    y = np.array([float(k)])
    return record(k, Step(k, Phase.ONLINE, y, y, y * 0, g, 10.0, alarm, y))


def test_decimate_keeps_the_peak_of_each_bucket():
    rng = np.random.default_rng(0)
    g = rng.exponential(size=103)
    entries = [_rec(k, float(g[k])) for k in range(103)]
    out = decimate(entries, 10)
    assert len(out) == 10
    ks = [r.seq for r in out]
    assert ks == sorted(ks)
    edges = [(b * 103) // 10 for b in range(11)]
    for b, k in enumerate(ks):
        assert edges[b] <= k < edges[b + 1]
        assert g[k] == g[edges[b] : edges[b + 1]].max()
    assert int(np.argmax(g)) in ks  # the global peak always survives
    assert decimate(entries[:7], 10) == entries[:7]
    warm = [_rec(k, None) for k in range(30)]  # no g_s yet (warmup)
    assert len(decimate(warm, 4)) == 4
    assert math.isfinite(max(r.g_s for r in out))


def test_record_copies_the_step_and_point_reads_one_channel():
    batch = np.arange(12.0)  # a round's batched forecast: y_hat of a stream is a view of it
    y_tilde, y_hat = np.array([1.0, 2.0, 3.0]), batch[3:6]
    alarm = Step(7, Phase.ONLINE, y_tilde, y_hat, y_tilde - y_hat, 40.0, 12.8, True, y_hat)
    r = record(70, alarm)
    assert not np.shares_memory(r.vec, batch)  # holding r does not hold the round's batch
    assert point(r, 1) == {"k": 70, "step": 7, "phase": "online", "g_s": 40.0, "tau_s": 12.8,
                           "alarm": True, "missing": False, "test": None, "y": 2.0,
                           "y_hat": 4.0, "estimate": 4.0}  # fmt: skip
    warm = record(0, Step(1, Phase.WARMUP, y_tilde, None, None, None, None, False, y_tilde))
    p = point(warm, 2)
    assert (p["y"], p["y_hat"], p["estimate"], p["g_s"], p["phase"]) == (
        3.0, None, 3.0, None, "warmup"
    )  # fmt: skip
    assert point(warm, 5)["y"] is None  # a channel the stream does not have
    inf = record(1, Step(2, Phase.ONLINE, y_tilde, y_hat, y_tilde, math.inf, 1.0, True, y_hat))
    assert point(inf, 0)["g_s"] is None  # JSON has no inf: shown as a gap, never a crash
