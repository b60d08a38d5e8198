"""``fmguard bench service --quick``: the scale sweep's code path (S = 2, 4; seconds).

Figures are printed and saved, never asserted: only that the run completes, every measured
step was an online one, and scale.json / scale.png are written with the expected keys.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

ROW_KEYS = {
    "streams", "rate_hz", "channels", "offered_channel_samples_per_s", "channel_samples_per_s",
    "p50_latency_ms", "p99_latency_ms", "max_lag_s", "lost", "unprocessed_at_stop",
    "service_cpu_s", "worker_cpu_share", "loadgen_cpu_s", "rss_per_stream_kib",
    "forecast_ms_per_round", "all_online", "real_time",
}  # fmt: skip


@pytest.mark.parametrize("warm_start", ["restore", "replay"])
def test_bench_sweep_quick(tmp_path, warm_start):
    cmd = [
        sys.executable, "-m", "fmguard.cli", "bench", "service", "--quick",
        "--warm-start", warm_start, "--out-dir", str(tmp_path),
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO), FMGUARD_LOG="WARNING")
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| S |" in r.stdout and "highest S holding p99 < 20 ms" in r.stdout
    res = json.loads((tmp_path / "scale.json").read_text())
    assert res["benchmark"] == "service-sweep" and res["forecaster"]["name"] == "ar"
    assert res["warmup_ticks"] == 51 + 680  # the default windows for m = 34
    assert res["warm_start"] == warm_start
    assert all(p["first_measured_seq"] == 731 for p in res["points"])
    assert {"highest_streams_p99_under_target", "rss_slope_kib_per_stream", "machine"} <= set(res)
    assert [row["streams"] for row in res["rows"]] == [2, 4]
    for row in res["rows"]:
        assert ROW_KEYS <= set(row)
        assert row["all_online"]  # the window opened after warm-up and calibration
        assert row["lost"] == 0
    png = (tmp_path / "scale.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
