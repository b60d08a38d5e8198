"""An online correction of the thresholds: adaptive conformal inference on ``step`` and on
the upper (``cusum``) and lower (``lower``) CUSUMs.

The ``step`` threshold ``tau_s`` is a tail quantile of the calibration scores (:mod:`.thresholds`:
the conformal order statistic or a GPD fit). It keeps its rate while the online scores are
exchangeable with the calibration ones; a real feed is not: over an hour of the realistic
grid the dispatch drifts and the load steps come in, and the calibrated ``0.6 alpha_s`` ran
at 2.5-3.1x on the grid and the tank (``fmguard evaluate --minutes 60``, forecaster ``ar``).
No window taken in the first seconds of a feed can hold a 1e-3 tail for the hours that follow.

So the test's threshold carries a factor ``c = exp(x)`` updated from the test's own errors, the
adaptive conformal inference of Gibbs and Candes (NeurIPS 2021) in log space:

    x[k+1] = clip(x[k] + eta (err[k] - alpha), log c_min, log c_max),
    err[k] = 1[g_s > tau_s s c],

with ``alpha`` the step test's share of ``alpha_s`` and ``s`` the local scale (:mod:`.scale`).
Two changes to the plain rule:

* A floor ``c >= c_min`` (``adapt_min``: 0.5 on the step and horizon tests of the default
  profile, raised to the guard below, 0.9 before the budget handover; 1, the calibrated
  threshold itself, in this class, on the CUSUMs, whose alarms come in runs that a lower
  threshold lengthens, and everywhere before 2026-12-24): the correction moves both ways,
  towards the test's rate, so a calibration window louder than what follows no longer leaves
  the test conservative for good; the floor keeps what a quiet stretch can leave behind
  small: it is raised to where a chi-square(``m``) test would run at ten times its rate
  (:func:`floor_for`: 0.72 of the threshold for 3 channels at 5e-4, 0.87 for 34, 0.97 for
  1,000, whose scores concentrate about their mean; since 2026-12-24 that fraction of the
  threshold the calibration scores came from, :func:`guard_for`, which is lower where a
  1e-3 tail fitted to a few hundred scores came out above the chi-square quantile), so
  ordinary noise returning after a quiet stretch costs a few isolated alarms, each raising
  ``c`` 5 %, and never long runs, which the correction would not count. Measured with the
  floor at 1 (forecaster ``ar``): at ``alpha_s = 0.005`` every plant variant of
  ``experiments/plant_variants.py`` (seed 11) ran below its rate, seven of sixteen at
  0.27-0.49x, the step test at 0.5-0.9x of its share and ``lower`` and ``replay`` near none
  of theirs; the README ("Evaluating") has what the floor changed.
* Exceedances are counted only in runs of at most ``run`` (5) steps, once the run has ended;
  the steps of a longer run (a persistent attack, or a nominal excursion the other tests
  treat) are left out of the sequence. A sustained attack therefore never raises ``c`` (this
  one is for the attacker).

Guarantee, stated (Gibbs-Candes Prop. 4.1): over any ``N`` counted steps during which ``x``
never reaches ``log c_max``, the test's alarm rate is at most ``alpha + (log (c_max / c_min) +
eta run) / (eta N)`` (the clip at the floor only raises ``x``, so the running sum of ``err -
alpha`` is at most ``(x[N+1] - x[1]) / eta <= log (c_max / c_min) / eta`` plus a pending run),
and where ``x`` never reaches ``log c_min`` either, at least ``alpha`` minus the same term: with
the defaults (``eta = 0.05``, ``c_max = 8``, ``c_min = 0.9``) and ``alpha = 0.5e-3``, an hour at
50 Hz (180,000 steps) is held within 2.7e-4 (1.9e-4 with ``c_max = 4``, 1.8e-4 with the floor at
1 too, which held no lower bound). No distributional assumption: it holds for any sequence. If
``x`` sits at ``log c_max`` the feed's tail is beyond ``c_max`` times the calibrated one and the
rate is not held (``threshold_factor`` in status says so). ``c`` moves about the level the feed
needs (5 % up per counted alarm, down between them): measured on Student-t(12) scores whose
``1 - alpha`` quantile is 1.30 ``tau``, it peaked at 1.58-1.70 over 200,000 steps and held
1.005-1.02 ``alpha`` (``tests/unit/test_adaptive.py``), so ``c_max`` holds feeds whose tail is
up to about 0.75 ``c_max`` times the calibrated one. ``c_max = 4``, not 2: of eleven hours of
the physical plants at ``alpha_s = 0.001``, one of the thermal plant (calibrated in the quiet
first seconds of a plant with setpoint changes) needed ``c`` of 3-3.7 and ran at 2.1x with
``c_max = 2`` (at its cap 2.6 % of the hour), 1.1x with 4. ``c_max = 8`` since 2026-12-24: one
hour of the stirred-tank reactor with sticky valves (``cstr``, seed 7501: each valve jump is a
one-sample residual far out in the tail its 10 s calibration window did not hold) had its step
correction at 4 from minute 24 on and ran at 2.16x; with 8 it needed 5.4-7.9 and ran at 1.09x,
and no other hour measured moved by more than 0.03x (every correction elsewhere stays below 4).

Leakage, stated: an attacker who makes ``n`` isolated alarms (runs of at most ``run``) raises
the step threshold by the factor ``min(c_max, exp(eta n (1 - alpha)))`` (5 % per alarm: 28
alarms to reach 4, a residual twice as large in amplitude then passes ``step``; 42 to reach
the cap of 8, 2.8 times as large), each one an
alarm the operator sees; it decays back by ``eta alpha`` per step (an e-fold in
``1 / (eta alpha)`` = 33,000 steps at the defaults). The CUSUMs carry their own factors
(below), not this one; ``replay`` and the quarantine's consistency check do not carry ``c``
except where they compare with the step threshold (the resync check). ``adapt_rate = 0``
turns it off (as in ``profile: paper``).

A warm start, where the calibration window misjudged the tail: a stream comes online after
``T_c`` samples (10 s at 50 Hz with the defaults), and a plant whose tail that window did not
hold (the stirred-tank reactor's sticky valves jump every few seconds; its 10 s window holds
one jump at most) runs far above its rate until the corrections have caught up: ``log c /
eta`` counted alarms for each (28 to reach ``c = 4``, 42 to reach 8). So once a correction's counted
alarm episodes are implausible under its ``alpha`` (``k`` of them in ``n`` steps, the
Chernoff bound on the binomial tail below ``1e-3``: :func:`implausible`; a run counts once,
since serially dependent scores alarm in clusters: counting alarms, one run of two horizon
alarms on the paper's grid engaged it), its rate jumps to ``K eta`` and decays back,

    eta_n = eta max(1, K T_0 / (T_0 + n - t0)),

``t0`` the step it engaged at (once per calibration), ``K = adapt_boost = 4``, ``T_0 =
adapt_warmup`` (default ``5 T_c``): back to ``eta`` ``(K - 1) T_0`` steps later (7,500
steps, 2.5 minutes at 50 Hz, for ``T_c = 500``). A plant its calibration describes rarely
engages it, and its thresholds move as before (an unconditional warm start, measured
first, cost the Theorem 2 attack on the paper's grid one of two trials over 3 minutes: the
plant's few early alarms raised the thresholds four times as fast).

Guarantee, stated: ``err - alpha <= (y[n+1] - y[n]) / eta_n`` at every counted step, ``y = x -
log c_min >= 0`` (the clip at the floor only raises ``x``); summed by parts, ``sum (err - alpha)
<= y[N+1] / eta_N + sum_n y[n] (1 / eta[n-1] - 1 / eta[n])``, whose terms are positive only
where the rate rises, at ``t0``, and there at most ``log (c_max / c_min) (1 / eta - 1 / (K
eta))``. So over any ``N`` counted steps with ``x`` below its cap, each test's rate is at most
``alpha + ((2 - 1/K) log (c_max / c_min) + eta run) / (eta N)`` (+4.5e-4 over an hour at 50 Hz
with the defaults, +2.7e-4 without the warm start; +3.2e-4 and +1.9e-4 with ``c_max = 4``).
Leakage, stated: once engaged, for ``T_0`` steps an isolated alarm raises ``c`` up to ``K``
times as much (7 alarms to reach 4, not 28; 11 to reach 8, not 42); engaging it takes alarms
implausible under the test's rate, each one an alarm the operator sees. Measured (``fmguard
evaluate``, forecaster ``ar``): the README, "Detection", the ``hours`` row.

The upper CUSUM (:mod:`.sequential`) gets a correction of its own on its threshold ``h``
(alarm when ``S > h c``), from its own alarms at its share of ``alpha_s``, with the same bound
and the same rule for runs: its stationary rate comes from the calibration scores' law, which
an hour of a plant with setpoint changes does not keep (the thermal plant's CUSUM ran at 7x its
share over an hour before it). A CUSUM alarm run longer than ``run`` (a sustained shift or a
ramp, what the CUSUM is for) never raises its ``c``.

The lower CUSUM (``lower``: frozen sensors, vanished noise) gets one too, on its threshold,
from its own alarms at its share: on the water plant (built after the detector) its online
normal scores sat below the calibration ones with Student-t sensors and it ran at 6.4x its
share over an hour; with the correction 1.3x (``fmguard evaluate``, forecaster ``ar``). A
freeze or a noise removal is a sustained run and never raises it; ``lower_factor`` in status.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from .slots import Slot

#: the length of :attr:`AdaptiveThreshold.values` (the compiled online step writes its entries)
N_STATE = 6


class AdaptiveThreshold:
    """``c`` of the module docstring; :meth:`update` once per online step.

    >>> a = AdaptiveThreshold(alpha=0.1, eta=0.5, c_max=4.0, run=2)
    >>> a.update(True), a.c                    # an exceedance waits for its run to end
    (None, 1.0)
    >>> a.update(False), round(a.c, 4)        # run of 1 <= 2: counted, exp(0.5 * 0.9 - 0.05)
    (None, 1.4918)
    """

    def __init__(
        self, alpha: float, eta: float, c_max: float, run: int, x: float = 0.0, streak: int = 0,
        boost: float = 1.0, warm: float = 0.0, n: float = 0.0, k: float = 0.0, t0: float = 0.0,
        c_min: float = 1.0,
    ) -> None:  # fmt: skip
        """``boost``, ``warm``: the warm start's ``K`` and ``T_0`` (module docstring; ``warm =
        0``: none); ``c_min``: the floor of ``c`` (module docstring, two-sided; 1: the
        calibrated threshold is a floor); ``x``, ``streak``, ``n``, ``k``, ``t0``: the state
        (a snapshot's)."""
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), not {alpha}")
        if eta <= 0.0 or c_max < 1.0 or run < 1 or boost < 1.0 or warm < 0.0:
            raise ValueError(
                f"need eta > 0, c_max >= 1, run >= 1, boost >= 1, warm >= 0 (got {eta}, "
                f"{c_max}, {run}, {boost}, {warm})"
            )
        if not 0.0 < c_min <= 1.0:
            raise ValueError(f"c_min must be in (0, 1], not {c_min}")
        self.alpha = float(alpha)
        self.eta = float(eta)
        self.x_max = math.log(c_max)
        self.x_min = math.log(c_min)
        self.run = int(run)
        self.boost = float(boost)
        self.warm = float(warm)
        #: the state ``[x, streak, c, n, k, t0]`` in one float64 array, which the compiled
        #: online step updates in place (:mod:`.online_tests`): ``x = log c``; ``streak`` the
        #: current run of exceedances, counted when it ends if no longer than ``run``; ``n``
        #: the steps folded in, ``k`` the counted runs of exceedances (episodes), ``t0`` the
        #: step at which the warm start engaged (0: not engaged)
        # a snapshot's x inside this correction's [floor, cap] (a reconfigured adapt_min or
        # adapt_max moves them)
        x = min(self.x_max, max(self.x_min, float(x)))
        #: the floor's guard (:func:`guard_for`) this correction was given from its
        #: calibration, kept in its state so a restore keeps the floor (None: none given)
        self.guard: float | None = None
        self.values = np.array([x, float(int(streak)), math.exp(x), float(n), float(k), float(t0)])
        assert self.values.size == N_STATE

    x = Slot(0, readonly=True)
    streak = Slot(1, int, readonly=True)
    c = Slot(
        2, doc="The threshold's factor for this step (past steps only), >= c_min.", readonly=True
    )
    n = Slot(3, readonly=True, doc="The steps folded in so far.")
    k = Slot(4, readonly=True, doc="The counted runs of exceedances (episodes) so far.")
    t0 = Slot(5, readonly=True, doc="The step the warm start engaged at (0: not engaged).")

    def rate(self) -> float:
        """``eta_n = eta max(1, K T_0 / (T_0 + n - t0))`` once the warm start has engaged at
        step ``t0`` (module docstring), ``eta`` before and without one."""
        v = self.values
        return boosted(self.eta, self.boost, self.warm, float(v[3]), float(v[5]))

    def update(self, exceeded: bool) -> None:
        """Fold in this step's outcome of ``g_s > tau_s s c``."""
        v = self.values
        v[3] += 1.0
        if exceeded:
            v[1] += 1.0
            return
        x, streak = float(v[0]), float(v[1])
        if x == self.x_min and streak == 0.0:
            return  # at its floor with nothing to count: x and c stay (most steps)
        if 0.0 < streak <= self.run:
            v[4] += 1.0  # an episode: a run counts once (serially dependent scores cluster)
            if self.warm and not v[5] and implausible(float(v[4]), float(v[3]), self.alpha):
                v[5] = v[3]  # the warm start engages: the calibrated tail does not hold
        eta = self.rate()
        x = x - eta * self.alpha
        if streak <= self.run:
            x += eta * (1.0 - self.alpha) * streak  # the short run, counted now
        x = min(self.x_max, max(self.x_min, x))
        v[0], v[1], v[2] = x, 0.0, math.exp(x)

    def overrule(self) -> None:
        """This step's exceedance, folded in by :meth:`update`, was overruled: a resync
        re-tested the sample against the raw buffer and it is no alarm (the detector's
        module doc, 3.). The step is counted as the non-exceedance it became, so the
        correction counts the test's alarms, not a superset of them. Without this, each
        resync added a phantom exceedance: the step test ran at 0.6-0.7x of its rate on
        feeds with many resyncs (``experiments/feed_pathologies.py``, alpha_s 0.005)."""
        v = self.values
        if v[1] < 1.0:
            return  # nothing pending from this step
        v[1] -= 1.0
        v[3] -= 1.0
        self.update(False)

    def state(self) -> dict[str, float | int]:
        s = {"x": self.x, "streak": self.streak, "n": self.n, "k": self.k, "t0": self.t0}
        if self.guard is not None:
            s["guard"] = self.guard
        return s


#: the warm start engages when the counted exceedances are this improbable under ``alpha``
ENGAGE_P = 1e-3
_LOG_ENGAGE = math.log(1.0 / ENGAGE_P)


def boosted(eta: float, boost: float, warm: float, n: float, t0: float) -> float:
    """``eta max(1, K T_0 / (T_0 + n - t0))`` once engaged at ``t0 > 0``, else ``eta`` (module
    docstring). Plain arithmetic: the compiled online step compiles this same function.

    >>> boosted(0.05, 4.0, 100.0, 50.0, 0.0), boosted(0.05, 4.0, 100.0, 50.0, 50.0)
    (0.05, 0.2)
    """
    if t0 == 0.0:
        return eta
    return eta * max(1.0, boost * warm / (warm + n - t0))


def implausible(k: float, n: float, alpha: float) -> bool:
    """Whether ``k`` exceedances in ``n`` steps are implausible at rate ``alpha``: the
    Chernoff bound ``exp(-n D(k/n || alpha))`` on the binomial tail ``P(X >= k)`` (``D`` the
    Bernoulli Kullback-Leibler divergence) is below :data:`ENGAGE_P`, so the exact tail is
    too. Plain arithmetic: the compiled online step compiles this same function.

    >>> implausible(3.0, 1000.0, 1e-3), implausible(12.0, 1000.0, 1e-3)
    (False, True)
    """
    if n <= 0.0 or k <= n * alpha:
        return False
    a = k / n
    if a >= 1.0:
        d = math.log(1.0 / alpha)
    else:
        d = a * math.log(a / alpha) + (1.0 - a) * math.log((1.0 - a) / (1.0 - alpha))
    return n * d > _LOG_ENGAGE


def implausibly_few(k: float, n: float, alpha: float, p: float = ENGAGE_P) -> bool:
    """Whether ``k`` exceedances in ``n`` steps are implausibly few at rate ``alpha``: the
    Chernoff bound ``exp(-n D(k/n || alpha))`` on the lower binomial tail ``P(X <= k)`` is
    below ``p`` (default :data:`ENGAGE_P`; the mirror of :func:`implausible`).

    >>> implausibly_few(3.0, 1000.0, 5e-3), implausibly_few(16.0, 29000.0, 5e-3)
    (False, True)
    """
    if n <= 0.0 or k >= n * alpha:
        return False
    a = k / n
    d = math.log(1.0 / (1.0 - alpha)) if a <= 0.0 else (
        a * math.log(a / alpha) + (1.0 - a) * math.log((1.0 - a) / (1.0 - alpha))
    )  # fmt: skip
    return n * d > math.log(1.0 / p)


def held_low(correction: AdaptiveThreshold | None, p: float = ENGAGE_P) -> bool:
    """Whether ``correction`` sits at its floor ``c_min < 1`` with implausibly few counted
    episodes for its rate (:func:`implausibly_few` at ``p``): its threshold would come down further
    and the floor stops it, so the test runs below its rate. The calibration window was
    louder than what followed (switches, a start-up transient in it), or the feed went
    quiet. Reported, not corrected: moving the floor would let a quiet stretch leave a
    threshold ordinary noise trips at more than :data:`FLOOR_RATE_RATIO` times its rate."""
    if correction is None or correction.x_min >= 0.0:
        return False
    return correction.x <= correction.x_min and implausibly_few(
        correction.k, correction.n, correction.alpha, p
    )


#: the floor keeps a chi-square(m) test at most this many times its rate (:func:`floor_for`)
FLOOR_RATE_RATIO = 10.0


def floor_for(c_min: float, alpha: float, m: int, guard: float | None = None) -> float:
    """The floor of a test of ``m`` channels at rate ``alpha``: ``c_min``, raised to
    ``guard`` (:func:`guard_for`; without one, its chi-square form, where a chi-square(``m``)
    statistic at that fraction of its ``1 - alpha`` quantile would exceed
    :data:`FLOOR_RATE_RATIO` times ``alpha``). The threshold's floor is a fraction of it, and
    the scores of many channels concentrate about their mean: for ``m`` near 2,000 a
    threshold at 0.9 of the 1e-3 quantile is below the median, more than half of the steps
    would alarm, in runs the correction does not count.

    >>> round(floor_for(0.9, 5e-4, 34), 2), round(floor_for(0.9, 5e-4, 1000), 3)
    (0.9, 0.97)
    """
    if c_min >= 1.0:
        return 1.0
    g = guard_for(alpha, m) if guard is None else guard
    return float(min(1.0, max(c_min, g)))


def guard_for(
    alpha: float, m: int, scores: np.ndarray | None = None, tau: float | None = None
) -> float:
    """The fraction of the calibrated threshold ``tau`` below which the correction may not
    pull it: where a statistic would alarm at :data:`FLOOR_RATE_RATIO` times ``alpha``.

    Without calibration ``scores``, the chi-square form: ``q(1 - 10 alpha) / q(1 - alpha)``,
    ``q`` the chi-square(``m``) quantile, which takes ``tau`` to be the Gaussian quantile.
    With them, the threshold itself: ``max(q(1 - 10 alpha), Q(1 - 10 alpha)) / tau``, ``Q``
    the empirical quantile of the scores ``tau`` came from, never above the chi-square form.
    Why: ``tau`` is a 1e-3 tail from a few hundred scores (a GPD extrapolation, never below the
    exact F value), often 1.3-1.55x the chi-square quantile where the scores' bulk is
    Gaussian (mean near ``m``); the ratio form then put the floor at 0.74-0.79 of an inflated
    ``tau``, above where the feed's own law alarms at ten times its rate, and the step test
    ran at 0.5-0.6x its rate with its correction at the floor
    (``experiments/feed_pathologies.py``: coloured noise, a clipping channel). Where this
    guard is below the ratio form, at the floor it gives neither a chi-square(``m``)
    statistic nor one with the calibration window's law alarms at more than
    ``FLOOR_RATE_RATIO alpha``; heavier calibration tails raise ``Q`` and keep the floor where
    the ratio form had it, no higher (as before this guard).

    >>> g = np.random.default_rng(0).chisquare(8, 500)
    >>> round(guard_for(5e-4, 8), 3), round(guard_for(5e-4, 8, g, 1.5 * 27.87), 3)
    (0.788, 0.525)
    """
    p = min(0.5, FLOOR_RATE_RATIO * alpha)
    q_chi2 = float(stats.chi2.ppf(1.0 - p, m))
    rel = q_chi2 / float(stats.chi2.ppf(1.0 - alpha, m))
    if scores is None or tau is None or not tau > 0.0 or scores.size == 0:
        return rel
    return min(rel, max(q_chi2, float(np.quantile(scores, 1.0 - p))) / tau)


def factor(correction: AdaptiveThreshold | None) -> float:
    """A correction's factor ``c`` (1 where there is none)."""
    return 1.0 if correction is None else correction.c
