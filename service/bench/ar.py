"""``fmguard bench ar``: the ``ar`` forecaster, full refit against sliding-window update.

The design load is 100 streams x 34 channels at 50 Hz: 3,400 one-step forecasts per 20 ms
step. For each context length ``L`` this times, in the same run and on the same data, the two
paths of :class:`~fmguard.forecasters.ar.ARForecaster`:

* **full refit** (``incremental=False``, or no ``keys``): every context's normal equations
  formed from its whole window at every step, ``O(L p^2)`` per context;
* **incremental** (``keys`` given, as :func:`fmguard.engine.step_batch` passes them): the lag
  Gram and sums of each row updated from the previous step's, ``O(p^2)`` per context, with the
  staggered periodic refresh (1/256 of the rows refitted per step) included.

Each step slides every window by one sample of the outputs of the paper's IEEE 14-bus plant
(100 seeds x 34 channels; ``--signals synthetic`` for ``fmguard bench forecast``'s signals, in
which fewer fits need the stability projection); both forecasters see the same windows,
alternating per step so that machine load hits both alike. After ``--warmup`` untimed steps
(the incremental path's first two build its state), ``--steps`` steps are timed; the figures
are the median, 90th and 99th percentile milliseconds per step. The forecasts of the two
paths are compared at every timed step against the equivalence bound of
``tests/unit/test_ar_incremental.py`` (``1e-8 std(window) + 8 ulp(level)``):
``max_diff_over_bound`` must stay below 1.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_JSON = Path("bench-out/ar_incremental.json")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--json", type=Path, default=DEFAULT_JSON, metavar="PATH", help=f"({DEFAULT_JSON})"
    )
    parser.add_argument("--contexts", type=int, default=3400, help="contexts per step (3400)")
    parser.add_argument(
        "--lengths", type=int, nargs="+", default=[50, 100, 200, 400], help="context lengths L"
    )
    parser.add_argument("--steps", type=int, default=200, help="timed steps per path (200)")
    parser.add_argument("--warmup", type=int, default=20, help="untimed steps first (20)")
    parser.add_argument("--threads", type=int, default=None, help="ar threads (default: ar's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--signals",
        default="ieee14",
        help="ieee14 (default: the paper's plant, 34 outputs per seed), ieee14-realistic, "
        "or synthetic (fmguard bench forecast's signals)",
    )


def _series(n_series: int, length: int, seed: int, signals: str = "ieee14") -> np.ndarray:
    """``[n_series, length]``: the outputs of ``n_series / 34`` IEEE 14-bus plants (the
    paper's, Sec. IV-B; one seed each), or ``fmguard bench forecast``'s synthetic signals."""
    if signals == "synthetic":
        from .forecast import make_contexts

        return np.stack(make_contexts(n_series, length, seed))
    from fmguard.simulators.plants import make_plant

    rows: list[np.ndarray] = []
    s = seed
    while len(rows) < n_series:
        rows.extend(make_plant(signals, seed=s).simulate(length)[1].T)
        s += 1
    return np.stack(rows[:n_series])


def _stats(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {
        "ms_per_step_median": float(np.median(ms)),
        "ms_per_step_p90": float(np.percentile(ms, 90)),
        "ms_per_step_p99": float(np.percentile(ms, 99)),
        "ms_per_step_min": float(ms.min()),
    }


def bench(
    *,
    contexts: int = 3400,
    lengths: tuple[int, ...] = (50, 100, 200, 400),
    steps: int = 200,
    warmup: int = 20,
    threads: int | None = None,
    seed: int = 0,
    signals: str = "ieee14",
    log=print,
) -> dict[str, Any]:
    """Run the benchmark and return the results (see the module docstring)."""
    from fmguard.forecasters.ar import ARForecaster

    if contexts < 1 or steps < 1 or warmup < 1 or not lengths or min(lengths) < 3:
        raise ValueError("--contexts, --steps, --warmup must be >= 1 and every L >= 3")
    keys = [("bench", i) for i in range(contexts)]
    rows = []
    log(f"ar, {contexts} contexts per step, {steps} timed steps after {warmup}")
    log(f"{'L':>5} {'full ms':>9} {'incr. ms':>9} {'speedup':>8} {'full p99':>9} {'incr. p99':>9}")
    for L in lengths:
        full = ARForecaster(threads=threads, incremental=False)
        inc = ARForecaster(threads=threads)
        S = _series(contexts, L + warmup + steps, seed, signals)
        t_full: list[float] = []
        t_inc: list[float] = []
        worst = 0.0
        first_inc = 0.0
        for k in range(warmup + steps):
            Y = np.ascontiguousarray(S[:, k : k + L])  # one block, as step_batch builds it
            t0 = time.perf_counter()
            a = inc.forecast(Y, keys=keys).point[:, 0]
            t1 = time.perf_counter()
            b = full.forecast(Y).point[:, 0]
            t2 = time.perf_counter()
            if k == 0:
                first_inc = t1 - t0
            if k >= warmup:
                t_inc.append(t1 - t0)
                t_full.append(t2 - t1)
                bound = 1e-8 * Y.std(axis=1) + 8 * np.spacing(np.abs(Y).max(axis=1))
                worst = max(worst, float((np.abs(a - b) / bound).max()))
        f, i = _stats(t_full), _stats(t_inc)
        speedup = f["ms_per_step_median"] / i["ms_per_step_median"]
        rows.append(
            {
                "L": L,
                "full_refit": f,
                "incremental": i,
                "incremental_first_step_ms": first_inc * 1e3,
                "speedup_median": speedup,
                "max_diff_over_bound": worst,
            }
        )
        log(
            f"{L:>5} {f['ms_per_step_median']:>9.2f} {i['ms_per_step_median']:>9.2f} "
            f"{speedup:>7.1f}x {f['ms_per_step_p99']:>9.2f} {i['ms_per_step_p99']:>9.2f}"
        )
    return {
        "benchmark": "ar_incremental",
        "forecaster": "ar",
        "config": ARForecaster(threads=threads).describe(),
        "contexts_per_step": contexts,
        "design_load": "100 streams x 34 channels at 50 Hz (3,400 contexts per 20 ms step)",
        "horizon": 1,
        "steps_timed": steps,
        "warmup_steps": warmup,
        "signals": signals,
        "signals_note": "outputs of the IEEE 14-bus plant (paper Sec. IV-B), one seed per 34 "
        "channels, windows sliding by one sample"
        if signals == "ieee14"
        else f"{signals} signals, windows sliding by one sample",
        "equivalence_bound": "1e-8 * std(window) + 8 ulp(max |window|)",
        "results": rows,
        "cpu_count": os.cpu_count(),
        "cpu": platform.processor() or platform.machine(),
        "numpy_version": np.__version__,
        "python_version": sys.version.split()[0],
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def run(args: argparse.Namespace) -> int:
    try:
        result = bench(
            contexts=args.contexts,
            lengths=tuple(args.lengths),
            steps=args.steps,
            warmup=args.warmup,
            threads=args.threads,
            seed=args.seed,
            signals=args.signals,
        )
    except ValueError as exc:
        print(f"fmguard bench ar: {exc}", file=sys.stderr)
        return 2
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0
