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

import bisect
import itertools
from abc import ABC, abstractmethod
from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass
from itertools import accumulate
from typing import ClassVar, Protocol, cast, overload

import numpy as np


class ForecasterError(ValueError):
    """A forecaster was given input it cannot use (empty context, NaN, bad horizon)."""


@dataclass(frozen=True)
class Forecast:
    """Point forecasts ``point`` [N, horizon]; optional ``quantiles`` [N, horizon, Q]."""

    point: np.ndarray
    quantiles: np.ndarray | None = None


class SeriesKey:
    """The identity of one series (a detector's buffer) to a stateful forecaster.

    Equal only to itself and hashed by identity; a forecaster that keeps state for it holds
    it (as part of its index), so a later series can never be handed that state. The key it
    replaces, ``id(detector)``, could: once a detector is freed its address goes to the next
    object, and a new detector at that address was taken for the old series (its sums were
    refitted, since the window did not match, but on the old series' refresh schedule).
    Measured with ``ar``, a series forecast under the key of one that went before it differed
    by round-off (up to 6e-12 on random walks) from the same series under a new key at 399 of
    400 steps; whether an address is reused depends on the allocator, so which runs were hit
    could vary from run to run. A copy (``copy.deepcopy`` of a detector, the evaluation's
    fork) is a new series and gets a new key; ``serial`` only names the key in messages.
    """

    __slots__ = ("serial",)
    _serials = itertools.count()

    def __init__(self) -> None:
        self.serial = next(SeriesKey._serials)

    def __deepcopy__(self, memo: dict[int, object]) -> SeriesKey:
        new = SeriesKey()
        memo[id(self)] = new  # one copy per copied object graph, however often it is reached
        return new

    def __repr__(self) -> str:
        return f"SeriesKey({self.serial})"


class RowBlocks(Sequence[Hashable]):
    """The rows' keys of one call as runs of rows: ``blocks = ((key, count), ...)``.

    Block ``b`` names the next ``count_b`` rows (in order): one detector buffer's ``m``
    channels, say, so that :func:`fmguard.engine.step_batch` builds ``O(streams)`` keys per
    round instead of ``O(streams x channels)``, and a stateful backend (``ar``) maps each
    block to its own run of state slots. Block keys must be unique within a call; the rows of
    one block must have one context length. As a sequence it is the per-row keys,
    ``(*key, c)`` for a tuple ``key`` and ``(key, c)`` otherwise (``c = 0..count-1``), so
    code that wants one key per row still gets one; building them is ``O(rows)``, which
    :class:`Forecaster` backends avoid by reading :attr:`blocks`. Two ``RowBlocks`` are
    equal when their blocks are (a cheap ``O(blocks)`` comparison, the steady-state test).
    """

    __slots__ = ("blocks", "_ends")

    def __init__(self, blocks: Sequence[tuple[Hashable, int]]) -> None:
        self.blocks: tuple[tuple[Hashable, int], ...] = tuple(blocks)
        if any(count < 0 for _, count in self.blocks):
            raise ForecasterError("a block's row count must be >= 0")
        self._ends = list(accumulate(count for _, count in self.blocks))

    def __len__(self) -> int:
        return self._ends[-1] if self._ends else 0

    @staticmethod
    def row_key(key: Hashable, c: int) -> Hashable:
        return (*key, c) if isinstance(key, tuple) else (key, c)

    @overload
    def __getitem__(self, i: int) -> Hashable: ...

    @overload
    def __getitem__(self, i: slice) -> list[Hashable]: ...

    def __getitem__(self, i: int | slice) -> Hashable | list[Hashable]:
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError("row index out of range")
        b = bisect.bisect_right(self._ends, i)
        key, count = self.blocks[b]
        return self.row_key(key, i - (self._ends[b] - count))

    def __iter__(self) -> Iterator[Hashable]:
        for key, count in self.blocks:
            for c in range(count):
                yield self.row_key(key, c)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, RowBlocks):
            return self.blocks == other.blocks
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self.blocks)

    def __repr__(self) -> str:
        return f"RowBlocks({list(self.blocks)!r})"


#: the ``keys`` a keyed backend's hooks get: one key per row, or runs of rows
Keys = list[Hashable] | RowBlocks


class _Keyed(Protocol):
    """The hooks of a backend with ``keyed = True``: they take the rows' keys as well."""

    def _forecast(
        self, contexts: list[np.ndarray], horizon: int, keys: Keys | None
    ) -> Forecast: ...

    def _forecast_block(self, Y: np.ndarray, horizon: int, keys: Keys | None) -> Forecast: ...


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
    #: :meth:`_forecast_block` are called with a third argument, the keys (a list of one key
    #: per row, a :class:`RowBlocks`, or None);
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

        ``keys`` (optional, one hashable per context, unique within the call, or a
        :class:`RowBlocks` naming runs of rows) name the series each row belongs to, so that a
        stateful backend can reuse work from the previous call for the same series (``ar``
        updates its fit when the new context is the old one shifted by one sample). A backend
        that keeps no state ignores them (``keyed = False``: its hooks never see them);
        forecasts never depend on them, only the cost does.
        """
        if horizon < 1:
            raise ForecasterError(f"horizon must be >= 1, got {horizon}")
        row_keys: Keys | None = None
        if keys is not None:
            row_keys = keys if isinstance(keys, RowBlocks) else list(keys)
            if len(row_keys) != len(contexts):
                raise ForecasterError(
                    f"got {len(row_keys)} keys for {len(contexts)} contexts (one key per context)"
                )
        if isinstance(contexts, np.ndarray) and contexts.ndim == 2:
            return self._forecast_array(contexts, horizon, row_keys)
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
            out = cast(_Keyed, self)._forecast(batch, horizon, row_keys)
        else:
            out = self._forecast(batch, horizon)
        if out.point.shape != (len(batch), horizon):
            raise RuntimeError(
                f"{self.name} returned shape {out.point.shape}, expected {(len(batch), horizon)}"
            )
        return out

    def _forecast_array(
        self, contexts: np.ndarray, horizon: int, keys: Keys | None = None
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
