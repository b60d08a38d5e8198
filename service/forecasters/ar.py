"""``ar``: the embedded forecaster, needing no weights.

For every context (one channel's last ``n <= L`` values) an autoregressive model of order ``p``

    y[t] = c + sum_{i=1..p} beta_i y[t-i] + e[t]

is fitted by ridge least squares on that window alone, at every step, and used for the
one-step forecast (the intercept ``c`` is not penalised). Like TimesFM it sees only the
series: no model of the plant, its structure or its order (model-structure-free in the
paper's sense).

The fit is vectorised over the whole batch: the normal equations
``(X'X + lambda D) beta = X'y`` are formed with one batched product of lagged windows (a
strided view of the context, no copy) and solved with one batched ``np.linalg.solve`` per
context length; ``lambda = ridge * trace(X'X) / p`` on the lag
coefficients keeps it scale-free. Each window is centred on its mean first (for conditioning;
the intercept absorbs what the centring leaves).

Stability: least squares does not guarantee a stable fit, and a context made mostly of the
detector's own forecasts (a stream in a long run of alarms, whose buffer is protected) then
grows without bound, step after step (measured: 4e4 times its scale after 400 self-fed steps).
So every fit is checked: the Schur-Cohn step-down recursion (``O(p^2)`` per context,
vectorised) flags fits that may have a root on or outside the unit circle, only those get an
eigenvalue computation, and the roots of a fit that lie outside the unit circle are projected
onto it (``r <- r / |r|``; the other roots are kept): an oscillation is kept, an exponential
blow-up is not, and the intercept of such a fit is refitted for its new lags (least squares
given the lags), so that a root moved onto 1 cannot turn the old intercept into a ramp.
Measured on the service bench's workload (34 noisy sinusoids per stream, default stream
config, 5 streams x 1,050 online steps): online alarm rate 0.3 % with this; 14.8 % with no
stabilisation (false alarms lock in: the protected buffer fills with forecasts that drift);
17 % projecting without refitting the intercept; 68 % when the intercept of any fit whose
long-run level lies outside its window is dropped instead; scaling all roots at once damps
the true oscillation and raised false alarms on the mass-spring system.

A noise-free sampled sinusoid satisfies ``y[t] = 2 cos(omega) y[t-1] - y[t-2]`` exactly, so the
mass-spring outputs of the paper are forecast to round-off for any ``p >= 2``.

Cost: about ``N (n - p) p^2`` multiply-adds per batch of ``N`` contexts, plus one ``p x p``
eigenvalue problem per fit the screen flags. Every context is fitted on its own, so a large
batch is split into row blocks fitted in parallel threads (numpy's BLAS/LAPACK calls release
the GIL); the results are the same as one block's, row for row.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .base import Forecast, Forecaster, ForecasterError


class ARForecaster(Forecaster):
    """Per-channel ridge AR(p) refitted on each context window (see module docstring).

    Parameters
    ----------
    order
        AR order ``p``; contexts too short for it use ``min(p, (n - 1) // 2)``.
    ridge
        relative ridge penalty ``lambda / (trace(X'X) / p)``.
    threads
        fit batches of at least ``min_rows_per_thread`` contexts per thread in this many
        threads (``None``: ``min(2, cpu count)``; 1: in the caller's thread only).
    """

    name = "ar"
    min_context = 1
    #: below this many contexts per thread, splitting costs more than it saves
    min_rows_per_thread = 512

    def __init__(self, order: int = 8, ridge: float = 1e-10, threads: int | None = None) -> None:
        if order < 1:
            raise ForecasterError(f"order must be >= 1, got {order}")
        if ridge < 0:
            raise ForecasterError(f"ridge must be >= 0, got {ridge}")
        if threads is not None and threads < 1:
            raise ForecasterError(f"threads must be >= 1, got {threads}")
        self.order = order
        self.ridge = ridge
        self.threads = min(2, os.cpu_count() or 1) if threads is None else threads
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()

    def describe(self) -> dict:
        d = {"name": self.name, "order": self.order, "ridge": self.ridge}
        return {**d, "threads": self.threads}

    def _forecast_block(self, Y: np.ndarray, horizon: int) -> Forecast:
        return Forecast(point=self._forecast_rows(Y, horizon))

    def _forecast_rows(self, Y: np.ndarray, horizon: int) -> np.ndarray:
        """:meth:`_forecast_equal`, on row blocks in parallel threads when the batch is large."""
        N = Y.shape[0]
        parts = min(self.threads, N // self.min_rows_per_thread)
        if parts < 2:
            return self._forecast_equal(Y, horizon)
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="fmguard-ar")
            pool = self._pool
        bounds = np.linspace(0, N, parts + 1).astype(int)
        blocks = [Y[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        # the caller's thread fits the first block while the pool fits the others
        futures = [pool.submit(self._forecast_equal, B, horizon) for B in blocks[1:]]
        first = self._forecast_equal(blocks[0], horizon)
        return np.concatenate([first, *(f.result() for f in futures)])

    def _forecast(self, contexts: list[np.ndarray], horizon: int) -> Forecast:
        out = np.empty((len(contexts), horizon))
        lengths = np.fromiter((c.size for c in contexts), dtype=np.int64, count=len(contexts))
        for n in np.unique(lengths):
            idx = np.flatnonzero(lengths == n)
            Y = np.stack([contexts[i] for i in idx])  # [N, n]
            out[idx] = self._forecast_rows(Y, horizon)
        return Forecast(point=out)

    def _forecast_equal(self, Y: np.ndarray, horizon: int) -> np.ndarray:
        N, n = Y.shape
        p = min(self.order, (n - 1) // 2)
        if p < 1:
            return np.repeat(Y[:, -1:], horizon, axis=1)  # too short: persistence
        mu = Y.mean(axis=1, keepdims=True)
        Z = Y - mu
        G = _lag_gram(Z, p)  # G[i, j] = sum_{t=p}^{n-1} z[t-i] z[t-j]
        # s[i] = sum_{t=p}^{n-1} z[t-i], from one cumulative sum
        c = np.concatenate([np.zeros((N, 1)), np.cumsum(Z, axis=1)], axis=1)
        q = np.arange(p + 1)
        s = c[:, n - q] - c[:, p - q]
        # regressors X = [1, z[t-1], ..., z[t-p]], target z[t]: X'X and X'y from G and s
        XtX = np.empty((N, p + 1, p + 1))
        XtX[:, 0, 0] = n - p
        XtX[:, 0, 1:] = XtX[:, 1:, 0] = s[:, 1:]
        XtX[:, 1:, 1:] = G[:, 1:, 1:]
        Xty = np.concatenate([s[:, :1], G[:, 1:, 0]], axis=1)
        # ridge on the lags only: (X'X + lambda D) beta = X'y
        lam = self.ridge * np.trace(G[:, 1:, 1:], axis1=1, axis2=2) / p
        lam = np.maximum(lam, np.finfo(float).tiny)
        lags = np.arange(1, p + 1)
        XtX[:, lags, lags] += lam[:, None]
        # a constant window (G = 0) has nothing to fit: its forecast is its mean (beta = 0)
        flat = ~(np.trace(G[:, 1:, 1:], axis1=1, axis2=2) > 1e-300)
        XtX[flat] = np.eye(p + 1)
        Xty[flat] = 0.0
        beta = np.linalg.solve(XtX, Xty[..., None])[..., 0]  # [N, 1 + p]
        changed = self._stabilise(beta)
        # new lags need their own intercept: c = mean_t (z[t] - sum_i beta_i z[t-i])
        beta[changed, 0] = (
            s[changed, 0] - np.einsum("ni,ni->n", beta[changed, 1:], s[changed, 1:])
        ) / (n - p)
        # iterate the fitted recursion for multi-step forecasts
        hist = np.concatenate([np.ones((N, 1)), Z[:, ::-1][:, :p]], axis=1)  # [1, z[n-1], ...]
        pred = np.empty((N, horizon))
        for h in range(horizon):
            z_next = np.einsum("ni,ni->n", beta, hist)
            pred[:, h] = z_next
            hist = np.concatenate([hist[:, :1], z_next[:, None], hist[:, 1:-1]], axis=1)
        return pred + mu

    @staticmethod
    def _stabilise(beta: np.ndarray) -> np.ndarray:
        """Keep every fit stable: project roots outside the unit circle onto it (module doc).

        The Schur-Cohn step-down recursion (reflection coefficients, ``O(N p^2)``) finds the
        fits that may be unstable; only those pay for an eigenvalue computation. Returns the
        rows whose lag coefficients were changed (their intercept must be refitted).
        """
        p = beta.shape[1] - 1
        maybe = np.flatnonzero(_maybe_unstable(beta[:, 1:]))
        if maybe.size:
            companion = np.zeros((maybe.size, p, p))
            companion[:, 0, :] = beta[maybe, 1:]
            companion[:, np.arange(1, p), np.arange(p - 1)] = 1.0
            roots = np.linalg.eigvals(companion)  # [M, p]
            modulus = np.abs(roots)
            unstable = (modulus > 1.0 + 1e-6).any(axis=1)
            if unstable.any():
                # project only the roots outside onto the unit circle; the others are kept
                r = roots[unstable]
                r = np.where(np.abs(r) > 1.0, r / np.abs(r), r)
                beta[maybe[unstable], 1:] = _coefficients_from_roots(r)
                return maybe[unstable]
        return np.empty(0, dtype=np.intp)


def _lag_gram(Z: np.ndarray, p: int) -> np.ndarray:
    """``G[:, i, j] = sum_{t=p}^{n-1} z[t-i] z[t-j]`` (``i, j = 0..p``) for rows ``z`` of ``Z``.

    ``V[a, v] = z[a + v]`` (``a = 0..p``, ``v = 0..n-p-1``) is a strided view of ``Z`` (no
    copy), and ``G[i, j] = sum_v V[p-i, v] V[p-j, v]``: one batched product.
    """
    V = sliding_window_view(Z, Z.shape[1] - p, axis=1)  # [N, p + 1, n - p]
    return (V @ V.transpose(0, 2, 1))[:, ::-1, ::-1]


def _coefficients_from_roots(roots: np.ndarray) -> np.ndarray:
    """``beta`` [M, p] of ``z^p - sum beta_i z^(p-i) = prod_j (z - r_j)`` (rows of roots)."""
    M, p = roots.shape
    poly = np.zeros((M, p + 1), dtype=complex)
    poly[:, 0] = 1.0
    for j in range(p):  # multiply by (z - r_j)
        poly[:, 1 : j + 2] = poly[:, 1 : j + 2] - roots[:, j : j + 1] * poly[:, : j + 1]
    return -poly[:, 1:].real


def _maybe_unstable(beta: np.ndarray) -> np.ndarray:
    """Rows of AR coefficients whose polynomial ``1 - sum beta_i z^-i`` may have a root on or
    outside the unit circle: some reflection coefficient of the step-down recursion has
    ``|k| >= 1`` (vectorised over rows)."""
    a = -beta.copy()  # a_1..a_p of A(z) = 1 + sum a_i z^-i
    bad = np.zeros(a.shape[0], dtype=bool)
    for m in range(a.shape[1], 0, -1):
        k = a[:, m - 1]
        bad |= ~(np.abs(k) < 1.0)
        if m == 1:
            break
        k = np.where(bad, 0.0, k)  # a row already found unstable stops changing
        a = (a[:, : m - 1] - k[:, None] * a[:, m - 2 :: -1]) / (1.0 - k * k)[:, None]
    return bad
