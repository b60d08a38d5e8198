"""The one forecaster interface: a batch of univariate contexts in, point forecasts out.

Every backend (``timesfm``, ``ar``, ``persistence``) implements :class:`Forecaster`. A context
is one channel's past values, oldest first, as a 1-D float array; contexts in one batch may have
different lengths. A 2-D array ``[N, n]`` is accepted too, for ``N`` contexts of one length
``n`` (validated in one pass; a backend may override :meth:`Forecaster._forecast_block` to use
it without splitting it into rows). TimesFM is univariate (paper, Sec. II-C): each channel of
each stream is an independent series, so a detection step over S streams of m channels is one
call with S*m contexts.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import ClassVar, Protocol, cast

import numpy as np


class ForecasterError(ValueError):
    """A forecaster was given input it cannot use (empty context, NaN, bad horizon)."""


@dataclass(frozen=True)
class Forecast:
    """Point forecasts ``point`` [N, horizon]; optional ``quantiles`` [N, horizon, Q]."""

    point: np.ndarray
    quantiles: np.ndarray | None = None


class _Keyed(Protocol):
    """The hooks of a backend with ``keyed = True``: they take the rows' keys as well."""

    def _forecast(
        self, contexts: list[np.ndarray], horizon: int, keys: list[Hashable] | None
    ) -> Forecast: ...

    def _forecast_block(
        self, Y: np.ndarray, horizon: int, keys: list[Hashable] | None
    ) -> Forecast: ...


class Forecasts(Protocol):
    """What :func:`fmguard.engine.step_batch` needs of a forecaster: a ``name`` and
    ``forecast`` (every :class:`Forecaster`, and the runtime's timing proxy around one)."""

    name: str

    def forecast(
        self,
        contexts: Sequence[np.ndarray] | np.ndarray,
        horizon: int = 1,
        keys: Sequence[Hashable] | None = None,
    ) -> Forecast: ...


class Forecaster(ABC):
    """Zero-shot forecaster: ``forecast(contexts, horizon, keys=None) -> Forecast``.

    Implementations must not mutate ``contexts`` and must return float64 arrays.
    """

    #: registry name, e.g. ``"ar"``; shown in status and results so every number is labelled
    name: str = "base"
    #: the shortest context the backend can forecast from
    min_context: int = 1
    #: whether the backend uses the rows' ``keys``: then :meth:`_forecast` and
    #: :meth:`_forecast_block` are called with a third argument, the keys (a list, or None);
    #: such a backend implements :class:`_Keyed`'s signatures
    keyed: ClassVar[bool] = False

    @abstractmethod
    def _forecast(self, contexts: list[np.ndarray], horizon: int) -> Forecast: ...

    def _forecast_block(self, Y: np.ndarray, horizon: int) -> Forecast:
        """Contexts of one length as a validated ``[N, n]`` array (default: split into rows)."""
        return self._forecast(list(Y), horizon)

    def forecast(
        self,
        contexts: Sequence[np.ndarray] | np.ndarray,
        horizon: int = 1,
        keys: Sequence[Hashable] | None = None,
    ) -> Forecast:
        """Forecast ``horizon`` steps ahead for every context (validated; never written to).

        ``keys`` (optional, one hashable per context, unique within the call) name the series
        each row belongs to, so that a stateful backend can reuse work from the previous call
        for the same series (``ar`` updates its fit when the new context is the old one shifted
        by one sample). A backend that keeps no state ignores them; forecasts never depend on
        them, only the cost does.
        """
        if horizon < 1:
            raise ForecasterError(f"horizon must be >= 1, got {horizon}")
        if keys is not None:
            keys = list(keys)
            if len(keys) != len(contexts):
                raise ForecasterError(
                    f"got {len(keys)} keys for {len(contexts)} contexts (one key per context)"
                )
        if isinstance(contexts, np.ndarray) and contexts.ndim == 2:
            return self._forecast_array(contexts, horizon, keys)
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
        if self.keyed:
            out = cast(_Keyed, self)._forecast(batch, horizon, keys)
        else:
            out = self._forecast(batch, horizon)
        if out.point.shape != (len(batch), horizon):
            raise RuntimeError(
                f"{self.name} returned shape {out.point.shape}, expected {(len(batch), horizon)}"
            )
        return out

    def _forecast_array(
        self, contexts: np.ndarray, horizon: int, keys: list[Hashable] | None = None
    ) -> Forecast:
        Y = np.asarray(contexts, dtype=np.float64)
        N, n = Y.shape
        if N == 0:
            return Forecast(point=np.empty((0, horizon)))
        if n < self.min_context:
            raise ForecasterError(
                f"contexts have {n} values, {self.name} needs >= {self.min_context}"
            )
        if not np.isfinite(Y).all():
            bad = int(np.flatnonzero(~np.isfinite(Y).all(axis=1))[0])
            raise ForecasterError(f"context {bad} contains NaN or inf")
        if self.keyed:
            out = cast(_Keyed, self)._forecast_block(Y, horizon, keys)
        else:
            out = self._forecast_block(Y, horizon)
        if out.point.shape != (N, horizon):
            raise RuntimeError(
                f"{self.name} returned shape {out.point.shape}, expected {(N, horizon)}"
            )
        return out

    def describe(self) -> dict:
        """A JSON-able description for status endpoints and result files."""
        return {"name": self.name}
