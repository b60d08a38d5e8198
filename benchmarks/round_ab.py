"""The worker's round, split by stage, for this checkout and a git revision, side by side.

This machine's speed moves by 2-4x within an hour (the same ``ar`` full-batch forecast took
6.8-32 ms across sessions), so a before/after is only a measurement when both run
alternately in one session. This script exports ``--baseline REV`` with ``git archive`` into
a scratch folder laid out as the installed ``fmguard`` package, then runs
``--repeats`` alternating child processes of each (baseline first). Each child brings
``--streams`` 34-channel streams online in-process (no Zenoh, no store: the round's own cost,
as ``fmguard bench service --round-cost``), warms up for 30 rounds and times 150 rounds of
the ``ar`` forecaster with the default detector configuration, per stage: ``admit`` (decode,
sequence checks), ``step`` (the detectors' steps and their accounting; ``step_batch`` the
steps alone), ``publish``, ``prefetch`` (the next round's forecast; ``ar`` the forecaster call
within it) and the whole ``round``. Medians per stage are printed and saved, with the ratio
of this checkout to the baseline from the medians over the repeats.

    .venv/bin/python benchmarks/round_ab.py --baseline c799a43 [--streams 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

STAGES = ("round", "admit", "step_batch", "step", "publish", "ar", "prefetch")
#: a fixed workload of the round's kind (small numpy calls and Python between them), timed
#: after every round: the machine's speed at that moment, so that a stage can be read
#: relative to it (``per_yardstick``) when the machine changes speed between runs

_CHILD = r"""
import json, sys, time, logging
if sys.argv[1]:
    # the baseline: its package folder ahead of the editable install of this checkout
    sys.meta_path[:] = [f for f in sys.meta_path if "ditable" not in type(f).__name__]
    sys.path.insert(0, sys.argv[1])
logging.disable(logging.INFO)
import gc
import numpy as np
from fmguard.bench.service import _bench_runtime, _bring_online, _ticker
from fmguard.runtime import worker

S = int(sys.argv[2])
rt = _bench_runtime(S, forecaster="ar", defaults={"L": 50, "T_c": None},
                    estimates_encoding="binary", forecaster_options={"ar": {}})
tick = _ticker(S, 34, [rt])
k = _bring_online([rt], tick, 34)
gc.collect()
gc.freeze()
T = {}
def wrap(name, obj, attr):
    f = getattr(obj, attr)
    def timed(*a, **kw):
        t0 = time.perf_counter()
        out = f(*a, **kw)
        T.setdefault(name, []).append(time.perf_counter() - t0)
        return out
    setattr(obj, attr, timed)
wrap("admit", rt, "_admit")
wrap("step", rt, "_step")
wrap("step_batch", worker, "step_admitted")
wrap("publish", rt.publisher, "publish")
wrap("prefetch", rt, "_prefetch")
wrap("ar", rt.forecaster("ar").inner, "forecast")
a, b = np.ones(34), np.full(34, 2.0)
def yardstick():
    acc = 0.0
    for i in range(2000):
        acc += float((a * 0.8 + b)[i % 34]) * 0.5
    return acc
for _ in range(30):
    tick(k); k += 1; rt.run_round()
T.clear()
T["round"], yard = [], []
for _ in range(150):
    tick(k); k += 1
    t0 = time.perf_counter(); rt.run_round(); T["round"].append(time.perf_counter() - t0)
    t0 = time.perf_counter(); yardstick(); yard.append(time.perf_counter() - t0)
out = {n: 1e3 * float(np.median(v)) for n, v in T.items()}
out["yardstick"] = 1e3 * float(np.median(yard))
print(json.dumps(out))
"""


def export(rev: str, dest: Path) -> Path:
    """``rev``'s tree as an importable ``fmguard`` package under ``dest`` (the layout of
    pyproject's package-dir: service/ is fmguard, simulators/ and clients/ its subpackages)."""
    tar = dest / "rev.tar"
    subprocess.run(["git", "archive", "-o", str(tar), rev], check=True)
    src = dest / "src"
    with tarfile.open(tar) as t:
        t.extractall(src, filter="data")
    pkg = dest / "pkg"
    (pkg).mkdir()
    (src / "service").rename(pkg / "fmguard")
    for sub in ("simulators", "clients"):
        (src / sub).rename(pkg / "fmguard" / sub)
    return pkg


def revisions(baseline: str) -> tuple[str, str]:
    """The short hashes of ``baseline`` and of this checkout (``+edits`` when it has
    uncommitted changes: it is HEAD with them)."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], check=True, capture_output=True, text=True).stdout

    rev = git("rev-parse", "--short", baseline).strip()
    head = git("rev-parse", "--short", "HEAD").strip()
    if git("status", "--porcelain", "--untracked-files=no").strip():
        head += "+edits"
    return rev, head


def alternate(
    rev: str, repeats: int, run: Callable[[Path | None], T], show: Callable[[T], str]
) -> dict[str, list[T]]:
    """``run(pkg)`` for the baseline (``rev`` exported, :func:`export`) and ``run(None)`` for
    this checkout, alternately, ``repeats`` times each (baseline first); each run's
    ``show(result)`` printed as it ends."""
    runs: dict[str, list[T]] = {"baseline": [], "this": []}
    with tempfile.TemporaryDirectory() as tmp:
        pkg = export(rev, Path(tmp))
        for i in range(repeats):
            for name, where in (("baseline", pkg), ("this", None)):
                r = run(where)
                runs[name].append(r)
                print(f"[{i + 1}/{repeats}] {name:8s} {show(r)}", flush=True)
    return runs


def write(out: str, doc: dict[str, Any]) -> None:
    """``doc`` with the time it was written, as JSON at ``out``."""
    doc = {**doc, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(doc, indent=2))
    print(f"wrote {out}")


def run_child(pkg: Path | None, streams: int) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(pkg) if pkg else "", str(streams)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="git revision to compare with")
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="bench-out/round_ab.json")
    args = ap.parse_args(argv)
    rev, head = revisions(args.baseline)
    runs = alternate(
        rev, args.repeats, lambda where: run_child(where, args.streams),
        lambda r: "ms: " + " ".join(f"{s} {r[s]:.2f}" for s in STAGES if s in r),
    )  # fmt: skip
    med = {
        name: {s: statistics.median(r[s] for r in rs) for s in (*STAGES, "yardstick") if s in rs[0]}
        for name, rs in runs.items()
    }
    # each stage in units of its own run's yardstick, then the median over the runs
    rel = {
        name: {
            s: statistics.median(r[s] / r["yardstick"] for r in rs) for s in STAGES if s in rs[0]
        }
        for name, rs in runs.items()
    }
    ratio = {s: med["this"][s] / med["baseline"][s] for s in STAGES if s in med["baseline"]}
    rel_ratio = {s: rel["this"][s] / rel["baseline"][s] for s in STAGES if s in rel["baseline"]}
    print(f"\nS = {args.streams}, forecaster ar, medians over {args.repeats} alternated runs:")
    print(
        f"{'stage':12s} {'ms ' + rev:>10s} {'ms ' + head:>10s} {'ratio':>6s} {'per yardstick':>14s}"
    )
    for s in STAGES:
        if s in med["baseline"] and s in med["this"]:
            print(f"{s:12s} {med['baseline'][s]:10.2f} {med['this'][s]:10.2f} {ratio[s]:6.2f} "
                  f"{rel_ratio[s]:14.2f}")  # fmt: skip
    y = med["baseline"]["yardstick"], med["this"]["yardstick"]
    print(f"yardstick    {y[0]:10.2f} {y[1]:10.2f}  (the machine's speed in each run)")
    write(args.out, {
        "benchmark": "round_ab", "forecaster": "ar", "streams": args.streams, "channels": 34,
        "baseline": rev, "this": head, "repeats": args.repeats, "runs": runs, "median_ms": med,
        "ratio_this_over_baseline": ratio,
        "per_yardstick": rel, "ratio_per_yardstick": rel_ratio,
    })  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
