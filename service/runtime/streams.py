"""Per-stream configuration (:class:`StreamSpec`) and state (:class:`StreamState`)."""

from __future__ import annotations

import math
import zlib
from collections import Counter
from typing import Any

from pydantic import ConfigDict, Field, ValidationError, model_validator

from ..engine import DetectorConfig, DetectorParams, Phase, StreamDetector
from ..engine.margins import margins
from ..engine.recent_rate import RATE_WARNING_P, RATE_WINDOW, recent_rate_p
from ..forecasters import NAMES as FORECASTERS
from ..models import Calibration, Detection, Lag, StreamStatus
from ..payloads import MAX_CHANNELS
from .metrics import StreamCounters
from .sequencing import JumpRun


class StreamSpec(DetectorParams):
    """A stream's configuration: the detector's parameters (:class:`DetectorParams`, one
    model for the engine and the service) plus ``channels`` and the stream's forecaster.

    Defaults (for ``PUT`` without them, and for a stream first seen on the bus, where
    ``channels`` is the length of its first valid sample) are the detector's, resolved once
    ``channels`` is known and filled in here so status shows them: ``profile="default"``,
    ``L=50``, ``T_w=L+1``, ``T_c=max(500, 20*channels)`` (``max(20, 3*channels)`` under
    ``profile="paper"``), ``alpha_s=0.005``, ``theta=0.8``, ``forecaster`` = the service's
    ``--forecaster`` (``ar``).
    """

    model_config = ConfigDict(extra="forbid", frozen=False)

    channels: int = Field(ge=1, le=MAX_CHANNELS, description="m, channels per sample")
    forecaster: str | None = Field(default=None, description=f"one of {', '.join(FORECASTERS)}")

    @model_validator(mode="after")
    def _fill_and_check(self) -> StreamSpec:
        if self.forecaster is not None and self.forecaster not in FORECASTERS:
            raise ValueError(
                f"forecaster {self.forecaster!r} is not one of {', '.join(FORECASTERS)}"
            )
        try:
            cfg = self.detector_config()  # DetectorConfig's own checks (e.g. T_c > m) -> 422
        except ValidationError as exc:
            msgs = "; ".join(e["msg"] for e in exc.errors(include_url=False))
            raise ValueError(msgs) from None
        for name in DetectorParams.model_fields:
            if getattr(self, name) is None and getattr(cfg, name) is not None:
                object.__setattr__(self, name, getattr(cfg, name))
        return self

    def detector_config(self) -> DetectorConfig:
        # every detector field passes through by name (DetectorConfig forbids extras)
        return DetectorConfig(
            m=self.channels, **self.model_dump(exclude={"channels", "forecaster"})
        )


def stagger(sid: str) -> int:
    """The phase of a stream's periodic detector work (:attr:`StreamDetector.stagger`), from
    its id: the same after a restart, and spread over streams (CRC-32 mod 1000, a multiple
    of each period: 100 steps, the tracker's 1,000 updates, and the default replay history
    of 250)."""
    return zlib.crc32(sid.encode()) % 1000


class StreamState:
    """Everything the service keeps about one stream (mutated by the worker under the lock)."""

    def __init__(self, sid: str, spec: StreamSpec, forecaster: str) -> None:
        self.id = sid
        self.spec = spec
        self.forecaster = forecaster
        self.det = StreamDetector(spec.detector_config())
        self.det.stagger = stagger(sid)
        self.last_seq: int | None = None
        self.counters: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.last_g_s: float | None = None
        #: the threshold the newest g_s was tested against (tau_s s c; Step.tau_s)
        self.last_threshold: float | None = None
        self.recent_alarm_rate = 0.0  # EWMA over ~RATE_WINDOW online steps
        self.lag_samples = 0
        self.lag_s = 0.0
        self.max_lag_s = 0.0
        self.max_queued = 0
        self.calibrated_at: dict[str, Any] | None = None
        self.snapshot_seq: int | None = None
        self.snapshot_phase: str | None = None
        self.snapshot_at: float | None = None
        self.dirty = False
        #: this stream's labelled metric children, set by the runtime right after creation
        self.metrics: StreamCounters
        #: created by its first sample on the bus (removed when idle), not through the API
        self.auto = False
        #: monotonic time of the last sample taken from its queue
        self.last_seen = 0.0
        #: consecutive samples beyond a suspected forged jump (fmguard.runtime.sequencing)
        self.jump_run: JumpRun | None = None
        #: samples shed by the full queue since the last consumed one (not ``missing``)
        self.shed_pending = 0
        #: the alarm run in progress: ``[row id, count, last k, max g_s, tests]``
        self.alarm_run: list[Any] | None = None
        #: estimated bytes this stream may hold (fmguard.limits.memory_bytes), set by the runtime
        self.memory_bytes: int | None = None

    RATE_WINDOW = RATE_WINDOW

    @property
    def m(self) -> int:
        return self.spec.channels

    @property
    def phase(self) -> Phase:
        return self.det.phase

    def count_alarm_rate(self, alarm: bool) -> None:
        a = 1.0 / self.RATE_WINDOW
        self.recent_alarm_rate += a * (float(alarm) - self.recent_alarm_rate)

    def recent_rate_bound(self) -> float | None:
        """:func:`~fmguard.engine.recent_rate.recent_rate_p` of the recent alarm rate at the
        stream's alpha_s (what its status and ``/metrics`` report); None unless online."""
        if self.det.phase is not Phase.ONLINE:
            return None
        return recent_rate_p(self.recent_alarm_rate, self.det.config.alpha_s, self.RATE_WINDOW)

    def counters_state(self) -> dict[str, Any]:
        return {
            "counters": dict(self.counters),
            "rejected": dict(self.rejected),
            "last_g_s": self.last_g_s,
            "last_threshold": self.last_threshold,
            "recent_alarm_rate": self.recent_alarm_rate,
            "max_lag_s": self.max_lag_s,
            "calibrated_at": self.calibrated_at,
        }

    def restore_counters(self, d: dict[str, Any]) -> None:
        self.counters.update(d.get("counters", {}))
        self.rejected.update(d.get("rejected", {}))
        self.last_g_s = d.get("last_g_s")
        self.last_threshold = d.get("last_threshold")
        self.recent_alarm_rate = float(d.get("recent_alarm_rate", 0.0))
        self.max_lag_s = float(d.get("max_lag_s", 0.0))
        self.calibrated_at = d.get("calibrated_at")

    def status(self, forecaster_info: dict[str, Any]) -> StreamStatus:
        """The status document shared by ``GET /streams/{id}/status`` and the Zenoh queryable."""
        det, c = self.det, self.counters
        sigma = det.sigma_hat
        online = c["online_steps"]
        rejected_total = sum(self.rejected.values())
        return StreamStatus(
            id=self.id,
            phase=det.phase.value,
            k=det.k,
            last_seq=self.last_seq,
            samples=c["accepted"],
            received=c["accepted"] + rejected_total,
            rejected=dict(sorted(self.rejected.items())),
            rejected_total=rejected_total,
            gaps=c["gaps"],
            missing=c["missing"],
            filled=c["filled"],
            sequence_restarts=c["sequence_restarts"],
            sequence_resyncs=c["sequence_resyncs"],
            shed=self.rejected.get("queue_full", 0),
            memory_bytes=self.memory_bytes,
            auto_created=self.auto,
            alarms=c["alarms"],
            online_steps=online,
            alarm_rate=(c["online_alarms"] / online) if online else None,
            recent_alarm_rate=self.recent_alarm_rate if online else None,
            last_g_s=self.last_g_s,
            tau_s=det.tau_s,
            consecutive_alarms=det.consecutive_alarms,
            calibration=Calibration(
                T_c=det.config.calibration_length,
                progress=det.calibration_progress,
                tau_s=det.tau_s,
                threshold=det.config.threshold_kind,
                sigma_hat_diag=None if sigma is None else [float(v) for v in sigma.diagonal()],
                sigma_hat_logdet=None if sigma is None else _finite_or_none(_logdet(sigma)),
                calibrations=c["calibrations"],
                at=self.calibrated_at,
                error=det.calibration_error,
            ),
            lag=Lag(
                queued=self.lag_samples,
                lag_s=self.lag_s,
                max_lag_s=self.max_lag_s,
                max_queued=self.max_queued,
            ),
            forecaster=forecaster_info,
            config=self.spec.model_dump(mode="json"),
            snapshot={
                "seq": self.snapshot_seq,
                "phase": self.snapshot_phase,
                "at": self.snapshot_at,
            },
            detection=_detection(
                det,
                self.last_g_s,
                self.last_threshold,
                self.recent_alarm_rate,
                self.recent_rate_bound(),
                self.RATE_WINDOW,
            ),
        )


#: calibration_mismatch above this is reported as a warning (the window was quieter)
MISMATCH_WARNING = 1.5
#: a threshold correction this close to ``adapt_max`` is reported: its rate is not held there
AT_CAP = 0.99


def _detection(
    det: StreamDetector,
    g_s: float | None = None,
    threshold: float | None = None,
    recent_rate: float = 0.0,
    rate_p: float | None = None,
    window: int = RATE_WINDOW,
) -> Detection:
    """The detection part of a stream's status; ``rate_p`` is the bound on its
    ``recent_rate`` (:meth:`StreamState.recent_rate_bound`; None: not online)."""
    mismatch = det.calibration_mismatch
    warnings = []
    if rate_p is not None and rate_p < RATE_WARNING_P:
        warnings.append(
            f"the alarms of about the last {window} online steps came at "
            f"{recent_rate / det.config.alpha_s:.3g}x alpha_s (probability below {rate_p:.1g} for "
            "alarms at the stated rate): an attack in progress, or plant behaviour the "
            "calibration window did not show (a switch, a new operating point); if the "
            "plant changed, recalibrate"
        )
    if mismatch > MISMATCH_WARNING:
        warnings.append(
            f"the residual covariance is {mismatch:.2g}x its calibrated size: the calibration "
            "window was quieter than what followed (recalibrate, or keep tracking on)"
        )
    cap = det.config.adapt_max
    factors = (
        ("step", det.threshold_factor), ("cusum", det.cusum_factor),
        ("lower", det.lower_factor), ("horizon", det.horizon_factor),
    )  # fmt: skip
    capped = [
        name for name, c in factors if det.config.adapt_rate and cap > 1.0 and c >= AT_CAP * cap
    ]
    if capped:
        warnings.append(
            f"the {' and '.join(capped)} threshold correction is at its cap ({cap:g}x): the "
            "feed's tail is beyond what calibration saw and its false-alarm rate is no longer "
            "held (recalibrate on a representative window, or raise adapt_max)"
        )
    low = det.held_low
    if low:
        warnings.append(
            f"the {' and '.join(low)} threshold correction sits at its floor with far fewer "
            "alarms than its rate: the calibration window was louder than what followed, and "
            "the stream runs below alpha_s (recalibrate on a representative window; "
            f"{det.low_recalibrations} of recalibrate_low={det.config.recalibrate_low} "
            "automatic recalibrations used)"
        )
    warning = "; ".join(warnings) or None
    return Detection(
        profile=det.config.profile,
        tests=list(det.config.tests or ()),
        tests_off=det.tests_off,
        alarms_by_test=dict(det.alarms_by_test),
        resyncs=det.resyncs,
        level_shifts=det.level_shifts,
        learned_repeats=det.learned_repeats,
        calibration_spikes=det.calibration_spikes,
        degenerate_channels=det.degenerate_channels,
        held_channels=det.held_channels,
        step_rate=det.step_rate,
        calibration_mismatch=mismatch,
        local_scale=det.local_scale,
        threshold_factor=det.threshold_factor,
        cusum_factor=det.cusum_factor,
        lower_factor=det.lower_factor,
        horizon_factor=det.horizon_factor,
        warm_start=det.warm_started,
        low_recalibrations=det.low_recalibrations,
        warning=warning,
        recent_rate_p=rate_p,
        parity=det.parity_status,
        margins=margins(det, g_s, threshold),
    )


def _logdet(a: Any) -> float:
    import numpy as np

    sign, ld = np.linalg.slogdet(a)
    return float(ld) if sign > 0 else math.nan


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
