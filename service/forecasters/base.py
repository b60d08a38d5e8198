"""The one forecaster interface: a batch of univariate contexts in, point forecasts out.

Every backend (``timesfm``, ``ar``, ``persistence``) implements :class:`Forecaster`. A context
is one channel's past values, oldest first, as a 1-D float array; contexts in one batch may have
different lengths. TimesFM is univariate (paper, Sec. II-C): each channel of each stream is an
independent series, so a detection step over S streams of m channels is one call with S*m
contexts.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


class ForecasterError(ValueError):
    """A forecaster was given input it cannot use (empty context, NaN, bad horizon)."""


@dataclass(frozen=True)
class Forecast:
    """Point forecasts ``point`` [N, horizon]; optional ``quantiles`` [N, horizon, Q]."""

    point: np.ndarray
    quantiles: np.ndarray | None = None


class Forecaster(ABC):
    """Zero-shot forecaster: ``forecast(contexts, horizon) -> Forecast``.

    Implementations must not mutate ``contexts`` and must return float64 arrays.
    """

    #: registry name, e.g. ``"ar"``; shown in status and results so every number is labelled
    name: str = "base"
    #: the shortest context the backend can forecast from
    min_context: int = 1

    @abstractmethod
    def _forecast(self, contexts: list[np.ndarray], horizon: int) -> Forecast: ...

    def forecast(self, contexts: Sequence[np.ndarray], horizon: int = 1) -> Forecast:
        """Forecast ``horizon`` steps ahead for every context (validated; never written to)."""
        if horizon < 1:
            raise ForecasterError(f"horizon must be >= 1, got {horizon}")
        batch: list[np.ndarray] = []
        for i, c in enumerate(contexts):
            a = np.asarray(c, dtype=np.float64)
            if a.ndim != 1:
                raise ForecasterError(f"context {i} must be 1-D, got shape {a.shape}")
            if a.size < self.min_context:
                raise ForecasterError(
                    f"context {i} has {a.size} values, {self.name} needs >= {self.min_context}"
                )
            batch.append(a)
        if not batch:
            return Forecast(point=np.empty((0, horizon)))
        if not np.isfinite(np.concatenate(batch)).all():  # one pass; name the culprit after
            bad = next(i for i, a in enumerate(batch) if not np.isfinite(a).all())
            raise ForecasterError(f"context {bad} contains NaN or inf")
        out = self._forecast(batch, horizon)
        if out.point.shape != (len(batch), horizon):
            raise RuntimeError(
                f"{self.name} returned shape {out.point.shape}, expected {(len(batch), horizon)}"
            )
        return out

    def describe(self) -> dict:
        """A JSON-able description for status endpoints and result files."""
        return {"name": self.name}
