"""Multichannel feeds with the defects real sensor feeds have, through the default detector.

Not a plant of this repository and not one the default profile was built on: each kind is a
generic process (a few slow latent states, AR(1), seen through a random mixing matrix and
sensor noise) with one defect a real SCADA or PMU feed has, added to every sample from the
first one on: a channel duplicated exactly (two transducers on one signal, a singular
covariance), a channel that is an exact sum of two others (a computed total), common-mode
noise on every channel (a shared reference), strongly coloured sensor noise, noise that grows
with the operating point, channels twelve decades apart in scale, a channel that clips at a
limit for stretches, a counter that wraps, a mains-hum harmonic aliased at the sample rate,
a slowly drifting transducer, jittered timing (a sample that is sometimes the previous
one, a delivery that repeats), a channel reported by exception (it changes only when the
signal has moved by more than a deadband) and two channels polled at 1 Hz among 50 Hz ones
(held between polls). ``--kinds held-out`` runs eight more, written after the detector as a
check no session tuned on (2026-12-25): an energy register at 1e6 and an offset channel sent
as float32, Student-t sensor noise, a lightly damped 0.7 Hz mode kicked every 20 s or so, a
communication outage holding the whole vector for 1-3 s every two minutes or so, samples
delivered out of order, one transducer recalibrated (its gain 1 % up, a real change: one
alarm at its onset is right, a run is not), sensor noise doubling and halving every few
minutes, and a channel time-stamped 25 samples late. Every sample is nominal but the
recalibration's, so every other alarm is a false alarm:
the script reports the nominal alarm rate against alpha_s, the longest run of consecutive
alarms and the alarms by test, forecaster ``ar``.

    .venv/bin/python experiments/feed_pathologies.py                  # alpha_s 0.001, 2 seeds
    .venv/bin/python experiments/feed_pathologies.py --alpha-s 0.005 --seeds 3
    .venv/bin/python experiments/feed_pathologies.py --kinds held-out --seeds 3 --samples 45000
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.forecasters.ar import ARForecaster
from fmguard.runtime.streams import _detection


def _latent(N: int, rng: np.random.Generator, m: int, d: int = 3) -> np.ndarray:
    """m channels of a d-state slow process (AR(1) states, poles 0.97-0.999) mixed at random."""
    poles = rng.uniform(0.97, 0.999, d)
    x, X = np.zeros(d), np.empty((N, d))
    for k in range(N):
        x = poles * x + rng.normal(0, 1, d) * np.sqrt(1 - poles**2)
        X[k] = x
    M = rng.normal(0, 1, (d, m))
    return 10 + X @ M


def feed(kind: str, N: int, rng: np.random.Generator, m: int = 8) -> np.ndarray:
    """One nominal feed of ``kind`` (:data:`KINDS`), ``[N, m]``."""
    y = _latent(N, rng, m)
    noise = 0.05 * rng.standard_normal((N, m))
    if kind == "duplicate":  # channel 1 is channel 0, transducer for transducer
        y = y + noise
        y[:, 1] = y[:, 0]
        return y
    if kind == "computed-total":  # channel 2 is the sum of channels 0 and 1, as reported
        y = y + noise
        y[:, min(2, m - 1)] = y[:, 0] + y[:, 1]  # two channels: the second is the total
        return y
    if kind == "common-mode":  # a shared reference: one noise on every channel, 3x the rest
        return y + noise + 0.15 * rng.standard_normal((N, 1))
    if kind == "coloured":  # sensor noise AR(1) at 0.95 (a filtered transducer)
        e = np.zeros((N, m))
        for k in range(1, N):
            e[k] = 0.95 * e[k - 1] + noise[k] * np.sqrt(1 - 0.95**2)
        return y + e
    if kind == "heteroscedastic":  # noise sd proportional to the level's distance from 10
        return y + noise * (0.2 + np.abs(y - 10))
    if kind == "scales":  # channels from 1e-6 to 1e6 of the same process
        return (y + noise) * np.logspace(-6, 6, m)
    if kind == "clipping":  # channel 0 saturates at its 70th percentile
        y = y + noise
        y[:, 0] = np.minimum(y[:, 0], np.quantile(y[:, 0], 0.7))
        return y
    if kind == "wrapping-counter":  # channel 0 an energy counter modulo 1000
        y = y + noise
        y[:, 0] = np.mod(np.cumsum(np.abs(y[:, 0])) * 0.5, 1000.0)
        return y
    if kind == "hum":  # a 49.7 Hz pickup sampled at 50 Hz: a 0.3 Hz alias on every channel
        t = np.arange(N)
        return y + noise + 0.1 * np.sin(2 * np.pi * 49.7 * t / 50.0)[:, None]
    if kind == "drift":  # channel 0's transducer drifts 20 noise sd over the run
        y = y + noise
        y[:, 0] += np.linspace(0, 1.0, N)
        return y
    if kind == "jitter":  # 2 % of samples repeat the previous sample vector (late delivery)
        y = y + noise
        late = np.flatnonzero(rng.random(N) < 0.02)
        late = late[late > 0]
        y[late] = y[late - 1]
        return y
    if kind == "deadband":  # channel 0 reported by exception: only a move of 3 noise sd
        y = y + noise
        x, last = y[:, 0], y[0, 0]
        for k in range(N):
            if abs(x[k] - last) > 0.15:
                last = x[k]
            x[k] = last
        return y
    if kind == "slow-channels":  # channels 0 and 1 polled at 1 Hz, held between polls
        y = y + noise
        polls = (np.arange(N) // 50) * 50
        y[:, :2] = y[polls, :2]
        return y
    if kind == "upsampled":  # a 10 Hz feed a historian repeats at 50 Hz (every vector 5 times)
        y = y + noise
        return y[(np.arange(N) // 5) * 5]
    if kind == "interpolated":  # a 10 Hz feed a historian interpolates linearly to 50 Hz
        y = y + noise
        knots = np.arange(0, N, 5)
        t = np.arange(N)
        return np.stack([np.interp(t, knots, y[knots, j]) for j in range(m)], axis=1)
    return _held_out(kind, y, noise, rng)


def _held_out(kind: str, y: np.ndarray, noise: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The kinds of :data:`HELD_OUT`, written after the detector (module docstring)."""
    N, m = y.shape
    if kind == "float32-offset":  # an energy register at 1e6 and a -5e4 offset, sent as float32
        y = y + noise
        y[:, 0] += 1e6
        y[:, 1] -= 5e4
        return y.astype(np.float32).astype(float)
    if kind == "student-t":  # sensor noise Student-t with 3 degrees of freedom, every channel
        return y + 0.05 * rng.standard_t(3, (N, m)) / np.sqrt(3.0)
    if kind == "ringdown":  # a 0.7 Hz mode (damping 3 %) kicked about every 20 s, every channel
        w, zeta, dt = 2 * np.pi * 0.7, 0.03, 0.02
        r = np.exp(-zeta * w * dt)
        a1, a2 = 2 * r * np.cos(w * dt * np.sqrt(1 - zeta**2)), -(r**2)
        kicks = (rng.random(N) < 1 / 1000) * rng.normal(0, 0.5, N)
        x = np.zeros(N)
        for k in range(2, N):
            x[k] = a1 * x[k - 1] + a2 * x[k - 2] + kicks[k]
        return y + noise + np.outer(x, rng.normal(0, 1, m))
    if kind == "outage":  # the vector holds its last value for 1-3 s about every 2 minutes
        y = y + noise
        starts = np.flatnonzero(rng.random(N) < 1 / 6000)
        for s in starts[starts > 0]:
            y[s : s + rng.integers(50, 151)] = y[s - 1]
        return y
    if kind == "reorder":  # 1 % of samples delivered after their successor
        y = y + noise
        for k in np.flatnonzero(rng.random(N - 1) < 0.01):
            y[[k, k + 1]] = y[[k + 1, k]]
        return y
    if kind == "gain-recal":  # channel 0's transducer recalibrated once: its gain up 1 %
        y = y + noise
        s = int(rng.integers(N // 2, N))
        y[s:, 0] *= 1.01
        return y
    if kind == "noise-regimes":  # sensor noise doubling and halving every 1-3 minutes
        sd = np.ones(N)
        k, loud = 0, False
        while k < N:
            n = int(rng.integers(3000, 9000))
            sd[k : k + n] = 2.0 if loud else 1.0
            k, loud = k + n, not loud
        return y + noise * sd[:, None]
    if kind == "lagged":  # channel 0 time-stamped 25 samples late (a misaligned clock)
        y = y + noise
        y[25:, 0] = y[:-25, 0].copy()
        return y
    raise ValueError(f"unknown kind {kind!r}")


KINDS = ("duplicate", "computed-total", "common-mode", "coloured", "heteroscedastic", "scales",
         "clipping", "wrapping-counter", "hum", "drift", "jitter", "deadband",
         "slow-channels", "upsampled", "interpolated")  # fmt: skip
#: kinds written after the detector, as a check no session tuned on (``--kinds held-out``)
HELD_OUT = ("float32-offset", "student-t", "ringdown", "outage", "reorder", "gain-recal",
            "noise-regimes", "lagged")  # fmt: skip


def run(kinds: list[str], seed: int, N: int, params: dict, m: int = 8) -> list[dict]:
    """All kinds of one seed stepped together (one forecaster batch per sample)."""
    Y = [feed(k, N, np.random.default_rng([seed, (KINDS + HELD_OUT).index(k)]), m) for k in kinds]
    dets = [StreamDetector(DetectorConfig(m=y.shape[1], **params)) for y in Y]
    ar = ARForecaster()
    alarms: list[list[bool]] = [[] for _ in kinds]
    tests: list[Counter] = [Counter() for _ in kinds]
    errors: list[Counter] = [Counter() for _ in kinds]
    events: list[Counter] = [Counter() for _ in kinds]
    for k in range(N):
        steps = step_batch([(d, y[k]) for d, y in zip(dets, Y, strict=True)], ar)
        for i, s in enumerate(steps):
            if isinstance(s, Exception):
                errors[i][type(s).__name__] += 1
                continue
            events[i].update(s.events)
            if s.phase.value == "online":
                alarms[i].append(s.alarm)
                tests[i].update(s.tests)
    out = []
    for i, kind in enumerate(kinds):
        best = run_ = 0
        for a in alarms[i]:
            run_ = run_ + 1 if a else 0
            best = max(best, run_)
        d = _detection(dets[i])
        out.append({"kind": kind, "seed": seed, "online": len(alarms[i]),
                    "alarms": int(sum(alarms[i])), "longest": best, "tests": dict(tests[i]),
                    "errors": dict(errors[i]), "warning": d.warning,
                    "tests_off": d.tests_off, "degenerate": d.degenerate_channels,
                    "held": d.held_channels, "events": dict(events[i])})  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--alpha-s", type=float, default=0.001)
    p.add_argument("--params", default="{}", help="more DetectorConfig fields as JSON")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. + seeds - 1")
    p.add_argument("--samples", type=int, default=15000, help="per feed (50 Hz: 5 minutes)")
    p.add_argument("--kinds", default=",".join(KINDS), help="comma-separated, or held-out")
    p.add_argument("--channels", type=int, default=8, help="channels per feed")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args()
    params = {"alpha_s": args.alpha_s, **json.loads(args.params)}
    print(
        f"forecaster ar; detector defaults with {params}; {args.samples} samples per feed, "
        f"{args.channels} channels"
    )
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        kinds = list(HELD_OUT) if args.kinds == "held-out" else args.kinds.split(",")
        rows += run(kinds, seed, args.samples, params, args.channels)
    n = a = worst = 0
    for r in rows:
        n, a, worst = n + r["online"], a + r["alarms"], max(worst, r["longest"])
        rate = r["alarms"] / max(r["online"], 1) / args.alpha_s
        print(f"{r['kind']:16s} seed {r['seed']}: {rate:6.2f}x longest {r['longest']:5d} "
              f"online {r['online']} {r['tests']} {r['errors'] or ''} off={r['tests_off'] or ''} "
              f"degenerate={r['degenerate'] or ''} held={r['held'] or ''} {r['events'] or ''} "
              f"{r['warning'] or ''}")  # fmt: skip
    print(f"pooled {a / n / args.alpha_s:.2f}x alpha_s, longest run {worst}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"params": params, "samples": args.samples, "channels": args.channels,
                       "rows": rows}, f, indent=1)  # fmt: skip


if __name__ == "__main__":
    main()
