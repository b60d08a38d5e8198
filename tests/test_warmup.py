"""The start-up warm-up leaves nothing for the first online rounds to compile.

A fresh process (its own numba dispatchers) runs :func:`fmguard.runtime.warmup.warm_up`, then
brings real 34-channel streams online in an in-process :class:`fmguard.runtime.Runtime` fed
binary and JSON samples, with an alarm burst, a missing sample and forecasts made ahead. Every
compiled kernel of the engine must hold after the warm-up every signature it holds after
the rounds: a new one is a compilation the first online round would have paid.
"""

from __future__ import annotations

import json
import subprocess
import sys

_CHILD = r"""
import json, logging
import numba
import numpy as np
logging.disable(logging.INFO)
from fmguard.engine import buffer, covariance, horizon, online_tests, replay
from fmguard.runtime.warmup import warm_up
from fmguard.bench.service import _bench_runtime
from fmguard.payloads import encode_binary, encode_json

def signatures():
    out = {}
    for mod in (buffer, covariance, horizon, online_tests, replay):
        for name in dir(mod):
            f = getattr(mod, name)
            # helpers inlined into the kernels are never called from Python
            inlined = getattr(f, "targetoptions", {}).get("inline") == "always"
            if isinstance(f, numba.core.registry.CPUDispatcher) and not inlined:
                # a kernel imported into another module is listed once, where it is defined
                key = f"{f.py_func.__module__}.{f.py_func.__qualname__}"
                out[key] = sorted(str(s) for s in f.signatures)
    return out

before = signatures()
seconds = warm_up()
warm = signatures()
S, m = 3, 34
rt = _bench_runtime(S, forecaster="ar", defaults={"L": 20, "T_c": 120})
rng = np.random.default_rng(1)
freqs = rng.uniform(0.01, 0.2, size=(S, m))
online_at = 21 + 120 + 1
for k in range(online_at + 80):
    y = np.sin(freqs * k) + rng.normal(0, 0.02, (S, m))
    if online_at + 10 <= k < online_at + 15:
        y[0] += 40.0  # alarms, quarantine, resync
    for s in range(S):
        if s == 1 and k == online_at + 30:
            continue  # a gap: the missing sample is stepped with its forecast
        enc = encode_json if (k + s) % 2 else encode_binary
        p, e, a = enc(k, y[s])
        rt.submit(f"s{s}", p, e, a)
    rt.run_round()
phases = sorted({st.det.phase.value for st in rt.streams.values()})
alarms = sum(rt.status(sid)["alarms"] for sid in rt.streams)
print(json.dumps({"before": before, "warm": warm, "after": signatures(), "seconds": seconds,
                  "phases": phases, "alarms": alarms}))
"""


def test_warm_up_compiles_every_signature_the_online_rounds_use() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=300, check=True
    )
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["phases"] == ["online"], r["phases"]
    assert r["alarms"] >= 3, "the burst must have alarmed (the quarantine path ran)"
    assert all(not sigs for sigs in r["before"].values()), "a fresh process starts uncompiled"
    assert all(r["warm"].values()), f"a kernel the warm-up never called: {r['warm']}"
    new = {k: sorted(set(r["after"][k]) - set(r["warm"][k])) for k in r["after"]}
    assert not any(new.values()), f"compiled after the warm-up: {new}"
