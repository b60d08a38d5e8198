"""The context buffers of Algorithm 1: the protected buffer ``B`` and the raw measurements.

Algorithm 1 keeps ``B``, the last ``L`` values the forecaster sees (lines 1-3 and 12); the
default profile keeps a second ring beside it, the last ``L`` measurements as received
(quarantine and resynchronisation, :mod:`fmguard.engine.detector`). Both are pushed together,
once per step, so one compiled call (:func:`push_pair`) writes both: four column writes in
numpy cost 9 us a step here, the compiled call about 1 us.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _write_pair(B: np.ndarray, R: np.ndarray, h: int, L: int, b: np.ndarray, r: np.ndarray) -> None:
    """``B[:, h] = B[:, h + L] = b`` and ``R[:, h] = R[:, h + L] = r``."""
    for i in range(b.shape[0]):
        B[i, h] = b[i]
        B[i, h + L] = b[i]
        R[i, h] = r[i]
        R[i, h + L] = r[i]


@njit(cache=True)
def _write_blend(
    B: np.ndarray, R: np.ndarray, h: int, L: int, y: np.ndarray, y_hat: np.ndarray,
    theta: np.ndarray,
) -> None:  # fmt: skip
    """:func:`_write_pair` of ``b = theta y + (1 - theta) y_hat`` (line 12, ``theta`` one
    weight per channel) and ``r = y``: the same two products and one sum per element as
    numpy's ``theta * y + (1 - theta) * y_hat``, so the buffer holds the same bits."""
    for i in range(y.shape[0]):
        v = theta[i] * y[i] + (1.0 - theta[i]) * y_hat[i]
        B[i, h] = v
        B[i, h + L] = v
        R[i, h] = y[i]
        R[i, h + L] = y[i]


class Ring:
    """The last ``L`` values of an ``m``-channel series, stored twice so a context is one
    slice (``data[:, h + L - n : h + L]``, oldest first: no gather per step)."""

    __slots__ = ("L", "data", "head", "n")

    def __init__(self, m: int, L: int) -> None:
        self.L = L
        self.data = np.zeros((m, 2 * L))
        self.head = 0  # next write position in [0, L)
        self.n = 0  # filled slots (<= L)

    def view(self) -> np.ndarray:
        L, h, n = self.L, self.head, self.n
        return self.data[:, h + L - n : h + L]

    def newest(self) -> np.ndarray:
        """The last value pushed (a view; the ring must not be empty)."""
        return self.data[:, (self.head - 1) % self.L]

    def _advance(self) -> None:
        self.head = (self.head + 1) % self.L
        self.n = min(self.n + 1, self.L)

    def copy_newest(self, other: Ring, n: int) -> None:
        """The newest ``n`` values of ``other`` (a ring of this shape pushed in step with
        this one) in place of this ring's newest ``n``."""
        L = self.L
        at = (self.head - 1 - np.arange(min(n, self.n))) % L
        self.data[:, at] = other.data[:, at]
        self.data[:, at + L] = other.data[:, at + L]

    def copy_from(self, other: Ring) -> None:
        self.data[:] = other.data
        self.head, self.n = other.head, other.n


def push_pair(B: Ring, R: Ring, b: np.ndarray, r: np.ndarray) -> None:
    """Push ``b`` onto ``B`` and ``r`` onto ``R`` (rings of one shape, pushed in step: the
    same head), in one compiled call; ``b`` and ``r`` are float64 vectors of ``m``."""
    assert B.head == R.head and B.L == R.L  # pushed in step since they were made
    _write_pair(B.data, R.data, B.head, B.L, b, r)
    B._advance()
    R._advance()


def push_blend(B: Ring, R: Ring, y: np.ndarray, y_hat: np.ndarray, theta: np.ndarray) -> None:
    """Algorithm 1, line 12 on both rings: ``B <- theta y + (1 - theta) y_hat`` (``theta``
    per channel), ``R <- y``."""
    assert B.head == R.head and B.L == R.L  # pushed in step since they were made
    _write_blend(B.data, R.data, B.head, B.L, y, y_hat, theta)
    B._advance()
    R._advance()
