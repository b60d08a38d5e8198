"""The documents fmguard writes and reads, one pydantic model per fact (pydantic only).

===================  ==========================================================================
:class:`AlarmRecord`     one row of the alarm log: written by the runtime, stored by
                         :mod:`fmguard.store`, served by ``GET /streams/{id}/alarms``
                         (:class:`fmguard.api.schemas.AlarmPublic` is it with ``id`` required)
:class:`EstimateMessage` the JSON message on ``<prefix>/<id>/estimates`` and ``/alarms``:
                         written by :func:`fmguard.payloads.encode_estimate`, parsed by
                         :class:`fmguard.clients.listener.AlarmListener`
:class:`StreamStatus`    the status document: built by :meth:`fmguard.runtime.StreamState.status`,
                         served by ``GET /streams/{id}/status`` and the Zenoh queryable
                         ``<prefix>/<id>/status``, read by the clients and the dashboard
===================  ==========================================================================

``k`` is always the sample's sequence number as published, ``step`` the detector's own count
(Algorithm 1's ``k``, 1-based). Field names are the wire format: renaming one breaks clients.

The estimate encoder does not go through :class:`EstimateMessage` (a model instance per step
would double the ~5 us it costs at 170k channel-samples/s); it writes a dict with exactly this
model's fields, which ``tests/unit/test_models.py`` checks.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class AlarmRecord(BaseModel):
    """One run of consecutive alarms in the log (``id`` is the store's row id, None before it
    is stored). ``k``, ``step``, ``t``, ``y_tilde``, ``y_hat``, ``tau_s`` are the run's first
    alarm's; ``last_k`` its last alarm's sequence number, ``count`` how many alarms it holds,
    ``g_s`` the largest score, ``test`` every test that fired in it, ``last_at`` when the
    last was logged. A stream locked in alarm writes one row, updated, not one per step."""

    model_config = ConfigDict(frozen=True)

    id: int | None = None
    stream: str
    k: int
    step: int
    t: float | None
    g_s: float
    tau_s: float
    y_tilde: list[float] | None
    y_hat: list[float] | None
    at: float
    test: str | None = None  # the tests that fired, joined by "+" (EstimateMessage.test)
    last_k: int | None = None
    count: int = 1
    last_at: float | None = None


class EstimateMessage(BaseModel):
    """One step of one stream as published (``alarm``: a test fired, ``test`` names which,
    joined by ``+``: ``step`` is ``g_s > tau_s``, the others are the default profile's
    sequential, lower-tail, subspace, replay and constant-channel tests; ``events``: what the
    detector did beside testing, ``resync`` or ``recalibrate``; ``missing``: a gap filled with
    the forecast). Unknown fields are kept, so an older client reads a newer service's
    messages."""

    model_config = ConfigDict(extra="allow")

    stream: str
    k: int
    step: int
    phase: str
    t: float | None = None
    y_hat: list[float] | None = None
    estimate: list[float] | None = None
    g_s: float | None = None
    tau_s: float | None = None
    alarm: bool
    missing: bool = False
    test: str | None = None
    events: list[str] = []


class Detection(BaseModel):
    """What the detector runs and what it did (``fmguard.engine.detector``, default profile):
    the tests configured, those calibration turned off (with the reason), alarms counted by
    the test that fired, re-synchronisations of the protected buffer, channels set aside as
    constant, and ``calibration_mismatch`` = tr(sigma_cal^-1 sigma_now)/m (about 1 while the
    plant looks like its calibration window; a warning when it is far above), and
    ``local_scale``, the factor the upper-tail tests' threshold carries now (1 on data like
    the calibration window; above 1 in a louder regime, ``fmguard.engine.scale``), and
    ``threshold_factor``, the online correction ``c`` on the step threshold (1 at the start,
    above 1 while the test's isolated alarms run above its rate, down to its floor while
    they run below it (``adapt_min``, raised to its chi-square guard); at ``adapt_max`` the
    rate is no longer held,
    ``fmguard.engine.adaptive``), ``cusum_factor``, ``lower_factor`` and ``horizon_factor`` the
    same on the upper and lower CUSUMs' and the horizon test's thresholds; ``warm_start``
    the tests whose correction engaged its warm start (their alarms came implausibly often for
    their rate: the calibration window misjudged the feed's tail, and the correction learns
    faster for a while); ``warning`` says when the calibration window was quieter than what
    followed, when a correction sits at its cap, and when the step or horizon correction sits
    at its floor with far fewer alarms than its rate (the window was louder than what
    followed), and when the recent alarm rate is implausible at ``alpha_s``
    (``recent_rate_p``: an attack, or plant behaviour the window did not show);
    ``parity``, where the opt-in parity test is configured, what it is doing
    (``learning 1234 of 15000 samples``, ``checking ...``, ``validating ...``, ``testing
    q=7``, ``testing q=27 (2 dropped by the check)``, ``off: why``;
    ``fmguard.engine.parity``); ``margins``, each running
    test's newest statistic over the threshold it applies (above 1: that test fires;
    ``fmguard.engine.margins``), how near the stream is to an alarm and by which test."""

    profile: str
    tests: list[str]
    tests_off: dict[str, str]
    alarms_by_test: dict[str, int]
    resyncs: int
    degenerate_channels: list[int]
    #: channels that held their value on most of calibration's samples (sample-and-hold,
    #: valve positions): left out of the per-step statistic (``fmguard.engine.detector``, 7.)
    held_channels: list[int] = Field(default_factory=list)
    #: resyncs that moved the window's history to a new level (``fmguard.engine.detector``,
    #: ``resync_level``: a plant's abrupt event accepted as its new level; event ``level_shift``)
    level_shifts: int = 0
    #: ``repeat_learn``: holds (runs of exact repeats) up to this long are taken as part of
    #: the feed, learned from the holds that ended (event ``repeats_learned``; 0: none)
    learned_repeats: int = 0
    #: samples of the last calibration window the calibration guard set aside as spikes
    #: (``fmguard.engine.detector``, ``calibration_guard``: bad data left out of
    #: ``sigma_hat`` and the thresholds; each such sample online is a step alarm)
    calibration_spikes: int = 0
    #: the rate the step test's correction targets now: its share of ``alpha_s`` plus what
    #: the stream's other tests have left of theirs (``fmguard.engine.detector``, 8.,
    #: ``handover``); None before the stream is online or where the correction is off
    step_rate: float | None = None
    calibration_mismatch: float
    local_scale: float = 1.0
    threshold_factor: float = 1.0
    cusum_factor: float = 1.0
    lower_factor: float = 1.0
    horizon_factor: float = 1.0
    warm_start: list[str] = Field(default_factory=list)
    #: calibrations the stream started again by itself because its step correction sat at
    #: its floor with implausibly few alarms (``recalibrate_low``; ``fmguard.engine.detector``,
    #: 9.: the window was louder than what followed)
    low_recalibrations: int = 0
    warning: str | None = None
    #: a bound on the probability of a recent alarm rate (``recent_alarm_rate``) at least this
    #: high for alarms at the stated rate ``alpha_s`` (``fmguard.runtime.streams``,
    #: ``recent_rate_p``); below 1e-6 ``warning`` names it; None before the stream is online
    recent_rate_p: float | None = None
    parity: str | None = None
    margins: dict[str, float] = Field(default_factory=dict)


class Calibration(BaseModel):
    """Algorithm 1's calibration (lines 4-7): progress of the window and its result."""

    T_c: int
    progress: int
    tau_s: float | None
    threshold: str
    sigma_hat_diag: list[float] | None
    sigma_hat_logdet: float | None
    calibrations: int
    at: dict[str, Any] | None
    error: str | None


class Lag(BaseModel):
    """How far the worker is behind this stream's publisher."""

    queued: int
    lag_s: float
    max_lag_s: float
    max_queued: int


class StreamStatus(BaseModel):
    """The status document (the Zenoh queryable ``<prefix>/<id>/status`` returns the same)."""

    model_config = ConfigDict(extra="allow")

    id: str
    phase: str
    k: int
    last_seq: int | None
    samples: int
    received: int
    rejected: dict[str, int]
    rejected_total: int
    gaps: int
    missing: int
    filled: int
    sequence_restarts: int
    #: a jump beyond max_jump accepted after forgery_resync consistent samples
    sequence_resyncs: int = 0
    #: samples shed by the full queue (the same as ``rejected["queue_full"]``)
    shed: int = 0
    #: estimated bytes the stream may hold (fmguard.limits.memory_bytes)
    memory_bytes: int | None = None
    #: created by its first sample on the bus (removed after idle_timeout), not by the API
    auto_created: bool = False
    #: the stream's rows of the alarm log: ``{"runs": n, "alarms": n}`` (absent without a store)
    alarm_log: dict[str, int] | None = None
    alarms: int
    online_steps: int
    alarm_rate: float | None
    #: EWMA of the online steps' alarms over about 1,000 steps, from 0 at each calibration's
    #: end (``detection.recent_rate_p`` judges it)
    recent_alarm_rate: float | None
    last_g_s: float | None
    tau_s: float | None
    consecutive_alarms: int
    calibration: Calibration
    lag: Lag
    forecaster: dict[str, Any]
    config: dict[str, Any]
    snapshot: dict[str, Any]
    detection: Detection | None = None
