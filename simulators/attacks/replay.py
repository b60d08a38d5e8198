"""Model-free replay attack (eq. 6)."""

from __future__ import annotations

import numpy as np

from ..base import SimulatorError


class ReplayAttack:
    """Record y[kappa_0..kappa_1], then send y~[k] = y[kappa_0 + (k - k_a) mod T] for k >= k_a.

    T = kappa_1 - kappa_0 + 1 and k_a >= kappa_1 (eq. 6). Works on one trial or a batch; the
    recording is made from the samples passed to :meth:`apply`, so every step must be passed.
    ``k_end`` (exclusive) optionally stops the replay.

    Examples
    --------
    >>> att = ReplayAttack(kappa_0=2, kappa_1=4, k_a=5)
    >>> [float(att.apply(k, np.array([float(k)]))[0]) for k in range(10)]
    [0.0, 1.0, 2.0, 3.0, 4.0, 2.0, 3.0, 4.0, 2.0, 3.0]
    """

    def __init__(self, kappa_0: int, kappa_1: int, k_a: int, k_end: int | None = None) -> None:
        if not 0 <= kappa_0 <= kappa_1:
            raise SimulatorError(f"need 0 <= kappa_0 <= kappa_1, got {kappa_0}, {kappa_1}")
        if k_a < kappa_1:
            raise SimulatorError(f"need k_a >= kappa_1 (eq. 6), got k_a={k_a}, kappa_1={kappa_1}")
        self.kappa_0, self.kappa_1, self.k_a, self.k_end = kappa_0, kappa_1, k_a, k_end
        self.T = kappa_1 - kappa_0 + 1
        self.recording: list[np.ndarray | None] = [None] * self.T

    def active(self, k: int) -> bool:
        return k >= self.k_a and (self.k_end is None or k < self.k_end)

    def source_index(self, k: int) -> int:
        """kappa_0 + (k - k_a) mod T: the recorded step replayed at step k."""
        return self.kappa_0 + (k - self.k_a) % self.T

    def apply(self, k: int, y) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        if self.kappa_0 <= k <= self.kappa_1:
            self.recording[k - self.kappa_0] = y.copy()
        if not self.active(k):
            return y
        rec = self.recording[self.source_index(k) - self.kappa_0]
        if rec is None:
            raise SimulatorError(
                f"replay at k={k} needs y[{self.source_index(k)}], which was not recorded "
                "(pass every step to apply)"
            )
        return rec.copy()
