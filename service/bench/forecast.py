"""``fmguard bench forecast``: forecaster seconds per detection step.

One detection step of Algorithm 1 (line 4) needs a one-step forecast for every channel: for
the IEEE 14-bus case 34 series of context L = 100. In the same run this times

* the **authors' calling pattern**: the package called as in the authors' scripts,
  ``ForecastConfig(max_context=512, max_horizon=1, normalize_inputs=True)`` with every other
  field at its default (``per_core_batch_size=1``, ``force_flip_invariance=True``), one
  ``forecast(horizon=1, inputs=[all series])`` call per step, which the package decodes one
  series at a time (slightly kinder than one call per channel: one Python call per step);
* **fmguard's pattern**: :class:`~fmguard.forecasters.timesfm_backend.TimesFMForecaster` with
  its defaults, one batched forward pass with max_context = L rounded up to 32 (flip
  invariance off); and the same with flip invariance on, to show what that option costs;
* the embedded ``ar`` forecaster (:class:`~fmguard.forecasters.ar.ARForecaster`), as channel
  steps per second.

Unless ``--checkpoint`` is given, TimesFM runs with **random weights** of the full TimesFM 2.5
size (231,289,280 parameters, the same FLOPs as the published checkpoint): the numbers are
timings only and say nothing about forecast accuracy; the output says ``"weights": "random"``.
``--small`` swaps in the 3.2 M parameter test configuration (seconds, for CI; its timings mean
nothing). The forecasts of the patterns are compared too: with flip invariance on in both,
fmguard's pattern computes the authors' forecast up to float32 round-off.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the results here")
    parser.add_argument("--series", type=int, default=34, help="series per step (default 34)")
    parser.add_argument("--context", type=int, default=100, help="context length L (100)")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed steps per TimesFM pattern (default 3)"
    )
    parser.add_argument(
        "--authors-series",
        type=int,
        default=None,
        metavar="K",
        help="time the authors' pattern on K of the series and scale to all (default: all)",
    )
    parser.add_argument(
        "--checkpoint", help="real TimesFM weights (directory, .safetensors or hub id)"
    )
    parser.add_argument(
        "--small", action="store_true", help="tiny test configuration (CI; timings meaningless)"
    )
    parser.add_argument("--device", default="auto", help="auto (default), cpu, cuda, ...")
    parser.add_argument("--seed", type=int, default=0, help="seed for weights and data")


def make_contexts(n_series: int, context: int, seed: int = 0) -> list[np.ndarray]:
    """IEEE-14-like signals: frequencies around 0 and flows of order 1, with noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(context) * 0.02
    out = []
    for i in range(n_series):
        level = 0.0 if i % 2 == 0 else rng.uniform(-2.0, 2.0)
        omega = rng.uniform(0.5, 5.0)
        wave = 0.05 * np.sin(omega * t + rng.uniform(0, 2 * np.pi))
        out.append(level + wave + 0.035 * rng.standard_normal(context))
    return out


def _time_steps(step: Callable[[], Any], repeats: int) -> tuple[list[float], Any]:
    """One untimed warm-up step, then ``repeats`` timed steps; returns seconds and last output."""
    out = step()
    seconds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = step()
        seconds.append(time.perf_counter() - t0)
    return seconds, out


def _summary(seconds: list[float], scale: float = 1.0) -> dict[str, Any]:
    s = [x * scale for x in seconds]
    return {
        "s_per_step_median": statistics.median(s),
        "s_per_step_min": min(s),
        "s_per_step_samples": s,
    }


def _device_info(device: str) -> dict[str, Any]:
    import torch

    info: dict[str, Any] = {
        "device": device,
        "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "cpu": platform.processor() or platform.machine(),
    }
    if device.startswith("cuda"):
        info["device_name"] = torch.cuda.get_device_name(torch.device(device))
    return info


def bench(
    *,
    series: int = 34,
    context: int = 100,
    repeats: int = 3,
    authors_series: int | None = None,
    checkpoint: str | None = None,
    small: bool = False,
    device: str = "auto",
    seed: int = 0,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the benchmark and return the results (see the module docstring)."""
    from importlib.metadata import version

    from fmguard.forecasters.ar import ARForecaster
    from fmguard.forecasters.timesfm_backend import (
        FULL_SIZE,
        SMALL_SIZE,
        TimesFMForecaster,
        count_parameters,
        load_model,
        random_model,
        resolve_device,
    )
    from timesfm import ForecastConfig

    if series < 1 or context < 1 or repeats < 1:
        raise ValueError("--series, --context and --repeats must be >= 1")
    if authors_series is not None and not 1 <= authors_series <= series:
        raise ValueError(f"--authors-series must be in [1, {series}]")
    device = resolve_device(device)
    contexts = make_contexts(series, context, seed)

    t0 = time.perf_counter()
    if checkpoint:
        model, info = load_model(checkpoint, device=device)
        weights, size = info["weights"], info["size"]
    else:
        chosen = SMALL_SIZE if small else FULL_SIZE
        model = random_model(chosen, seed=seed, device=device)
        weights, size = "random", dataclasses.asdict(chosen)
    load_s = time.perf_counter() - t0
    n_params = count_parameters(model)
    label = f"TimesFM 2.5 ({n_params:,} parameters, {weights} weights)"
    log(f"{label} on {device}, built in {load_s:.1f} s; {series} series, context {context}")

    # -- the authors' pattern: the package as their scripts call it ------------------------------
    authors_cfg = ForecastConfig(max_context=512, max_horizon=1, normalize_inputs=True)
    timed = contexts[: authors_series or series]

    model.compile(authors_cfg)  # the model is shared: fmguard's forecasters recompile it later

    def authors_step() -> np.ndarray:
        point, _ = model.forecast(horizon=1, inputs=list(timed))
        return np.asarray(point, dtype=np.float64)

    secs, authors_point = _time_steps(authors_step, repeats)
    authors = {
        "forecaster": "timesfm (authors' calling pattern)",
        "calling_pattern": "one forecast() call per step, per_core_batch_size=1: "
        "the package decodes the series one at a time",
        "config": dataclasses.asdict(authors_cfg),
        "series_timed": len(timed),
        "extrapolated": len(timed) < series,
        **_summary(secs, series / len(timed)),
    }
    log(f"authors' pattern : {authors['s_per_step_median']:.4f} s/step")

    # -- fmguard's pattern -------------------------------------------------------------------
    ours = TimesFMForecaster(model=model, max_context=context, device=device, weights=weights)
    secs, ours_out = _time_steps(lambda: ours.forecast(contexts), repeats)
    fmguard = {"forecaster": "timesfm", "config": ours.describe(), **_summary(secs)}
    log(f"fmguard's pattern: {fmguard['s_per_step_median']:.4f} s/step (flip invariance off)")

    flip = TimesFMForecaster(
        model=model, max_context=context, device=device, weights=weights, flip_invariance=True
    )
    secs, flip_out = _time_steps(lambda: flip.forecast(contexts), repeats)
    fmguard_flip = {"forecaster": "timesfm", "config": flip.describe(), **_summary(secs)}
    log(f"fmguard, flip on : {fmguard_flip['s_per_step_median']:.4f} s/step")

    # -- agreement of the forecasts (flip on in both: the same forecast up to float32) --------
    spread = float(np.std(np.concatenate(timed)))
    diff_flip = float(np.max(np.abs(flip_out.point[: len(timed), 0] - authors_point[:, 0])))
    diff_default = float(np.max(np.abs(ours_out.point[: len(timed), 0] - authors_point[:, 0])))
    agreement = {
        "context_std": spread,
        "fmguard_flip_on_vs_authors_max_abs_diff": diff_flip,
        "fmguard_default_vs_authors_max_abs_diff": diff_default,
        "note": "flip on in both: the same forecast up to float32 round-off (padding is masked)"
        "; the default (flip off) is a different forecast of the same model",
    }

    # -- ar: channel steps per second --------------------------------------------------------
    ar = ARForecaster()
    ar_calls, ar_secs = 0, 0.0
    ar.forecast(contexts)
    while ar_secs < 1.0 or ar_calls < 5:
        t1 = time.perf_counter()
        ar.forecast(contexts)
        ar_secs += time.perf_counter() - t1
        ar_calls += 1
    ar_rate = series * ar_calls / ar_secs
    ar_result = {
        "forecaster": "ar",
        "config": ar.describe(),
        "calls": ar_calls,
        "s_per_step_mean": ar_secs / ar_calls,
        "channel_steps_per_s": ar_rate,
    }
    ms = ar_secs / ar_calls * 1e3
    log(f"ar               : {ar_rate:,.0f} channel-steps/s ({ms:.2f} ms/step)")

    speedup = authors["s_per_step_median"] / fmguard["s_per_step_median"]
    speedup_flip = authors["s_per_step_median"] / fmguard_flip["s_per_step_median"]
    log(f"speedup vs the authors' pattern: {speedup:.1f}x ({speedup_flip:.1f}x with flip on)")
    if weights == "random" and not small:
        log("random weights: timings only (same FLOPs as the real checkpoint), no accuracy")
    if small:
        log("--small: random weights of the 3.2 M parameter test config; not TimesFM 2.5 timings")

    return {
        "benchmark": "forecast",
        "model": "TimesFM 2.5 (timesfm.TimesFM_2p5_200M_torch)",
        "weights": weights,
        "weights_note": (
            "random weights of the full TimesFM 2.5 architecture: the same FLOPs as the "
            "published checkpoint; timings only, not forecasting results"
            if weights == "random" and not small
            else "random weights of a small test configuration: timings meaningless"
            if weights == "random"
            else "checkpoint weights"
        ),
        "small_config": small,
        "size": size,
        "parameters": n_params,
        "n_series": series,
        "context": context,
        "horizon": 1,
        "repeats": repeats,
        "model_build_s": load_s,
        **_device_info(device),
        "timesfm_version": version("timesfm"),
        "numpy_version": np.__version__,
        "python_version": sys.version.split()[0],
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "authors_pattern": authors,
        "fmguard_pattern": fmguard,
        "fmguard_pattern_flip_on": fmguard_flip,
        "speedup_vs_authors_pattern": speedup,
        "speedup_vs_authors_pattern_flip_on": speedup_flip,
        "speedup_target": 15.0,
        "agreement": agreement,
        "ar": ar_result,
        "ar_channel_steps_per_s": ar_rate,
    }


def run(args: argparse.Namespace) -> int:
    try:
        result = bench(
            series=args.series,
            context=args.context,
            repeats=args.repeats,
            authors_series=args.authors_series,
            checkpoint=args.checkpoint,
            small=args.small,
            device=args.device,
            seed=args.seed,
        )
    except ValueError as exc:  # bad options, unloadable checkpoint
        print(f"fmguard bench forecast: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
        print(f"wrote {args.json}")
    else:
        print(text)
    return 0
