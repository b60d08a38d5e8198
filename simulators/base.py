"""Shared errors, the named-matrix shape checker (python-control style) and the plant base."""

from __future__ import annotations

import numpy as np


class SimulatorError(ValueError):
    """A simulator, detector or attack was given values it cannot use."""


class ShapeError(SimulatorError):
    """A matrix or vector has the wrong shape; the message names it."""


def as_matrix(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value`` as a finite float64 array of ``shape`` (``None`` = any size)."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, a.shape, strict=False)
    ):
        want = "x".join("*" if s is None else str(s) for s in shape)
        raise ShapeError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SimulatorError(f"{name} contains NaN or inf")
    return a


class Plant:
    """A steppable plant of the form (1): subclasses set ``x`` (state [n] or [B, n]) and
    ``trials`` (``None`` or B) and define :meth:`step`, which returns y[k] and advances x."""

    x: np.ndarray
    trials: int | None

    def step(self) -> np.ndarray:
        raise NotImplementedError

    def simulate(self, N: int) -> tuple[np.ndarray, np.ndarray]:
        """Run N steps; return true states X [.., N, n] (x[k] before step k) and outputs
        Y [.., N, m] (the trial axis first when ``trials`` is set)."""
        X, Y = [], []
        for _ in range(N):
            X.append(self.x.copy())
            Y.append(self.step())
        axis = 0 if self.trials is None else 1
        return np.stack(X, axis=axis), np.stack(Y, axis=axis)
