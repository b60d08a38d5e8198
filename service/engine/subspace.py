"""Cross-channel consistency: the measurement against the channel subspace of calibration.

TimesFM and ``ar`` forecast each channel alone (the paper names this as TimesFM's limit), and a
per-channel forecaster refitted on its window absorbs a bias on a few channels within a few
steps. The channels of a physical plant are coupled: the 20 line flows of the IEEE 14-bus grid
are functions of 13 angle differences, so the measurement vector moves in fewer directions
than it has channels, and a bias on a few flows leaves that set. This is the squared
prediction error (SPE, or Q statistic) of PCA process monitoring (Jackson & Mudholkar 1979)
and the residual test of power-system bad-data detection, learned from the calibration window
instead of from a model:

    z = (y - mu) / d,        Q = || P' z ||^2,

``d`` the channels' one-step residual sd, ``mu`` the calibration mean and ``P`` the ``q``
eigenvectors of the standardised calibration covariance with eigenvalue below ``floor``
(default 0.5: directions in which the measurement varied less over the calibration window than
one-step noise explains). Memoryless, so the buffer policy cannot absorb what it sees. Where no
such direction exists (``m = 1``; every direction excited) the test is off and says so.

Its per-step threshold and normal scores come from cross-fitted calibration scores: each of
``folds`` contiguous folds is scored with the subspace learned on the others (in-sample
scores would be biased low: the minor directions are chosen where the window is quietest).
``mu`` may follow the plant slowly on non-alarmed samples (same trade-off as the covariance
tracker: an attacker slower than the half-life is absorbed).
"""

from __future__ import annotations

import numpy as np


def _minor(Zc: np.ndarray, q: int) -> np.ndarray:
    C = Zc.T @ Zc / max(Zc.shape[0] - 1, 1)
    w, V = np.linalg.eigh(C)
    return V[:, :q]


class Subspace:
    """The Q statistic (module docstring). ``fit`` on calibration measurements ``Y`` [n, m].

    ``var`` is the cross-fitted variance of one coordinate of ``v = P' z`` (the projections
    are nearly isotropic: the minor directions all carry noise), used by :class:`WindowMean`.
    """

    def __init__(self, mu: np.ndarray, d: np.ndarray, P: np.ndarray, var: float = 1.0) -> None:
        self.mu = mu
        self.d = d
        self.P = P  # [m, q]
        self.var = var

    @property
    def q(self) -> int:
        return self.P.shape[1]

    @classmethod
    def fit(
        cls, Y: np.ndarray, d: np.ndarray, floor: float = 0.5, folds: int = 5
    ) -> tuple[Subspace | None, np.ndarray | None, str | None]:
        """``(subspace, cross-fitted scores, None)``, or ``(None, None, reason)`` when off."""
        Y = np.asarray(Y, dtype=np.float64)
        n, m = Y.shape
        if m < 2:
            return None, None, "one channel: no cross-channel structure"
        Z = Y / d
        mu_z = Z.mean(axis=0)
        Zc = Z - mu_z
        w = np.linalg.eigvalsh(Zc.T @ Zc / (n - 1))
        q = int(np.sum(w < floor))
        if q == 0:
            return None, None, f"every direction excited (smallest eigenvalue {w[0]:.3g})"
        if q == m:
            return None, None, "no direction excited: the channels only carry noise"
        scores = np.empty(n)
        edges = np.linspace(0, n, folds + 1).astype(int)
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            rest = np.concatenate([Z[:a], Z[b:]])
            mu_r = rest.mean(axis=0)
            P_r = _minor(rest - mu_r, q)
            scores[a:b] = np.sum(((Z[a:b] - mu_r) @ P_r) ** 2, axis=1)
        var = float(np.mean(scores)) / q
        return cls(mu_z * d, d, _minor(Zc, q), var), scores, None

    def project(self, y: np.ndarray) -> np.ndarray:
        """``v = P' (y - mu) / d``; ``Q = ||v||^2``."""
        return ((y - self.mu) / self.d) @ self.P

    def score(self, y: np.ndarray) -> float:
        v = self.project(y)
        return float(v @ v)

    def track(self, y: np.ndarray, lam: float) -> None:
        """Follow the plant's level on a non-alarmed sample (``mu <- mu + lam (y - mu)``)."""
        self.mu += lam * (y - self.mu)


class WindowMean:
    """Windowed chi-square on the subspace projections: a persistent offset, however small.

    A bias ``b`` on a few coupled channels moves ``v = P' z`` by a constant ``P' b / d``; one
    sample's ``Q`` hides it in noise (3 noise sd on 3 of the 34 IEEE-14 channels raise ``Q``
    by ~27 against a nominal spread of ~8 with heavy tails), a mean over ``W`` samples does
    not: ``M = W ||v_bar||^2 / var`` is chi-square with ``q`` degrees of freedom for white,
    Gaussian-by-averaging ``v`` (the central limit theorem tames the sensor's heavy tails),
    and grows as ``W ||P' b / d||^2 / var`` under the bias. Threshold
    ``chi2.ppf(1 - alpha, q)``; ``var`` the cross-fitted variance of one coordinate of ``v``.
    The level ``mu`` follows the plant on non-alarmed samples only (the tracker's trade-off):
    a bias that trips the test freezes it, so the bias stays visible for as long as it lasts.
    """

    def __init__(self, q: int, W: int, var: float, alpha: float) -> None:
        from scipy import stats

        self.W = W
        self.var = var
        self.tau = float(stats.chi2.ppf(1.0 - alpha, q))
        self._ring = np.zeros((W, q))
        self._sum = np.zeros(q)
        self._head = 0
        self._n = 0

    def update(self, v: np.ndarray) -> tuple[bool, float]:
        """Fold in ``v``; returns ``(alarm, M)`` (no alarm until ``W`` samples are in)."""
        old = self._ring[self._head]
        self._sum += v - old
        self._ring[self._head] = v
        self._head = (self._head + 1) % self.W
        self._n = min(self._n + 1, self.W)
        if self._n < self.W:
            return False, 0.0
        mean = self._sum / self.W
        M = self.W * float(mean @ mean) / self.var
        return M > self.tau, M
