"""``fmguard evaluate``: detection statistics of Algorithm 1 over plants x attacks x detectors.

The pure core (no files, no argument parsing): :func:`run_evaluation` returns an
:class:`EvaluationResult`; :mod:`fmguard.simulators.evaluate_cli` writes it as JSON and
markdown.

Per plant, ``trials`` independent noise realisations are simulated twice: an *attacked* run
(seed ``1000 seed + b``), to which every attack is applied (paired: all attacks of a trial see
the same plant noise), and a separate *attack-free* run (seed ``1000 seed + 500 + b``) that
measures the nominal alarm rate over the whole online horizon. Per plant x detector
configuration, one :class:`fmguard.engine.StreamDetector` per (trial, attack) and per
attack-free trial steps through :func:`fmguard.engine.step_batch`: one forecaster call per time
step for every stream. The detector never sees attack times: until the attack start k_a every
attacked stream receives the same samples as its trial's base stream, so the base stream's
detector is stepped alone and copied (``deepcopy``) once per attack at k_a, which is the state
each attacked stream's own detector would have reached; the base stream itself goes on
unattacked as the trial's paired control. Attacked samples are generated ``CHUNK`` steps at a
time, so an hour-long run holds the true records but no attacked copy of them.

Timeline (0-based steps): the run has ``N = round(60 minutes / dt)`` steps, raised to
``2 (T_on + margin)`` when shorter, with ``T_on = max(T_w + T_c)`` over the plant's detector
configurations and ``margin = max(20, T_on // 5)``; the attack starts at
``k_a = max(T_on + margin, round(ATTACK_AT N))``, never inside warmup or calibration, and runs
to the end (Theorem 1 and 2 attacks: the paper's lengths, 20 and 51 steps).

Metrics (per row; per-trial values in ``per_trial``):

- nominal alarm rate: alarms / tested steps (online, sample delivered), pooled over trials, on
  (a) the attacked run's online steps before k_a and (b) the attack-free run's online steps.
- longest nominal alarm run: the longest run of consecutive alarms on the attack-free run's
  online steps (max over trials).
- detection (:func:`detection`): the window's alarm count ``x`` out of ``n`` tested steps is
  implausible under the nominal rate: ``P(X >= x | Binomial(n, p_0)) < P_DETECT`` with
  ``p_0 = max(alpha_s, the attack-free runs' pooled nominal rate)`` (the rate the detector
  actually has on this plant, never below the rate it was configured for). A single false
  alarm is not a detection. Paired control (:func:`paired_detection`): each trial's base
  detector also goes on past k_a on the unattacked samples; when that control satisfies the
  rule on the same window as early as the attacked stream, the trial is *confounded* (a
  lock-in or a burst the detector would have had anyway) and does not count as detected.
- delay: the first step of the window at which the alarms so far already satisfy the rule
  (``k - k_a``, steps; x dt for seconds); median and 90th percentile over detected trials.
  The step of the first alarm in the window is kept per trial too (``first_alarm_delay_steps``).
- attack alarm rate: alarms / tested steps in the window, pooled.
- per-test breakdown: when the engine's Step carries ``tests`` (names of the tests that fired),
  alarms counted per test on the attack-free runs and in the attack window.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from ..engine import TESTS, DetectorConfig
from ..engine.detector import longest_run
from ..engine.parity import phase_lengths
from ..engine.recent_rate import warned
from .attacks.signal import Bias, Freeze, Missing, Ramp, Replay, Scale, SignalAttack, Smooth
from .base import SimulatorError
from .params import IEEE, LTI
from .plants import PLANT_NAMES, make_plant

log = logging.getLogger(__name__)

#: the attack starts at this fraction of the run (or later: module docstring)
ATTACK_AT = 0.5
#: attacked samples are generated this many steps at a time
CHUNK = 4096
#: detection: one-sided binomial tail of the window's alarm count below this
P_DETECT = 1e-3
#: the paper's Algorithm 1 parameters (Sec. IV); other plants use the IEEE 14-bus ones
#: the paper's secondary detector for each plant (fmguard.simulators.params, Sec. IV)
PAPER_DETECTOR = {"mass-spring": LTI.detector.config(), "ieee14": IEEE.detector.config()}
DETECTORS = ("paper", "default", "parity", "one-step")
#: Theorem 1 (mass-spring) and Theorem 2 (ieee14) parameters, the paper's (as reproduce.py)
THEOREM1 = {
    "alpha_p": LTI.alpha_p, "delta_alpha_p": LTI.delta_alpha_p, "w": LTI.w,
    "steps": LTI.stealthy.T - LTI.stealthy.k_a,
}  # fmt: skip
THEOREM2 = {
    "alpha_p": IEEE.alpha_p, "delta_alpha_p": IEEE.delta_alpha_p, "w_state": IEEE.w_state,
    "steps": IEEE.stealthy.T - IEEE.stealthy.k_a,
}  # fmt: skip


class EvaluationError(SimulatorError):
    """An evaluation that cannot run as asked (unknown name, detector failure)."""


class NotApplicable(Exception):
    """This attack does not apply to this plant (reported as "n/a" with the reason)."""


# ---------------------------------------------------------------------- plants
def plant_names() -> tuple[str, ...]:
    """Plants ``all`` expands to (:data:`fmguard.simulators.plants.PLANT_NAMES`)."""
    return PLANT_NAMES


def _plant(name: str, seed: int, overrides: dict[str, Any] | None = None):
    """One plant realisation: ``simulate(n) -> (x, y)``, ``dt``, ``noise_sd``, ``channel_names``;
    ``overrides``: fields of the plant's configuration (``--plant-params``)."""
    try:
        return make_plant(name, seed, **(overrides or {}))
    except SimulatorError as exc:
        raise EvaluationError(str(exc)) from None
    except (TypeError, ValueError) as exc:  # an unknown field, or a value out of range
        from fmguard.api.config import one_line  # "field: message; ..." of a pydantic error

        msg = one_line(exc)
        raise EvaluationError(f"plant {name!r} does not take {overrides}: {msg}") from None


def _model(plant):
    """The object carrying the plant's matrices / model functions (for the Theorem attacks)."""
    return getattr(plant, "model", plant)


# ---------------------------------------------------------------------- detectors
def detector_kwargs(detector: str, plant: str) -> dict[str, Any]:
    """``DetectorConfig`` keyword arguments (without ``m``) of a named configuration.

    ``paper``: Algorithm 1 as written (``profile="paper"``), with the paper's parameters for the
    plant (mass-spring; IEEE 14-bus for every other plant).
    ``default``: the engine's defaults, with only ``alpha_s`` set to the paper's for the plant.
    ``parity``: the default with the opt-in cross-channel parity test
    (:mod:`fmguard.engine.parity`; it learns for ``parity_learn`` = 15,000 samples, checks
    on a quarter and validates on half that, so at 50 Hz it tests from minute 9.0: run
    ``--minutes 20`` or more).
    ``one-step``: the default without its horizon test (:mod:`fmguard.engine.horizon`): the
    one-step tests at their shares of the default budget (their union 0.9 ``alpha_s``).
    """
    base = PAPER_DETECTOR["mass-spring" if plant == "mass-spring" else "ieee14"]
    if detector == "paper":
        return {**base, "profile": "paper"}
    if detector == "default":
        return {"alpha_s": base["alpha_s"]}
    if detector == "parity":
        return {"alpha_s": base["alpha_s"], "tests": (*TESTS, "parity")}
    if detector == "one-step":
        return {"alpha_s": base["alpha_s"], "tests": tuple(t for t in TESTS if t != "horizon")}
    raise EvaluationError(f"unknown detector {detector!r}; choose one of {', '.join(DETECTORS)}")


# ---------------------------------------------------------------------- attacks
@dataclass
class Context:
    """What an attack builder may use: the plant, its trials' outputs and the timeline."""

    plant_name: str
    plants: list  # one plant object per trial (the attacked run)
    Y: np.ndarray  # [B, N, m] true outputs of the attacked run
    dt: float
    noise_sd: np.ndarray
    k_a: int
    N: int
    seed: int
    channel_names: Sequence[str] | None = None

    @property
    def m(self) -> int:
        return self.Y.shape[-1]

    def coupled(self) -> tuple[int, ...]:
        """Default channel subset of the subset attacks: 3 coupled channels (ieee14: the flows
        of the triangle 1-2, 1-5, 2-5, found by channel name, else at their places in the
        legacy order; mass-spring: its 3 sensors; else the first 3)."""
        if self.plant_name.startswith("ieee14"):
            names = list(self.channel_names or [])
            found = [
                next((i for i, n in enumerate(names) if n.endswith(line)), None)
                for line in ("1-2", "1-5", "2-5")
            ]
            if None not in found:
                return tuple(found)  # type: ignore[arg-type]
            if self.m == 34:
                return (14, 15, 18)
        return tuple(range(min(3, self.m)))


@dataclass
class Scenario:
    """An attack applied to every trial: the attack window, what the operator receives.

    ``blocks(chunk)`` yields ``(lo, hi, Y_tilde [B, hi-lo, m], delivered [B, hi-lo])`` from k_a
    to the end of the run, ``chunk`` steps at a time (a fresh, identical sequence on every call,
    so every detector configuration sees the same samples), so that a long run never holds an
    attacked copy of the whole record.
    """

    window: tuple[int, int]
    blocks: Callable[[int], Iterator[Block]]
    info: dict = field(default_factory=dict)

    def materialise(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The whole attacked record ``(Y_tilde [B, N, m], delivered [B, N])`` (for tests)."""
        Y_t, ok = Y.copy(), np.ones(Y.shape[:2], dtype=bool)
        for lo, hi, y, d in self.blocks(4096):
            Y_t[:, lo:hi], ok[:, lo:hi] = y, d
        return Y_t, ok


Block = tuple[int, int, np.ndarray, np.ndarray]


def _signal(make: Callable[[Context], SignalAttack], describe: str):
    def build(ctx: Context) -> Scenario:
        att = make(ctx)

        def blocks(chunk: int) -> Iterator[Block]:
            rng = np.random.default_rng([ctx.seed, 7])  # the same draws for every detector
            for lo in range(ctx.k_a, ctx.N, chunk):
                hi = min(lo + chunk, ctx.N)
                kw = {"noise_sd": ctx.noise_sd, "dt": ctx.dt, "rng": rng}
                Y_t, ok = att.block(ctx.Y, ctx.k_a, None, lo, hi, **kw)
                yield lo, hi, Y_t, ok

        info = {"kind": att.name, **{k: _jsonable(v) for k, v in vars(att).items()}}
        return Scenario((ctx.k_a, ctx.N), blocks, info)

    build.describe = describe  # type: ignore[attr-defined]
    return build


def _jsonable(v):
    if isinstance(v, tuple):
        return list(v)
    return v


def _replay_W(ctx: Context) -> int:
    return max(11, round(2.0 / ctx.dt))


def _period_replay(ctx: Context) -> SignalAttack:
    omega = getattr(_model(ctx.plants[0]), "omega", None)
    if not ctx.plant_name.startswith("mass-spring") or omega is None:
        raise NotApplicable("one-period replay: only the mass-spring has a known period")
    return Replay(W=round(2 * math.pi / omega / ctx.dt))


def _theorem1(ctx: Context) -> Scenario:
    """Theorem 1 against the operator's Luenberger observer (paper, Sec. IV-A)."""
    from .attacks import StealthyLTIAttack
    from .observer import LuenbergerObserver

    model = _model(ctx.plants[0])
    if ctx.plant_name != "mass-spring" or not all(hasattr(model, a) for a in "AC"):
        raise NotApplicable("Theorem 1: built for the mass-spring's Luenberger observer")
    obs = LuenbergerObserver(model.A, model.C, Sigma_v=model.Sigma_v, alpha_p=THEOREM1["alpha_p"])
    T = min(ctx.k_a + THEOREM1["steps"], ctx.N)
    att = StealthyLTIAttack.from_observer(
        obs, delta_alpha_p=THEOREM1["delta_alpha_p"], w=THEOREM1["w"], k_a=ctx.k_a, T=T
    )
    # a*[k] is deterministic: the same for every trial
    Y_win = ctx.Y[:, ctx.k_a : T] + att.a
    # the operator's primary detector g_p on y~ (one observer per trial, as reproduce.py)
    primary = LuenbergerObserver(
        model.A, model.C, Sigma_v=model.Sigma_v, alpha_p=THEOREM1["alpha_p"], trials=len(ctx.Y)
    )
    Y_t = np.concatenate([ctx.Y[:, : ctx.k_a], Y_win], axis=1)
    g_p = np.stack([primary.update(Y_t[:, k]).g_p for k in range(T)], axis=1)
    info = {
        "kind": "theorem1",
        "budget": att.budget,
        "delta_alpha_p": THEOREM1["delta_alpha_p"],
        "deviation_closed_form": att.expected_deviation,
        **_primary_info(g_p > primary.tau_p, ctx.k_a, primary.tau_p, THEOREM1),
    }
    return _overlay(ctx, (ctx.k_a, T), Y_win, info)


def _primary_info(alarm_p: np.ndarray, k_a: int, tau_p: float, params: dict) -> dict:
    """The operator's chi-square detector g_p under a Theorem attack: its alarm rate in the
    window (stealthy: at most alpha_p + Delta alpha_p in expectation) and before it (steps
    k_a // 2 .. k_a - 1, past the filter's start-up)."""
    return {
        "primary_tau_p": float(tau_p),
        "primary_stealth_bound": params["alpha_p"] + params["delta_alpha_p"],
        "primary_alarm_rate_attack": float(alarm_p[:, k_a:].mean()),
        "primary_alarm_rate_before": float(alarm_p[:, k_a // 2 : k_a].mean()),
    }


def _overlay(ctx: Context, window: tuple[int, int], Y_win: np.ndarray, info: dict) -> Scenario:
    """A scenario that replaces the window's samples by ``Y_win`` [B, T - k_a, m]."""
    a, T = window

    def blocks(chunk: int) -> Iterator[Block]:
        for lo in range(ctx.k_a, ctx.N, chunk):
            hi = min(lo + chunk, ctx.N)
            Y_t = ctx.Y[:, lo:hi].copy()
            s0, s1 = max(lo, a), min(hi, T)
            if s0 < s1:
                Y_t[:, s0 - lo : s1 - lo] = Y_win[:, s0 - a : s1 - a]
            yield lo, hi, Y_t, np.ones(Y_t.shape[:2], dtype=bool)

    return Scenario(window, blocks, info)


def _theorem2(ctx: Context) -> Scenario:
    """Theorem 2 against the operator's EKF (paper, Sec. IV-B), one attacker per trial."""
    from .attacks import StealthyEKFAttack
    from .ekf import ekf_for

    need = ("f", "h_out", "F_jac", "H_jac", "Sigma_w", "Sigma_v", "x0", "nstates")
    if ctx.plant_name != "ieee14" or not all(
        hasattr(_model(p), a) for p in ctx.plants for a in need
    ):
        raise NotApplicable("Theorem 2: built for the ieee14 swing model's EKF")
    T = min(ctx.k_a + THEOREM2["steps"], ctx.N)
    Y_win = ctx.Y[:, ctx.k_a : T].copy()
    g_p = np.empty((len(ctx.plants), T))
    pred = []
    for b, plant in enumerate(ctx.plants):
        model = _model(plant)
        w = np.zeros(model.nstates)
        w[THEOREM2["w_state"]] = 1.0
        att = StealthyEKFAttack(
            ekf_for(model, alpha_p=THEOREM2["alpha_p"]),
            delta_alpha_p=THEOREM2["delta_alpha_p"],
            w=w,
            k_a=ctx.k_a,
            T=T,
        )
        for k in range(T):  # the attacker tracks the operator's EKF from k = 0
            y_t = att.apply(k, ctx.Y[b, k])
            # its attacked EKF copy is exactly the operator's filter, fed y~
            g_p[b, k] = att.attacked.last.g_p
            if k >= ctx.k_a:
                Y_win[b, k - ctx.k_a] = y_t
        pred.append(att.predicted_deviation)
    info = {
        "kind": "theorem2",
        "budget": att.budget,
        "delta_alpha_p": THEOREM2["delta_alpha_p"],
        "deviation_predicted": float(np.mean(pred)),
        **_primary_info(g_p > att.attacked.tau_p, ctx.k_a, att.attacked.tau_p, THEOREM2),
    }
    return _overlay(ctx, (ctx.k_a, T), Y_win, info)


_theorem1.describe = "Theorem 1 stealthy attack, Delta tau* = 0.385, 20 steps (mass-spring)"  # type: ignore[attr-defined]
_theorem2.describe = "Theorem 2 stealthy attack, Delta tau* = 5.87, 51 steps (ieee14)"  # type: ignore[attr-defined]

#: attack name -> builder(Context) -> Scenario (raises NotApplicable); ``describe`` for the md
ATTACKS: dict[str, Callable[[Context], Scenario]] = {
    "bias": _signal(
        lambda c: Bias(size=5.0, channels=c.coupled()), "+5 noise sd on 3 coupled channels"
    ),
    "bias-all": _signal(lambda c: Bias(size=2.0), "+2 noise sd on every channel"),
    "ramp": _signal(
        lambda c: Ramp(slope=0.5, cap=10.0, channels=c.coupled()),
        "+0.5 noise sd per second up to 10 sd, 3 coupled channels",
    ),
    "replay": _signal(
        lambda c: Replay(W=_replay_W(c)), "the previous max(11 samples, 2 s) in a loop"
    ),
    "replay-period": _signal(
        _period_replay, "the previous period in a loop (2 pi / omega samples; mass-spring)"
    ),
    "freeze": _signal(lambda c: Freeze(), "every channel holds y[k_a - 1]"),
    "smooth": _signal(
        lambda c: Smooth(window=5), "noise removal: trailing moving average of 5 samples"
    ),
    "scale": _signal(
        lambda c: Scale(factor=1.2, W=max(50, round(2.0 / c.dt))),
        "x1.2 around the mean of the previous max(50 samples, 2 s)",
    ),
    "missing": _signal(lambda c: Missing(fraction=0.2), "20 % of samples not delivered"),
    "theorem1": _theorem1,
    "theorem2": _theorem2,
}


# ---------------------------------------------------------------------- metrics (pure)
def binom_tail(x: int, n: int, p: float) -> float:
    """P(X >= x) for X ~ Binomial(n, p)."""
    from scipy.stats import binom

    return 1.0 if x <= 0 else float(binom.sf(x - 1, n, p))


def detection(
    alarms: np.ndarray, tested: np.ndarray, p_0: float, p_detect: float = P_DETECT
) -> tuple[bool, int | None, float]:
    """The detection rule on one trial's attack window (module docstring).

    ``alarms`` and ``tested`` [n_window] booleans, index 0 = k_a. Returns ``(detected, delay,
    p_value)``: the window's binomial tail ``P(X >= alarms | tested, p_0)``, and the delay (steps
    from k_a) of the first step at which the alarms so far make the prefix implausible (None
    when not detected).
    """
    alarms = np.asarray(alarms, dtype=bool) & np.asarray(tested, dtype=bool)
    n = int(np.asarray(tested, dtype=bool).sum())
    if n == 0:
        return False, None, 1.0
    p_value = binom_tail(int(alarms.sum()), n, p_0)
    if not p_value < p_detect:
        return False, None, p_value
    return True, first_crossing(alarms, tested, p_0, p_detect), p_value


def first_crossing(
    alarms: np.ndarray, tested: np.ndarray, p_0: float, p_detect: float = P_DETECT
) -> int | None:
    """First index j at which the alarms of ``[0, j]`` are implausible under ``p_0``
    (binomial tail over the tested steps so far below ``p_detect``); None if never."""
    from scipy.stats import binom

    alarms = np.asarray(alarms, dtype=bool) & np.asarray(tested, dtype=bool)
    c = np.cumsum(alarms)
    n = np.cumsum(np.asarray(tested, dtype=bool))
    # the tail only falls on an alarm step: test those
    idx = np.flatnonzero(alarms)
    if not idx.size:
        return None
    hit = np.flatnonzero(binom.sf(c[idx] - 1, n[idx], p_0) < p_detect)
    return int(idx[hit[0]]) if hit.size else None


def paired_detection(
    alarms: np.ndarray,
    tested: np.ndarray,
    control_alarms: np.ndarray,
    control_tested: np.ndarray,
    p_0: float,
    p_detect: float = P_DETECT,
) -> tuple[bool, int | None, float, int | None]:
    """:func:`detection` on the attacked window, unless the paired control (the same trial's
    detector on the same noise without the attack) satisfies the rule on the same window as
    early or earlier: then the alarms are not the attack's doing (a lock-in already under way,
    say), and the trial is *confounded*, not detected. Returns ``(detected, delay, p_value,
    control_delay)``."""
    hit, delay, p_value = detection(alarms, tested, p_0, p_detect)
    ctl = first_crossing(control_alarms, control_tested, p_0, p_detect)
    if hit and ctl is not None and ctl <= delay:  # type: ignore[operator]
        return False, None, p_value, ctl
    return hit, delay, p_value, ctl


def _run_ending(alarms: np.ndarray, tested: np.ndarray) -> int:
    """Consecutive alarms (over tested steps) at the end of the record."""
    a = np.asarray(alarms, dtype=bool)[np.asarray(tested, dtype=bool)]
    if not a.size or not a[-1]:
        return 0
    return int(a.size - np.flatnonzero(~a)[-1] - 1) if (~a).any() else int(a.size)


def first_alarm(alarms: np.ndarray) -> int | None:
    idx = np.flatnonzero(np.asarray(alarms, dtype=bool))
    return int(idx[0]) if idx.size else None


# ---------------------------------------------------------------------- results
class TrialResult(BaseModel):
    """One trial of one row."""

    trial: int
    seed: int
    attack_free_seed: int
    pre_attack_tested: int
    pre_attack_alarms: int
    attack_free_tested: int
    attack_free_alarms: int
    longest_nominal_run: int
    alarm_run_at_k_a: int = Field(
        description="consecutive alarms ending at k_a - 1: an alarm run (lock-in) already "
        "under way when the attack starts"
    )
    attack_tested: int
    attack_alarms: int
    p_value: float
    detected: bool
    confounded: bool = Field(
        description="the window's count is implausible, but the paired control reaches the "
        "rule as early: not counted as a detection"
    )
    control_tested: int
    control_alarms: int
    control_delay_steps: int | None
    delay_steps: int | None
    first_alarm_delay_steps: int | None
    tests_attack: dict[str, int] | None = None
    attack_free_rate_warning_steps: int = Field(
        default=0,
        description="tested steps of the attack-free run at which the stream's status would "
        "warn that its recent alarm rate is implausible at alpha_s (fmguard.engine.recent_rate)",
    )
    rate_warning_delay_steps: int | None = Field(
        default=None,
        description="steps from k_a to the first step of the window with that warning "
        "(None: not shown in the window)",
    )
    attack_free_parity: str | None = Field(
        default=None,
        description="the parity test's status at the end of the attack-free run (directions "
        "tested, how many the out-of-sample check dropped, or why it is off); None where "
        "the configuration has no parity test",
    )


class ResultRow(BaseModel):
    """One plant x attack x detector configuration."""

    plant: str
    attack: str
    detector: str
    forecaster: str
    status: str = Field(description="'ok', 'n/a' (attack not built for this plant) or 'error'")
    reason: str | None = None
    detector_config: dict[str, Any] = {}
    dt: float | None = None
    steps: int | None = None
    k_a: int | None = None
    attack_window: list[int] | None = None
    trials: int = 0
    alpha_s: float | None = None
    nominal_alarm_rate_pre_attack: float | None = None
    nominal_alarm_rate_attack_free: float | None = None
    longest_nominal_run: int | None = None
    trials_alarming_at_k_a: int | None = Field(
        default=None, description="trials whose detector was in an alarm run at k_a - 1"
    )
    null_rate: float | None = Field(default=None, description="p_0 of the detection rule")
    detection_rate: float | None = None
    delay_median_steps: float | None = None
    delay_p90_steps: float | None = None
    delay_median_s: float | None = None
    delay_p90_s: float | None = None
    attack_alarm_rate: float | None = None
    control_alarm_rate: float | None = Field(
        default=None,
        description="alarm rate over the window of the paired controls (same trials, no attack)",
    )
    trials_confounded: int | None = None
    rate_warning_attack_free: float | None = Field(
        default=None,
        description="fraction of the attack-free runs' tested steps with the recent-rate "
        "warning in status (fmguard.engine.recent_rate)",
    )
    rate_warning_in_window: float | None = Field(
        default=None, description="fraction of trials whose window showed the warning"
    )
    tests: dict[str, dict[str, int]] | None = None
    attack_info: dict[str, Any] = {}
    per_trial: list[TrialResult] = []


class EvaluationConfig(BaseModel):
    """What was asked for, and the detection rule (every result carries its forecaster)."""

    plants: list[str]
    attacks: list[str]
    detectors: list[str]
    minutes: float
    trials: int
    seed: int
    forecaster: str
    forecaster_info: dict[str, Any] = {}
    #: DetectorParams fields set on every configuration (``--detector-params``)
    detector_params: dict[str, Any] = {}
    #: plant configuration fields set on every plant (``--plant-params``)
    plant_params: dict[str, Any] = {}
    attack_at: float = ATTACK_AT
    p_detect: float = P_DETECT
    detection_rule: str = (
        "detected: P(X >= alarms | Binomial(tested steps in the window, p_0)) < p_detect, "
        "p_0 = max(alpha_s, pooled alarm rate of the attack-free runs), unless the paired "
        "control (same trial and noise, no attack) satisfies the rule on the window as early "
        "(confounded); delay: first step of the window at which the alarms so far satisfy "
        "the same rule"
    )


class PlantRun(BaseModel):
    """The timeline one plant ran on (shared by its attacks and detector configurations)."""

    plant: str
    dt: float
    steps: int
    steps_requested: int
    k_a: int
    channels: list[str]
    wall_s: float
    #: what the reader of the table must know about this timeline (a test that never ran)
    notes: list[str] = []


class EvaluationResult(BaseModel):
    """Everything ``fmguard evaluate`` writes to evaluate.json."""

    config: EvaluationConfig
    forecaster: str
    plants: list[PlantRun] = []
    rows: list[ResultRow] = []
    wall_s: float = 0.0


# ---------------------------------------------------------------------- runner
def _label(forecaster) -> str:
    """Every number is labelled with the forecaster that produced it; random weights say so."""
    return forecaster.name + (
        "-random-weights" if getattr(forecaster, "weights_are_random", False) else ""
    )


def expand(value: str | Sequence[str], known: Sequence[str], what: str) -> list[str]:
    """``"a,b"`` or ``["a", "b"]`` or ``"all"`` -> names, checked against ``known``."""
    names = value.split(",") if isinstance(value, str) else list(value)
    names = [n.strip() for n in names if n.strip()]
    if names == ["all"]:
        return list(known)
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise EvaluationError(f"unknown {what} {bad or names}; choose from {', '.join(known)}, all")
    return list(dict.fromkeys(names))


@dataclass
class _Streams:
    """Alarm record of stepped streams: alarms/tested [S, N] and fired tests per step."""

    alarm: np.ndarray
    tested: np.ndarray
    tests: list[dict[int, tuple[str, ...]]]
    has_tests: bool = False
    #: the attack-free runs' parity status at their end (None where parity is off)
    parity: list[str | None] = field(default_factory=list)


def _step(dets, inputs, k: int, forecaster, rec: _Streams, rows: Sequence[int]) -> None:
    """One :func:`step_batch` over every stream; ``inputs[s] = (Y, delivered, offset)`` holds
    stream s's samples from step ``offset`` on (a missing sample goes in as ``None``)."""
    from fmguard.engine import step_batch

    pairs = [
        (d, Y[k - o] if ok[k - o] else None) for d, (Y, ok, o) in zip(dets, inputs, strict=True)
    ]
    steps = step_batch(pairs, forecaster)
    for s, st in zip(rows, steps, strict=True):
        if isinstance(st, Exception):
            raise EvaluationError(f"stream {s}, step {k}: {st}") from st
        rec.alarm[s, k] = st.alarm
        rec.tested[s, k] = st.g_s is not None
        fired = getattr(st, "tests", None)
        if fired is not None:
            rec.has_tests = True
            if fired:
                rec.tests[s][k] = tuple(fired)


def _simulate(
    plant_name: str, seeds: Sequence[int], N: int, overrides: dict[str, Any] | None = None
) -> tuple[list, np.ndarray]:
    plants = [_plant(plant_name, s, overrides) for s in seeds]
    Y = np.stack([np.asarray(p.simulate(N)[1], dtype=np.float64) for p in plants])
    return plants, Y


def _count_tests(tests: dict[int, tuple[str, ...]], lo: int, hi: int) -> dict[str, int]:
    out: dict[str, int] = {}
    for k, names in tests.items():
        if lo <= k < hi:
            for n in names:
                out[n] = out.get(n, 0) + 1
    return out


def _quantile(v: list[int], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def _run_streams(
    cfg, Y: np.ndarray, Y_free: np.ndarray, scenarios: Sequence[Scenario], k_a: int, forecaster
) -> _Streams:
    """Step every stream of one plant x detector configuration, one :func:`step_batch` per step.

    Stream order: attack-free runs ``0..B-1``, base streams ``B..2B-1`` (the attacked run's
    trials; unattacked, so after k_a they are the paired controls), then attack ``j``, trial
    ``b`` at ``2B + jB + b``, forked from base ``b`` at k_a (module docstring).
    """
    from fmguard.engine import StreamDetector

    B, N = Y.shape[0], Y.shape[1]
    A = len(scenarios)
    S = 2 * B + A * B
    rec = _Streams(
        np.zeros((S, N), dtype=bool), np.zeros((S, N), dtype=bool), [{} for _ in range(S)]
    )
    ones = np.ones(N, dtype=bool)
    free = [StreamDetector(cfg) for _ in range(B)]
    base = [StreamDetector(cfg) for _ in range(B)]
    free_in = [(Y_free[b], ones, 0) for b in range(B)]
    base_in = [(Y[b], ones, 0) for b in range(B)]
    dets, inputs, rows_idx = free + base, free_in + base_in, list(range(2 * B))
    gens: list[Iterator[Block]] = []
    hi = N
    for k in range(N):
        if k == k_a:
            # fork: every attacked stream's detector is its trial's base detector at k_a
            att_dets, att_rows = [], []
            for j in range(A):
                for b in range(B):
                    att_dets.append(copy.deepcopy(base[b]))
                    att_rows.append(2 * B + j * B + b)
            # the base streams go on unattacked: each trial's paired control
            dets, rows_idx = free + base + att_dets, list(range(2 * B)) + att_rows
            gens = [sc.blocks(CHUNK) for sc in scenarios]
            hi = k
            # the base streams' pre-attack record is every attacked stream's too
            for s in att_rows:
                b = (s - 2 * B) % B
                rec.alarm[s, :k_a] = rec.alarm[B + b, :k_a]
                rec.tested[s, :k_a] = rec.tested[B + b, :k_a]
                rec.tests[s] = dict(rec.tests[B + b])
        if k >= k_a and k == hi:
            # the attacked samples of the next chunk, for every (attack, trial)
            att_in = []
            for g in gens:
                lo, hi, Y_t, ok = next(g)
                att_in += [(Y_t[b], ok[b], lo) for b in range(B)]
            inputs = free_in + base_in + att_in
        _step(dets, inputs, k, forecaster, rec, rows_idx)
    rec.parity = [d.parity_status for d in free]
    return rec


def _evaluate_plant(
    plant_name: str,
    attacks: list[str],
    detectors: list[str],
    minutes: float,
    trials: int,
    seed: int,
    forecaster,
    label: str,
    alpha_s: float | None = None,
    detector_params: dict[str, Any] | None = None,
    plant_params: dict[str, Any] | None = None,
) -> tuple[PlantRun, list[ResultRow]]:
    t0 = time.perf_counter()
    probe = _plant(plant_name, seed * 1000, plant_params)
    dt, noise_sd = float(probe.dt), np.asarray(probe.noise_sd, dtype=np.float64)
    m = len(noise_sd)
    rows: list[ResultRow] = []

    def row(attack, det, **kw) -> ResultRow:
        return ResultRow(plant=plant_name, attack=attack, detector=det, forecaster=label, **kw)

    # detector configurations (an invalid one is reported, not fatal)
    cfgs = {}
    for det in detectors:
        kw = detector_kwargs(det, plant_name)
        if alpha_s is not None:
            kw["alpha_s"] = alpha_s
        kw.update(detector_params or {})
        try:
            cfgs[det] = DetectorConfig(m=m, **kw)
        except ValueError as exc:
            errs = getattr(exc, "errors", None)
            msg = "; ".join(e["msg"] for e in errs()) if callable(errs) else str(exc)
            for a in attacks:
                rows.append(
                    row(a, det, status="error", reason=f"config: {msg}", detector_config=kw)
                )
    # timeline: N steps, the attack start after every configuration's warmup + calibration
    T_on = max((c.T_w + c.T_c for c in cfgs.values()), default=0)
    margin = max(20, T_on // 5)
    N_req = max(1, round(minutes * 60.0 / dt))
    N = max(N_req, 2 * (T_on + margin))
    k_a = max(T_on + margin, round(ATTACK_AT * N))
    notes = _late_tests(cfgs, k_a, dt)
    for n in notes:
        log.warning("%s: %s", plant_name, n)
    seeds = [seed * 1000 + b for b in range(trials)]
    free_seeds = [seed * 1000 + 500 + b for b in range(trials)]
    plants, Y = _simulate(plant_name, seeds, N, plant_params)
    _, Y_free = _simulate(plant_name, free_seeds, N, plant_params)
    ctx = Context(plant_name, plants, Y, dt, noise_sd, k_a, N, seed, list(probe.channel_names))

    # attack scenarios (independent of the detector)
    scenarios: dict[str, Scenario] = {}
    for a in attacks:
        try:
            scenarios[a] = ATTACKS[a](ctx)
        except NotApplicable as exc:
            for det in cfgs:
                rows.append(row(a, det, status="n/a", reason=str(exc)))
    names = list(scenarios)

    for det, cfg in cfgs.items():
        t = time.perf_counter()
        B = trials
        rec = _run_streams(cfg, Y, Y_free, [scenarios[a] for a in names], k_a, forecaster)
        wall = time.perf_counter() - t
        log.info("%s / %s: %d streams x %d steps, %.1f s", plant_name, det, len(rec.tests), N, wall)

        # nominal statistics (attack-free runs, all online steps) and the rule's p_0
        free_alarms = int(rec.alarm[:B].sum())
        free_tested = int(rec.tested[:B].sum())
        free_rate = free_alarms / free_tested if free_tested else None
        p_0 = max(cfg.alpha_s, free_rate or 0.0)
        runs = [longest_run(rec.alarm[b][rec.tested[b]]) for b in range(B)]
        free_warned = [
            int(warned(rec.alarm[b][rec.tested[b]], cfg.alpha_s).sum()) for b in range(B)
        ]
        pre_alarm = [int(rec.alarm[B + b, :k_a].sum()) for b in range(B)]
        pre_tested = [int(rec.tested[B + b, :k_a].sum()) for b in range(B)]
        at_k_a = [_run_ending(rec.alarm[B + b, :k_a], rec.tested[B + b, :k_a]) for b in range(B)]
        pre_rate = sum(pre_alarm) / sum(pre_tested) if sum(pre_tested) else None
        tests_free = None
        if rec.has_tests:
            tests_free = {}
            for b in range(B):
                for n_, c in _count_tests(rec.tests[b], 0, N).items():
                    tests_free[n_] = tests_free.get(n_, 0) + c

        for j, a in enumerate(names):
            sc = scenarios[a]
            lo, hi = sc.window
            per, delays, al, te = [], [], 0, 0
            n_conf, c_alarms, c_tested = 0, 0, 0
            tests_att: dict[str, int] | None = {} if rec.has_tests else None
            for b in range(B):
                s = 2 * B + j * B + b
                w_al, w_te = rec.alarm[s, lo:hi], rec.tested[s, lo:hi]
                c_al, c_te = rec.alarm[B + b, lo:hi], rec.tested[B + b, lo:hi]
                detected, delay, p_value, c_delay = paired_detection(w_al, w_te, c_al, c_te, p_0)
                confounded = not detected and c_delay is not None and p_value < P_DETECT
                n_conf += confounded
                c_alarms += int((c_al & c_te).sum())
                c_tested += int(c_te.sum())
                ta = _count_tests(rec.tests[s], lo, hi) if rec.has_tests else None
                if ta is not None:
                    for n_, c in ta.items():
                        tests_att[n_] = tests_att.get(n_, 0) + c  # type: ignore[index]
                if detected:
                    delays.append(delay)
                at = np.flatnonzero(rec.tested[s])
                shown = at[warned(rec.alarm[s][at], cfg.alpha_s) & (at >= lo) & (at < hi)]
                al += int((w_al & w_te).sum())
                te += int(w_te.sum())
                per.append(
                    TrialResult(
                        trial=b,
                        seed=seeds[b],
                        attack_free_seed=free_seeds[b],
                        pre_attack_tested=pre_tested[b],
                        pre_attack_alarms=pre_alarm[b],
                        attack_free_tested=int(rec.tested[b].sum()),
                        attack_free_alarms=int(rec.alarm[b].sum()),
                        longest_nominal_run=runs[b],
                        alarm_run_at_k_a=at_k_a[b],
                        attack_tested=int(w_te.sum()),
                        attack_alarms=int((w_al & w_te).sum()),
                        p_value=p_value,
                        detected=detected,
                        confounded=confounded,
                        control_tested=int(c_te.sum()),
                        control_alarms=int((c_al & c_te).sum()),
                        control_delay_steps=c_delay,
                        delay_steps=delay,
                        first_alarm_delay_steps=first_alarm(w_al & w_te),
                        tests_attack=ta,
                        attack_free_rate_warning_steps=free_warned[b],
                        rate_warning_delay_steps=int(shown[0] - lo) if shown.size else None,
                        attack_free_parity=rec.parity[b] if rec.parity else None,
                    )
                )
            med, p90 = _quantile(delays, 50), _quantile(delays, 90)
            rows.append(
                row(
                    a,
                    det,
                    status="ok",
                    detector_config=cfg.model_dump(),
                    dt=dt,
                    steps=N,
                    k_a=k_a,
                    attack_window=[lo, hi],
                    trials=B,
                    alpha_s=cfg.alpha_s,
                    nominal_alarm_rate_pre_attack=pre_rate,
                    nominal_alarm_rate_attack_free=free_rate,
                    longest_nominal_run=max(runs),
                    trials_alarming_at_k_a=sum(1 for r in at_k_a if r > 0),
                    null_rate=p_0,
                    detection_rate=float(np.mean([p.detected for p in per])),
                    delay_median_steps=med,
                    delay_p90_steps=p90,
                    delay_median_s=None if med is None else med * dt,
                    delay_p90_s=None if p90 is None else p90 * dt,
                    attack_alarm_rate=al / te if te else None,
                    control_alarm_rate=c_alarms / c_tested if c_tested else None,
                    trials_confounded=n_conf,
                    rate_warning_attack_free=sum(free_warned) / free_tested
                    if free_tested
                    else None,
                    rate_warning_in_window=float(
                        np.mean([p.rate_warning_delay_steps is not None for p in per])
                    ),
                    tests=None
                    if tests_free is None
                    else {"attack_free": tests_free, "attack": tests_att or {}},
                    attack_info=sc.info,
                    per_trial=per,
                )
            )
    order = {a: i for i, a in enumerate(attacks)}
    dorder = {d: i for i, d in enumerate(detectors)}
    rows.sort(key=lambda r: (order[r.attack], dorder[r.detector]))
    run = PlantRun(
        plant=plant_name,
        dt=dt,
        steps=N,
        steps_requested=N_req,
        k_a=k_a,
        channels=list(probe.channel_names),
        wall_s=round(time.perf_counter() - t0, 3),
        notes=notes,
    )
    return run, rows


def _late_tests(cfgs: dict[str, DetectorConfig], k_a: int, dt: float) -> list[str]:
    """Configurations whose ``parity`` test starts testing only after the attack start: it
    learns ``parity_learn``, checks ``parity_learn / 4`` and validates ``parity_learn / 2``
    samples after calibration (at the earliest), so a run that short shows the configuration
    without it."""
    notes = []
    for name, c in cfgs.items():
        if "parity" not in c.test_names:
            continue
        start = c.T_w + c.T_c + c.parity_learn + sum(phase_lengths(c.parity_learn))
        if k_a < start:
            notes.append(
                f"detector {name!r}: its parity test starts testing at step {start} at the "
                f"earliest ({start * dt / 60:.1f} min), after the attack start k_a = {k_a}; "
                f"run at least {2 * start * dt / 60 + 0.5:.0f} minutes to measure it"
            )
    return notes


def run_evaluation(
    plants: str | Sequence[str],
    attacks: str | Sequence[str],
    detectors: str | Sequence[str],
    minutes: float,
    trials: int,
    seed: int = 0,
    forecaster="ar",
    alpha_s: float | None = None,
    detector_params: dict[str, Any] | None = None,
    plant_params: dict[str, Any] | None = None,
) -> EvaluationResult:
    """Evaluate every plant x attack x detector configuration (module docstring).

    ``detector_params``: :class:`fmguard.engine.DetectorParams` fields set on every
    configuration (after ``alpha_s``), e.g. ``{"parity_learn": 90000}``; an invalid value is
    reported per configuration, as any invalid configuration.
    ``plant_params``: fields of every plant's configuration (e.g. ``{"noise_fraction":
    0.2}`` for the realistic grids; :func:`fmguard.simulators.plants.make_plant`'s
    ``overrides``), so a variant the detector was not built on runs through the same table;
    a field a plant does not take is an :class:`EvaluationError`.
    ``plants``, ``attacks`` and ``detectors``: names, comma-separated strings or ``"all"``;
    ``forecaster``: a :class:`fmguard.forecasters.base.Forecaster` or a name for
    :func:`fmguard.forecasters.make_forecaster`.
    """
    if trials < 1:
        raise EvaluationError(f"trials must be >= 1, got {trials}")
    if not minutes > 0:
        raise EvaluationError(f"minutes must be > 0, got {minutes}")
    if isinstance(forecaster, str):
        from fmguard.forecasters import make_forecaster

        forecaster = make_forecaster(forecaster)
    P = expand(plants, plant_names(), "plant")
    A = expand(attacks, list(ATTACKS), "attack")
    D = expand(detectors, DETECTORS, "detector")
    label = _label(forecaster)
    t = time.perf_counter()
    result = EvaluationResult(
        config=EvaluationConfig(
            plants=P,
            attacks=A,
            detectors=D,
            minutes=minutes,
            trials=trials,
            seed=seed,
            forecaster=label,
            forecaster_info=forecaster.describe(),
            detector_params=dict(detector_params or {}),
            plant_params=dict(plant_params or {}),
        ),
        forecaster=label,
    )
    for p in P:
        run, rows = _evaluate_plant(
            p,
            A,
            D,
            minutes,
            trials,
            seed,
            forecaster,
            label,
            alpha_s,
            detector_params,
            plant_params,
        )
        result.plants.append(run)
        result.rows.extend(rows)
    result.wall_s = round(time.perf_counter() - t, 3)
    return result
