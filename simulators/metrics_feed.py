"""A univariate field metric: the kind of series a monitoring feed carries, not a physical plant.

Public real-world series (server load, traffic counts, machine temperatures, prices) break the
assumptions the paper's plants satisfy (field notes 6): cycles longer than the context ``L``,
level shifts, flat stretches, calibration windows far quieter than what follows, heavy tails,
integer counts. This generator makes such a series so the detector's false-alarm rate and
lock-in can be measured on it (``fmguard evaluate --plant metric``); it models no system, and
its parameters are ours:

    y[k] = Q( level[k] + A sin(2 pi k / P) + s[k] + e[k] ),   flat stretches: y held,

``level`` a random walk of Poisson-timed jumps (rate ``shift_rate``, size ``shift_sd``),
``s`` an AR(1) "load" with correlation time ``tau`` samples, ``e`` Student-t noise (``dof``),
``Q`` rounding to ``quantum`` (integer counts by default), and with probability ``flat_rate``
per sample a stretch of ``flat_len`` samples held at its first value (an idle sensor or a
stalled exporter). The amplitude of the slow cycle grows after the first ``quiet`` samples
(x ``loud``), so a calibration window there is quieter than what follows.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .base import Plant


class MetricConfig(BaseModel):
    """Parameters of :class:`MetricFeed` (all ours; units: samples and counts)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dt: float = Field(1.0, gt=0, description="sample period [s] (a 1 s scrape)")
    base: float = Field(200.0, description="mean level [counts]")
    cycle_amplitude: float = Field(40.0, ge=0, description="slow cycle amplitude [counts]")
    cycle_period: float = Field(3600.0, gt=0, description="slow cycle period [samples]")
    load_sd: float = Field(8.0, ge=0, description="AR(1) load sd [counts]")
    load_tau: float = Field(30.0, gt=0, description="AR(1) correlation time [samples]")
    noise_sd: float = Field(3.0, ge=0, description="sensor noise sd [counts]")
    noise_dof: float = Field(4.0, gt=2, description="Student-t degrees of freedom")
    shift_rate: float = Field(1 / 1500, ge=0, description="level shifts per sample")
    shift_sd: float = Field(25.0, ge=0, description="level shift sd [counts]")
    flat_rate: float = Field(1 / 4000, ge=0, description="flat stretches per sample")
    flat_len: int = Field(60, ge=1, description="length of a flat stretch [samples]")
    quantum: float = Field(1.0, ge=0, description="rounding step (0: none)")
    quiet: int = Field(600, ge=0, description="samples at the quiet cycle amplitude")
    loud: float = Field(2.0, gt=0, description="cycle amplitude factor after ``quiet``")


class MetricFeed(Plant):
    """One univariate metric series (module docstring); deterministic given ``seed``."""

    nstates = 1
    noutputs = 1
    trials = None

    def __init__(self, config: MetricConfig | None = None, seed: int | None = None, **fields):
        self.config = c = config or MetricConfig(**fields)
        self.dt = c.dt
        self.noise_sd = np.array([c.noise_sd])
        self.channel_names = ("metric",)
        self.rng = np.random.default_rng(seed)
        self.x = np.array([c.base])
        self.k = 0

    def simulate(self, N: int) -> tuple[np.ndarray, np.ndarray]:
        c, rng = self.config, self.rng
        k = self.k + np.arange(N)
        jumps = (rng.random(N) < c.shift_rate) * rng.normal(0.0, c.shift_sd, N)
        level = self.x[0] + np.cumsum(jumps)
        a = np.exp(-1.0 / c.load_tau)
        w = rng.normal(0.0, c.load_sd * np.sqrt(1 - a * a), N)
        s = np.empty(N)
        prev = getattr(self, "_s", 0.0)
        for i in range(N):  # AR(1) load
            prev = a * prev + w[i]
            s[i] = prev
        self._s = prev
        amp = np.where(k < c.quiet, c.cycle_amplitude, c.cycle_amplitude * c.loud)
        e = rng.standard_t(c.noise_dof, N) * c.noise_sd / np.sqrt(c.noise_dof / (c.noise_dof - 2))
        y = level + amp * np.sin(2 * np.pi * k / c.cycle_period) + s + e
        starts = np.flatnonzero(rng.random(N) < c.flat_rate)
        for i in starts:
            y[i : i + c.flat_len] = y[i]
        if c.quantum > 0:
            y = c.quantum * np.round(y / c.quantum)
        self.x = np.array([level[-1]])
        self.k += N
        return level[:, None], y[:, None]

    def step(self) -> np.ndarray:
        return self.simulate(1)[1][0]
