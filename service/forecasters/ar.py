"""``ar``: the embedded forecaster, needing no weights.

For every context (one channel's last ``n <= L`` values) an autoregressive model of order ``p``

    y[t] = c + sum_{i=1..p} beta_i y[t-i] + e[t]

is fitted by ridge least squares on that window alone, at every step, and used for the
one-step forecast (the intercept ``c`` is not penalised). Like TimesFM it sees only the
series: no model of the plant, its structure or its order (model-structure-free in the
paper's sense).

The fit is vectorised over the whole batch: the normal equations
``(X'X + lambda D) beta = X'y`` are formed with one ``einsum`` and solved with one batched
``np.linalg.solve`` per context length; ``lambda = ridge * trace(X'X) / p`` on the lag
coefficients keeps it scale-free. Each window is centred on its mean first (for conditioning;
the intercept absorbs what the centring leaves).

A noise-free sampled sinusoid satisfies ``y[t] = 2 cos(omega) y[t-1] - y[t-2]`` exactly, so the
mass-spring outputs of the paper are forecast to round-off for any ``p >= 2``.

Cost: about ``N (n - p) p^2`` multiply-adds per batch of ``N`` contexts.
"""

from __future__ import annotations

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
    """

    name = "ar"
    min_context = 1

    def __init__(self, order: int = 8, ridge: float = 1e-10) -> None:
        if order < 1:
            raise ForecasterError(f"order must be >= 1, got {order}")
        if ridge < 0:
            raise ForecasterError(f"ridge must be >= 0, got {ridge}")
        self.order = order
        self.ridge = ridge

    def describe(self) -> dict:
        return {"name": self.name, "order": self.order, "ridge": self.ridge}

    def _forecast(self, contexts: list[np.ndarray], horizon: int) -> Forecast:
        out = np.empty((len(contexts), horizon))
        lengths = np.fromiter((c.size for c in contexts), dtype=np.int64, count=len(contexts))
        for n in np.unique(lengths):
            idx = np.flatnonzero(lengths == n)
            Y = np.stack([contexts[i] for i in idx])  # [N, n]
            out[idx] = self._forecast_equal(Y, horizon)
        return Forecast(point=out)

    def _forecast_equal(self, Y: np.ndarray, horizon: int) -> np.ndarray:
        N, n = Y.shape
        p = min(self.order, (n - 1) // 2)
        if p < 1:
            return np.repeat(Y[:, -1:], horizon, axis=1)  # too short: persistence
        mu = Y.mean(axis=1, keepdims=True)
        Z = Y - mu
        # rows t = p..n-1 of W hold [z[t], z[t-1], ..., z[t-p]]
        W = np.ascontiguousarray(sliding_window_view(Z, p + 1, axis=1)[:, :, ::-1])
        G = W.transpose(0, 2, 1) @ W  # G[i, j] = sum_t z[t-i] z[t-j]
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
        beta = np.linalg.solve(XtX, Xty[..., None])[..., 0]  # [N, 1 + p]
        # iterate the fitted recursion for multi-step forecasts
        hist = np.concatenate([np.ones((N, 1)), Z[:, ::-1][:, :p]], axis=1)  # [1, z[n-1], ...]
        pred = np.empty((N, horizon))
        for h in range(horizon):
            z_next = np.einsum("ni,ni->n", beta, hist)
            pred[:, h] = z_next
            hist = np.concatenate([hist[:, :1], z_next[:, None], hist[:, 1:-1]], axis=1)
        return pred + mu
