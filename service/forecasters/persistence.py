"""``persistence``: the last value is the forecast (``y_hat[k] = B[k-1]``), a baseline."""

from __future__ import annotations

import numpy as np

from .base import Forecast, Forecaster


class PersistenceForecaster(Forecaster):
    name = "persistence"
    min_context = 1

    def _forecast(self, contexts: list[np.ndarray], horizon: int) -> Forecast:
        last = np.array([c[-1] for c in contexts], dtype=np.float64)
        return Forecast(point=np.repeat(last[:, None], horizon, axis=1))
