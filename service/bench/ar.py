"""``fmguard bench ar``: the ``ar`` forecaster, full refit against sliding-window update, and
the numpy reference against the compiled numba kernel.

The design load is 100 streams x 34 channels at 50 Hz: 3,400 one-step forecasts per 20 ms
step. For each context length ``L`` this times, in the same run and on the same data:

* **full refit** (``incremental=False``, or no ``keys``): every context's normal equations
  formed from its whole window at every step, ``O(L p^2)`` per context (numpy reference, and
  ``full_refit_numba``, the compiled kernel's);
* **incremental** (``keys`` given, as :func:`fmguard.engine.step_batch` passes them: one
  :class:`~fmguard.forecasters.RowBlocks` block of 34 rows per stream): the lag Gram and sums
  of each row updated from the previous step's, ``O(p^2)`` per context, with the staggered
  periodic refresh (1/256 of the rows refitted per step) included, with the numpy reference
  (``incremental_numpy``) and the numba kernel (``incremental_numba``); ``incremental`` is
  the default kernel's.

Each step slides every window by one sample of the outputs of the paper's IEEE 14-bus plant
(100 seeds x 34 channels; ``--signals synthetic`` for ``fmguard bench forecast``'s signals, in
which fewer fits need the stability projection); every variant sees the same windows, in an
order that rotates per step so that machine load hits them alike. After ``--warmup`` untimed
steps (the incremental path's first two build its state), ``--steps`` steps are timed; the
figures are the median, 90th and 99th percentile milliseconds per step. The forecasts are
compared at every timed step against the full refit's with the equivalence bound of
``tests/unit/test_ar_incremental.py`` (``1e-8 std(window) + 8 ulp(level)``):
``max_diff_over_bound`` (default kernel) and ``max_diff_over_bound_numpy`` must stay below 1.

``compile`` (unless ``--no-compile``): the numba kernel's first call in a fresh process with an
empty cache (``$NUMBA_CACHE_DIR`` a new temporary directory: the compilation) and in a second
process that loads it from that cache, seconds, with the import of numba included.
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
        "--no-compile", action="store_true", help="skip timing the numba kernel's compilation"
    )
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


VARIANTS = ("full_refit", "incremental_numpy", "incremental_numba", "full_refit_numba")


def compile_seconds() -> dict[str, Any]:
    """The numba kernel's first call (import of numba and warm-up included) in a fresh process
    with an empty on-disk cache, then in another process that loads that cache."""
    import subprocess
    import tempfile

    probe = (
        "import time; t = time.perf_counter(); from fmguard.forecasters import ar;"
        "k = ar.numba_kernel(); assert k is not None, ar.numba_error();"
        "print(time.perf_counter() - t, sum(k.ar_rows.stats.cache_hits.values()))"
    )
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for name in ("cold_s", "cached_s"):
            r = subprocess.run(
                [sys.executable, "-c", probe], env=env, capture_output=True, text=True
            )
            if r.returncode != 0:
                return {"error": r.stderr.strip().splitlines()[-1:]}
            seconds, hits = r.stdout.split()
            out[name] = float(seconds)
            out[name.replace("_s", "_cache_hits")] = int(hits)
    return out


def bench(
    *,
    contexts: int = 3400,
    lengths: tuple[int, ...] = (50, 100, 200, 400),
    steps: int = 200,
    warmup: int = 20,
    threads: int | None = None,
    seed: int = 0,
    signals: str = "ieee14",
    compile_time: bool = False,
    log=print,
) -> dict[str, Any]:
    """Run the benchmark and return the results (see the module docstring)."""
    from fmguard.forecasters import RowBlocks
    from fmguard.forecasters.ar import ARForecaster, numba_error, numba_kernel

    if contexts < 1 or steps < 1 or warmup < 1 or not lengths or min(lengths) < 3:
        raise ValueError("--contexts, --steps, --warmup must be >= 1 and every L >= 3")
    # one block per stream of 34 channels, as step_batch passes them
    keys = RowBlocks(
        [(("bench", b), min(34, contexts - a)) for b, a in enumerate(range(0, contexts, 34))]
    )
    has_numba = numba_kernel() is not None
    variants = [v for v in VARIANTS if has_numba or not v.endswith("numba")]
    default = ARForecaster(threads=threads)
    rows = []
    log(
        f"ar, {contexts} contexts per step, {steps} timed steps after {warmup}, "
        f"{default.threads} thread(s), default kernel {default.kernel}"
    )
    log(f"{'L':>5} " + " ".join(f"{v:>18}" for v in variants) + "  (median ms per step)")
    for L in lengths:
        fs = {
            "full_refit": ARForecaster(threads=threads, incremental=False, kernel="numpy"),
            "incremental_numpy": ARForecaster(threads=threads, kernel="numpy"),
        }
        if has_numba:
            fs["incremental_numba"] = ARForecaster(threads=threads, kernel="numba")
            fs["full_refit_numba"] = ARForecaster(
                threads=threads, incremental=False, kernel="numba"
            )
        S = _series(contexts, L + warmup + steps, seed, signals)
        times: dict[str, list[float]] = {v: [] for v in variants}
        worst = {v: 0.0 for v in variants if v != "full_refit"}
        first: dict[str, float] = {}
        for k in range(warmup + steps):
            Y = np.ascontiguousarray(S[:, k : k + L])  # one block, as step_batch builds it
            got: dict[str, np.ndarray] = {}
            for v in variants[k % len(variants) :] + variants[: k % len(variants)]:
                incremental = v.startswith("incremental")
                t0 = time.perf_counter()
                point = fs[v].forecast(Y, keys=keys if incremental else None).point[:, 0]
                dt = time.perf_counter() - t0
                got[v] = point
                first.setdefault(v, dt)
                if k >= warmup:
                    times[v].append(dt)
            if k >= warmup:
                bound = 1e-8 * Y.std(axis=1) + 8 * np.spacing(np.abs(Y).max(axis=1))
                for v in worst:
                    gap = float((np.abs(got[v] - got["full_refit"]) / bound).max())
                    worst[v] = max(worst[v], gap)
        stats = {v: _stats(times[v]) for v in variants}
        med = {v: s["ms_per_step_median"] for v, s in stats.items()}
        inc = "incremental_numba" if default.kernel == "numba" else "incremental_numpy"
        row: dict[str, Any] = {
            "L": L,
            **stats,
            "incremental": stats[inc],
            "first_step_ms": {v: first[v] * 1e3 for v in variants},
            "incremental_first_step_ms": first[inc] * 1e3,
            "speedup_median": med["full_refit"] / med[inc],
            "max_diff_over_bound": worst[inc],
            "max_diff_over_bound_numpy": worst["incremental_numpy"],
        }
        if has_numba:
            row["speedup_numba_over_numpy_incremental"] = (
                med["incremental_numpy"] / med["incremental_numba"]
            )
            row["speedup_numba_over_full_refit"] = med["full_refit"] / med["incremental_numba"]
            row["max_diff_over_bound_numba"] = worst["incremental_numba"]
            row["max_diff_over_bound_full_refit_numba"] = worst["full_refit_numba"]
        rows.append(row)
        log(f"{L:>5} " + " ".join(f"{med[v]:>18.2f}" for v in variants))
        if has_numba:
            log(
                "      numba vs numpy incremental "
                f"{row['speedup_numba_over_numpy_incremental']:.1f}x,"
                f" vs full refit {row['speedup_numba_over_full_refit']:.1f}x;"
                f" max diff / bound: numba {worst['incremental_numba']:.2g},"
                f" numpy {worst['incremental_numpy']:.2g}"
            )
    compiled: dict[str, Any] | None = None
    if compile_time and has_numba:
        compiled = compile_seconds()
        log(f"numba kernel first call: {compiled}")
    try:
        import numba

        numba_info: dict[str, Any] = {
            "numba_version": numba.__version__,
            "numba_threads": numba.get_num_threads(),
            "kernel_threads_note": "the kernel is not parallel=True: row blocks run in the "
            "forecaster's threads (ar threads; nogil), "
            f"{default.threads} here, on {os.cpu_count()} cores",
        }
    except ImportError:
        numba_info = {"numba_version": None, "numba_error": numba_error()}
    return {
        "benchmark": "ar_incremental",
        "forecaster": "ar",
        "config": default.describe(),
        "contexts_per_step": contexts,
        "keys": f"RowBlocks, {len(keys.blocks)} blocks (one per stream of 34 rows)",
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
        "variants": list(variants),
        "results": rows,
        "compile": compiled,
        **numba_info,
        "threads": default.threads,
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
            compile_time=not args.no_compile,
        )
    except ValueError as exc:
        print(f"fmguard bench ar: {exc}", file=sys.stderr)
        return 2
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0
