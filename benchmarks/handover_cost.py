"""What the budget handover (fmguard.engine.detector, module doc 8.) costs per stream-step.

Two detectors of one configuration but ``handover`` (34 channels, the default profile,
``alpha_s = 0.001``), calibrated on the same white noise, then timed in alternation over the
same online samples with a fixed forecast (the detector's own step, compiled path; the
forecaster's cost is not in it): the minimum and median microseconds per step of each over
``--reps`` alternated rounds, and their ratio. Noisy machines: the ratio of minima is the
figure; run it twice.

    .venv/bin/python benchmarks/handover_cost.py [--out bench-out/handover_cost.json]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _output import save_json, side_by_side
from fmguard.engine import DetectorConfig, StreamDetector
from fmguard.forecasters import make_forecaster


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench-out/handover_cost.json")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--reps", type=int, default=8)
    args = ap.parse_args(argv)
    m, rng, ar = 34, np.random.default_rng(0), make_forecaster("ar")
    dets = {on: StreamDetector(DetectorConfig(m=m, alpha_s=0.001, handover=on))
            for on in (True, False)}  # fmt: skip
    warm = dets[True].config.T_w + dets[True].config.T_c + 1
    Y = rng.normal(size=(warm + args.steps, m))
    for d in dets.values():
        for y in Y[:warm]:
            d.step(y, ar)
        if d.phase.value != "online":
            raise SystemExit(f"not online after {warm} samples: {d.phase.value}")
    y_hat = np.zeros(m)
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(args.reps):
        for on, d in dets.items():
            t = time.perf_counter()
            for y in Y[warm:]:
                d.advance(y, y_hat)
            times[on].append(1e6 * (time.perf_counter() - t) / args.steps)
    u, ratio = side_by_side(times, "handover", "shares", digits=4)
    out = {
        "channels": m, "steps": args.steps, "reps": args.reps,
        "us_per_step": u, "ratio_of_minima": ratio,
    }  # fmt: skip
    print(
        f"detector step, {m} channels: handover {u['handover']['min']} us (median "
        f"{u['handover']['median']}), shares alone {u['shares']['min']} us (median "
        f"{u['shares']['median']}): ratio {out['ratio_of_minima']}"
    )
    save_json(out, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
