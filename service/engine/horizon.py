"""The horizon test: each measurement against the forecast made ``h`` steps before it.

Algorithm 1 tests the *one-step* residual ``y~[k] - y_hat[k]``, the forecast made from the
buffer up to ``k - 1``. A forecaster that reads its context afresh every step (TimesFM's
in-context inference, the ``ar`` refit) follows a corruption that is smooth: the Theorem 1
attack on the mass-spring's single sensor moves the measurement by up to 7.6 noise sd over
20 steps, but each step only by what a smooth curve does from one step to the next, the
forecast moves with it, and the one-step residual barely changes (``fmguard reproduce
lti-mitigation``: 3 of 10 trials detected at the default profile's windows). Measured
from the same forecasts, the residual against the forecast made ``h`` steps earlier, from
a context the corruption had not yet reached, carries the whole deviation from the plant's
own evolution over those ``h`` steps: 18-20 of 20 trials for ``h`` of 10 to 20, against 2
for ``h = 1`` (forecaster ``ar``, raw context, a chi-square threshold at 0.1 %).

The statistic, per online step ``k``::

    r_h[k] = (y_hat[k] - y_hat[k | k - h]) + clip(y~[k] - y_hat[k], +-3 sd),
    g_h[k] = r_h' sigma_h^-1 r_h,

``y_hat[k | k - h]`` the ``h``-th value of the multi-step forecast made at step ``k - h + 1``
from the buffer up to ``k - h`` (the forecaster is asked for ``h`` values instead of one:
the same call, :func:`fmguard.engine.step_batch`), ``y_hat[k]`` this step's one-step
forecast. The first term is the *revision*: how far the forecaster's view of sample ``k``
moved in ``h - 1`` steps, which a smooth corruption moves and a bad sample at ``k`` does not;
the second is the one-step residual, each channel clipped at 3 of its calibrated sd
(:data:`fmguard.engine.detector.HORIZON_CLIP`), so that the test keeps the part of the
current sample's deviation a smooth corruption has (a few sd) and leaves a single spike to
the step test. Unclipped, ``r_h`` is the plain ``h``-step residual ``y~[k] - y_hat[k | k - h]``;
measured on the stirred-tank reactor (10 minutes, seed 11), its alarms were single-sample
flow-meter spikes of 7-10 sd that the step test's heavier calibrated tail let through (15 of
15 once held channels were left out, below); clipped: none, and the same detections in
``fmguard reproduce`` (178 of 180 trials over three seeds). The revision is bounded too,
per channel at 20 robust sd (1.4826 MAD) of calibration's revisions
(:func:`fmguard.engine.detector.revision_bound`, since the night of 2026-12-24): a
multi-step forecast from a context that holds a jump the one-step tests let pass
extrapolates it (an energy counter modulo 1,000 wraps every 200 samples, its wraps in
calibration's tail, and 16 samples after a wrap the revision was 24,000 to 191,000: the
test at its cap and the stream at 2.74x alpha_s, ``experiments/feed_pathologies.py`` at
seed 6; 0.8x with the bound), where a smooth corruption moves it by a few sd. ``sigma_h``
and the threshold come from the unbounded calibration revisions (bounded, a channel whose
calibration held such jumps got the variance of its quiet revisions, and each wrap then
scored at the bound: 168 alarms instead of 93). ``sigma_h`` is the shrunk
(Ledoit-Wolf) covariance of calibration's ``r_h``. The alarm is ``g_h > tau_h s_h c_h``, with
``tau_h`` the empirical threshold of the cross-fitted calibration scores at the test's share
of ``alpha_s`` (conformal or GPD, never below the ``exact`` F value, as the step test), ``s_h``
its own local scale (:mod:`.scale`) and ``c_h`` its own online correction (:mod:`.adaptive`).

Held channels are left out: a channel that repeats its previous value exactly on more than
half of calibration's samples (:data:`fmguard.engine.detector.HELD_FRACTION`: a
sample-and-hold analyser, report by exception, counts) is piecewise constant, and a
multi-step forecast from a context that ends in one of its jumps extrapolates the jump (on
the stirred-tank reactor 39 of 41 alarms over 10 minutes came ``h`` samples after an update
of its 2 s sample-and-hold analyser). With no channel left the test is off, with the reason.

Guarantee: ``P(g_h > tau_h) <= alpha_h`` where an online ``h``-step score is exchangeable
with the calibration ones (the conformal argument is marginal, per step); the online
correction bounds the rate over any counted steps whatever the sequence (:mod:`.adaptive`).
An alarm puts the forecast in the protected buffer like any alarm; it does not block a
resynchronisation (it depends on the buffer the forecasts came from), so a nominal run ends
as the step test's does.

Abrupt events: a step in the plant (a valve jump, a load switch) is reported by the one-step
tests at once, and every ``h``-step forecast made before it is wrong for the next ``h``
samples. So the test is quiet for ``h`` samples after any sample the ``step`` or ``cusum``
test fired on (it has nothing to add there: the event is already reported); measured over 10
minutes (``fmguard evaluate``, 2 trials, alpha_s = 0.001) this took its alarms on the
stirred-tank reactor from 106 to 74, on ``water`` from 69 to 13, on the PMU-grade grid from 39
to 27, and changed no detection of ``fmguard reproduce``.

In the default profile (since 2026-12-24; ``tests`` without ``"horizon"`` turns it off), its
share ``0.1 alpha_s`` (``step``'s went from 0.6 to 0.5, so the union stays ``alpha_s``).
Consecutive ``r_h`` share ``h - 1`` steps, so the calibration window holds about ``T_c / h``
independent values: the test is off where ``T_c <= h m`` (fewer than the channels; the
paper's windows, ``T_c`` = 20 and 200), with the reason. Over an attack-free hour (1 trial
each, ``experiments/evaluate-60min.md``, forecaster ``ar``) it alarmed at 1.2-1.8x its share
on ``ieee14-realistic``, ``ieee14-pmu``, ``quadtank``, ``thermal`` and ``water`` and 3.2x on
the stirred-tank reactor at alpha_s = 0.001 (0.7-1.5x at 0.005), every plant's total inside
[0.5, 2] x alpha_s (0.71-1.77x and 0.58-1.55x). As first built, with the plain ``h``-step
residual and no held channels left out, it ran at 8.1x its share on the reactor (2.69x in
all).

Leakage, stated: a corruption whose deviation from the plant's free evolution over ``h``
steps stays within the ``h``-step forecast noise is not seen; one slower than the local
scale's half-life raises ``s_h`` and is absorbed, as for the step test; an attacker who
makes the one-step tests fire every ``h`` samples keeps this test quiet (and is reported by
them).

The local scale's half-life is ``horizon_halflife``, by default twice the step test's
(:data:`fmguard.engine.detector.HORIZON_HALFLIFE_FACTOR`; since 2026-12-24): consecutive
``g_h`` share ``h - 1`` steps, so the same half-life averages about ``h`` times fewer
independent scores, and a smooth attack that holds ``g_h`` near its threshold raised the
shorter one within its own length. Measured (forecaster ``ar``, ``fmguard reproduce
ieee14-stealthy``, 10 trials a seed): with the step's half-life (136 steps on the grid)
9, 9 and 10 trials detected at seeds 0-2, the missed trial at seed 0 peaking at 0.93 of its
threshold while ``s_h`` climbed 1.04 -> 1.41 in the attack's 51 steps; with twice it 10, 10
and 10 (200 and 600 steps: the same); at seeds 4 and 5 9 and 9 with either (the missed
trial's ``g_h`` peaks at 0.83 of its threshold, ``s_h`` at 1.02-1.12: within the noise).
Nominal rates moved by at most 0.06x (``fmguard evaluate`` over 3 minutes and the hour, the
plant variants, ``experiments/univariate.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from .adaptive import AdaptiveThreshold, factor
from .scale import LocalScale

#: the length of :meth:`HorizonTest.pack` (the compiled online step reads its entries)
N_HORIZON_PARAMS = 12


class FarForecasts:
    """The ``h``-step forecasts waiting for their sample: a ring indexed by target step.

    >>> far = FarForecasts(h=3, m=1)
    >>> far.put(5, np.array([1.5]))           # made at step 3, for sample 5
    >>> far.get(5), far.get(4)
    (array([1.5]), None)
    """

    def __init__(self, h: int, m: int) -> None:
        if h < 2:
            raise ValueError(f"a horizon test needs h >= 2, got {h}")
        self.h = int(h)
        self.values = np.full((self.h, m), np.nan)
        self.target = np.full(self.h, -1, dtype=np.int64)

    def put(self, target: int, forecast: np.ndarray) -> None:
        """Keep ``forecast``, the forecast of sample ``target``."""
        i = target % self.h
        self.values[i] = forecast
        self.target[i] = target

    def get(self, k: int) -> np.ndarray | None:
        """The forecast of sample ``k`` made ``h`` steps before it, or None (none was made:
        warmup, a restart, a forecast that was not finite)."""
        i = k % self.h
        return self.values[i] if self.target[i] == k else None

    def state(self, arr) -> dict[str, Any]:
        return {"values": arr(self.values), "target": arr(self.target)}

    def load(self, s: dict[str, Any], load) -> None:
        values, target = load(s["values"]), load(s["target"], np.int64)
        if values.shape == self.values.shape and target.shape == self.target.shape:
            self.values, self.target = values, target


@njit(cache=True)
def horizon_statistic(
    y: np.ndarray, y_hat: np.ndarray, far: np.ndarray, idx: np.ndarray, clip: np.ndarray,
    inv: np.ndarray, r: np.ndarray,
) -> float:  # fmt: skip
    """``g_h = r_h' sigma_h^-1 r_h`` on channels ``idx``: ``r_h`` the revision
    ``y_hat - far`` clipped at ``clip[m + i]`` plus the one-step residual ``y - y_hat``
    clipped at ``clip[i]`` (``clip`` holds both, ``2 m`` values; into ``r``), the quadratic
    form summed in index order (one compiled pass, shared by the Python path and
    :func:`fmguard.engine.online_tests.online_step`, so both agree bit for bit)."""
    n = idx.shape[0]
    m = clip.shape[0] // 2
    for a in range(n):
        i = idx[a]
        e = y[i] - y_hat[i]
        c = clip[i]
        if e > c:
            e = c
        elif e < -c:
            e = -c
        d = y_hat[i] - far[i]
        c = clip[m + i]
        if d > c:
            d = c
        elif d < -c:
            d = -c
        r[a] = d + e
    g = 0.0
    for a in range(n):
        s = 0.0
        for b in range(n):
            s += inv[a, b] * r[b]
        g += r[a] * s
    return g


class HorizonTest:
    """``g_h > tau_h s_h c_h`` (module docstring): :meth:`statistic`, then :meth:`update`,
    per online step."""

    def __init__(
        self,
        inv: np.ndarray,
        tau: float,
        h: int,
        clip: np.ndarray,
        scale: LocalScale | None = None,
        adaptive: AdaptiveThreshold | None = None,
        channels: np.ndarray | None = None,
    ) -> None:
        self.inv = np.ascontiguousarray(inv, dtype=np.float64)
        #: the channels tested, by index (``channels``; None: every channel)
        n = self.inv.shape[0]
        self.idx = (
            np.arange(n, dtype=np.int64) if channels is None else np.asarray(channels, np.int64)
        )
        self._r = np.zeros(self.idx.shape[0])  # scratch
        self.tau = float(tau)
        self.h = int(h)
        #: per channel, the bound of the one-step residual's part of ``r_h``, then of the
        #: revision's (module docstring): ``2 m`` values, ``m`` the stream's channels
        self.clip = np.asarray(clip, dtype=np.float64)
        self.scale = scale
        self.adaptive = adaptive
        #: ``[quiet]``: samples left whose ``h``-step forecast predates an event a one-step
        #: test reported (an int64 array the compiled online step updates in place)
        self.values = np.zeros(1, dtype=np.int64)
        #: ``[g_h]``, the newest statistic (NaN before the first), likewise
        self.gv = np.full(1, np.nan)

    @property
    def g(self) -> float | None:
        """The newest ``g_h`` (None before the first)."""
        g = float(self.gv[0])
        return None if g != g else g

    @property
    def quiet(self) -> int:
        return int(self.values[0])

    @quiet.setter
    def quiet(self, value: int) -> None:
        self.values[0] = int(value)

    def statistic(self, y: np.ndarray, y_hat: np.ndarray, far: np.ndarray) -> float:
        """``g_h = r_h' sigma_h^-1 r_h`` on the tested channels, ``r_h`` the revision
        ``y_hat - far`` plus the one-step residual ``y - y_hat`` clipped (module docstring)."""
        return horizon_statistic(y, y_hat, far, self.idx, self.clip, self.inv, self._r)

    def update(self, g: float, reported: bool = False) -> bool:
        """Test ``g_h`` and fold it in; ``reported``: a one-step test fired on this sample
        (the forecasts of this and the next ``h - 1`` samples were made before it: the test
        is quiet for them, module docstring)."""
        self.gv[0] = g
        v = self.values
        if reported:
            v[0] = self.h
        if v[0] > 0:
            v[0] -= 1
            return False
        s = 1.0 if self.scale is None else self.scale.s
        alarm = g > self.tau * s * factor(self.adaptive)
        if self.adaptive is not None:
            self.adaptive.update(alarm)
        if self.scale is not None:
            self.scale.update(g)
        return alarm

    def pack(self) -> np.ndarray:
        """The compiled online step's ``hz_p``: ``(tau, g_bar, lam, alpha, eta, log c_max, run,
        K, T_0, h, scale tau, log c_min)`` (:func:`fmguard.engine.online_tests.online_step`;
        scale and correction both present)."""
        sc, a = self.scale, self.adaptive
        assert sc is not None and a is not None
        p = np.array([self.tau, sc.g_bar, sc.lam, a.alpha, a.eta, a.x_max, a.run, a.boost,
                      a.warm, self.h, sc.tau, a.x_min])  # fmt: skip
        assert p.size == N_HORIZON_PARAMS
        return p

    def state(self, arr) -> dict[str, Any]:
        s: dict[str, Any] = {
            "inv": arr(self.inv),
            "tau": self.tau,
            "quiet": self.quiet,
            "clip": arr(self.clip),
            "channels": arr(self.idx),
        }
        if self.scale is not None:
            s["scale"] = self.scale.state()
        if self.adaptive is not None:
            s["adaptive"] = self.adaptive.state()
        return s
