"""One-shot GPU check: fmguard's TimesFM path against the bare batched forward pass.

The design load is 100 streams x 34 channels = 3,400 univariate contexts of length L = 100 per
detection step, horizon 1 (paper, Algorithm 1 line 4). This script runs the real TimesFM 2.5
module class (``timesfm.TimesFM_2p5_200M_torch``) loaded through fmguard's loader
(:mod:`fmguard.forecasters.timesfm_backend`) and times, in the same run and on the same
windows, alternating step by step:

* **service**: ``TimesFMForecaster.forecast`` on the ``[3400, 100]`` block, numpy in and out,
  as ``fmguard.engine.step_batch`` calls it (padding and float64 z-scores on the host, the
  host-to-device copy, the package's compiled decode, the copy back, de-normalisation);
* **bare**: the package's batched ``decode`` (running statistics, the transformer forward,
  the output heads) on the same inputs already resident on the device, synchronised: the
  forward pass with nothing of the service around it.

It reports per-step latency (p50, p90, p99, max, in ms) of both, the service's overhead over the
bare pass (``service_p50 / bare_p50 - 1``; the target is <= 10 %), and checks that both compute
the same forecast (float32 round-off). Unless ``--checkpoint`` is given, the weights are
**random** (``save_random_checkpoint``: the full TimesFM 2.5 size, 231,289,280 parameters, the
same FLOPs as the published checkpoint, written to a temporary directory and loaded back through
the same loader): every number is labelled ``"weights": "random"`` and is a timing only, never a
forecasting result.

On a GPU machine (the one command; about 2-4 minutes on an H100, hard cap ``--budget-s``):

    python benchmarks/gpu_timesfm.py --device cuda

It writes ``$OUT/gpu_timesfm.json`` (or ``--out PATH``; without either,
``bench-out/gpu_timesfm.json``) and exits 0, or 3 when the overhead exceeds 10 % (the JSON is
written either way). Add ``--tf32`` to let the matmuls use TF32 (off by default, as in the
service); ``--checkpoint DIR`` for real weights.

CPU smoke test (small 3.2 M parameter configuration, a few steps, seconds; timings meaningless):

    python benchmarks/gpu_timesfm.py --device cpu --small --streams 4 --steps 3 --warmup 1
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

#: the service's overhead over the bare forward pass must stay below this fraction
OVERHEAD_TARGET = 0.10


def _percentiles(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {
        "ms_p50": float(np.percentile(ms, 50)),
        "ms_p90": float(np.percentile(ms, 90)),
        "ms_p99": float(np.percentile(ms, 99)),
        "ms_max": float(ms.max()),
        "ms_mean": float(ms.mean()),
        "steps": int(ms.size),
    }


def _windows(n_series: int, context: int, n_steps: int, seed: int) -> np.ndarray:
    """IEEE-14-like signals (``fmguard bench forecast``'s), ``[n_series, context + n_steps]``:
    step ``k`` forecasts from columns ``k .. k + context - 1``."""
    from fmguard.bench.forecast import make_contexts

    return np.stack(make_contexts(n_series, context + n_steps, seed))


def main(
    *,
    device: str = "cuda",
    small: bool = False,
    checkpoint: str | None = None,
    streams: int = 100,
    channels: int = 34,
    context: int = 100,
    steps: int = 200,
    warmup: int = 10,
    budget_s: float = 420.0,
    tf32: bool = False,
    seed: int = 0,
    out: Path | None = None,
    log=print,
) -> tuple[dict[str, Any], int]:
    """Run the check; return the results and the exit status (0, or 3 over the target)."""
    t_start = time.perf_counter()
    import torch
    from fmguard.forecasters.timesfm_backend import (
        FULL_SIZE,
        SMALL_SIZE,
        TimesFMForecaster,
        resolve_device,
        save_random_checkpoint,
    )

    device = resolve_device(device)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("gpu_timesfm: --device cuda but torch sees no CUDA device")
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32
    N = streams * channels
    size = SMALL_SIZE if small else FULL_SIZE

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    # -- the model, through fmguard's loader ------------------------------------------------
    tmp = None
    t0 = time.perf_counter()
    if checkpoint is None:
        tmp = tempfile.mkdtemp(prefix="fmguard-timesfm-")
        checkpoint = str(save_random_checkpoint(tmp, size, seed=seed))
    try:
        fc = TimesFMForecaster(checkpoint, max_context=context, horizon=1, device=device)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    build_s = time.perf_counter() - t0
    info = fc.describe()
    weights = info["weights"]
    label = f"{weights} weights" + (", small test configuration" if small else "")
    log(f"TimesFM 2.5, {info['parameters']:,} parameters ({label}) on {device}, {build_s:.1f} s")
    log(f"{streams} streams x {channels} channels = {N} contexts, L = {context}, horizon 1")

    S = _windows(N, context, warmup + steps, seed)

    def window(k: int) -> np.ndarray:
        return np.ascontiguousarray(S[:, k : k + context])  # one [N, L] block, as step_batch

    # -- the bare pass: the package's decode on device-resident inputs ----------------------
    fc.forecast(window(0))  # compiles the decode closure for this shape
    H = fc.model.forecast_config.max_horizon
    C = fc._compiled[0]

    def device_inputs(Y: np.ndarray) -> tuple[Any, Any, np.ndarray, np.ndarray]:
        Z, mask, mu, sigma, _ = fc._pad_and_normalise(list(Y), C)
        x = torch.from_numpy(Z).to(device=device, dtype=torch.float32)
        m = torch.from_numpy(mask).to(device=device)
        return x, m, mu, sigma

    def bare(x: Any, m: Any) -> Any:
        out, _, _ = fc.model.model.decode(H, x, m)
        sync()
        return out

    # -- agreement: the bare pass computes the service's forecast ----------------------------
    Y0 = window(0)
    point = fc.forecast(Y0).point[:, 0]
    x, m, mu, sigma = device_inputs(Y0)
    median = bare(x, m)[:, -1, 0, 5].double().cpu().numpy()  # decode index 5: the median
    bare_point = sigma * median + mu
    positive = (Y0 >= 0).all(axis=1)  # the service clamps these at 0 (infer_is_positive)
    bare_point[positive] = np.maximum(bare_point[positive], 0.0)
    agreement = float(np.max(np.abs(point - bare_point)) / max(float(np.std(Y0)), 1e-12))

    # -- timing: alternate service and bare step by step ------------------------------------
    t_service: list[float] = []
    t_bare: list[float] = []
    deadline = time.perf_counter() + budget_s
    done = 0
    for k in range(warmup + steps):
        Y = window(k)
        xk, mk, _, _ = device_inputs(Y)  # the bare pass's inputs, on the device, untimed
        sync()
        t1 = time.perf_counter()
        fc.forecast(Y)
        sync()
        t2 = time.perf_counter()
        bare(xk, mk)
        t3 = time.perf_counter()
        if k >= warmup:
            t_service.append(t2 - t1)
            t_bare.append(t3 - t2)
            done += 1
        if time.perf_counter() > deadline and done >= 1:
            log(f"time budget of {budget_s:.0f} s reached after {done} timed steps")
            break
    service, bare_stats = _percentiles(t_service), _percentiles(t_bare)
    overhead = service["ms_p50"] / bare_stats["ms_p50"] - 1.0
    ok = overhead <= OVERHEAD_TARGET
    log(
        f"service p50 {service['ms_p50']:.2f} ms, p99 {service['ms_p99']:.2f} ms | bare p50 "
        f"{bare_stats['ms_p50']:.2f} ms, p99 {bare_stats['ms_p99']:.2f} ms | overhead "
        f"{100 * overhead:.1f} % ({'within' if ok else 'OVER'} the 10 % target) [{label}]"
    )
    log(f"service vs bare forecast: max |diff| = {agreement:.2e} of the contexts' spread")

    result: dict[str, Any] = {
        "benchmark": "gpu_timesfm",
        "model": "TimesFM 2.5 (timesfm.TimesFM_2p5_200M_torch)",
        "weights": weights,
        "weights_note": (
            "random weights: timings only, not forecasting results"
            if weights == "random"
            else "checkpoint weights"
        ),
        "small_config": small,
        "parameters": info["parameters"],
        "size": info.get("size"),
        "streams": streams,
        "channels": channels,
        "contexts_per_step": N,
        "context": context,
        "compiled_max_context": C,
        "horizon": 1,
        "decode_horizon": H,
        "warmup_steps": warmup,
        "steps_requested": steps,
        "service": {"what": "TimesFMForecaster.forecast([N, L] numpy block)", **service},
        "bare": {
            "what": "model.model.decode on device-resident inputs, synchronised",
            **bare_stats,
        },
        "overhead_p50": overhead,
        "overhead_target": OVERHEAD_TARGET,
        "overhead_within_target": ok,
        "agreement_max_abs_diff_over_std": agreement,
        "model_build_s": build_s,
        "tf32": tf32,
        "device": device,
        "device_name": torch.cuda.get_device_name(torch.device(device))
        if device.startswith("cuda")
        else platform.processor() or platform.machine(),
        "torch_version": torch.__version__,
        "cuda_version": torch.version.cuda,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "numpy_version": np.__version__,
        "python_version": sys.version.split()[0],
        "total_runtime_s": time.perf_counter() - t_start,
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    try:
        from importlib.metadata import version

        result["timesfm_version"] = version("timesfm")
    except Exception:  # noqa: BLE001 - metadata is informative only
        pass
    if out is None:
        base = os.environ.get("OUT")
        out = Path(base) / "gpu_timesfm.json" if base else Path("bench-out/gpu_timesfm.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    log(f"wrote {out}")
    return result, 0 if ok else 3


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda", help="cuda (default), cuda:1, cpu, auto")
    p.add_argument("--small", action="store_true", help="3.2 M parameter test config (smoke)")
    p.add_argument("--checkpoint", help="real weights (directory, .safetensors or hub id)")
    p.add_argument("--streams", type=int, default=100)
    p.add_argument("--channels", type=int, default=34)
    p.add_argument("--context", type=int, default=100)
    p.add_argument("--steps", type=int, default=None, help="timed steps (200; --small: 5)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps (10; --small: 1)")
    p.add_argument("--budget-s", type=float, default=420.0, help="cap on the timed loop (s)")
    p.add_argument("--tf32", action="store_true", help="allow TF32 matmuls")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="JSON path ($OUT/gpu_timesfm.json)")
    return p


if __name__ == "__main__":
    import logging

    logging.basicConfig(level=os.environ.get("LOGLEVEL", "WARNING"))
    a = _parser().parse_args()
    _, status = main(
        device=a.device,
        small=a.small,
        checkpoint=a.checkpoint,
        streams=a.streams,
        channels=a.channels,
        context=a.context,
        steps=a.steps if a.steps is not None else (5 if a.small else 200),
        warmup=a.warmup if a.warmup is not None else (1 if a.small else 10),
        budget_s=a.budget_s,
        tf32=a.tf32,
        seed=a.seed,
        out=a.out,
    )
    sys.exit(status)
