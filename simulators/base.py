"""Shared errors and the named-matrix shape checker (python-control style)."""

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
