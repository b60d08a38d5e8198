"""`fmguard bench service` for this checkout and a git revision, alternated, side by side.

The service bench's tail (p99, the largest lag) moves with the machine's speed from run to
run, so a before/after is only a measurement when both run alternately in one session (as
``round_ab.py`` does for the in-process round). This script exports ``--baseline REV`` with
``git archive`` (``round_ab.export``) and runs ``--repeats`` alternating child processes of
each (baseline first), each one ``bench_service`` with every stream restored online and
binary estimates (``--restore-online --estimates-encoding binary``: the load generator, Zenoh
on loopback, the real service). It prints each run's line and the medians, and writes the
runs to ``--out``.

    .venv/bin/python benchmarks/service_ab.py --baseline HEAD~1 [--streams 100 --rate 50
        --duration 60 --repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from round_ab import alternate, revisions, write

FIELDS = (
    "channel_samples_per_s", "p50_latency_ms", "p99_latency_ms", "p99_e2e_ms", "max_lag_s",
    "lost", "estimates_missing", "forecast_ms_full_batch", "real_time",
)  # fmt: skip

_CHILD = r"""
import json, logging, sys
if sys.argv[1]:
    # the baseline: its package folder ahead of the editable install of this checkout
    sys.meta_path[:] = [f for f in sys.meta_path if "ditable" not in type(f).__name__]
    sys.path.insert(0, sys.argv[1])
logging.disable(logging.INFO)
from fmguard.bench import service as bench
r = bench.bench_service(int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]),
                        estimates_encoding="binary", restore_online=10, drain_s=5.0)
print(bench._summary(r), file=sys.stderr)
print(json.dumps({k: r.get(k) for k in json.loads(sys.argv[5])}))
"""


def run_child(pkg: Path | None, a: argparse.Namespace) -> tuple[dict, str]:
    args = [str(pkg) if pkg else "", str(a.streams), str(a.rate), str(a.duration)]
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, *args, json.dumps(FIELDS)],
        capture_output=True, text=True,
    )  # fmt: skip
    if out.returncode:
        raise RuntimeError(f"bench child failed:\n{out.stderr[-4000:]}")
    line = next(s for s in out.stderr.splitlines() if s.startswith("service bench"))
    return json.loads(out.stdout.strip().splitlines()[-1]), line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="git revision to compare with")
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="bench-out/service_ab.json")
    a = ap.parse_args(argv)

    rev, head = revisions(a.baseline)
    runs = alternate(rev, a.repeats, lambda where: run_child(where, a), lambda r: r[1])
    results = {name: [r for r, _ in rs] for name, rs in runs.items()}
    num = [f for f in FIELDS if f != "real_time"]
    med = {
        name: {f: statistics.median(r[f] for r in rs if r[f] is not None) for f in num}
        for name, rs in results.items()
    }
    print(f"\nS = {a.streams} at {a.rate:g} Hz, {a.duration:g} s, forecaster ar, medians of "
          f"{a.repeats} alternated runs:")  # fmt: skip
    print(f"{'':24s} {rev:>12s} {head:>12s}")
    for f in num:
        print(f"{f:24s} {med['baseline'][f]:12.4g} {med['this'][f]:12.4g}")
    for name, rs in results.items():
        lags = ", ".join(f"{1e3 * r['max_lag_s']:.1f}" for r in rs)
        print(f"max lag ms, {name}: {lags}")
    write(a.out, {
        "benchmark": "service_ab", "forecaster": "ar", "streams": a.streams, "rate_hz": a.rate,
        "duration_s": a.duration, "baseline": rev, "this": head, "repeats": a.repeats,
        "runs": results, "median": med,
    })  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
