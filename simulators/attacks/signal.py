"""Signal-level attacks on the measurement stream, vectorised over trials and time.

Each attack maps the true outputs ``Y`` [..., N, m] (time on the second-to-last axis, any
leading trial axes) to what the operator receives, from the attack start ``k_a`` (0-based) to
``k_end`` (exclusive; ``None``: the end of the run); samples before ``k_a`` are untouched. Sizes
are in units of each channel's sensor-noise standard deviation ``noise_sd`` [m], and rates in
noise sd per second (``dt`` seconds per sample), so one parameter means the same on every
plant.

Every attack has ``apply(Y, k_a, k_end=None, *, noise_sd, dt, rng=None) -> (Y_tilde,
delivered)``: ``Y_tilde`` a new array (``Y`` is not modified) and ``delivered`` a boolean
[..., N] mask, False where the sample never reaches the operator (only :class:`Missing` drops
samples; the evaluation passes those steps to ``step_batch`` as ``None``).
``block(Y, k_a, k_end, lo, hi, ...)`` returns steps ``lo..hi-1`` only, bit for bit what
``apply`` gives there when the blocks are taken in time order, so a long run is attacked
chunk by chunk.

===========  =====================================================================
Bias         y~ = y + size * sd on ``channels`` (default: all)
Ramp         y~ = y + min(slope * (k - k_a + 1) * dt, cap) * sd on ``channels``
Replay       y~[k] = y[k_a - W + (k - k_a) mod W]: the previous W samples in a loop (eq. 6
             with kappa_0 = k_a - W, kappa_1 = k_a - 1)
Freeze       y~[k] = y[k_a - 1] on every channel (a stuck sensor set)
Smooth       noise removal: y~[k] = mean(y[k - window + 1 .. k]), trailing moving average
Scale        y~ = y_0 + factor * (y - y_0), y_0 the mean of the W samples before k_a
             (the operating point the attacker sees)
Missing      a ``fraction`` of the samples in the window are not delivered (random, ``rng``)
===========  =====================================================================

>>> import numpy as np
>>> Y = np.zeros((6, 2))
>>> Y_t, ok = Bias(size=2.0, channels=(1,)).apply(Y, 3, noise_sd=np.array([1.0, 0.5]), dt=1.0)
>>> Y_t[:, 1].tolist(), bool(ok.all())
([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..base import SimulatorError


def _window(N: int, k_a: int, k_end: int | None) -> tuple[int, int]:
    stop = N if k_end is None else k_end
    if not 0 <= k_a < stop <= N:
        raise SimulatorError(f"need 0 <= k_a < k_end <= N, got k_a={k_a}, k_end={k_end}, N={N}")
    return k_a, stop


def _prepare(Y, noise_sd) -> tuple[np.ndarray, np.ndarray]:
    Y = np.asarray(Y, dtype=np.float64)
    if Y.ndim < 2:
        raise SimulatorError(f"Y must be [..., N, m], got shape {Y.shape}")
    sd = np.broadcast_to(np.asarray(noise_sd, dtype=np.float64), (Y.shape[-1],))
    if not np.all(np.isfinite(sd)) or np.any(sd < 0):
        raise SimulatorError("noise_sd must be finite and >= 0")
    return Y, sd


def _channels(channels: tuple[int, ...] | None, m: int) -> np.ndarray:
    if channels is None:
        return np.arange(m)
    idx = np.asarray(channels, dtype=int)
    if idx.size == 0 or idx.min() < -m or idx.max() >= m:
        raise SimulatorError(f"channels {channels} outside the {m} channels")
    return idx


class SignalAttack:
    """Base: subclasses define :meth:`corrupt` on the attack window (module docstring)."""

    name = "signal"

    def apply(
        self,
        Y,
        k_a: int,
        k_end: int | None = None,
        *,
        noise_sd,
        dt: float,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The whole run: ``(Y_tilde [..., N, m], delivered [..., N])``."""
        return self.block(Y, k_a, k_end, 0, np.shape(Y)[-2], noise_sd=noise_sd, dt=dt, rng=rng)

    def block(
        self,
        Y,
        k_a: int,
        k_end: int | None,
        lo: int,
        hi: int,
        *,
        noise_sd,
        dt: float,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Steps ``lo..hi-1`` only: ``(Y_tilde[..., lo:hi, :], delivered[..., lo:hi])``.

        Consecutive blocks give the same values as one :meth:`apply` (the random draws of
        :class:`Missing` are made in time order), so a long run never holds a whole attacked
        copy of ``Y`` in memory.
        """
        Y, sd = _prepare(Y, noise_sd)
        if dt <= 0:
            raise SimulatorError(f"dt must be > 0, got {dt}")
        a, b = _window(Y.shape[-2], k_a, k_end)
        if not 0 <= lo < hi <= Y.shape[-2]:
            raise SimulatorError(f"need 0 <= lo < hi <= N, got lo={lo}, hi={hi}")
        out = Y[..., lo:hi, :].copy()
        delivered = np.ones(out.shape[:-1], dtype=bool)
        s0, s1 = max(lo, a), min(hi, b)
        if s0 < s1:
            part, ok = out[..., s0 - lo : s1 - lo, :], delivered[..., s0 - lo : s1 - lo]
            self.corrupt(Y, part, ok, a, s0, s1, sd, dt, rng)
        return out, delivered

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        """Write y~[s0..s1-1] into ``out`` (and ``delivered``), the attack having started at
        ``a``; ``Y`` is the whole true record (read only)."""
        raise NotImplementedError


@dataclass(frozen=True)
class Bias(SignalAttack):
    """A constant offset of ``size`` noise sd on ``channels`` (None: all)."""

    size: float = 5.0
    channels: tuple[int, ...] | None = None
    name = "bias"

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        idx = _channels(self.channels, Y.shape[-1])
        # y~ = y + size * sd
        out[..., idx] += self.size * sd[idx]


@dataclass(frozen=True)
class Ramp(SignalAttack):
    """An offset growing by ``slope`` noise sd per second up to ``cap`` noise sd."""

    slope: float = 0.5
    cap: float = 10.0
    channels: tuple[int, ...] | None = None
    name = "ramp"

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        idx = _channels(self.channels, Y.shape[-1])
        # offset[k] = min(slope * (k - k_a + 1) dt, cap) sd: nonzero from k_a on
        t = (np.arange(s0, s1) - a + 1) * dt
        out[..., idx] += np.minimum(self.slope * t, self.cap)[:, None] * sd[idx]


@dataclass(frozen=True)
class Replay(SignalAttack):
    """The ``W`` samples before k_a replayed in a loop (eq. 6)."""

    W: int = 11
    name = "replay"

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        if not 1 <= self.W <= a:
            raise SimulatorError(f"replay needs 1 <= W <= k_a, got W={self.W}, k_a={a}")
        # y~[k] = y[kappa_0 + (k - k_a) mod W], kappa_0 = k_a - W
        src = a - self.W + (np.arange(s0, s1) - a) % self.W
        out[...] = Y[..., src, :]


@dataclass(frozen=True)
class Freeze(SignalAttack):
    """Every channel holds its last value before the attack, y[k_a - 1]."""

    name = "freeze"

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        if a < 1:
            raise SimulatorError("freeze needs k_a >= 1 (a value to hold)")
        out[...] = Y[..., a - 1 : a, :]


@dataclass(frozen=True)
class Smooth(SignalAttack):
    """Noise removal: a trailing moving average of the true y over ``window`` samples."""

    window: int = 5
    name = "smooth"

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        w = self.window
        if not 1 <= w <= a + 1:
            raise SimulatorError(f"smooth needs 1 <= window <= k_a + 1, got {w}")
        # y~[k] = (1/w) sum_{j=0}^{w-1} y[k - j]; each window summed on its own (not by a running
        # sum), so a block gives bit-for-bit the values of the whole run
        win = sliding_window_view(Y[..., s0 - w + 1 : s1, :], w, axis=-2)
        out[...] = win.mean(axis=-1)


@dataclass(frozen=True)
class Scale(SignalAttack):
    """y~ = y_0 + factor (y - y_0), y_0 the mean of the ``W`` samples before k_a."""

    factor: float = 1.2
    W: int = 50
    name = "scale"

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        W = min(self.W, a)
        if W < 1:
            raise SimulatorError("scale needs k_a >= 1 (an operating point)")
        y0 = Y[..., a - W : a, :].mean(axis=-2, keepdims=True)
        out[...] = y0 + self.factor * (out - y0)


@dataclass(frozen=True)
class Missing(SignalAttack):
    """A ``fraction`` of the window's samples are not delivered (drawn from ``rng``)."""

    fraction: float = 0.2
    name = "missing"

    def corrupt(self, Y, out, delivered, a, s0, s1, sd, dt, rng) -> None:
        if not 0 <= self.fraction <= 1:
            raise SimulatorError(f"fraction must be in [0, 1], got {self.fraction}")
        rng = np.random.default_rng() if rng is None else rng
        # drawn in time order (time axis first), so consecutive blocks equal one apply
        u = np.moveaxis(rng.random((s1 - s0,) + delivered.shape[:-1]), 0, -1)
        delivered[...] = u >= self.fraction


__all__ = ["Bias", "Freeze", "Missing", "Ramp", "Replay", "Scale", "SignalAttack", "Smooth"]
