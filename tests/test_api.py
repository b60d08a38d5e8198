"""HTTP control API on a real uvicorn server: validation (422), auth (401/403), 404s, metrics."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from fmguard.api.config import Settings
from fmguard.payloads import encode_json
from pydantic import ValidationError

REPO = Path(__file__).resolve().parents[1]
TOKEN = "t0ken-0123456789abc"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def api(zenoh_router, tmp_path_factory, free_port, wait_for):
    from fmguard.serve import Service
    from fmguard.zenoh_flags import make_config

    port = free_port()
    s = Settings(db=str(tmp_path_factory.mktemp("api") / "api.db"), http_port=port, token=TOKEN)
    svc = Service(s, make_config("client", connect=[zenoh_router]), defaults={"L": 20, "T_c": 20})
    svc.start()
    wait_for(lambda: svc.server.started, 10)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
        client.svc = svc
        yield client
    svc.stop()


def test_healthz(api):
    r = api.get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "ok"


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("PUT", "/streams/x", {"channels": 3}),
        ("POST", "/streams/x/recalibrate", None),
        ("DELETE", "/streams/x", None),
    ],
)
def test_mutations_need_the_token(api, method, path, body):
    r = api.request(method, path, json=body)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = api.request(method, path, json=body, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 403
    r = api.request(method, path, json=body, headers={"Authorization": f"Basic {TOKEN}"})
    assert r.status_code in (401, 403)
    assert "x" not in api.svc.runtime.streams


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({}, "channels"),
        ({"channels": 0}, "channels"),
        ({"channels": 34, "T_c": 20}, "T_c"),
        ({"channels": 3, "alpha_s": 1.5}, "alpha_s"),
        ({"channels": 3, "theta": -0.1}, "theta"),
        ({"channels": 3, "threshold": "magic"}, "threshold"),
        ({"channels": 3, "forecaster": "oracle"}, "forecaster"),
        ({"channels": 3, "L": 1}, "L"),
        ({"channels": 3, "surprise": 1}, "surprise"),
        ({"channels": "three"}, "channels"),
    ],
)
def test_config_validation_is_422(api, body, field):
    r = api.put("/streams/v", json=body, headers=AUTH)
    assert r.status_code == 422
    assert field in r.text
    assert "v" not in api.svc.runtime.streams


def test_configure_status_recalibrate_delete(api, zenoh_session, matched_publisher, wait_for):
    r = api.put("/streams/c", json={"channels": 2, "L": 20, "T_c": 10}, headers=AUTH)
    assert r.status_code == 201
    st = r.json()
    assert st["phase"] == "warmup" and st["config"]["T_w"] == 21 and st["samples"] == 0
    assert (
        api.put("/streams/c", json={"channels": 2, "L": 20, "T_c": 10}, headers=AUTH).status_code
        == 200
    )
    assert api.get("/streams").json()["count"] >= 1
    pub = matched_publisher(zenoh_session, "fmguard/c/measurements")
    rng = np.random.default_rng(0)
    for k in range(40):
        y = [np.sin(0.2 * k) + rng.normal(0, 0.01), np.cos(0.2 * k) + rng.normal(0, 0.01)]
        p, e, _ = encode_json(k, y)
        pub.put(p, encoding=e)
    wait_for(lambda: api.get("/streams/c/status").json()["samples"] == 40, 10)
    st = api.get("/streams/c/status").json()
    assert st["phase"] == "online" and st["tau_s"] is not None
    r = api.post("/streams/c/recalibrate", headers=AUTH)
    assert r.status_code == 200 and r.json()["phase"] == "calibration"
    assert r.json()["tau_s"] is None and r.json()["k"] == 40
    assert api.get("/streams/c/alarms").status_code == 200
    assert api.delete("/streams/c", headers=AUTH).status_code == 204
    assert api.get("/streams/c/status").status_code == 404


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/streams/nope/status"),
        ("GET", "/streams/nope/alarms"),
        ("POST", "/streams/nope/recalibrate"),
        ("DELETE", "/streams/nope"),
    ],
)
def test_unknown_stream_is_404(api, method, path):
    assert api.request(method, path, headers=AUTH).status_code == 404


def test_metrics_are_prometheus(api):
    r = api.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    for name in (
        "fmguard_samples_total", "fmguard_forecast_seconds", "fmguard_batch_streams",
        "fmguard_sample_to_publish_seconds", "fmguard_rejected_total", "fmguard_lag_seconds",
    ):  # fmt: skip
        assert name in r.text


def test_settings_refuse_public_bind_without_token(monkeypatch):
    with pytest.raises(ValidationError, match="refusing to bind 0.0.0.0"):
        Settings(http_host="0.0.0.0")
    assert Settings(http_host="0.0.0.0", token="x" * 16).token == "x" * 16
    assert Settings(http_host="::1").http_host == "::1"
    monkeypatch.setenv("FMGUARD_TOKEN", "fromenv-0123456789")
    monkeypatch.setenv("FMGUARD_HTTP_PORT", "9999")
    s = Settings(http_host="10.1.2.3")
    assert s.token == "fromenv-0123456789" and s.http_port == 9999


def test_serve_refuses_public_bind_at_start(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "fmguard.cli", "serve", "--http-host", "0.0.0.0",
         "--db", str(tmp_path / "x.db")],
        capture_output=True, text=True, timeout=60, cwd=REPO, env={"PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert r.returncode == 2
    assert "refusing to bind 0.0.0.0" in r.stderr
