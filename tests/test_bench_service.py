"""``fmguard bench service`` end to end (a small load, so it runs in seconds)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_service_small(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [
        sys.executable, "-m", "fmguard.cli", "bench", "service", "--streams", "3", "--rate", "20",
        "--duration", "3", "--channels", "4", "--L", "20", "--T-c", "20", "--json", str(out),
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO), FMGUARD_LOG="WARNING")
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "channel-samples/s" in r.stdout
    res = json.loads(out.read_text())
    assert res["forecaster"]["name"] == "ar"
    assert res["samples_sent"] == 3 * 60 and res["lost"] == 0 and res["estimates_missing"] == 0
    # and so no gap in any stream's sequence, and every stream got its last sample
    assert res["missing_in_sequence"] == 0 and res["streams_short_at_end"] == 0
    assert res["phases"] == {"online": 3}
    offered = res["offered_channel_samples_per_s"]
    assert offered == 3 * 20 * 4
    # throughput is a wall-clock figure: the bench reports it, the test checks it is there
    # (every offered sample was sent, answered and none lost, above)
    assert res["channel_samples_per_s"] > 0
    for key in ("p50_latency_ms", "p99_latency_ms", "max_lag_s", "forecast_ms_per_round"):
        assert res[key] is not None and res[key] >= 0
    assert res["p50_latency_ms"] <= res["p99_latency_ms"]
    # alarms are counted among the online steps (3 streams x the steps after T_w + T_c)
    assert 0 <= res["alarms"] <= res["online_steps"] <= 3 * 60
    assert res["online_steps"] > 0 and 0 <= res["alarm_rate_online"] <= 1


def test_bench_service_timesfm_small_random_weights(tmp_path):
    """The TimesFM closed-loop path (small random weights: timings of the code path only)."""
    out = tmp_path / "tfm.json"
    cmd = [
        sys.executable, "-m", "fmguard.cli", "bench", "service", "--forecaster", "timesfm",
        "--random-weights", "--small", "--streams", "1,2", "--ticks", "3", "--L", "32",
        "--channels", "4", "--json", str(out),
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO), FMGUARD_LOG="WARNING")
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["forecaster"]["weights"] == "random" and "random" in res["weights"]
    assert set(res["overhead_vs_forward"]) == {"1", "2"}
    for row in res["rows"]:
        assert row["lost"] == 0 and row["forecast_calls"] == 3  # one forward per timed tick
        # the forward pass happens inside the tick, so the tick can never be shorter
        assert row["overhead_vs_forward"] >= 0 and row["overhead_ms_median"] >= 0


def test_bench_service_sharded_over_two_processes(tmp_path):
    """``--shards 2``: two service processes split the streams by key expression; every sample
    of every stream is answered once, by its shard, and the figures are merged."""
    out = tmp_path / "bench.json"
    cmd = [
        sys.executable, "-m", "fmguard.cli", "bench", "service", "--restore-online",
        "--streams", "4", "--rate", "20", "--duration", "3", "--shards", "2",
        "--estimates-encoding", "binary", "--drain-s", "3", "--json", str(out),
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO), FMGUARD_LOG="WARNING")
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["shards"] == 2 and res["streams"] == 4
    assert [s["streams"] for s in res["per_shard"]] == [2, 2]
    assert res["samples_sent"] == 4 * 60 and res["samples_processed"] == 4 * 60
    assert res["lost"] == 0 and res["estimates_missing"] == 0
    assert res["online_steps"] == 4 * 60  # restored online: every step is online
    assert res["offered_channel_samples_per_s"] == 4 * 20 * 34
    assert res["p50_latency_ms"] <= res["p99_latency_ms"]
    assert all(s["lost"] == 0 for s in res["per_shard"])
    assert all(s["streams_short_at_end"] == 0 for s in res["per_shard"])
