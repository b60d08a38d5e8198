"""Warm-up: the engine's compiled kernels loaded (or compiled) before the first sample.

The detectors' online step runs numba kernels
(:func:`fmguard.engine.covariance.residual_statistic`,
:func:`fmguard.engine.online_tests.online_tests`, the buffer writes of
:mod:`fmguard.engine.buffer`, the tracker's and the replay fingerprint's updates). numba
compiles a kernel on its first call for each argument type (a read-only view of a binary
payload is another type than a JSON sample's writable array) and keeps the machine code in
its on-disk cache. In a fresh install the first online round would pay that compilation:
4.6 s on a slow day here for the engine's kernels, every stream of that round late by as
much. :func:`warm_up` pays it at start instead: one throwaway detector, fed samples decoded
from both payload encodings exactly as the runtime decodes them, is stepped through warmup,
calibration, online steps, a burst of alarms (quarantine and resynchronisation), a missing
sample and forecasts made ahead, so every kernel meets every argument type a stream will
give it. ``tests/test_warmup.py`` checks that a runtime stepped after it compiles nothing.

The ``ar`` forecaster warms its own kernel when it is first built
(:func:`fmguard.forecasters.ar.numba_kernel`).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from ..engine import DetectorConfig, StreamDetector, prefetch, step_batch
from ..engine.adaptive import N_STATE
from ..engine.covariance import CovarianceTracker
from ..engine.horizon import N_HORIZON_PARAMS
from ..engine.online_tests import N_PARAMS, online_step
from ..forecasters.ar import ARForecaster
from ..payloads import decode, encode_binary, encode_json

log = logging.getLogger(__name__)

_lock = threading.Lock()
_seconds: float | None = None

#: the throwaway detector: small, calibrated quickly; ``step`` and ``replay`` only (with the
#: CUSUMs, their Monte Carlo thresholds would cost 0.4 s here: the compiled online step
#: they enable is called directly, :func:`_online_step`)
_M, _L, _T_C, _ONLINE = 3, 16, 80, 60


def warm_up() -> float:
    """Step one throwaway detector through every path that calls a compiled kernel (module
    docstring), once per process; returns the seconds it took (the first call's figure on
    every later call, which does nothing)."""
    global _seconds
    with _lock:
        if _seconds is None:
            t0 = time.perf_counter()
            _exercise()
            _seconds = time.perf_counter() - t0
            log.info("compiled kernels ready in %.2f s", _seconds)
        return _seconds


def _exercise() -> None:
    cfg = DetectorConfig(m=_M, L=_L, T_c=_T_C, tests=("step", "replay", "horizon"))
    det = StreamDetector(cfg)
    forecaster = ARForecaster(threads=1)
    rng = np.random.default_rng(0)
    n_calibrate = (cfg.T_w or _L + 1) + cfg.calibration_length
    phase = np.arange(_M) + 1.0
    for k in range(n_calibrate + _ONLINE):
        y = np.sin(0.1 * k * phase) + 0.05 * rng.standard_normal(_M)
        if n_calibrate + 20 <= k < n_calibrate + 26:
            y = y + 50.0  # a burst: alarms, quarantine, then the resync once it ends
        encode = encode_binary if k % 2 else encode_json
        payload, encoding, attachment = encode(k, y)
        meas = decode(payload, encoding, attachment, m=_M)
        sample = None if k == n_calibrate + 40 else meas.y  # one missing sample
        step_batch([(det, sample)], forecaster, validated=True)
        if k % 3 == 0:
            prefetch([det], forecaster)
        if k >= n_calibrate:
            _online_step(meas.y)
    # the tracker's Python update (a quarantined stream's steps) and its refresh step
    CovarianceTracker(np.eye(_M), halflife=10.0).update(np.ones(_M), float(_M))
    CovarianceTracker(np.eye(_M), halflife=10.0, refresh=1).update(np.ones(_M), float(_M))


def _online_step(y: np.ndarray) -> None:
    """:func:`fmguard.engine.online_tests.online_step` on arrays of the types a stream's
    detector passes (``y`` as decoded: read-only from a binary payload, writable from JSON)."""
    m, H = y.size, 8
    vec = np.zeros(m)
    mat = np.eye(m)
    online_step(
        y, vec.copy(), np.empty(m), np.empty(m), 1.0, 0, 0, 0, True,
        mat.copy(), 10.0, np.ones(N_PARAMS), np.zeros(N_STATE), np.zeros(N_STATE),
        np.zeros(N_STATE),
        np.zeros(2), np.ones(1), np.arange(4.0), np.zeros(9),
        True, np.zeros((2 * H, m)), np.zeros(1, dtype=np.int64), np.zeros((1, 2 * H)),
        np.zeros(H, dtype=np.int64), np.zeros(m), np.ones(m), 1e-3,
        np.zeros((m, 2 * _L)), np.zeros((m, 2 * _L)), _L, np.ones(m), mat.copy(), 0.01,
        np.arange(m, dtype=np.int64), np.full(m, np.inf), mat.copy(), np.empty(m),
        np.ones(N_HORIZON_PARAMS), np.zeros(N_STATE), np.ones(1), np.zeros(1, dtype=np.int64),
        np.zeros(1), True, vec.copy(),
    )  # fmt: skip
