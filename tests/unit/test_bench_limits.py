"""The in-process bench admits all of its streams at once (the stream-creation token bucket of
:class:`fmguard.limits.Limits` would otherwise leave most of them in calibration), and refuses
to time rounds unless every stream is online."""

from __future__ import annotations

import pytest
from fmguard.bench.service import (
    _bench_runtime,
    _bring_online,
    _compare_summary,
    _phase_counts,
    _require_online,
    _ticker,
    bench_limits,
    round_cost,
    round_cost_compare,
)
from fmguard.limits import Limits
from fmguard.runtime import NullSink, Runtime

S = 30  # beyond the default burst of 20 stream creations


def test_bench_limits_admit_the_bench_streams() -> None:
    lim = bench_limits(400)
    assert lim.max_streams >= 400 and lim.new_streams_burst >= 400
    assert lim.new_streams_per_s >= 400
    assert bench_limits(5).model_dump() == Limits().model_dump()  # never below the defaults


def test_default_limits_leave_streams_behind() -> None:
    """The bug: with the default limits a tight loop creates only ``new_streams_burst``."""
    rt = Runtime(None, NullSink(), forecaster="persistence", defaults={"L": 20})
    tick = _ticker(S, 4, [rt])
    tick(0)
    rt.run_round()
    assert len(rt.streams) < S
    with pytest.raises(RuntimeError, match="expected online"):
        _require_online([rt], S, "test")


def test_bench_runtime_brings_every_stream_online() -> None:
    rt = _bench_runtime(S, forecaster="persistence", defaults={"L": 20})
    tick = _ticker(S, 4, [rt])
    _bring_online([rt], tick, 4)
    assert _phase_counts(rt.streams.values()) == {"online": S}
    _require_online([rt], S, "test")


def test_round_cost_times_online_streams() -> None:
    rc = round_cost(S, 4, 20, forecaster="persistence", rounds=3)
    assert rc["phases"] == {"online": S}
    assert rc["round_ms"] > 0 and rc["rest_us_per_stream"] > 0


def test_round_cost_compare_reports_rest_per_stream_and_a_profile() -> None:
    rc = round_cost_compare(S, 4, 20, rounds=3, T_c=20, profile=True)
    for name in ("full_refit", "incremental_numpy", "incremental"):
        assert rc[name]["phases"] == {"online": S}
        assert rc[name]["rest_us_per_stream"] == pytest.approx(1e3 * rc[name]["rest_ms"] / S)
    assert "run_round" in rc["profile"]
    assert "us/stream" in _compare_summary(rc) and "kernel=numpy" in _compare_summary(rc)
    assert rc["incremental_numpy"]["forecaster"]["kernel"] == "numpy"
