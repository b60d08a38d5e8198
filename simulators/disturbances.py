"""Vectorised disturbance and sensor-noise generators shared by the realistic plants.

Every generator draws a whole block of samples at once from a numpy ``Generator``; the plants
(:mod:`.realistic`, :mod:`.quadtank`, :mod:`.thermal`) call them block by block through
:class:`BlockStream`, so that ``step()`` one sample at a time and ``simulate(N)`` give the same
trajectory for the same seed, and so that each disturbance has its own random stream (turning
one feature off leaves the others' samples unchanged).

Models (all standard; the parameterisations are ours):

- **Ornstein-Uhlenbeck** (OU) process du = -u/tau dt + sigma sqrt(2/tau) dW, sampled exactly:

      u[k+1] = a u[k] + sigma sqrt(1 - a^2) e[k],   a = exp(-dt/tau),  e[k] ~ N(0, 1)

  stationary variance sigma^2, autocorrelation exp(-|lag| dt / tau) (Uhlenbeck and Ornstein,
  Phys. Rev. 36, 1930). Started from a stationary draw, it is stationary from the first sample.
- **Student-t sensor noise** with ``dof`` > 2 degrees of freedom, scaled to standard deviation
  ``sd``: v = sd sqrt((dof - 2)/dof) t, excess kurtosis 6/(dof - 4) for dof > 4 (infinite for
  2 < dof <= 4). ``dof=None`` gives Gaussian noise.
- **Quantisation** to a grid of step q: Q(y) = q round(y / q) (adds ~q/sqrt(12) of noise when
  q is small against the noise sd).
- **Bad-data spikes**: each sample of each channel independently, with probability ``p``, gets
  +-``size`` added (random sign).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.signal import lfilter

from .base import Plant, SimulatorError

C = TypeVar("C", bound=BaseModel)

#: samples per disturbance block (fixed: changing it changes every realistic trajectory)
BLOCK = 4096


def ou_coefficients(tau: float, dt: float) -> tuple[float, float]:
    """(a, b) of the exact OU recursion u[k+1] = a u[k] + b sigma e[k]: a = exp(-dt/tau),
    b = sqrt(1 - a^2)."""
    if tau <= 0 or dt <= 0:
        raise SimulatorError(f"tau and dt must be > 0, got tau={tau}, dt={dt}")
    a = float(np.exp(-dt / tau))
    return a, float(np.sqrt(1.0 - a * a))


def ou_block(
    rng: np.random.Generator,
    n: int,
    sigma: np.ndarray,
    tau: float,
    dt: float,
    u_prev: np.ndarray | None = None,
) -> np.ndarray:
    """n samples [n, d] of d independent OU processes with stationary sd ``sigma`` [d].

    ``u_prev`` is the sample before the block (``None``: a stationary draw, so the block is
    stationary from its first sample). Exact discretisation (module docstring), filtered with
    ``scipy.signal.lfilter`` instead of a Python loop.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    a, b = ou_coefficients(tau, dt)
    if u_prev is None:
        u_prev = sigma * rng.standard_normal(sigma.shape)
    e = rng.standard_normal((n,) + sigma.shape)
    # u[k] = a u[k-1] + b sigma e[k], with u[-1] = u_prev
    zi = (a * np.asarray(u_prev, dtype=np.float64))[None, ...]
    u, _ = lfilter([1.0], [1.0, -a], b * sigma * e, axis=0, zi=zi)
    return u


def sensor_noise(rng: np.random.Generator, n: int, sd: np.ndarray, dof: float | None) -> np.ndarray:
    """n samples [n, m] of zero-mean noise with per-channel sd ``sd`` [m]: Gaussian when
    ``dof`` is ``None``, else Student-t with ``dof`` (> 2) scaled to the same sd."""
    sd = np.asarray(sd, dtype=np.float64)
    if dof is None:
        return sd * rng.standard_normal((n,) + sd.shape)
    if dof <= 2:
        raise SimulatorError(f"Student-t dof must be > 2 for a finite sd, got {dof}")
    # Var(t_dof) = dof / (dof - 2)
    return sd * np.sqrt((dof - 2.0) / dof) * rng.standard_t(dof, (n,) + sd.shape)


def quantise(y: np.ndarray, step: np.ndarray | float) -> np.ndarray:
    """Q(y) = q round(y / q) per channel; a step of 0 leaves that channel unquantised."""
    step = np.broadcast_to(np.asarray(step, dtype=np.float64), np.shape(y)[-1:])
    if np.any(step < 0):
        raise SimulatorError("quantisation steps must be >= 0")
    on = step > 0
    if not on.any():
        return y
    q = np.where(on, step, 1.0)
    return np.where(on, q * np.round(y / q), y)


def spikes(
    rng: np.random.Generator, n: int, m: int, p: float, size: np.ndarray | float
) -> np.ndarray:
    """Bad-data spikes [n, m]: each entry is +-``size`` (per channel) with probability ``p``,
    else 0."""
    if not 0.0 <= p <= 1.0:
        raise SimulatorError(f"spike probability must lie in [0, 1], got {p}")
    hit = rng.random((n, m)) < p
    sign = np.where(rng.random((n, m)) < 0.5, -1.0, 1.0)
    return np.where(hit, sign * np.broadcast_to(size, (m,)), 0.0)


def poisson_events(rng: np.random.Generator, n: int, rate: float, dt: float) -> np.ndarray:
    """Event indicators [n] of a Poisson process of ``rate`` [1/s] sampled at dt (at most one
    event per sample: Bernoulli with p = 1 - exp(-rate dt))."""
    if rate < 0:
        raise SimulatorError(f"event rate must be >= 0, got {rate}")
    return rng.random(n) < -np.expm1(-rate * dt)


def switched_loads(
    rng: np.random.Generator, n: int, switch: np.ndarray, rate: float, dt: float, size: float
) -> tuple[np.ndarray, np.ndarray]:
    """Loads switched on and off [n, L], centred (``+-size/2``), and the switches after the
    block: events arrive as one Poisson process of ``rate`` [1/s] over all ``L`` loads, each
    toggling the switch of a uniformly drawn load (``switch``: their states before the
    block)."""
    nl = switch.size
    events = poisson_events(rng, n, rate, dt)
    which = rng.integers(0, nl, n)
    toggles = np.zeros((n, nl), dtype=np.int64)
    toggles[np.flatnonzero(events), which[events]] = 1
    on = switch ^ (np.cumsum(toggles, axis=0) % 2).astype(bool)
    return size * (on - 0.5), on[-1]


class GridLoads:
    """The grids' load model (:mod:`.realistic`, :mod:`.machines`): each of ``L`` loads
    fluctuates as an OU process of sd ``sd`` [L] and switches a step on and off
    (:func:`switched_loads`), and all drift together as ``1 + A sin(2 pi t / T_d + phi)``.
    The config ``c`` carries ``load_ou``, ``load_tau``, ``load_steps``, ``step_rate``,
    ``step_size``, ``drift``, ``drift_amplitude``, ``drift_period`` and ``dt``; the drift
    phase and the first switch states are drawn from ``init``, in that order, and each
    block's draws come from the plant's streams ``ou_stream`` and ``step_stream``."""

    def __init__(
        self, sd: np.ndarray, init: np.random.Generator, ou_stream: int, step_stream: int
    ) -> None:
        self.sd = sd
        self.drift_phase = init.uniform(0.0, 2.0 * np.pi)
        self.switch = init.random(sd.size) < 0.5
        self.u_last: np.ndarray | None = None
        self._ou, self._steps = ou_stream, step_stream

    def drift(self, c: Any, t: np.ndarray) -> np.ndarray:
        """The drift factor at times ``t`` [s] (ones where ``c.drift`` is off)."""
        if not c.drift:
            return np.ones(t.size)
        return 1.0 + c.drift_amplitude * np.sin(2 * np.pi * t / c.drift_period + self.drift_phase)

    def deviations(self, c: Any, entropy: int, blk: int, n: int) -> np.ndarray:
        """Block ``blk``'s fluctuations and switched steps of every load [n, L] (added to the
        loads; the OU state and the switches carry over to the next block)."""
        dload = np.zeros((n, self.sd.size))
        if c.load_ou:
            u = ou_block(
                block_rng(entropy, self._ou, blk), n, self.sd, c.load_tau, c.dt, self.u_last
            )
            self.u_last = u[-1]
            dload += u
        if c.load_steps:
            steps, self.switch = switched_loads(
                block_rng(entropy, self._steps, blk), n, self.switch, c.step_rate, c.dt,
                c.step_size,
            )  # fmt: skip
            dload += steps
        return dload


class BlockStream:
    """Samples of a sequential random source, drawn in blocks of :data:`BLOCK`.

    ``draw(b)`` returns block b as a tuple of arrays with :data:`BLOCK` rows; it is called
    once per block, in order (so it may carry state such as the last OU sample). ``take(j, n)``
    returns rows j..j+n-1 of each array. Reads must not go backwards: blocks before the one
    holding j are dropped, keeping memory bounded on hour-long runs.
    """

    def __init__(self, draw: Callable[[int], tuple[np.ndarray, ...]]) -> None:
        self.draw = draw
        self.blocks: dict[int, tuple[np.ndarray, ...]] = {}
        self.next_block = 0

    def take(self, j: int, n: int) -> tuple[np.ndarray, ...]:
        b0, b1 = j // BLOCK, (j + n - 1) // BLOCK
        if b0 < min(self.blocks, default=b0):
            raise SimulatorError("BlockStream reads must not go backwards")
        while self.next_block <= b1:
            self.blocks[self.next_block] = self.draw(self.next_block)
            self.next_block += 1
        for b in [b for b in self.blocks if b < b0]:
            del self.blocks[b]
        parts = [self.blocks[b] for b in range(b0, b1 + 1)]
        lo = j - b0 * BLOCK
        return tuple(np.concatenate(cols, axis=0)[lo : lo + n] for cols in zip(*parts, strict=True))


class SensorConfig(BaseModel):
    """The realistic sensor features every block plant shares (its config subclasses this):
    Student-t noise, quantisation, rare bad-data spikes."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    heavy_tails: bool = Field(True, description="Student-t sensor noise (else Gaussian).")
    noise_dof: float = Field(5.0, gt=2, description="Student-t degrees of freedom.")
    quantise: bool = Field(True, description="quantise the outputs.")
    spikes: bool = Field(True, description="rare bad-data spikes.")
    spike_prob: float = Field(1e-5, ge=0, le=1, description="spike probability per sample.")
    spike_size: float = Field(10.0, ge=0, description="spike size in noise sd.")
    poll_every: int = Field(
        1,
        ge=1,
        le=1000,
        description="the feed reads every n-th step of the simulation (a SCADA poll slower "
        "than the plant's step): one sample every n dt, the plant's dt stays its integration "
        "step and the feed's period is n dt.",
    )


def sensor_block(
    c: SensorConfig, entropy: int, blk: int, n: int, noise_sd: np.ndarray, noise_stream: int,
    spike_stream: int,
) -> np.ndarray:  # fmt: skip
    """Sensor noise plus spikes [n, m] of block ``blk`` (their own random streams)."""
    v = sensor_noise(
        block_rng(entropy, noise_stream, blk), n, noise_sd, c.noise_dof if c.heavy_tails else None
    )
    if c.spikes:
        v += spikes(
            block_rng(entropy, spike_stream, blk), n, noise_sd.size, c.spike_prob,
            c.spike_size * noise_sd,
        )  # fmt: skip
    return v


def with_fields(cls: type[C], config: C | None, fields: dict) -> C:
    """A plant's configuration: ``config`` (default: ``cls()``) with ``fields`` set on it,
    validated (unknown fields and values out of range raise)."""
    if config is None:
        return cls(**fields)
    return cls(**{**config.model_dump(), **fields}) if fields else config


def block_rng(entropy: int, stream: int, block: int) -> np.random.Generator:
    """The generator of one stream's block: independent of how the samples are read."""
    return np.random.default_rng([entropy, stream, block])


def seed_entropy(seed: int | None) -> int:
    """A reproducible integer entropy for ``seed`` (fresh OS entropy when ``None``)."""
    if seed is None:
        return int(np.random.SeedSequence().entropy)
    if seed < 0:
        raise SimulatorError(f"seed must be >= 0, got {seed}")
    return int(seed)


class BlockPlant(Plant):
    """Base of the realistic plants: one plant (no trial axis), disturbances from
    :class:`BlockStream` (so ``step()`` and ``simulate(N)`` agree sample for sample), an
    optional burn-in run at construction, and the attributes an evaluation harness reads:
    ``dt``, ``noise_sd`` [m] (sensor-noise sd of each output channel), ``channel_names``,
    ``nstates``, ``noutputs``.

    Subclasses set those attributes and ``x`` and define :meth:`_advance`, which runs internal
    samples j..j+n-1 from ``self.x`` and returns the states X [n, nstates] (x before each
    sample) and the outputs Y [n, noutputs]. Internal sample j = k + burn-in samples.
    """

    trials = None
    noise_sd: np.ndarray
    channel_names: tuple[str, ...]
    nstates: int
    noutputs: int

    def __init__(self, seed: int | None) -> None:
        self.seed = seed
        self.entropy = seed_entropy(seed)
        self.k = 0
        self._j = 0

    @property
    def dt(self) -> float:
        """The feed's sample period: the integration step times ``poll_every``."""
        return self._dt * self._poll_every

    @dt.setter
    def dt(self, value: float) -> None:  # subclasses set their integration step
        self._dt = float(value)

    @property
    def _poll_every(self) -> int:
        return int(getattr(getattr(self, "config", None), "poll_every", 1))

    def _burn_in(self, n: int) -> None:
        if n > 0:
            self._advance(0, n)
        self._j = n

    def _advance(self, j: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def simulate(self, N: int) -> tuple[np.ndarray, np.ndarray]:
        """Run N samples; return true states X [N, nstates] (x[k] before sample k) and outputs
        Y [N, noutputs]."""
        if N < 0:
            raise SimulatorError(f"N must be >= 0, got {N}")
        if N == 0:
            return np.empty((0, self.nstates)), np.empty((0, self.noutputs))
        n = self._poll_every  # sample k is internal step j + k n: a poll every n steps
        X, Y = self._advance(self._j, N * n)
        self._j += N * n
        self.k += N
        return (X, Y) if n == 1 else (X[::n].copy(), Y[::n].copy())

    def step(self) -> np.ndarray:
        """Return y[k] and advance one sample (the same sample ``simulate`` would give)."""
        return self.simulate(1)[1][0]
