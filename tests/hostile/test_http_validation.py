"""Hostile input to the HTTP API, purely in the app (TestClient): values, ids, tokens.

Each case was accepted (or a 500) before issue 12: ``T_c``/``T_w`` = 1e30 accepted,
``alpha_s: NaN`` and ``since=1e30`` a 500, ``channels: true`` read as 1, 1-character tokens
accepted, and ids with ``*``, ``$*``, ``#``, ``..``, NUL or newline accepted as streams.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from fmguard.api.config import MIN_TOKEN_LENGTH, Settings
from fmguard.api.main import create_app
from fmguard.keys import check_stream_id
from fmguard.runtime import NullSink, Runtime
from fmguard.store import Store
from pydantic import ValidationError

REPO = Path(__file__).resolve().parents[2]
TOKEN = "hostile-validation-token"
AUTH = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"}


@pytest.fixture
def runtime():
    store = Store(":memory:")
    rt = Runtime(store, NullSink(), defaults={"L": 20, "T_c": 10})
    yield rt
    store.close()


@pytest.fixture
def client(runtime):
    settings = Settings(token=TOKEN, db=":memory:", rate_limit_per_s=0)
    with TestClient(create_app(runtime, settings), base_url="http://127.0.0.1") as c:
        yield c


@pytest.mark.parametrize(
    ("raw", "field", "why"),
    [
        ('{"channels": 2, "T_c": 1e30}', "T_c", "valid integer"),
        ('{"channels": 2, "T_w": 1e30}', "T_w", "valid integer"),
        ('{"channels": 2, "T_c": 1000000000000000000000000000000}', "T_c", "limit 20000"),
        ('{"channels": 2, "T_w": 10001}', "T_w", "limit 10000"),
        ('{"channels": 2, "L": 513}', "L", "limit 512"),
        ('{"channels": 2, "L": 20.0}', "L", "valid integer"),
        ('{"channels": 2, "alpha_s": NaN}', "alpha_s", "finite number"),
        ('{"channels": 2, "theta": NaN}', "theta", "finite number"),
        ('{"channels": 2, "alpha_s": Infinity}', "alpha_s", "finite number"),
        ('{"channels": 2, "track_halflife": Infinity}', "track_halflife", "finite number"),
        ('{"channels": true}', "channels", "valid integer"),
        ('{"channels": "2"}', "channels", "valid integer"),
        ('{"channels": 2, "replay_window": false}', "replay_window", "valid integer"),
    ],
)
def test_config_out_of_range_or_not_strict_is_422(client, runtime, raw, field, why):
    r = client.put("/streams/v", content=raw, headers=AUTH)
    assert r.status_code == 422, r.text
    assert field in r.text and why in r.text
    assert "v" not in runtime.streams


def test_strict_config_still_takes_what_it_should(client, runtime):
    body = {"channels": 2, "L": 20, "T_c": 30, "alpha_s": 0.01, "theta": 1, "tests": ["step"]}
    r = client.put("/streams/ok", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    cfg = r.json()["config"]
    assert cfg["theta"] == 1.0 and cfg["tests"] == ["step"] and cfg["T_w"] == 21


def test_window_limits_are_settings(runtime):
    settings = Settings(token=TOKEN, db=":memory:", max_T_c=50, max_L=30)
    with TestClient(create_app(runtime, settings), base_url="http://127.0.0.1") as c:
        r = c.put("/streams/w", json={"channels": 2, "L": 20, "T_c": 51}, headers=AUTH)
        assert r.status_code == 422 and "--max-T-c" in r.text
        r = c.put("/streams/w", json={"channels": 2, "L": 31}, headers=AUTH)
        assert r.status_code == 422 and "--max-L" in r.text
        assert c.put(
            "/streams/w", json={"channels": 2, "L": 30, "T_c": 50}, headers=AUTH
        ).is_success
    settings = Settings(token=TOKEN, db=":memory:", max_parity_learn=1000)
    with TestClient(create_app(runtime, settings), base_url="http://127.0.0.1") as c:
        body = {"channels": 2, "tests": ["step", "parity"], "parity_learn": 1001}
        r = c.put("/streams/p", json=body, headers=AUTH)
        assert r.status_code == 422 and "--max-parity-learn" in r.text
        # without the parity test its learning length holds nothing: not limited
        body = {"channels": 2, "tests": ["step"], "parity_learn": 1001}
        assert c.put("/streams/q", json=body, headers=AUTH).is_success


@pytest.mark.parametrize("since", [str(2**63), str(-(2**63) - 1), "1" + "0" * 30])
def test_since_beyond_int64_is_422(client, since):
    assert client.put("/streams/a", json={"channels": 2}, headers=AUTH).status_code == 201
    r = client.get("/streams/a/alarms", params={"since": since})
    assert r.status_code == 422 and "int64" in r.text
    r = client.get("/streams/a/alarms", params={"since": str(2**63 - 1)})
    assert r.status_code == 200 and r.json()["count"] == 0


BAD_IDS = ["a*", "*", "**", "$*", "a$*b", "#", "x#y", "..", ".", "a\x00b", "a\nb", "a b", "a?b",
           "@x", "a:b", "é", "x" * 129]  # fmt: skip


@pytest.mark.parametrize("sid", BAD_IDS)
def test_unsafe_stream_ids_are_422_on_every_route(client, runtime, sid):
    from urllib.parse import quote

    path = "/streams/" + quote(sid, safe="").replace(".", "%2E")
    for method, suffix, body in (
        ("PUT", "", {"channels": 2}),
        ("GET", "/status", None),
        ("GET", "/alarms", None),
        ("POST", "/recalibrate", None),
        ("DELETE", "", None),
        ("GET", "/events", None),
    ):
        r = client.request(method, path + suffix, json=body, headers=AUTH)
        assert r.status_code == 422, (method, suffix, sid, r.status_code, r.text)
        assert "stream id" in r.json()["detail"]
    assert runtime.streams == {} or sid not in runtime.streams


def test_check_stream_id_reasons():
    assert check_stream_id("plant-1.a_B") == "plant-1.a_B"
    assert check_stream_id("x" * 128)
    for sid, reason in (("", "empty"), ("a/b", "'/'"), ("a*", "'*'"), ("..", "path segment"),
                        ("a\x00", "'\\x00'"), ("x" * 129, "longer than 128")):  # fmt: skip
        with pytest.raises(ValueError, match=reason.replace("*", r"\*").replace("\\x", "\\\\x")):
            check_stream_id(sid)


def test_short_tokens_are_refused():
    for short in ("x", "s3cret", "a" * (MIN_TOKEN_LENGTH - 1)):
        with pytest.raises(ValidationError, match="token too short"):
            Settings(token=short)
    assert Settings(token="a" * MIN_TOKEN_LENGTH).token == "a" * MIN_TOKEN_LENGTH
    assert Settings(token="").token is None  # empty: no token (loopback only)


def test_serve_refuses_a_short_token_in_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "fmguard.cli", "serve", "--token", "x",
         "--db", str(tmp_path / "x.db")],
        capture_output=True, text=True, timeout=60, cwd=REPO, env={"PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("fmguard serve: token: token too short (1 characters; at least 16")
