"""A fleet started together: the worker's rounds while its streams finish calibration.

Streams created in the same second (a service started next to a feed, a restart without a
store) reach the end of their calibration windows in the same round, and each fit (lines
6-7: Ledoit-Wolf covariance, cross-fitted scores, thresholds, the tests' state) costs
milliseconds. This runs S streams of ``m`` channels (forecaster ``ar``, the default detector
configuration) in one in-process runtime, from their first sample until every stream is
online and 30 rounds more, a sample of every stream per tick with the worker's idle time
between ticks simulated (the runtime's idle call, as its loop makes it, until the tick's
period is up), once without a budget (``calibration_budget_ms = 0``: every fit in its
stream's step, as before) and once with each given budget, alternated; it prints and saves
per run: the slowest round, the rounds over one sample period, how many ticks after the
windows closed the last stream went online, the deferred fits and the median round after.

    .venv/bin/python benchmarks/calibration_burst.py --streams 100 --budgets 5 --repeats 2
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np


def run(streams: int, channels: int, budget_ms: float, period_s: float) -> dict:
    from fmguard.bench.service import _bench_runtime, _phase_counts, _ticker

    rt = _bench_runtime(streams, forecaster="ar", calibration_budget_ms=budget_ms)
    tick = _ticker(streams, channels, [rt])
    spec = rt._default_spec(channels)
    end = spec.T_w + spec.T_c
    rounds: list[tuple[int, float, int]] = []  # (k, seconds, streams online after it)
    k, after = 0, 0
    while after < 30:
        tick(k)
        t_tick = t0 = time.perf_counter()
        rt.run_round()
        dt = time.perf_counter() - t0
        worst = dt
        # the rest of the period: the worker's idle calls (held fits, one budget each)
        while time.perf_counter() - t_tick < period_s:
            t1 = time.perf_counter()
            if not rt.run_round():
                break
            worst = max(worst, time.perf_counter() - t1)  # a sample would wait for it
        online = _phase_counts(rt.streams.values()).get("online", 0)
        if k >= end - 5:
            rounds.append((k, worst, online))
        after += online == streams
        k += 1
    ms = np.array([1e3 * r[1] for r in rounds])
    last = next(r[0] for r in rounds if r[2] == streams)
    steady = ms[-30:]
    status = rt.service_status()
    return {
        "calibration_budget_ms": budget_ms,
        "slowest_round_ms": round(float(ms.max()), 1),
        "ticks_with_a_round_over_period": int(np.sum(ms > 1e3 * period_s)),
        "steady_round_ms_median": round(float(np.median(steady)), 2),
        "last_online_at_k": int(last),
        "ticks_after_window_to_all_online": int(last - (end - 1)),
        "calibrations_deferred": status["calibrations_deferred"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--channels", type=int, default=34)
    ap.add_argument("--budgets", default="5", help="comma-separated calibration_budget_ms")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--period-ms", type=float, default=20.0, help="one sample period (50 Hz)")
    ap.add_argument("--out", default="bench-out/calibration_burst.json")
    a = ap.parse_args(argv)
    logging.disable(logging.INFO)
    budgets = [0.0] + [float(b) for b in a.budgets.split(",")]
    results = []
    for rep in range(a.repeats):
        for b in budgets if rep % 2 == 0 else budgets[::-1]:
            r = run(a.streams, a.channels, b, a.period_ms / 1e3)
            r["repeat"] = rep
            results.append(r)
            print(f"[ar] S={a.streams} x m={a.channels}, calibration_budget_ms={b:g} "
                  f"({'fits in the step' if b == 0 else 'budget'}): slowest round "
                  f"{r['slowest_round_ms']} ms, {r['ticks_with_a_round_over_period']} "
                  f"ticks with a round over {a.period_ms:g} ms, all online "
                  f"{r['ticks_after_window_to_all_online']} tick(s) after the windows "
                  f"closed, {r['calibrations_deferred']} fits deferred, median round after "
                  f"{r['steady_round_ms_median']} ms", flush=True)  # fmt: skip
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({
        "benchmark": "calibration_burst", "forecaster": "ar", "streams": a.streams,
        "channels": a.channels, "period_ms": a.period_ms, "runs": results,
    }, indent=2))  # fmt: skip
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
