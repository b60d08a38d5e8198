"""Stepping: the round's samples grouped by forecaster, each group one :func:`step_batch`.

The samples reaching here were decoded by :func:`fmguard.payloads.decode` with their stream's
``m``, which checks length and finiteness and yields float64 vectors: exactly what
:meth:`StreamDetector.validate` would return, so they are stepped with ``validated=True`` and
checked once. Gaps are filled in layers: layer ``j`` steps the ``j``-th missing sample of every
gap at once, so one forecaster call serves all the gaps of a round at each depth.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass
from typing import TypeVar

from ..engine import DetectorError, Phase, Step, step_batch
from ..forecasters import Forecasts
from ..payloads import Measurement
from .streams import StreamState

T = TypeVar("T")
K = TypeVar("K", bound=Hashable)


@dataclass(slots=True)
class Admitted:
    """A decoded sample that passed the sequence checks, waiting for its step (not frozen:
    one is built per sample per round, and a frozen dataclass costs ~3x to construct)."""

    state: StreamState
    meas: Measurement
    recv_t: float


@dataclass(frozen=True, slots=True)
class GapFill:
    """``count`` missing samples of ``state`` to step with forecasts, from sequence ``first``."""

    state: StreamState
    first: int
    count: int


def group_by(items: Iterable[T], key: Callable[[T], K]) -> dict[K, list[T]]:
    """``items`` grouped by ``key``, groups and items in first-seen order."""
    groups: dict[K, list[T]] = {}
    for item in items:
        groups.setdefault(key(item), []).append(item)
    return groups


def fill_layers(gaps: Iterable[GapFill]) -> list[list[tuple[StreamState, int]]]:
    """``(state, seq)`` of every missing sample to fill, layer ``j`` holding each gap's
    ``j``-th (so a stream appears at most once per layer, in order).

    >>> a, b = object(), object()
    >>> fill_layers([GapFill(a, 10, 2), GapFill(b, 3, 1)]) == [[(a, 10), (b, 3)], [(a, 11)]]
    True
    """
    gaps = list(gaps)
    depth = max((g.count for g in gaps), default=0)
    return [[(g.state, g.first + j) for g in gaps if j < g.count] for j in range(depth)]


def step_admitted(
    items: list[Admitted], forecaster: Forecasts
) -> list[tuple[Admitted, Phase, Step | DetectorError]]:
    """One step of each sample (one forecaster call), with the phase it was stepped in."""
    before = [a.state.det.phase for a in items]
    steps = step_batch([(a.state.det, a.meas.y) for a in items], forecaster, validated=True)
    return list(zip(items, before, steps, strict=True))


def step_missing(
    items: list[tuple[StreamState, int]], forecaster: Forecasts
) -> list[tuple[StreamState, int, Step | DetectorError]]:
    """One missing sample of each stream stepped with its forecast (one forecaster call)."""
    steps = step_batch([(st.det, None) for st, _ in items], forecaster)
    return [(st, seq, step) for (st, seq), step in zip(items, steps, strict=True)]
