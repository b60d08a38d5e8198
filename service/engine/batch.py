"""One forecaster call per detection step for many streams (micro-batching).

TimesFM is univariate (paper, Sec. II-C), so a step over streams ``s = 1..S`` with ``m_s``
channels each is a single batch of ``sum_s m_s`` contexts. Contexts may differ in length
(streams at different points of their warmup, or with different ``L``).

**Forecasting ahead** (:func:`prefetch`): the forecast of step ``k + 1`` depends only on the
buffers after step ``k``, so a service can make it as soon as step ``k`` is published, in the
time before the next sample arrives, instead of after it: the forecaster call leaves the
sample-to-publish path. :func:`step_batch` uses a detector's ``ahead`` forecast when it was
made by the same forecaster from the buffers as they still are (any push drops it), and
forecasts the rest as before; the results are the same either way (``tests/unit/test_prefetch.py``).

**Multi-step forecasts**: a detector with the horizon test (:mod:`.horizon`) uses the
``h``-th value of each forecast too. The call then asks for the largest ``h`` of the batch
(every row gets that many values: ``ar`` extends its recursion, TimesFM decodes up to 128
values in one pass anyway), and each such detector gets its ``h``-th value
(:meth:`StreamDetector.note_far`) before its step.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence

import numpy as np

from ..forecasters.base import Forecasts, RowBlocks, SeriesKey
from .detector import DetectorError, Step, StepFailed, StreamDetector

#: a context block's key and row count: ``((detector.series_key, buffer), m)`` (see
#: :func:`step_batch`)
BlockKey = tuple[tuple[SeriesKey, int], int]


def step_batch(
    pairs: Sequence[tuple[StreamDetector, np.ndarray | None]],
    forecaster: Forecasts,
    *,
    validated: bool = False,
) -> list[Step | DetectorError]:
    """Run one step of Algorithm 1 for every ``(detector, y_tilde)`` pair.

    ``y_tilde=None`` marks a missing sample: the forecast stands in (:meth:`StreamDetector.skip`).
    A pair whose sample is invalid (wrong length, NaN) gets its :class:`DetectorError` in its
    place in the result and leaves its detector untouched; every other pair is processed.
    A pair whose forecast is not finite gets a :class:`DetectorError` too, and a pair whose
    step raised anything else a :class:`StepFailed` (one stream's defect fails its sample
    only, not the batch).

    ``validated=True`` says every ``y_tilde`` is already what :meth:`StreamDetector.validate`
    returns for its detector (a finite float64 vector of shape ``(m,)``, e.g. decoded by
    :func:`fmguard.payloads.decode` with the stream's ``m``): the check is not repeated.
    """
    results: list[Step | DetectorError | None] = [None] * len(pairs)
    ready: dict[int, np.ndarray] = {}  # pair index -> forecast made ahead (prefetch)
    blocks: list[np.ndarray] = []
    slots: list[tuple[int, int, int]] = []  # (pair index, first row, channels)
    checked: list[np.ndarray | None] = []
    # a stable key per block of context rows, (detector, buffer) with buffer 0 for the
    # protected buffer and 1 for the raw one, and its row count (the detector's m channels):
    # lets a stateful forecaster (ar) update its fits, at O(streams) keys per round, not
    # O(streams x channels); row c of a block is the series (detector, buffer, c)
    keys: list[BlockKey] = []
    rows = 0
    horizon = 1
    for i, (det, y) in enumerate(pairs):
        try:
            checked.append(y if validated or y is None else det.validate(y))
        except DetectorError as exc:
            checked.append(None)
            results[i] = exc
            continue
        if det.needs_forecast:
            # quarantined: the raw buffer's forecast rides in the same call (not for a skip)
            raw = det.needs_raw_forecast and y is not None
            ahead = det.ahead
            if ahead is not None and ahead[0] is forecaster:
                want = 2 * det.m if raw else det.m
                if ahead[1].size >= want:
                    ready[i] = ahead[1][:want]
                    if ahead[2] is not None:
                        det.note_far(ahead[2])
                    continue
            m = _add_contexts(det, raw, blocks, keys)
            slots.append((i, rows, m))
            rows += m
            horizon = max(horizon, det.horizon)
    point = _forecast_once(blocks, forecaster, RowBlocks(keys), horizon)
    # the one-step forecasts as one contiguous vector (the compiled step's arrays)
    first = point[:, 0] if horizon == 1 else np.ascontiguousarray(point[:, 0])
    if not np.isfinite(first).all():  # the per-slot check only when something is off
        for i, a, m in slots:
            if not np.isfinite(first[a : a + m]).all():
                results[i] = DetectorError(f"{forecaster.name} returned a non-finite forecast")
    y_hats = {i: first[a : a + m] for i, a, m in slots}
    if horizon > 1:
        for i, a, _ in slots:
            det = pairs[i][0]
            if det.horizon > 1 and results[i] is None:
                det.note_far(point[a : a + det.m, det.horizon - 1])
    y_hats.update(ready)
    for i, (det, _) in enumerate(pairs):
        if results[i] is not None:
            continue
        y = checked[i]
        y_hat = y_hats.get(i)
        try:
            if y is None:
                results[i] = det.skip(y_hat)
            elif y_hat is not None and y_hat.size == 2 * det.m:
                results[i] = det.advance(y, y_hat[: det.m], y_hat[det.m :])
            else:
                results[i] = det.advance(y, y_hat)
        except DetectorError as exc:
            results[i] = exc
        except Exception as exc:  # a defect: this pair's result, not the batch's
            failed = StepFailed(f"the step raised {type(exc).__name__}: {exc}")
            failed.__cause__ = exc
            results[i] = failed
    return results  # type: ignore[return-value]


def prefetch(detectors: Sequence[StreamDetector], forecaster: Forecasts) -> int:
    """Forecast the next step of every detector that will need one, now (module docstring):
    one forecaster call, the raw buffer's forecast too where a detector is quarantined.
    Each finite forecast is kept on its detector (``ahead``) for :func:`step_batch`; a
    non-finite one is dropped (the step forecasts again and reports it). Returns how many
    detectors got one."""
    blocks: list[np.ndarray] = []
    keys: list[BlockKey] = []
    slots: list[tuple[StreamDetector, int, int]] = []
    rows = 0
    horizon = 1
    for det in detectors:
        if not det.needs_forecast:
            continue
        m = _add_contexts(det, det.needs_raw_forecast, blocks, keys)
        slots.append((det, rows, m))
        rows += m
        horizon = max(horizon, det.horizon)
    if not slots:
        return 0
    # a copy: the forecasts wait for rounds to come, past any buffer a forecaster may reuse
    point = np.array(_forecast_once(blocks, forecaster, RowBlocks(keys), horizon), copy=True)
    first = np.ascontiguousarray(point[:, 0])
    finite = bool(np.isfinite(first).all())  # a non-finite far value: note_far drops it
    done = 0
    for det, a, m in slots:
        y_hat = first[a : a + m]
        if finite or np.isfinite(y_hat).all():
            h = det.horizon
            det.ahead = (forecaster, y_hat, point[a : a + det.m, h - 1] if h > 1 else None)
            done += 1
    return done


def _add_contexts(
    det: StreamDetector, raw: bool, blocks: list[np.ndarray], keys: list[BlockKey]
) -> int:
    """Append ``det``'s protected-buffer context block (and, with ``raw``, its raw buffer's)
    and their keys; returns the rows added (``m``, or ``2 m``)."""
    blocks.append(det.context_view())
    keys.append(((det.series_key, 0), det.m))
    if not raw:
        return det.m
    blocks.append(det.raw_context_view())
    keys.append(((det.series_key, 1), det.m))
    return 2 * det.m


def _forecast_once(
    blocks: list[np.ndarray], forecaster: Forecasts, keys: RowBlocks, horizon: int = 1
) -> np.ndarray:
    """One forecaster call for all ``[m, n]`` context blocks, ``[rows, horizon]``: one 2-D
    array when every context has the same length (the steady state), else a list of rows.
    The blocks' ``keys`` (one
    :class:`~fmguard.forecasters.RowBlocks` entry per context block) go to any forecaster
    whose ``forecast`` takes ``keys`` (every :class:`Forecaster`; those that keep no state
    ignore them); a wrapper with the old signature is called without them."""
    if not blocks:
        return np.empty((0, horizon))
    if len({b.shape[1] for b in blocks}) == 1:
        contexts: np.ndarray | list[np.ndarray] = np.concatenate(blocks, axis=0)
    else:
        contexts = [row for b in blocks for row in b]
    if _takes_keys(forecaster):
        return forecaster.forecast(contexts, horizon=horizon, keys=keys).point
    return forecaster.forecast(contexts, horizon=horizon).point


_TAKES_KEYS: dict[type, bool] = {}


def _takes_keys(forecaster: Forecasts) -> bool:
    """Whether ``forecaster.forecast`` has a ``keys`` parameter (looked up once per class)."""
    cls = type(forecaster)
    takes = _TAKES_KEYS.get(cls)
    if takes is None:
        try:
            takes = "keys" in inspect.signature(forecaster.forecast).parameters
        except (TypeError, ValueError):
            takes = False
        _TAKES_KEYS[cls] = takes
    return takes
