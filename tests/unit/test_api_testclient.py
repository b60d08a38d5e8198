"""The whole API in-process: FastAPI's TestClient around a real Runtime, a list-collecting sink
and an in-memory SQLite store. No Zenoh, no uvicorn, no sleeps: samples go in with
``Runtime.submit`` and rounds run with ``Runtime.run_round`` in the test's own thread.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from fmguard.api.config import Settings
from fmguard.api.hub import DashboardHub, decimate
from fmguard.api.main import create_app
from fmguard.api.routes.dashboard import STATIC_DIR
from fmguard.engine import Phase, Step
from fmguard.payloads import encode_json
from fmguard.runtime import EstimateEvent, Runtime, StepRecord
from fmguard.store import Store

TOKEN = "unit-t0ken-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: T_w = 21 samples of warmup, then T_c = 10 residuals: online from the 32nd sample
CONFIG = {"channels": 2, "L": 20, "T_c": 10}


class ListSink:
    """The runtime's publisher, collecting what would go on the bus."""

    def __init__(self) -> None:
        self.estimates: list[tuple[str, dict]] = []
        self.alarms: list[tuple[str, dict]] = []
        self.errors: list[tuple[str, dict]] = []
        self.forgotten: list[str] = []

    def estimate(self, stream: str, payload: bytes) -> None:
        self.estimates.append((stream, json.loads(payload)))

    def alarm(self, stream: str, payload: bytes) -> None:
        self.alarms.append((stream, json.loads(payload)))

    def error(self, stream: str, payload: bytes) -> None:
        self.errors.append((stream, json.loads(payload)))

    def forget(self, stream: str) -> None:
        self.forgotten.append(stream)


class FakeBus:
    """The primary feed as the app sees it (:meth:`fmguard.bus.Bus.subscribe_primary`)."""

    def __init__(self) -> None:
        self.callbacks: list = []

    def subscribe_primary(self, callback):
        self.callbacks.append(callback)
        return lambda: self.callbacks.remove(callback)


@pytest.fixture
def runtime():
    store = Store(":memory:")
    rt = Runtime(store, ListSink(), defaults={"L": 20, "T_c": 10})
    yield rt
    store.close()


@pytest.fixture
def bus():
    return FakeBus()


@pytest.fixture
def client(runtime, bus):
    app = create_app(runtime, Settings(token=TOKEN, db=":memory:"), bus=bus)
    with TestClient(
        app, base_url="http://127.0.0.1"
    ) as c:  # runs the lifespan: the hub is registered on start
        yield c


def feed(rt: Runtime, sid: str, ks, bias: float = 0.0) -> None:
    """Submit samples ``ks`` of a two-channel sinusoid, then run every round they need."""
    rng = np.random.default_rng(0)
    for k in ks:
        y = np.array([np.sin(0.2 * k), np.cos(0.2 * k)]) + rng.normal(0, 0.01, 2) + bias
        payload, encoding, _ = encode_json(k, y)
        rt.submit(sid, payload, encoding)
    while rt.run_round():
        pass


def sse_messages(text: str) -> list[tuple[str, dict]]:
    """``(event, data)`` of every message in an SSE body (comments and bare retries skipped)."""
    out = []
    for block in text.replace("\r\n", "\n").split("\n\n"):
        lines = block.split("\n")
        event = next((ln[6:].strip() for ln in lines if ln.startswith("event:")), None)
        data = [ln[5:].strip() for ln in lines if ln.startswith("data:")]
        if data:
            out.append((event, json.loads("\n".join(data))))
    return out


# --------------------------------------------------------------------------- control API
def test_healthz(client, runtime):
    r = client.get("/healthz")
    assert r.status_code == 200
    assert r.json()["status"] == "ok" and r.json()["streams"] == 0


def test_a_parity_stream_is_configured_and_reports_its_learning(client, runtime):
    body = {"channels": 2, "L": 20, "T_c": 40, "tests": ["step", "cusum", "parity"],
            "parity_learn": 500}  # fmt: skip
    r = client.put("/streams/g", json=body, headers=AUTH)
    assert r.status_code == 201
    cfg = r.json()["config"]
    assert cfg["tests"] == ["step", "cusum", "parity"] and cfg["parity_learn"] == 500
    feed(runtime, "g", range(80))
    st = client.get("/streams/g/status").json()
    assert st["phase"] == "online"
    assert st["detection"]["tests_off"]["parity"].startswith("learning")
    assert st["detection"]["parity"] == st["detection"]["tests_off"]["parity"]


def test_configure_status_recalibrate_delete(client, runtime):
    r = client.put("/streams/c", json=CONFIG, headers=AUTH)
    assert r.status_code == 201
    assert r.json()["phase"] == "warmup" and r.json()["config"]["T_w"] == 21
    assert client.put("/streams/c", json=CONFIG, headers=AUTH).status_code == 200
    assert client.get("/streams").json() == {
        "data": [{"id": "c", "phase": "warmup", "k": 0, "channels": 2, "alarms": 0,
                  "forecaster": "ar"}],
        "count": 1,
    }  # fmt: skip
    feed(runtime, "c", range(40))
    st = client.get("/streams/c/status").json()
    assert st["samples"] == 40 and st["phase"] == "online" and st["tau_s"] is not None
    assert len(runtime.sink.estimates) == 40
    r = client.post("/streams/c/recalibrate", headers=AUTH)
    assert r.status_code == 200 and r.json()["phase"] == "calibration" and r.json()["k"] == 40
    assert client.delete("/streams/c", headers=AUTH).status_code == 204
    assert runtime.sink.forgotten == ["c"]
    for method, path in (("GET", "/streams/c/status"), ("GET", "/streams/c/alarms"),
                         ("POST", "/streams/c/recalibrate"), ("DELETE", "/streams/c")):  # fmt: skip
        assert client.request(method, path, headers=AUTH).status_code == 404, (method, path)


def test_status_lists_a_held_channel(client, runtime):
    """A channel that holds its value between updates (a sample-and-hold analyser, every 8
    samples) is listed in status as held, not as degenerate (``fmguard.engine.detector``,
    7.)."""
    body = {"channels": 3, "L": 20, "T_c": 40}
    assert client.put("/streams/h", json=body, headers=AUTH).status_code == 201
    rng = np.random.default_rng(1)
    for k in range(120):
        y = [np.sin(0.2 * k) + rng.normal(0, 0.05), np.cos(0.2 * k) + rng.normal(0, 0.05),
             np.sin(0.02 * (k // 8 * 8))]  # fmt: skip
        payload, encoding, _ = encode_json(k, np.array(y))
        runtime.submit("h", payload, encoding)
    while runtime.run_round():
        pass
    det = client.get("/streams/h/status").json()["detection"]
    assert det["held_channels"] == [2] and det["degenerate_channels"] == []


def test_status_reports_the_step_rate_and_a_stream_can_keep_the_shares(client, runtime):
    """``step_rate`` (``fmguard.engine.detector``, 8.): on a quiet stream the step test
    targets more than its share of ``alpha_s`` (the others left theirs) and never more than
    ``alpha_s``; a stream configured with ``handover: false`` keeps the share."""
    base = {"channels": 2, "L": 20, "T_c": 60, "alpha_s": 0.01}
    for sid, extra in (("on", {}), ("off", {"handover": False})):
        r = client.put(f"/streams/{sid}", json=base | extra, headers=AUTH)
        assert r.status_code == 201, r.text
    rng = np.random.default_rng(2)
    for k in range(500):
        for sid in ("on", "off"):
            y = np.array([np.sin(0.2 * k), np.cos(0.2 * k)]) + rng.normal(0, 0.05, 2)
            payload, encoding, _ = encode_json(k, y)
            runtime.submit(sid, payload, encoding)
        while runtime.run_round():
            pass
    on = client.get("/streams/on/status").json()["detection"]
    off = client.get("/streams/off/status").json()["detection"]
    assert off["step_rate"] == pytest.approx(0.005)
    assert 0.005 < on["step_rate"] <= 0.01


def test_alarm_log_and_published_alarms(client, runtime):
    assert client.put("/streams/a", json=CONFIG, headers=AUTH).status_code == 201
    feed(runtime, "a", range(40))
    feed(runtime, "a", range(40, 45), bias=50.0)
    body = client.get("/streams/a/alarms", params={"since": 40}).json()
    # one run of five consecutive alarms: one row, its first k, last k and count
    assert body["count"] == 1
    assert [(a["k"], a["last_k"], a["count"]) for a in body["data"]] == [(40, 44, 5)]
    assert [p["k"] for s, p in runtime.sink.alarms if s == "a"] == [40, 41, 42, 43, 44]


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [("PUT", "/streams/x", CONFIG), ("POST", "/streams/x/recalibrate", None),
     ("DELETE", "/streams/x", None)],
)  # fmt: skip
def test_mutations_need_the_token(client, runtime, method, path, body):
    r = client.request(method, path, json=body)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = client.request(method, path, json=body, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 403
    assert "x" not in runtime.streams


@pytest.mark.parametrize(
    ("body", "field"),
    [({}, "channels"), ({"channels": 0}, "channels"), ({"channels": 3, "T_c": 2}, "T_c"),
     ({"channels": 3, "forecaster": "oracle"}, "forecaster"), ({"channels": 3, "x": 1}, "x"),
     ({"channels": 3, "tests": ["parity", "oracle"]}, "tests"),
     ({"channels": 3, "parity_ratio": 0.5}, "parity_ratio")],
)  # fmt: skip
def test_invalid_config_is_422(client, runtime, body, field):
    r = client.put("/streams/v", json=body, headers=AUTH)
    assert r.status_code == 422 and field in r.text
    assert "v" not in runtime.streams


def test_metrics_are_prometheus(client, runtime):
    client.put("/streams/m", json=CONFIG, headers=AUTH)
    feed(runtime, "m", range(5))
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    assert "fmguard_" in r.text


# --------------------------------------------------------------------------- dashboard
def test_dashboard_page_and_static_files(client):
    for path in ("/", "/dashboard"):
        r = client.get(path)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "/dashboard/static/dashboard.js" in r.text
    for name, ctype in (("dashboard.js", "text/javascript"), ("plot.js", "text/javascript"),
                        ("dashboard.css", "text/css")):  # fmt: skip
        r = client.get(f"/dashboard/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(ctype)
        assert r.content == (STATIC_DIR / name).read_bytes()
    for bad in ("nope.js", "index.html.bak", "..%2F..%2Fmain.py", "../routes/dashboard.py"):
        assert client.get(f"/dashboard/static/{bad}").status_code == 404, bad


def test_lifespan_registers_the_hub_and_the_primary_feed(runtime, bus):
    app = create_app(runtime, Settings(db=":memory:"), bus=bus)
    runtime.configure("h", runtime._default_spec(2))
    with TestClient(app):
        hub = app.state.dashboard_hub
        assert bus.callbacks == [hub.on_primary]
        assert not app.state.stopping.is_set()
        feed(runtime, "h", range(5))
        assert len(hub.cursor_at_end("h", 100)[1].steps) == 5  # a listener of the runtime
    assert bus.callbacks == [] and app.state.stopping.is_set()
    bare = TestClient(create_app(runtime), base_url="http://127.0.0.1")
    assert bare.get("/events").status_code == 503  # no lifespan run
    feed(runtime, "h", range(5, 8))
    assert len(hub.cursor_at_end("h", 100)[1].steps) == 5  # no longer


def test_stream_feed_history_in_readable_keys(client, runtime):
    """With the service stopping, a feed sends its history and ends (no clock involved)."""
    assert client.put("/streams/p", json=CONFIG, headers=AUTH).status_code == 201
    feed(runtime, "p", range(40))
    feed(runtime, "p", range(40, 42), bias=50.0)
    on_primary = client.app.state.dashboard_hub.on_primary
    on_primary("p", json.dumps({"k": 7, "g_p": 3.5, "tau_p": 12.8, "alarm": False}).encode())
    on_primary("p", b"{not json")
    on_primary("ghost", json.dumps({"k": 1, "g_p": 1, "tau_p": 1, "alarm": True}).encode())
    assert client.app.state.dashboard_hub.primary_rejected == {"invalid": 1, "unknown_stream": 1}
    assert client.get("/streams/ghost/events").status_code == 404
    assert client.get("/streams/p/events", params={"channel": 2}).status_code == 422
    assert client.get("/streams/p/events", params={"rate": 50}).status_code == 422
    assert client.get("/streams/p/events", params={"points": 501}).status_code == 422
    client.app.state.stopping.set()
    r = client.get("/streams/p/events", params={"n": 20, "channel": 1})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    assert "retry: 500" in r.text
    [(event, d)] = sse_messages(r.text)
    assert event == "history" and d["stream"] == "p" and d["channel"] == 1
    assert [p["k"] for p in d["points"]] == list(range(22, 42))
    last = d["points"][-1]
    assert set(last) == {"k", "step", "phase", "g_s", "tau_s", "alarm", "missing", "test", "y",
                         "y_hat", "estimate"}  # fmt: skip
    assert last["alarm"] and last["phase"] == "online" and last["g_s"] > last["tau_s"]
    assert [a["k"] for a in d["alarms"]] == [40, 41]
    assert d["primary"] == [{"k": 7, "g_p": 3.5, "tau_p": 12.8, "alarm": False}]
    r = client.get("/events")
    [(event, d)] = sse_messages(r.text)
    assert event == "streams" and d["count"] == 1
    row = d["streams"][0]
    assert row["id"] == "p" and row["alarm_active"] and row["primary"] is True


# --------------------------------------------------------------------------- the hub
def _event(seq: int, g_s: float, tau_s: float) -> EstimateEvent:
    y = np.array([float(seq)])
    step = Step(seq, Phase.ONLINE, y, y, y * 0, g_s, tau_s, g_s > tau_s, y)
    return EstimateEvent(StepRecord("s", seq, None, None, step), b"{}", 0.0)


def test_hub_decimation_keeps_each_buckets_peak_and_every_alarm(runtime):
    """103 steps read at once, decimated to 10 points: each point is its bucket's largest g_s;
    the alarms (g_s > tau_s = 5, scattered) all come back in full, whatever the decimation."""
    hub = DashboardHub(runtime)
    rng = np.random.default_rng(0)
    g = rng.exponential(2.0, size=103)
    cur, _ = hub.cursor_at_end("s", 0)
    for k in range(103):
        hub(_event(k, float(g[k]), 5.0))
    batch = hub.read("s", cur)
    assert len(batch.steps) == 103 and batch.steps_skipped == 0
    out = decimate(batch.steps, 10)
    ks = [r.seq for r in out]
    edges = [(b * 103) // 10 for b in range(11)]
    assert len(ks) == 10 and ks == sorted(ks)
    for b, k in enumerate(ks):
        assert edges[b] <= k < edges[b + 1] and g[k] == g[edges[b] : edges[b + 1]].max()
    alarms = [r.seq for r in batch.alarms]
    assert alarms == [k for k in range(103) if g[k] > 5.0]
    assert set(alarms) - set(ks)  # alarms that decimation dropped from the points
    assert batch.alarms_skipped == 0
    assert hub.read("s", cur).steps == []  # the cursor advanced
