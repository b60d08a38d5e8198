"""A local scale for the upper-tail tests: heteroscedastic feeds without lock-in.

Real feeds change their noise level (volatility clusters of prices, busy and quiet hours of
a server, a grid whose load noise grows). Against a fixed ``sigma_hat`` every loud period is
one long alarm (measured with ``experiments/univariate.py``, twelve kinds of field-like
series at ``alpha_s = 0.005``: 3.1 % of online steps pooled and a run of 411 without the
scale, 0.70 % and a longest run of 11 with it; a GARCH-like price alone went 10.5 % to
2.2 %). The covariance tracker follows the level over ``track_halflife`` (thousands of
steps) on non-alarmed residuals only, so it cannot catch up with a regime that alarms.

The upper-tail tests (``step``, ``cusum``) therefore divide ``g_s`` by a local scale

    e[k] = min(g_s[k], tau_s s[k]) / g_bar,      s[k] = max(1, s[k-1] + lam (e[k-1] - s[k-1])),

``g_bar`` the mean of the clipped cross-fitted calibration scores (so ``E e = 1`` on data
like the calibration window) and ``lam = 1 - 2^(-1/h)``, ``h`` the half-life in steps: an
exponentially weighted mean of ``e`` held at 1 or above at every step, so a quiet stretch
does not leave it low and slow to follow the next loud one. ``s`` uses
only past steps (the current sample cannot hide itself), every step counts (alarmed ones
too: a loud regime is absorbed instead of locking the stream in), and each contribution is
clipped at the step's threshold ``tau_s s`` (one spike moves ``s`` by at most
``lam tau_s s / g_bar``; a loud regime raises the clip with the scale, so ``s`` converges to
the regime's level instead of stopping short of it).

Guarantee, stated: ``s >= 1`` so ``g_s / s <= g_s``; the step test's nominal alarm rate on
data exchangeable with the calibration window stays at most its share of ``alpha_s``
(the normalised test is more conservative, never less). The lower tests (frozen sensors,
vanished noise) keep the raw ``g_s`` against calibration: a quiet period is never explained
away.

Leakage, stated: an attacker who raises the residual energy by a factor ``c`` is flagged at
the onset and absorbed after about ``h log2(c)`` steps if nothing else fires (a bias or
replay stays visible to the buffer-independent tests; a noise-injection attack that grows
more slowly than ``h`` is not seen by ``step``/``cusum``). Measured with ``ar`` on the
paper's IEEE-14 Theorem 2 attack (``fmguard reproduce``, 10 trials, the paper's short
windows): detected in 6 of 10 trials with the scale, 9 of 10 without it, since the attack's
own elevated ``g_s`` raises ``s`` during its 51 steps; a dead band that held ``s`` at 1
through nominal fluctuations kept 9 of 10 but let the thermal plant's setpoint changes run
at 3x its nominal rate (1.5x without). ``scale_halflife=0`` turns the normalisation off.
"""

from __future__ import annotations

import numpy as np

from .slots import Slot


class LocalScale:
    """``s`` of the module docstring; :meth:`update` after each online step.

    >>> ls = LocalScale(g_bar=1.0, tau=10.0, halflife=1.0)
    >>> ls.s, ls.update(5.0), ls.s
    (1.0, None, 3.0)
    """

    def __init__(self, g_bar: float, tau: float, halflife: float, ewma: float = 1.0) -> None:
        self.g_bar = float(g_bar)
        self.tau = float(tau)
        self.halflife = float(halflife)
        self.lam = 1.0 - 2.0 ** (-1.0 / halflife)
        #: ``[ewma]``, a float64 array the compiled online step updates in place
        #: (:mod:`.online_tests`)
        self.values = np.array([float(ewma)])

    ewma = Slot(0)
    s = Slot(0, doc="The scale for the current step (from past steps only), at least 1.")

    @classmethod
    def from_scores(cls, scores: np.ndarray, tau: float, halflife: float) -> LocalScale:
        """``g_bar`` = mean of the calibration scores clipped at ``tau``."""
        g_bar = float(np.mean(np.minimum(np.asarray(scores, dtype=np.float64), tau)))
        return cls(max(g_bar, 1e-300), tau, halflife)

    def state(self) -> dict[str, float]:
        """What a snapshot keeps (:meth:`from_state` reads it back)."""
        return {"g_bar": self.g_bar, "tau": self.tau, "ewma": self.ewma}

    @classmethod
    def from_state(cls, s: dict[str, float], halflife: float) -> LocalScale:
        """A scale from :meth:`state`, its half-life from the configuration."""
        return cls(s["g_bar"], s["tau"], halflife, s["ewma"])

    def update(self, g: float) -> None:
        """Fold in this step's ``g_s`` (clipped at ``tau s``) for the next step's scale."""
        ewma = float(self.values[0])
        e = min(g, self.tau * ewma) / self.g_bar
        self.values[0] = max(1.0, ewma + self.lam * (e - ewma))
