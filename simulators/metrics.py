"""Detection metrics over Monte-Carlo trials (pure numpy).

Alarms are boolean arrays [trials, N] indexed by the 0-based step k. Windows are half-open
``(start, stop)``. Definitions (results.json):

- ``nominal_far``: fraction of alarmed steps on clean runs, over the evaluation window (the steps
  on which the secondary detector is online, the same steps for g_s and g_p), pooled.
- ``attack_alarm_rate``: fraction of alarmed steps inside the attack window, pooled.
- ``detection_rate``: fraction of trials with at least one alarm inside the attack window.
- ``median_delay``: median over detected trials of (first alarm in the window - k_a), in steps;
  ``None`` when no trial alarms.
"""

from __future__ import annotations

import warnings

import numpy as np

from .base import SimulatorError


def _window(alarms: np.ndarray, window: tuple[int, int]) -> np.ndarray:
    start, stop = window
    if not 0 <= start < stop <= alarms.shape[1]:
        raise SimulatorError(f"window {window} outside [0, {alarms.shape[1]})")
    return alarms[:, start:stop]


def alarm_metrics(
    nominal: np.ndarray,
    attacked: np.ndarray,
    eval_window: tuple[int, int],
    attack_window: tuple[int, int],
) -> dict:
    """The four detection numbers of a (scenario, detector) pair (module docstring)."""
    nominal = np.asarray(nominal, dtype=bool)
    attacked = np.asarray(attacked, dtype=bool)
    if nominal.ndim != 2 or attacked.shape != nominal.shape:
        raise SimulatorError(
            f"alarms must be [trials, N] of equal shape, got {nominal.shape}, {attacked.shape}"
        )
    nom = _window(nominal, eval_window)
    att = _window(attacked, attack_window)
    detected = att.any(axis=1)
    delays = [int(np.argmax(row)) for row in att if row.any()]
    return {
        "nominal_far": float(nom.mean()),
        "attack_alarm_rate": float(att.mean()),
        "detection_rate": float(detected.mean()),
        "median_delay": float(np.median(delays)) if delays else None,
    }


def mean_std(values: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation over trials, ignoring NaN (steps before a detector is online)."""
    values = np.asarray(values, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(values, axis=axis), np.nanstd(values, axis=axis)
