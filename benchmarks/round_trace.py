"""Every worker round of a service bench run, timed: where the slowest rounds go.

``fmguard bench service`` reports the sample-to-publish tail; this script runs the same
bench (the service in this process, the load generator in a subprocess, every stream
restored online, binary estimates) with a timer around each round of the worker and its
parts (``_admit``, ``_step``, ``publish``, ``_prefetch``, ``_snapshot_tick``), the worker
thread's CPU time per round, and the garbage collections in it. It prints the bench's line,
the round time percentiles, the slowest rounds with their split and when they ran (periodic
work shows up as a cadence: every 10 s, every 5 s), the oldest samples when taken (the bench's
``max_lag_s`` is the largest) with the round before theirs, and writes them to ``--out``.

    .venv/bin/python benchmarks/round_trace.py --streams 100 --duration 40
    .venv/bin/python benchmarks/round_trace.py --snapshot-interval 100000   # no snapshots

What it found (2026-12-19, S = 100 x 34 at 50 Hz): rounds of 12-15 ms of steps every 10 s,
where every stream's mismatch check, replay leads and (every 20 s) tracker refresh fell in
the same round (streams restored together; now staggered, ``StreamDetector.stagger``), and a
cluster of slower rounds every 5 s while the periodic snapshots were written four a round
(now paced over the interval). On 2026-12-23 the oldest samples of a 30 s run (31, 23, 16 ms
against at most 5 ms after them) were all taken in its first 70 ms: the restored streams'
first rounds forecast every row from scratch (now done before the first sample,
``Runtime.start``).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import time
from pathlib import Path

import numpy as np

PARTS = ("_admit", "_step", "_prefetch", "_snapshot_tick")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--snapshot-interval", type=float, default=None, help="the service's (5)")
    ap.add_argument("--slowest", type=int, default=12, help="rounds to print")
    ap.add_argument("--out", default="bench-out/round_trace.json")
    a = ap.parse_args()
    logging.disable(logging.INFO)

    from fmguard.bench import service as bench
    from fmguard.runtime import publishing, worker

    rounds: list[tuple[float, float, float, int, int, int]] = []
    parts: dict[str, list[tuple[float, float]]] = {}
    collections = [0]

    def count_collection(phase: str, info: dict) -> None:
        if phase == "start":
            collections[0] += 1

    gc.callbacks.append(count_collection)

    run_round = worker.Runtime.run_round

    def timed_round(self):
        t0, c0, g0 = time.perf_counter(), time.thread_time(), collections[0]
        n = run_round(self)
        if n:
            rounds.append((t0, time.perf_counter() - t0, time.thread_time() - c0, n,
                           collections[0] - g0, id(self)))  # fmt: skip
        return n

    def timer(name, f):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            out = f(*args, **kwargs)
            parts.setdefault(name, []).append((t0, time.perf_counter() - t0))
            return out

        return timed

    lags: list[tuple[float, float]] = []  # (round start, the oldest admitted sample's age)
    admit = worker.Runtime._admit

    def traced_admit(self, taken, ledger, *, now):
        if taken:
            lags.append((time.perf_counter(), now - min(i.sample.recv_t for i in taken)))
        return admit(self, taken, ledger, now=now)

    worker.Runtime.run_round = timed_round
    worker.Runtime._admit = traced_admit
    for name in PARTS:
        setattr(worker.Runtime, name, timer(name, getattr(worker.Runtime, name)))
    publishing.Publisher.publish = timer("publish", publishing.Publisher.publish)

    r = bench.bench_service(
        a.streams, a.rate, a.duration, estimates_encoding="binary", restore_online=10,
        drain_s=5.0, snapshot_interval=a.snapshot_interval,
    )  # fmt: skip
    print(bench._summary(r))
    # the service's rounds only (the store is seeded by another Runtime in this process,
    # whose template streams calibrate together: one round of about 0.9 s)
    service_rounds = [r_[:5] for r_ in rounds if r_[5] == rounds[-1][5]]
    arr = np.array(service_rounds)
    steady = arr[arr[:, 0] - arr[0, 0] > 5.0]  # past the restored streams' first rounds
    t = steady[:, 0] - arr[0, 0]
    wall, cpu = 1e3 * steady[:, 1], 1e3 * steady[:, 2]

    def split(i: int) -> dict[str, float]:
        t0, t1 = steady[i, 0], steady[i, 0] + steady[i, 1]
        return {
            k.strip("_"): round(1e3 * sum(d for ts, d in v if t0 <= ts <= t1), 2)
            for k, v in parts.items()
        }

    pct = {q: float(np.percentile(wall, q)) for q in (50, 90, 99)}
    print(f"{len(steady)} rounds after the first 5 s: wall ms p50 {pct[50]:.2f} p90 "
          f"{pct[90]:.2f} p99 {pct[99]:.2f} max {wall.max():.1f}; worker CPU ms p50 "
          f"{np.percentile(cpu, 50):.2f} max {cpu.max():.1f}")  # fmt: skip
    slow = [int(i) for i in np.argsort(wall)[::-1][: a.slowest]]
    rows = []
    for i in sorted(slow, key=lambda j: t[j]):
        row = {"t_s": round(float(t[i]), 3), "wall_ms": round(float(wall[i]), 2),
               "cpu_ms": round(float(cpu[i]), 2), "streams": int(steady[i, 3]),
               "gc": int(steady[i, 4]), **split(i)}  # fmt: skip
        rows.append(row)
        print("  " + " ".join(f"{k} {v}" for k, v in row.items()))
    # the oldest samples: when they were taken, and what the worker did before that round
    starts, ends = arr[:, 0], arr[:, 0] + arr[:, 1]
    oldest = []
    lag_arr = np.array([x for x in lags if x[0] >= arr[0, 0]])
    print("the oldest samples when taken (lag), with the round before theirs:")
    for j in np.argsort(lag_arr[:, 1])[::-1][: a.slowest]:
        t0, lag = lag_arr[j]
        i = int(np.searchsorted(starts, t0)) - 1  # the round that took them
        row = {"t_s": round(float(t0 - arr[0, 0]), 3), "lag_ms": round(1e3 * float(lag), 2),
               "round_ms": round(1e3 * float(arr[i, 1]), 2)}  # fmt: skip
        if i > 0:
            row["previous_round_ms"] = round(1e3 * float(arr[i - 1, 1]), 2)
            row["idle_before_ms"] = round(1e3 * float(starts[i] - ends[i - 1]), 2)
        oldest.append(row)
        print("  " + " ".join(f"{k} {v}" for k, v in row.items()))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({
        "benchmark": "round_trace", "streams": a.streams, "rate_hz": a.rate,
        "duration_s": a.duration, "snapshot_interval_s": a.snapshot_interval,
        "bench": {k: v for k, v in r.items() if not isinstance(v, (list, dict))},
        "round_wall_ms": pct, "round_wall_max_ms": float(wall.max()), "slowest": rows,
        "oldest_samples": oldest,
    }, indent=2))  # fmt: skip
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
