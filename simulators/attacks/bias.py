"""A constant offset on the measurements (the simplest attack, for the demo)."""

from __future__ import annotations

import numpy as np

from ..base import SimulatorError


class BiasAttack:
    """y~[k] = y[k] + b for k_a <= k < k_end (``b`` a scalar or a vector [m])."""

    def __init__(self, b, k_a: int, k_end: int | None = None) -> None:
        if k_a < 0 or (k_end is not None and k_end <= k_a):
            raise SimulatorError(f"need 0 <= k_a < k_end, got k_a={k_a}, k_end={k_end}")
        self.b = np.asarray(b, dtype=np.float64)
        if not np.all(np.isfinite(self.b)):
            raise SimulatorError("b contains NaN or inf")
        self.k_a, self.k_end = k_a, k_end

    def active(self, k: int) -> bool:
        return k >= self.k_a and (self.k_end is None or k < self.k_end)

    def apply(self, k: int, y) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        return y + self.b if self.active(k) else y
