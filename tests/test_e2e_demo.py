"""``fmguard demo`` as a user runs it: a subprocess, its table, demo.json, demo.png, no hang."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from fmguard.simulators.processes.launch import REPO

pytestmark = pytest.mark.slow


def test_demo_runs_end_to_end_and_writes_its_outputs(tmp_path):
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "FMGUARD_LOG": "WARNING"}
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "fmguard.cli", "demo", "--out", str(tmp_path / "out")],
        cwd=REPO, capture_output=True, text=True, timeout=180, env=env,
    )  # fmt: skip
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    print(f"demo wall time {wall:.1f} s")  # a figure, not asserted (subprocess timeout: 180 s)
    print(r.stdout)  # shown by pytest when an assertion below fails
    print(r.stderr[-3000:])
    out = tmp_path / "out"
    doc = json.loads((out / "demo.json").read_text())
    # the forecaster that ran is named (no checkpoint here: auto falls back to ar)
    assert doc["forecaster"]["name"] == "ar" and doc["forecaster_requested"] == "auto"
    assert "forecaster that ran: ar" in r.stdout
    assert set(doc["phases"]) == {"nominal", "replay", "stealthy"}
    for phase in doc["phases"].values():
        assert set(phase) == {"g_s", "g_p"}
        for det in phase.values():
            assert {"alarm_rate", "detected", "delay"} <= set(det)
    p = doc["phases"]
    assert p["nominal"]["g_s"]["steps"] == 200 and p["stealthy"]["g_s"]["steps"] == 51
    assert not p["nominal"]["g_s"]["detected"] and not p["nominal"]["g_p"]["detected"]
    assert p["replay"]["g_s"]["detected"] and p["replay"]["g_s"]["alarm_rate"] > 0.9
    # Theorem 2 is stealthy against the operator's EKF by construction
    assert not p["stealthy"]["g_p"]["detected"]
    # deterministic: the plant is gated on the demo's acks; re-armed after k = 575, the new
    # stream starts at 576 and is online 310 steps later
    assert doc["timeline"]["rearmed_at"] == 575
    series = doc["series"]["g_s"]
    assert series["k"][0] == 310 and 576 + 310 in series["k"] and 576 + 309 not in series["k"]
    assert doc["detector"] == {"L": 100, "T_w": 110, "T_c": 200, "theta": 1.0, "alpha_s": 0.001}
    # every process exited 0 on SIGTERM, none had to be killed
    assert doc["exit_codes"] == {"plant": 0, "attack": 0, "operator": 0, "service": 0}
    assert doc["killed"] == []
    for row in ("nominal    g_s", "replay     g_s", "stealthy   g_p"):
        assert row in r.stdout
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
