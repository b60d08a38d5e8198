"""Where the parity test's alarms fall on one attack-free run, against the plant's events.

    .venv/bin/python experiments/parity_trace.py [--plant ieee14-machines] [--seed 31501]
        [--minutes 60] [--detector-params JSON]

Runs ``fmguard evaluate``'s ``parity`` configuration (the default profile with the opt-in
parity test, forecaster ``ar``) on the plant realisation of ``--seed`` (``fmguard evaluate
--seed S`` runs its attack-free trials at ``1000 S + 500 + b``) and prints: the parity
status at the end, parity's alarms and the other tests', how many parity alarms fall within
50-500 steps after a ``level_shift`` event, and each cluster of parity alarms (gaps under 50
steps) with the steps since the last level shift and the tests that fired at its first
alarm. It is how the settle (``fmguard.engine.parity``, *Settle*) was found and measured.
"""

from __future__ import annotations

import argparse

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector
from fmguard.forecasters import make_forecaster
from fmguard.simulators.evaluate import _plant, detector_kwargs
from fmguard.simulators.evaluate_cli import json_object


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="ieee14-machines")
    ap.add_argument("--seed", type=int, default=31501)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--detector-params", type=json_object, default={})
    args = ap.parse_args()
    plant = _plant(args.plant, args.seed)
    N = int(round(args.minutes * 60.0 / plant.dt))
    Y = np.asarray(plant.simulate(N)[1], dtype=np.float64)
    kw = {**detector_kwargs("parity", args.plant), **args.detector_params}
    det = StreamDetector(DetectorConfig(m=Y.shape[1], **kw))
    ar = make_forecaster("ar")
    parity, shifts, settles, others = [], [], 0, 0
    onset: dict[int, tuple[int, tuple[str, ...]]] = {}  # parity alarm -> its run's onset
    run_start: tuple[int, tuple[str, ...]] = (0, ())
    was_alarm = False
    for k in range(N):
        st = det.step(Y[k], ar)
        if st.alarm and not was_alarm:
            run_start = (k, st.tests)
        was_alarm = st.alarm
        if "parity" in st.tests:
            parity.append(k)
            onset[k] = run_start
        elif st.alarm:
            others += 1
        if "level_shift" in st.events:
            shifts.append(k)
        settles += "parity_settle" in st.events
    p, ls = np.array(parity, dtype=int), np.array(shifts, dtype=int)
    print(f"{args.plant} seed {args.seed}, {N} steps, forecaster ar, {kw}")
    print(f"parity: {det.parity_status}")
    print(f"parity alarms {len(p)}, other tests' alarms {others}, level shifts {len(ls)}, "
          f"parity_settle events {settles}")  # fmt: skip
    if not len(p):
        return
    since = np.array([k - ls[ls <= k].max() if np.any(ls <= k) else N for k in p])
    print("parity alarms within n steps after a level shift: " + ", ".join(
        f"{n}: {int((since <= n).sum())}" for n in (50, 100, 200, 500)))  # fmt: skip
    starts = p[np.r_[True, np.diff(p) > 50]]
    ends = np.r_[starts[1:], N]
    for s0, e0 in zip(starts, ends, strict=True):
        n = int(((p >= s0) & (p < e0)).sum())
        prev = ls[ls <= s0]
        ago = f"{s0 - prev.max()} steps after a level shift" if len(prev) else "no level shift"
        k0, tests = onset[int(s0)]
        print(f"  cluster at step {s0} ({s0 * plant.dt / 60:.1f} min): {n} alarms, {ago}; "
              f"its alarm run began {s0 - k0} steps before, with {'+'.join(tests)}")  # fmt: skip


if __name__ == "__main__":
    main()
