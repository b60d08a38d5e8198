"""One forecaster call per detection step for many streams (micro-batching).

TimesFM is univariate (paper, Sec. II-C), so a step over streams ``s = 1..S`` with ``m_s``
channels each is a single batch of ``sum_s m_s`` contexts. Contexts may differ in length
(streams at different points of their warmup, or with different ``L``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..forecasters.base import Forecaster
from .detector import DetectorError, Step, StreamDetector


def step_batch(
    pairs: Sequence[tuple[StreamDetector, np.ndarray | None]], forecaster: Forecaster
) -> list[Step | DetectorError]:
    """Run one step of Algorithm 1 for every ``(detector, y_tilde)`` pair.

    ``y_tilde=None`` marks a missing sample: the forecast stands in (:meth:`StreamDetector.skip`).
    A pair whose sample is invalid (wrong length, NaN) gets its :class:`DetectorError` in its
    place in the result and leaves its detector untouched; every other pair is processed.
    """
    results: list[Step | DetectorError | None] = [None] * len(pairs)
    contexts: list[np.ndarray] = []
    slots: list[tuple[int, int, int]] = []  # (pair index, first row, channels)
    checked: list[np.ndarray | None] = []
    for i, (det, y) in enumerate(pairs):
        try:
            checked.append(det._check("y_tilde", y))
        except DetectorError as exc:
            checked.append(None)
            results[i] = exc
            continue
        if det.needs_forecast:
            slots.append((i, len(contexts), det.m))
            contexts.extend(det.context())
    point = forecaster.forecast(contexts, horizon=1).point[:, 0] if contexts else np.empty(0)
    y_hats: dict[int, np.ndarray] = {i: point[a : a + m] for i, a, m in slots}
    for i, (det, _) in enumerate(pairs):
        if results[i] is not None:
            continue
        y = checked[i]
        y_hat = y_hats.get(i)
        results[i] = det.skip(y_hat) if y is None else det.update(y, y_hat)
    return results  # type: ignore[return-value]
