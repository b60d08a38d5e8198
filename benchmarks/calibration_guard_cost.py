"""What the calibration guard (fmguard.engine.detector, module doc 10.) costs per calibration
step, and at the fit.

Two detectors of one configuration but ``calibration_guard`` (34 channels, the default
profile), timed in alternation over the same calibration window of white noise with a fixed
forecast (the detector's own step; the forecaster's cost is not in it): the minimum and
median microseconds per calibration step of each over ``--reps`` alternated rounds, the
fit (lines 6-7, the guard's look-back included) in milliseconds, and their ratios. The
guard runs in calibration only; online steps do not reach it.

    .venv/bin/python benchmarks/calibration_guard_cost.py   # bench-out/calibration_guard_cost.json
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _output import save_json, side_by_side
from fmguard.engine import DetectorConfig, StreamDetector


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench-out/calibration_guard_cost.json")
    ap.add_argument("--channels", type=int, default=34)
    ap.add_argument("--reps", type=int, default=8)
    args = ap.parse_args(argv)
    m, rng = args.channels, np.random.default_rng(0)
    cfg = {on: DetectorConfig(m=m, calibration_guard=on) for on in (True, False)}
    T_w, T_c = cfg[True].T_w, cfg[True].calibration_length
    assert T_w is not None
    Y, y_hat = rng.normal(size=(T_w + T_c, m)), np.zeros(m)
    steps: dict[bool, list[float]] = {True: [], False: []}
    fits: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(args.reps):
        for on in (True, False):
            det = StreamDetector(cfg[on])
            for y in Y[:T_w]:
                det.advance(y, None)
            t = time.perf_counter()
            for y in Y[T_w:-1]:
                det.advance(y, y_hat)
            steps[on].append(1e6 * (time.perf_counter() - t) / (T_c - 1))
            t = time.perf_counter()
            det.advance(Y[-1], y_hat)  # the window's last sample: the fit
            fits[on].append(1e3 * (time.perf_counter() - t))
            if det.phase.value != "online":
                raise SystemExit(f"not online after the window: {det.phase.value}")

    s, step_ratio = side_by_side(steps, "guard", "no guard")
    f, fit_ratio = side_by_side(fits, "guard", "no guard")
    out = {
        "channels": m, "T_c": T_c, "reps": args.reps,
        "us_per_calibration_step": s, "ms_fit": f,
        "step_ratio_of_minima": step_ratio, "fit_ratio_of_minima": fit_ratio,
    }  # fmt: skip
    print(
        f"calibration step, {m} channels: guard {s['guard']['min']} us (median "
        f"{s['guard']['median']}), none {s['no guard']['min']} us (median "
        f"{s['no guard']['median']}); fit {f['guard']['min']} ms against "
        f"{f['no guard']['min']} ms"
    )
    save_json(out, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
