"""What the opt-in parity test (fmguard.engine.parity) costs per stream and step, by phase.

Runs the test alone on the PMU-grade realistic IEEE-14 grid (34 channels; plant outputs, no
forecaster): learning (15,000 samples), the out-of-sample check (3,750, including its
eigenproblem at the end), validation (7,500, including the one-off CUSUM threshold at its
end) and testing, and prints and saves the microseconds per step of each.
The detector's whole online step is about 30 us a stream on this machine
(``fmguard bench service --round-cost-compare``), so the ratio says what turning parity on
adds. Noisy machines: run it twice.

    .venv/bin/python benchmarks/parity_cost.py [--out bench-out/parity_cost.json]
"""

from __future__ import annotations

import argparse
import time

from _output import save_json
from fmguard.engine.parity import Parity, phase_lengths
from fmguard.simulators.plants import make_plant


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench-out/parity_cost.json")
    ap.add_argument("--test-steps", type=int, default=10_000)
    args = ap.parse_args(argv)
    learn = 15_000
    n = (learn, *phase_lengths(learn), args.test_steps)
    plant = make_plant("ieee14-pmu", seed=0)
    _, Y = plant.simulate(sum(n))
    p = Parity(34, 1.5e-4, learn=learn, adapt_rate=0.05)
    marks = [time.perf_counter()]
    lo = 0
    for steps in n:
        for y in Y[lo : lo + steps]:
            p.update(y, False)
        lo += steps
        marks.append(time.perf_counter())
    out = {
        "plant": "ieee14-pmu", "channels": 34, "q": p.q, "phase": p.phase,
        "us_per_step": {
            name: round(1e6 * (marks[i + 1] - marks[i]) / n[i], 2)
            for i, name in enumerate(("learning", "checking", "validating", "testing"))
        },
    }  # fmt: skip
    print(
        f"parity on {out['plant']} (q={out['q']}, {out['phase']}): "
        + ", ".join(f"{k} {v} us/step" for k, v in out["us_per_step"].items())
    )
    save_json(out, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
