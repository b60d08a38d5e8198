"""Algorithm 1 of the paper for one stream: warmup, calibration, online chi-square testing.

Symbols (paper, Sec. IV, Algorithm 1):

===========  ==================================================================
``m``        number of channels of the stream (``y[k]`` in R^m)
``L``        context length: the forecaster sees ``B[k-L:k-1]``
``T_w``      warmup length (lines 1-3): samples stored, nothing tested
``T_c``      clean calibration window (lines 4-6): residuals ``r[k]`` collected
``alpha_s``  nominal false-alarm rate of the secondary detector
``theta``    blend of measurement and forecast written to the buffer (line 12)
``B``        context buffer, one value per time step, last ``L`` kept
``y_hat``    one-step forecast of ``y_tilde[k]`` from ``B[k-L:k-1]`` (lines 5, 9)
``g_s``      ``(y_tilde - y_hat)' sigma_hat^-1 (y_tilde - y_hat)`` (line 10)
``tau_s``    threshold from :mod:`fmguard.engine.thresholds` (line 7)
===========  ==================================================================

The buffer on an alarm: Algorithm 1 writes nothing to ``B`` on an alarm (line 12 updates it
only when there is no alarm), which leaves a hole, since a forecaster needs one value per time
step; the authors' script writes ``theta*y_hat + (1-theta)*y_tilde``, which still lets a fraction
``1-theta`` of the corrupted sample into the context. Here the forecast ``y_hat`` itself is
written on an alarm: the buffer keeps one value per step, and no part of a sample judged
corrupted ever enters it, so a sustained attack cannot drag the forecast towards itself. The
cost is that after a true change of the plant, or once an undetected attack has been absorbed
into ``B`` and then stops, the forecasts stay on the old trajectory and the stream keeps
alarming (measured with ``ar`` on the paper's single-sensor mitigation run: the alarms never
stop after the attack ends). A false alarm can start the same lock-in where the forecaster's
forecasts of its own forecasts drift (seen with ``ar`` on slow oscillations whose period is
longer than ``L``: 3 of 10 synthetic 34-channel streams). Two ways out, both explicit:
:meth:`StreamDetector.recalibrate` (or reconfigure) by the operator, or ``readmit_after=N`` in
the config, which writes the measurement again (line 12's blend) once ``N`` alarms in a row
have passed. ``readmit_after`` is off by default because it hands the buffer back to an
attacker who keeps attacking for ``N`` steps; the run of consecutive alarms is reported
either way (``consecutive_alarms``).

Calibration samples are written to ``B`` as received (line 5, "update B"): the calibration
window is assumed clean, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, cast

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .thresholds import ThresholdKind, threshold


class DetectorError(ValueError):
    """A sample or a configuration the detector cannot use."""


class Phase(StrEnum):
    WARMUP = "warmup"
    CALIBRATION = "calibration"
    ONLINE = "online"


class DetectorConfig(BaseModel):
    """Hyper-parameters of Algorithm 1 for one stream (kept verbatim, as river does).

    Defaults are the paper's mass-spring values (Sec. IV-A) with ``m`` taken from the stream.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    m: int = Field(ge=1, le=4096, description="channels per sample")
    L: int = Field(default=50, ge=2, le=16384, description="context length")
    T_w: int = Field(default=51, ge=2, description="warmup samples")
    T_c: int = Field(default=20, ge=2, description="calibration residuals")
    alpha_s: float = Field(default=0.005, gt=0.0, lt=1.0, description="nominal FAR")
    theta: float = Field(default=0.8, ge=0.0, le=1.0, description="buffer blend (line 12)")
    threshold: ThresholdKind = Field(default="exact", description="'exact' (F) or 'chi2' (Prop. 1)")
    readmit_after: int | None = Field(
        default=None,
        ge=1,
        description="write measurements to B again after this many alarms in a row (off: None)",
    )

    @model_validator(mode="after")
    def _check(self) -> DetectorConfig:
        if self.T_c <= self.m:
            raise ValueError(
                f"T_c={self.T_c} must exceed m={self.m}: a covariance estimated from T_c "
                f"residuals is singular otherwise"
            )
        return self

    @property
    def tau_s(self) -> float:
        """The threshold this configuration implies (Prop. 1 or the exact F form)."""
        return threshold(self.threshold, self.m, self.alpha_s, self.T_c)


@dataclass(frozen=True)
class Step:
    """What one call of Algorithm 1's loop produced for sample ``k`` (1-based, as the paper)."""

    k: int
    phase: Phase
    y_tilde: np.ndarray | None
    y_hat: np.ndarray | None
    residual: np.ndarray | None
    g_s: float | None
    tau_s: float | None
    alarm: bool
    estimate: np.ndarray | None
    missing: bool = False

    def to_dict(self) -> dict[str, Any]:
        def vec(a: np.ndarray | None) -> list[float] | None:
            return None if a is None else [float(v) for v in a]

        return {
            "k": self.k,
            "phase": self.phase.value,
            "y_tilde": vec(self.y_tilde),
            "y_hat": vec(self.y_hat),
            "residual": vec(self.residual),
            "g_s": self.g_s,
            "tau_s": self.tau_s,
            "alarm": self.alarm,
            "estimate": vec(self.estimate),
            "missing": self.missing,
        }


def sigma_hat_from_residuals(R: np.ndarray) -> np.ndarray:
    """Algorithm 1, line 7: ``sigma_hat = 1/(T_c - 1) sum_k r[k] r[k]'`` for ``R`` [T_c, m].

    Not centred, exactly as the paper writes it; the ``"exact"`` threshold is derived for this
    estimator (:mod:`fmguard.engine.thresholds`). Batched over leading axes.
    """
    R = np.asarray(R, dtype=np.float64)
    T_c = R.shape[-2]
    return np.swapaxes(R, -1, -2) @ R / (T_c - 1)


class StreamDetector:
    """Algorithm 1 for one stream, split into a pure :meth:`context` and an :meth:`update`.

    The split lets one forecaster call serve many streams (:func:`fmguard.engine.step_batch`).

    Examples
    --------
    A noiseless sinusoid is forecast exactly by the embedded AR forecaster, so a bias after
    calibration is an alarm:

    >>> import numpy as np
    >>> from fmguard.forecasters.ar import ARForecaster
    >>> det = StreamDetector(DetectorConfig(m=1, L=30, T_w=31, T_c=20, alpha_s=0.005))
    >>> ar = ARForecaster(order=2)
    >>> noise = np.random.default_rng(0).normal(0, 0.01, 80)
    >>> y = [np.array([np.cos(0.3 * k) + noise[k]]) for k in range(80)]
    >>> phases = [det.step(y_k, ar).phase.value for y_k in y[:51]]
    >>> phases[30], phases[31], phases[50]
    ('warmup', 'calibration', 'calibration')
    >>> det.step(y[51] + 1.0, ar).alarm
    True
    """

    def __init__(self, config: DetectorConfig) -> None:
        self.config = config
        # learned state, kept apart from the hyper-parameters
        self.k = 0
        # ring of the last L buffer values, stored twice so a context is one slice
        self._ring = np.zeros((config.m, 2 * config.L))
        self._head = 0  # next write position in [0, L)
        self._n_B = 0  # how many buffer slots are filled (<= L)
        self._r: list[np.ndarray] = []  # calibration residuals r[k]
        self.sigma_hat: np.ndarray | None = None
        self.sigma_hat_inv: np.ndarray | None = None
        self.tau_s: float | None = None
        self.calibration_error: str | None = None
        self.consecutive_alarms = 0

    # ------------------------------------------------------------------ phases
    @property
    def phase(self) -> Phase:
        """Phase of the *next* sample: warmup, calibration, or online."""
        if self.k < self.config.T_w:
            return Phase.WARMUP
        if self.sigma_hat is None:
            return Phase.CALIBRATION
        return Phase.ONLINE

    @property
    def needs_forecast(self) -> bool:
        return self.phase is not Phase.WARMUP

    @property
    def m(self) -> int:
        return self.config.m

    # ------------------------------------------------------------------ buffer
    def context(self) -> np.ndarray:
        """``B[k-L:k-1]`` as an ``[m, n]`` array (``n <= L``), oldest first."""
        return self.context_view().copy()

    def context_view(self) -> np.ndarray:
        """:meth:`context` without the copy (read-only use within one step: batching)."""
        L, h, n = self.config.L, self._head, self._n_B
        return self._ring[:, h + L - n : h + L]

    @property
    def last_buffered(self) -> np.ndarray | None:
        """The newest buffer value ``B[k]`` (None while empty)."""
        if not self._n_B:
            return None
        L, h = self.config.L, self._head
        return self._ring[:, h + L - 1].copy()

    def _push(self, value: np.ndarray) -> None:
        L, h = self.config.L, self._head
        self._ring[:, h] = value
        self._ring[:, h + L] = value
        self._head = (h + 1) % L
        self._n_B = min(self._n_B + 1, L)

    def validate(self, y_tilde: np.ndarray) -> np.ndarray:
        """``y_tilde`` as a float64 vector of this stream's shape; :class:`DetectorError` if it
        has the wrong shape or a NaN or inf. :meth:`advance` takes what this returns."""
        return self._check("y_tilde", y_tilde)  # type: ignore[return-value]

    def _check(self, name: str, v: np.ndarray | None) -> np.ndarray | None:
        if v is None:
            return None
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (self.m,):
            raise DetectorError(f"{name} must have shape ({self.m},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise DetectorError(f"{name} contains NaN or inf")
        return a

    # ------------------------------------------------------------------ Algorithm 1
    def update(self, y_tilde: np.ndarray, y_hat: np.ndarray | None = None) -> Step:
        """Consume sample ``k = self.k + 1`` given its forecast ``y_hat`` from :meth:`context`."""
        return self.advance(self.validate(y_tilde), self._check("y_hat", y_hat))

    def advance(self, y_tilde: np.ndarray, y_hat: np.ndarray | None) -> Step:
        """:meth:`update` on arrays already validated (by :meth:`validate`, and a finite
        forecast of shape ``(m,)``): the batched path validates each sample once."""
        phase = self.phase
        if phase is not Phase.WARMUP and y_hat is None:
            raise DetectorError(f"a forecast is needed in the {phase.value} phase")
        self.k += 1
        cfg = self.config

        if phase is Phase.WARMUP:
            # lines 1-3: store y~[k] in B
            self._push(y_tilde)
            return Step(self.k, phase, y_tilde, None, None, None, None, False, y_tilde)

        y_hat = cast(np.ndarray, y_hat)  # past warmup: not None (checked above)
        # lines 5 / 9-10: r[k] = y~[k] - y_hat[k]
        r = y_tilde - y_hat
        if phase is Phase.CALIBRATION:
            # line 5: collect r[k]; update B (calibration window assumed clean)
            self._r.append(r)
            self._push(y_tilde)
            if len(self._r) == cfg.T_c:
                self._finish_calibration()
            return Step(self.k, phase, y_tilde, y_hat, r, None, None, False, y_tilde)

        # line 10: g_s[k] = r' sigma_hat^-1 r
        g_s = float(r @ self.sigma_hat_inv @ r)
        alarm = g_s > cast(float, self.tau_s)  # line 11 (tau_s is set once online)
        self.consecutive_alarms = self.consecutive_alarms + 1 if alarm else 0
        readmit = cfg.readmit_after is not None and self.consecutive_alarms > cfg.readmit_after
        if alarm and not readmit:
            # protected buffer: the forecast stands in for the corrupted sample (module doc)
            self._push(y_hat)
            estimate = y_hat
        elif alarm:
            # readmission after readmit_after alarms in a row (module doc); still an alarm
            self._push(cfg.theta * y_tilde + (1.0 - cfg.theta) * y_hat)
            estimate = y_hat
        else:
            # line 12: B <- theta y~[k] + (1 - theta) y_hat[k]
            self._push(cfg.theta * y_tilde + (1.0 - cfg.theta) * y_hat)
            estimate = y_tilde
        return Step(self.k, phase, y_tilde, y_hat, r, g_s, self.tau_s, alarm, estimate)

    def skip(self, y_hat: np.ndarray | None = None) -> Step:
        """A missing sample ``k``: the forecast stands in the buffer (one value per step).

        Nothing is tested and no calibration residual is collected. In warmup, where there is
        no forecast yet, the last buffered value is repeated (or nothing, if the buffer is
        empty, so warmup simply lasts longer).
        """
        y_hat = self._check("y_hat", y_hat)
        phase = self.phase
        stand_in = y_hat if y_hat is not None else self.last_buffered
        if stand_in is not None:  # else nothing to stand in: warmup lasts one sample longer
            self.k += 1
            self._push(stand_in)
        return Step(self.k, phase, None, y_hat, None, None, self.tau_s, False, y_hat, missing=True)

    def step(self, y_tilde: np.ndarray, forecaster) -> Step:
        """Forecast from this detector's own context, then :meth:`update` (single stream)."""
        if not self.needs_forecast:
            return self.update(y_tilde, None)
        point = forecaster.forecast(self.context(), horizon=1).point[:, 0]  # one [m, n] block
        return self.update(y_tilde, point)

    def _finish_calibration(self) -> None:
        # line 7: sigma_hat = 1/(T_c - 1) sum r r'
        sigma_hat = sigma_hat_from_residuals(np.asarray(self._r))
        self._r.clear()
        if not np.all(np.isfinite(sigma_hat)) or np.linalg.cond(sigma_hat) > 1e12:
            # a constant or perfectly forecast channel: the test would be meaningless, so
            # calibration starts over on the next window and the reason is reported
            self.calibration_error = (
                f"sigma_hat ill-conditioned (cond={np.linalg.cond(sigma_hat):.3g}) at k={self.k}: "
                "a constant or perfectly forecast channel? calibration restarted"
            )
            return
        inv = np.linalg.inv(sigma_hat)
        self.calibration_error = None
        self.sigma_hat = sigma_hat
        self.sigma_hat_inv = inv
        # line 7: tau_s via Proposition 1 (or its exact finite-sample form)
        self.tau_s = self.config.tau_s

    def recalibrate(self) -> None:
        """Start a new calibration window from the next sample; the buffer is kept."""
        self.sigma_hat = None
        self.sigma_hat_inv = None
        self.tau_s = None
        self.consecutive_alarms = 0
        self._r.clear()

    @property
    def calibration_progress(self) -> int:
        """Residuals collected so far in the current calibration window."""
        return len(self._r)

    # ------------------------------------------------------------------ persistence
    def to_state(self) -> dict[str, Any]:
        """JSON-able learned state (with the config), for snapshots."""
        return {
            "config": self.config.model_dump(),
            "k": self.k,
            "buffer": self.context().tolist(),
            "calibration_residuals": [r.tolist() for r in self._r],
            "sigma_hat": None if self.sigma_hat is None else self.sigma_hat.tolist(),
            "tau_s": self.tau_s,
            "consecutive_alarms": self.consecutive_alarms,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> StreamDetector:
        det = cls(DetectorConfig(**state["config"]))
        det.k = int(state["k"])
        buf = np.asarray(state["buffer"], dtype=np.float64).reshape(det.m, -1)
        n = buf.shape[1]
        if n > det.config.L:
            raise DetectorError(f"state buffer holds {n} values, more than L={det.config.L}")
        for j in range(n):
            det._push(buf[:, j])
        det._r = [np.asarray(r, dtype=np.float64) for r in state.get("calibration_residuals", [])]
        det.consecutive_alarms = int(state.get("consecutive_alarms", 0))
        if state.get("sigma_hat") is not None:
            det.sigma_hat = np.asarray(state["sigma_hat"], dtype=np.float64)
            det.sigma_hat_inv = np.linalg.inv(det.sigma_hat)
            det.tau_s = float(state["tau_s"])
        return det
