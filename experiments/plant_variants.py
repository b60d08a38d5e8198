"""The default profile on variants of the plants that no session tuned it on.

    .venv/bin/python experiments/plant_variants.py [--minutes 10] [--trials 2] [--out DIR]

Every plant of ``fmguard evaluate`` was in the loop when the default profile was built (the
last two as checks, built after it). This script changes what a real feed changes, one plant
configuration at a time (``fmguard evaluate --plant-params``): sensor noise, sample rate,
load, setpoint and switching rates, quantisation, drift, valve friction, and runs the default
profile on each, attack-free and under the attacks it claims (freeze, replay, noise removal).
It writes ``DIR/variants.json`` (every row of every run) and ``DIR/variants.md`` (one line per
variant: nominal alarm rate against ``alpha_s``, longest nominal run, the alarms by test, and
detection rate / median delay per attack). Forecaster ``ar``; each row says so.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from fmguard.simulators.evaluate import run_evaluation
from fmguard.simulators.evaluate_cli import json_object

#: (name, plant, plant configuration fields, what the variant changes)
VARIANTS: tuple[tuple[str, str, dict, str], ...] = (
    ("pmu-noise-0.05", "ieee14-pmu", {"noise_fraction": 0.05}, "sensor noise 5 % of spread"),
    ("pmu-noise-0.2", "ieee14-pmu", {"noise_fraction": 0.2}, "sensor noise 20 % of spread"),
    (
        "pmu-fast-drift",
        "ieee14-pmu",
        {"drift_period": 120.0, "drift_amplitude": 0.2},
        "dispatch drift 20 % over 2 min",
    ),
    ("grid-25hz", "ieee14-realistic", {"dt": 0.04}, "25 Hz instead of 50"),
    (
        "grid-busy-loads",
        "ieee14-realistic",
        {"load_tau": 1.0, "step_rate": 0.1, "step_size": 0.2},
        "1 s load noise, a 20 MW load step every 10 s",
    ),
    (
        "grid-big-steps",
        "ieee14-realistic",
        {"step_size": 0.3, "step_rate": 0.05},
        "a 30 MW load step every 20 s",
    ),
    ("grid-slow-loads", "ieee14-realistic", {"load_tau": 30.0}, "30 s load correlation"),
    (
        "grid-coarse",
        "ieee14-realistic",
        {"quant_flow": 0.05, "quant_omega": 0.02},
        "quantisation 5 MW and 0.02",
    ),
    (
        "tank-busy",
        "quadtank",
        {"setpoint_rate": 1 / 30, "pump_tau": 1.0},
        "a setpoint change every 30 s, 1 s pump noise",
    ),
    (
        "tank-coarse",
        "quadtank",
        {"sigma_h": 0.01, "quant_h": 0.05},
        "quantisation 5x the sensor noise",
    ),
    ("thermal-fine", "thermal", {"sigma_T": 0.02, "quant_T": 0.01}, "finer temperature sensors"),
    (
        "thermal-busy",
        "thermal",
        {"setpoint_rate": 1 / 120, "occupancy_rate": 1 / 120},
        "a setpoint change and occupancy toggles every 2 min",
    ),
    (
        "water-switch-60s",
        "water",
        {"switch_rate": 1 / 60},
        "a large consumer switches every 60 s (5x)",
    ),
    (
        "water-switch-30s",
        "water",
        {"switch_rate": 1 / 30},
        "a large consumer switches every 30 s (10x)",
    ),
    ("cstr-no-stiction", "cstr", {"stiction": False}, "valves without stiction"),
    ("cstr-noisy-feed", "cstr", {"feed_T_sd": 3.0}, "feed temperature sd 3 K"),
    ("grid-10hz-poll", "ieee14-realistic", {"poll_every": 5}, "polled at 10 Hz (50 Hz plant)"),
    ("tank-10hz-poll", "quadtank", {"poll_every": 5}, "polled at 10 Hz (50 Hz plant)"),
    ("water-10hz-poll", "water", {"poll_every": 5}, "polled at 10 Hz (50 Hz plant)"),
)
ATTACKS = ("freeze", "replay", "smooth")


def summary_line(name: str, what: str, rows: list[dict]) -> str:
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return f"| {name} | {what} | {rows[0]['status']}: {rows[0].get('reason', '')[:80]} |||||"
    r0 = ok[0]
    rate = r0["nominal_alarm_rate_attack_free"]
    alpha = r0["alpha_s"]
    tests = (r0.get("tests") or {}).get("attack_free", {})
    cells = []
    for r in ok:
        d = r["detection_rate"]
        cells.append(f"{r['attack']} {d:g}" + (f" / {r['delay_median_steps']:g}" if d else ""))
    return (
        f"| {name} | {what} | {100 * rate:.3f} % ({rate / alpha:.2f}x) | "
        f"{r0['longest_nominal_run']} | {json.dumps(tests)} | {', '.join(cells)} |"
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--alpha-s", type=float, default=0.001)
    p.add_argument("--only", default=None, help="variant names, comma-separated")
    p.add_argument("--out", type=Path, default=Path("bench-out/variants"))
    p.add_argument("--detector-params", type=json_object, default={},
                   help="DetectorParams fields as JSON")  # fmt: skip
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    only = set(a.only.split(",")) if a.only else None
    t0 = time.perf_counter()
    doc: dict = {"minutes": a.minutes, "trials": a.trials, "seed": a.seed, "alpha_s": a.alpha_s,
                 "variants": []}  # fmt: skip
    lines = [
        f"# The default profile on plant variants (forecaster `ar`, alpha_s = {a.alpha_s:g}, "
        f"{a.minutes:g} minutes, {a.trials} trials, seed {a.seed}"
        + (f", detector parameters `{json.dumps(a.detector_params)}`" if a.detector_params else "")
        + ")",
        "",
        "| variant | what changes | nominal alarm rate (x alpha_s) | longest nominal run "
        "| alarms by test (attack-free) | detection rate / median delay (steps) |",
        "|---|---|---|---|---|---|",
    ]
    for name, plant, params, what in VARIANTS:
        if only and name not in only:
            continue
        res = run_evaluation(plant, ATTACKS, "default", a.minutes, a.trials, seed=a.seed,
                             alpha_s=a.alpha_s, plant_params=params,
                             detector_params=a.detector_params)  # fmt: skip
        rows = [r.model_dump() for r in res.rows]
        doc["forecaster"] = res.forecaster
        doc["variants"].append({"name": name, "plant": plant, "plant_params": params,
                                "what": what, "rows": rows})  # fmt: skip
        lines.append(summary_line(name, what, rows))
        print(lines[-1], flush=True)
    doc["wall_s"] = round(time.perf_counter() - t0, 1)
    (a.out / "variants.json").write_text(json.dumps(doc, indent=1))
    (a.out / "variants.md").write_text("\n".join(lines) + "\n")
    print(f"wall time {doc['wall_s']} s; {a.out}/variants.md")


if __name__ == "__main__":
    main()
