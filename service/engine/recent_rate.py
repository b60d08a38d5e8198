"""The recent alarm rate a stream's status reports, and when it is implausible at alpha_s.

A stream keeps an EWMA of its online steps' alarm indicators over about ``W =
:data:`RATE_WINDOW``` = 1000 steps
(``fmguard.runtime.streams.StreamState.recent_alarm_rate``). :func:`recent_rate_p` bounds the
probability of a value that high for alarms at the stated rate; below :data:`RATE_WARNING_P`
the status carries a warning (``fmguard.runtime.streams``), and ``fmguard evaluate`` counts the
steps it would be shown (:func:`warned`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq
from scipy.signal import lfilter

#: the recent alarm rate is reported as a warning when a stream whose alarms came
#: independently at alpha_s would reach it with at most this probability (recent_rate_p)
RATE_WARNING_P = 1e-6
#: the EWMA's window ``W`` (online steps)
RATE_WINDOW = 1000


def recent_rate_p(rate: float, alpha: float, window: int) -> float:
    """A bound on how likely a recent alarm rate this high is for a stream at ``alpha``.

    ``rate`` is the EWMA ``R_k = R_{k-1} + (x_k - R_{k-1}) / W`` of the online steps' alarm
    indicators ``x`` (``recent_alarm_rate`` in a stream's status, ``W = window``), so
    ``W R_k = sum_j w_j x_{k-j}`` with weights ``w_j = (1 - 1/W)^j <= 1`` summing to at most
    ``W``. If the alarms are independent with probability at most ``alpha`` each (the stated
    false-alarm rate, met), then for ``lambda > 0``
    ``E exp(lambda W R) <= exp(alpha sum_j (e^(lambda w_j) - 1)) <= exp(alpha W (e^lambda - 1))``
    (``e^(lambda w) - 1 <= w (e^lambda - 1)`` on ``[0, 1]``), and Markov's inequality at
    ``lambda = ln(rate / alpha)`` gives

        P(R_k >= rate) <= exp(-W (rate ln(rate / alpha) - rate + alpha)),

    the Chernoff bound of a Poisson count of mean ``alpha W``, at any one step, from the
    first online step on. At ``W = 1000`` the bound reaches :data:`RATE_WARNING_P` at
    ``R = 0.0099`` (about ten recent alarms) for ``alpha = 0.001`` and ``R = 0.0208`` (about
    21) for 0.005. What it cannot say is which of the two reasons holds: an attack in progress, or
    plant behaviour the calibration window did not show (a pump switching, a new operating
    point), whose alarms then come in bursts, not independently.

    >>> recent_rate_p(0.0005, 0.001, 1000)
    1.0
    >>> f"{recent_rate_p(0.0100, 0.001, 1000):.1e}", f"{recent_rate_p(0.0210, 0.005, 1000):.1e}"
    ('8.1e-07', '7.3e-07')
    """
    if not rate > alpha > 0:
        return 1.0
    return math.exp(-window * (rate * math.log(rate / alpha) - rate + alpha))


def warning_level(alpha: float, window: int, p: float = RATE_WARNING_P) -> float:
    """The recent rate at which :func:`recent_rate_p` reaches ``p`` (the warning's level).

    >>> round(warning_level(0.001, 1000), 4), round(warning_level(0.005, 1000), 4)
    (0.0099, 0.0208)
    """
    return float(brentq(lambda r: recent_rate_p(r, alpha, window) - p, alpha * (1 + 1e-12), 1.0))


def ewma(alarms: np.ndarray, window: int) -> np.ndarray:
    """The stream's EWMA after each of ``alarms`` (its online steps' indicators, in order),
    from 0: ``R_k = R_{k-1} + (x_k - R_{k-1}) / window``."""
    a = 1.0 / window
    return lfilter([a], [1.0, -(1.0 - a)], np.asarray(alarms, dtype=np.float64))


def warned(alarms: np.ndarray, alpha: float, window: int = RATE_WINDOW) -> np.ndarray:
    """At which of the online steps ``alarms`` the status would carry the warning."""
    return ewma(alarms, window) >= warning_level(alpha, window)
