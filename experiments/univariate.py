"""Univariate field-like series through the default detector: nominal alarm rate and runs.

Not a plant: twelve kinds of series with the shapes public metric feeds have (daily cycles,
flat and noisy stretches, Poisson counts, GARCH-like prices, level shifts, noiseless cycles,
quantised drift, spikes, random walks, trends, clipped CPU bursts, business-hours patterns),
4,000 samples each, m = 1, the engine's defaults (calibration ends at sample 551, inside the
first 15 %), forecaster ``ar``. Every sample is nominal, so every alarm is a false alarm.

    .venv/bin/python experiments/univariate.py                     # defaults, 2 seeds
    .venv/bin/python experiments/univariate.py --params '{"scale_halflife": 0}'
    .venv/bin/python experiments/univariate.py --kinds held-out --seeds 6

``--kinds held-out`` runs twelve more kinds written on 2026-12-25 as a check no session had
tuned on (intermittent error counts, bursty negative-binomial counts, two-period taxi
demand, a price on a tick grid, a machine temperature with drops, lognormal latencies,
counts of rare events, a window with one 30-sd outlier, a cumulative counter, hourly daily
and weekly cycles, setpoint steps, a lightly damped oscillation); ``calspike`` found the
calibration guard's case (``fmguard.engine.detector``, module doc, 10.).

``--kinds held-out-2`` runs twelve more, written later on 2026-12-25 and run once before
anything was changed for them: PV power with exact zeros at night and clouds, a wind turbine
through its power curve, a queue length, disk usage with cleanups, a JVM heap's sawtooth,
hourly till receipts with opening hours, a bang-bang thermostat's limit cycle, a
quasi-periodic pulse train, an exchange rate with stochastic volatility on 1e-5 ticks, page
views with decaying viral spikes, a battery's state of charge, a regulated line pressure.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.forecasters.ar import ARForecaster


def _ar1(N: int, rng: np.random.Generator, a: float, sd: float) -> np.ndarray:
    e = np.zeros(N)
    for k in range(1, N):
        e[k] = a * e[k - 1] + rng.normal(0, sd)
    return e


def series(kind: str, N: int, rng: np.random.Generator) -> np.ndarray:
    """One series of ``kind`` (:data:`KINDS`)."""
    t = np.arange(N)
    day = 288  # 5-minute samples
    if kind == "seasonal":
        return 20 + 10 * np.sin(2 * np.pi * t / day) + _ar1(N, rng, 0.7, 1.0)
    if kind == "flat":  # stretches held exactly, then noisy ones, the level moving between
        y, k, lvl = np.zeros(N), 0, 5.0
        while k < N:
            n = int(rng.integers(50, 600))
            noisy = rng.random() >= 0.5
            y[k : k + n] = lvl + (rng.normal(0, 1, min(n, N - k)) if noisy else 0.0)
            lvl, k = lvl + rng.normal(0, 2), k + n
        return y
    if kind == "counts":
        return rng.poisson(5 + 4 * np.sin(2 * np.pi * t / day)).astype(float)
    if kind == "garch":  # a price with volatility clusters (GARCH(1, 1), Student-t shocks)
        r, s2 = np.zeros(N), 1e-4
        for k in range(1, N):
            s2 = 1e-6 + 0.1 * r[k - 1] ** 2 + 0.88 * s2
            r[k] = rng.standard_t(5) * np.sqrt(s2 * 3 / 5)
        return 100 * np.exp(np.cumsum(r))
    if kind == "shifts":
        jumps = np.where(rng.random(N) < 0.002, rng.normal(0, 8, N), 0.0)
        return rng.normal(0, 1, N) + np.cumsum(jumps)
    if kind == "noiseless":
        return 50 + 20 * np.sin(2 * np.pi * t / day)
    if kind == "quantised":
        x = 20 + np.cumsum(rng.normal(0, 0.01, N)) + 2 * np.sin(2 * np.pi * t / 1000)
        return np.round(x + rng.normal(0, 0.05, N), 1)
    if kind == "spiky":
        y = 10 + rng.normal(0, 1, N)
        hit = rng.random(N) < 0.003
        y[hit] += rng.normal(0, 15, int(hit.sum()))
        return y
    if kind == "randomwalk":
        return 1.3 + np.cumsum(rng.normal(0, 1e-3, N))
    if kind == "trend":
        return 0.01 * t + rng.normal(0, 1, N)
    if kind == "cpu":  # a floor with bursts, clipped and rounded
        bursts = np.convolve((rng.random(N) < 0.01).astype(float), np.ones(30), mode="same")
        return np.clip(np.round(2 + 0.5 * rng.normal(size=N) + 20 * bursts, 1), 0, 100)
    if kind == "sawtooth":  # business hours on weekdays
        weekday = (t // day) % 7 < 5
        busy = 8 * np.maximum(0, np.sin(2 * np.pi * t / day)) * weekday
        return 10 + busy + rng.normal(0, 0.5, N)
    return _held_out(kind, N, rng, t, day)


def _held_out(kind: str, N: int, rng: np.random.Generator, t: np.ndarray, day: int) -> np.ndarray:
    """The kinds of :data:`HELD_OUT` (module docstring)."""
    if kind == "intermittent":  # error counts: mostly 0, occasional bursts
        lam = np.where(rng.random(N) < 0.05, rng.gamma(2, 3, N), 0.02)
        return rng.poisson(lam).astype(float)
    if kind == "negbin":  # bursty counts with a daily cycle
        mu = 30 * (1.5 + np.sin(2 * np.pi * t / day))
        return rng.negative_binomial(3, 3 / (3 + mu)).astype(float)
    if kind == "taxi":  # 30-minute samples: daily and weekly periods, multiplicative noise
        base = (
            15000
            * (1 + 0.6 * np.sin(2 * np.pi * t / 48))
            * (1 + 0.15 * np.sin(2 * np.pi * t / 336))
        )
        return np.round(base * np.exp(_ar1(N, rng, 0.6, 0.05)))
    if kind == "ticks":  # a price on a tick grid, moving on 30 % of samples
        return np.round(100 + np.cumsum(rng.normal(0, 0.02, N) * (rng.random(N) < 0.3)), 2)
    if kind == "machine":  # a slow temperature with three drops and recoveries
        x = 80 + _ar1(N, rng, 0.995, 0.3)
        for s in rng.choice(N, 3):
            n = min(200, N - s)
            x[s : s + n] -= np.linspace(0, 15, n) * np.exp(-np.arange(n) / 80)
        return x + rng.normal(0, 0.2, N)
    if kind == "latency":  # lognormal latencies with a Pareto tail
        return np.exp(rng.normal(3, 0.4, N)) + 5 * (rng.random(N) < 0.01) * rng.pareto(1.5, N)
    if kind == "lowcounts":  # rare events per interval
        return rng.poisson(0.8, N).astype(float)
    if kind == "calspike":  # one 30-sd outlier inside the calibration window
        y = 10 + _ar1(N, rng, 0.5, 1.0)
        y[300] += 30
        return y
    if kind == "counter":  # a cumulative counter
        return np.cumsum(rng.poisson(50, N)).astype(float)
    if kind == "dailyweekly":  # hourly samples: daily cycle, weekends higher, lognormal noise
        d = 1 + 0.5 * np.sin(2 * np.pi * t / 24) + 0.3 * ((t // 24) % 7 >= 5)
        return 100 * d * np.exp(rng.normal(0, 0.1, N))
    if kind == "steps":  # a setpoint held for 200 samples at a time, small noise
        return np.repeat(rng.normal(0, 5, N // 200 + 1), 200)[:N] + rng.normal(0, 0.3, N)
    if kind == "ar2":  # a lightly damped oscillation driven by noise
        e = np.zeros(N)
        for k in range(2, N):
            e[k] = 1.8 * e[k - 1] - 0.9 * e[k - 2] + rng.normal()
        return e
    return _held_out_2(kind, N, rng, t, day)


def _held_out_2(kind: str, N: int, rng: np.random.Generator, t: np.ndarray, day: int) -> np.ndarray:
    """The kinds of :data:`HELD_OUT_2` (module docstring)."""
    if kind == "solar":  # PV power: exact zeros at night, clouds cutting the daytime bell
        sun = np.maximum(0.0, np.sin(2 * np.pi * (t % day) / day - np.pi / 2) + 0.2) / 1.2
        cloud = np.clip(1 - 0.6 * np.maximum(0, _ar1(N, rng, 0.97, 0.08)), 0.2, 1)
        return np.round(500 * sun * cloud, 1)
    if kind == "wind":  # a turbine: Weibull-ish speed through a power curve, cut-in, rated
        v = np.clip(7 + _ar1(N, rng, 0.99, 0.4), 0, None)
        p = np.clip((v**3 - 3**3) / (12**3 - 3**3), 0, 1) * (v < 25)
        return np.round(2000 * p + rng.normal(0, 5, N) * (p > 0), 0)
    if kind == "queue":  # queue length: Lindley recursion with bursty arrivals, integers
        q, a = np.zeros(N), rng.poisson(np.where(rng.random(N) < 0.01, 8, 0.9))
        for k in range(1, N):
            q[k] = max(0, q[k - 1] + a[k] - rng.poisson(1.0))
        return q
    if kind == "disk":  # disk usage: slow growth, cleanups at random times, tiny noise
        y, lvl = np.empty(N), 40.0
        for k in range(N):
            lvl += 0.01 + 0.002 * rng.normal()
            if rng.random() < 0.001:
                lvl = 40 + rng.normal(0, 1)
            y[k] = lvl
        return np.round(y, 2)
    if kind == "heap":  # JVM heap: allocation ramps, a collection at a threshold
        y, h = np.empty(N), 200.0
        for k in range(N):
            h += rng.gamma(2, 1.5)
            if h > 900 + 50 * rng.normal():
                h = 200 + 20 * rng.random()
            y[k] = h
        return np.round(y)
    if kind == "retail":  # hourly till receipts: opening hours, weekends, Poisson
        open_ = ((t % 24) >= 8) & ((t % 24) < 20)
        lam = (
            open_
            * (40 + 30 * np.sin(np.pi * ((t % 24) - 8) / 12))
            * (1 + 0.4 * ((t // 24) % 7 >= 5))
        )
        return rng.poisson(lam + 0.2).astype(float)
    if kind == "thermostat":  # bang-bang heating: a relay limit cycle between 19.5 and 20.5
        y, x, on = np.empty(N), 20.0, True
        for k in range(N):
            x += (0.02 if on else -0.015) + rng.normal(0, 0.01)
            on = (x < 20.5) if on else (x < 19.5)
            y[k] = x
        return np.round(y + rng.normal(0, 0.02, N), 2)
    if kind == "beats":  # a quasi-periodic pulse train (heartbeat-like), variable period
        y, k = 0.05 * rng.normal(size=N), 0
        shape = np.exp(-0.5 * ((np.arange(12) - 4) / 1.2) ** 2)
        while k < N - 12:
            y[k : k + 12] += (1 + 0.1 * rng.normal()) * shape
            k += int(rng.normal(40, 3))
        return y
    if kind == "fx":  # an exchange rate: stochastic volatility, 1e-5 ticks
        lv = _ar1(N, rng, 0.995, 0.05)
        return np.round(1.1 + np.cumsum(1e-4 * np.exp(lv) * rng.normal(size=N)), 5)
    if kind == "viral":  # page views: daily cycle, a spike that decays over hours
        base = 200 * (1.3 + np.sin(2 * np.pi * t / day))
        hit = np.zeros(N)
        for s in rng.choice(N, 2):
            hit[s:] += 2000 * np.exp(-(t[s:] - s) / 60.0)
        return rng.poisson(base + hit).astype(float)
    if kind == "battery":  # state of charge: charge and discharge ramps, noisy gauge
        y, soc, d = np.empty(N), 50.0, 1
        for k in range(N):
            soc += d * 0.08 + rng.normal(0, 0.02)
            if soc > 95 or soc < 15:
                d = -d
            y[k] = soc
        return np.round(y + rng.normal(0, 0.1, N), 1)
    if kind == "pressure":  # a line pressure behind a regulator: 0.5 % steps, sensor noise
        return 6 + 0.03 * np.round(_ar1(N, rng, 0.999, 0.002) / 0.03) + rng.normal(0, 0.005, N)
    raise ValueError(f"unknown kind {kind!r}")


KINDS = ("seasonal", "flat", "counts", "garch", "shifts", "noiseless", "quantised", "spiky",
         "randomwalk", "trend", "cpu", "sawtooth")  # fmt: skip
#: kinds written after the detector, as a check (module docstring)
HELD_OUT = ("intermittent", "negbin", "taxi", "ticks", "machine", "latency", "lowcounts",
            "calspike", "counter", "dailyweekly", "steps", "ar2")  # fmt: skip
#: a second set written after the detector (2026-12-25, morning), as a check (module docstring)
HELD_OUT_2 = ("solar", "wind", "queue", "disk", "heap", "retail", "thermostat", "beats", "fx",
              "viral", "battery", "pressure")  # fmt: skip


def run(kind: str, seed: int, N: int = 4000, params: dict | None = None) -> dict:
    """The online alarm rate, longest run and alarms by test of one series."""
    y = series(kind, N, np.random.default_rng(seed))
    det, ar = StreamDetector(DetectorConfig(m=1, **(params or {}))), ARForecaster()
    alarms, tests = [], Counter()
    for v in y:
        step = step_batch([(det, np.array([v]))], ar)[0]
        if isinstance(step, Exception):
            raise step
        if step.phase.value == "online":
            alarms.append(step.alarm)
            tests.update(step.tests)
    best = run_ = 0
    for a in alarms:
        run_ = run_ + 1 if a else 0
        best = max(best, run_)
    return {"kind": kind, "seed": seed, "online": len(alarms), "alarms": int(sum(alarms)),
            "longest": best, "tests": dict(tests)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--params", default="{}", help="DetectorConfig fields as JSON")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. + seeds - 1")
    p.add_argument(
        "--kinds", default=",".join(KINDS), help="comma-separated, held-out or held-out-2"
    )
    args = p.parse_args()
    params = json.loads(args.params)
    alpha_s = params.get("alpha_s", DetectorConfig(m=1).alpha_s)
    print(f"forecaster ar; detector {params or 'defaults'}; alpha_s {alpha_s}")
    n = a = worst = 0
    sets = {"held-out": HELD_OUT, "held-out-2": HELD_OUT_2}
    kinds = sets[args.kinds] if args.kinds in sets else args.kinds.split(",")
    for kind in kinds:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            r = run(kind, seed, params=params)
            n, a, worst = n + r["online"], a + r["alarms"], max(worst, r["longest"])
            rate = 100 * r["alarms"] / r["online"]
            print(f"{kind:11s} seed {seed}: {rate:5.2f} % longest {r['longest']:4d} {r['tests']}")
    print(f"pooled {100 * a / n:.2f} % ({a / n / alpha_s:.1f}x alpha_s), longest run {worst}")


if __name__ == "__main__":
    main()
