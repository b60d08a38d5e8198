"""The README's summary table from an ``fmguard evaluate`` run's ``evaluate.json``.

    .venv/bin/python experiments/summarize_evaluate.py bench-out/evaluate/evaluate.json

One row per plant x detector: the attack-free nominal alarm rate (x alpha_s), the longest
nominal run, and per attack ``detection rate / median delay in steps (alarm rate during the
attack)``; ``n/a`` where the attack was built for another plant.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _cell(row: dict) -> str:
    if row.get("status") != "ok":
        return "n/a"
    rate = row["detection_rate"]
    a = row["attack_alarm_rate"]
    during = "(never online)" if a is None else f"({100 * a:.0f} %)"
    if not rate:
        return f"0 {during}"
    return f"{rate:g} / {row['delay_median_steps']:g} {during}"


def summarize(doc: dict) -> str:
    rows = doc["rows"]
    attacks = [a for a in doc["config"]["attacks"] if a != "missing"]
    head = ["plant", "detector", "nominal alarm rate (x alpha_s)", "longest nominal run", *attacks]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for plant in doc["config"]["plants"]:
        for det in sorted(doc["config"]["detectors"], key=lambda d: d != "default"):
            mine = {r["attack"]: r for r in rows if r["plant"] == plant and r["detector"] == det}
            ok = [r for r in mine.values() if r.get("status") == "ok"]
            if not ok:
                continue
            r0 = ok[0]
            nominal = r0["nominal_alarm_rate_attack_free"]
            # None: the attack-free run never went online (e.g. paper's calibration restarting
            # on a singular sigma_hat), so it has no rate
            rate = "never online" if nominal is None else (
                f"{100 * nominal:.2f} % ({nominal / r0['alpha_s']:.1f}x)"
            )  # fmt: skip
            cells = [_cell(mine[a]) if a in mine else "-" for a in attacks]
            out.append(
                f"| {plant} | {det} | {rate} | "
                f"{r0['longest_nominal_run']} | " + " | ".join(cells) + " |"
            )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("evaluate_json", type=Path)
    a = p.parse_args(argv)
    doc = json.loads(a.evaluate_json.read_text())
    print(f"forecaster: {doc['forecaster']}")
    print(summarize(doc))


if __name__ == "__main__":
    main()
