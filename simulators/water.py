"""A water distribution network (a district metered area): a plant with conservation laws that
is not a power grid, so the cross-channel tests are checked on physics they were not built on.

Network (ours, sized like a small district metered area): a reservoir R feeds junction J1
through a pumped main; six junctions J1..J6 are joined by eight distribution pipes in three
loops, and J6 feeds an elevated storage tank T that floats on the system:

    pipe  0: R -> J1 (pump)   1: J1 -> J2   2: J1 -> J3   3: J2 -> J4   4: J3 -> J4
          5: J3 -> J5         6: J4 -> J6   7: J5 -> J6   8: J2 -> J5   9: J6 -> T

Hydraulics (quasi-static, as EPANET's extended-period simulation: flows settle within a
sample): each pipe obeys Hazen-Williams, ``H_a - H_b = r Q |Q|^0.852`` (heads in m, flows in
L/s; the pump adds a constant head ``pump_head`` to pipe 0 while it runs, and its check valve
closes pipe 0 while it is off), and each junction balances its flows, ``sum in - sum out =
d_j`` (its demand). The junction heads solve these by Newton's method (Todini and Pilati's
head formulation), warm-started from the previous solution. The tank level follows its net
inflow, ``A_T dh/dt = Q_9``; the pump runs while the level is below ``level_on`` and stops
above ``level_off`` (hysteresis), so the network switches between filling and draining every
10-20 minutes, a regime change of every flow and head. The hydraulics are solved for 50
samples at a time with the tank head of the first (it moves by under 1 cm in a second).

Demands (ours): base demands ``base_demand`` scaled by a compressed daily pattern
``1 + pattern_amplitude sin(2 pi t / pattern_period)`` (a 30-minute "day", so an hour holds
two), each with its own Ornstein-Uhlenbeck fluctuation (sd ``demand_sd`` relative, time
constant ``demand_tau``), and large consumers switching on or off as a Poisson process
(``switch_rate``): a junction's demand steps by +-``switch_size`` of its base.

Measured (the SCADA view): the 10 pipe flows ``Q0..Q9``, the 6 metered demands ``d1..d6``
(L/s), the 6 junction heads ``H1..H6`` and the tank level ``level`` (m): 23 channels. Mass
balance ties flows and demands exactly at every junction (6 linear constraints between
channels, whatever the demands do); heads are nonlinear functions of the flows. Sensors as the
other realistic plants (Student-t, quantised, rare spikes; :class:`SensorConfig`).

x = [tank level (m), pump running (0/1)].
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import ConfigDict, Field

from .disturbances import (
    BLOCK,
    BlockPlant,
    BlockStream,
    SensorConfig,
    block_rng,
    ou_block,
    poisson_events,
    quantise,
    sensor_block,
    with_fields,
)

_OU, _SWITCH, _V, _SPIKES = range(4)

#: pipes as (from node, to node); node 0 = reservoir, 1..6 = junctions, 7 = tank
PIPES = ((0, 1), (1, 2), (1, 3), (2, 4), (3, 4), (3, 5), (4, 6), (5, 6), (2, 5), (6, 7))
N_J = 6
_FROM = np.array([p[0] for p in PIPES])
_TO = np.array([p[1] for p in PIPES])
#: Hazen-Williams exponent
HW = 1.852
#: samples per hydraulic solve (the tank head held over them)
CHUNK = 50


class WaterConfig(SensorConfig):
    """Parameters of :class:`WaterNetwork` (all ours; module docstring)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt: float = Field(0.02, gt=0, description="sample period [s] (50 Hz, as the service).")
    reservoir_head: float = Field(20.0, description="reservoir head [m].")
    pump_head: float = Field(40.0, gt=0, description="head the pump adds while running [m].")
    r_pump: float = Field(0.0054, gt=0, description="pumped main resistance (3 m at 30 L/s).")
    r_pipe: float = Field(0.028, gt=0, description="distribution pipe resistance (2 m at 10 L/s).")
    tank_elevation: float = Field(45.0, description="tank floor head [m].")
    tank_area: float = Field(6.0, gt=0, description="tank cross-section [m^2].")
    level_on: float = Field(2.5, gt=0, description="pump starts below this level [m].")
    level_off: float = Field(4.5, gt=0, description="pump stops above this level [m].")
    base_demand: tuple[float, ...] = Field(
        (2.0, 3.0, 4.0, 3.0, 5.0, 3.0), description="junction base demands [L/s]."
    )
    pattern_amplitude: float = Field(0.3, ge=0, lt=1, description="daily pattern amplitude.")
    pattern_period: float = Field(1800.0, gt=0, description="the compressed day [s].")
    demand_sd: float = Field(0.1, ge=0, description="relative sd of each demand's OU.")
    demand_tau: float = Field(30.0, gt=0, description="OU time constant [s].")
    switch_rate: float = Field(1.0 / 300.0, ge=0, description="large-consumer switches per s.")
    switch_size: float = Field(0.3, ge=0, description="a switch's step, of the base demand.")
    sigma_q: float = Field(0.05, gt=0, description="flow and demand meter sd [L/s].")
    sigma_h: float = Field(0.05, gt=0, description="head sensor sd [m].")
    sigma_level: float = Field(0.01, gt=0, description="tank level sensor sd [m].")
    quant_q: float = Field(0.01, ge=0, description="flow quantisation [L/s].")
    quant_h: float = Field(0.01, ge=0, description="head and level quantisation [m].")
    burn_in_s: float = Field(120.0, ge=0, description="seconds run before sample 0.")


def _flow(dH: np.ndarray, r: np.ndarray, eps: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Hazen-Williams ``Q = sign(dH) (|dH| / r)^(1/1.852)``, smoothed below ``eps`` m so
    Newton's derivative exists at zero flow; returns ``(Q, dQ/d dH)``."""
    p = 1.0 / HW
    s = dH * dH + eps * eps
    base = r ** (-p) * s ** ((p - 1.0) / 2.0)
    return dH * base, base * (1.0 + (p - 1.0) * dH * dH / s)


class WaterNetwork(BlockPlant):
    """The district metered area of the module docstring.

    >>> plant = WaterNetwork(seed=0)
    >>> x, y = plant.simulate(500)
    >>> y.shape, plant.channel_names[:3], plant.channel_names[-1]
    ((500, 23), ('Q0', 'Q1', 'Q2'), 'level')
    >>> d = y[:, 10:16]; Q = y[:, :10]                 # mass balance at J1: Q0 - Q1 - Q2 = d1
    >>> bool(np.abs(np.median(Q[:, 0] - Q[:, 1] - Q[:, 2] - d[:, 0])) < 0.05)
    True
    """

    def __init__(self, config: WaterConfig | None = None, seed: int | None = None, **fields):
        config = with_fields(WaterConfig, config, fields)
        super().__init__(seed)
        self.config = c = config
        if len(c.base_demand) != N_J:
            raise ValueError(f"base_demand needs {N_J} values, got {len(c.base_demand)}")
        self.dt = c.dt
        self.nstates = 2
        names = [f"Q{p}" for p in range(len(PIPES))]
        names += [f"d{j}" for j in range(1, N_J + 1)] + [f"H{j}" for j in range(1, N_J + 1)]
        self.channel_names = (*names, "level")
        self.noutputs = len(self.channel_names)
        nq = len(PIPES) + N_J
        self.noise_sd = np.r_[np.full(nq, c.sigma_q), np.full(N_J, c.sigma_h), c.sigma_level]
        self._quant = np.r_[np.full(nq, c.quant_q), np.full(N_J + 1, c.quant_h)]
        # incidence of the junctions: +1 where a pipe ends (inflow), -1 where it starts
        self._A = np.zeros((N_J, len(PIPES)))
        for p, (a, b) in enumerate(PIPES):
            if 1 <= a <= N_J:
                self._A[a - 1, p] = -1.0
            if 1 <= b <= N_J:
                self._A[b - 1, p] = 1.0
        self._r = np.r_[c.r_pump, np.full(len(PIPES) - 1, c.r_pipe)]
        self._base = np.array(c.base_demand)
        self._H = np.full(N_J, c.tank_elevation + c.level_on)  # Newton's warm start
        self._ou_last = None
        self._extra_demand = np.zeros(N_J)  # large consumers switched on (L/s)
        self._streams = BlockStream(self._draw)
        self.x = np.array([0.5 * (c.level_on + c.level_off), 1.0])
        self._burn_in(int(round(c.burn_in_s / c.dt)))

    # -------------------------------------------------------------- disturbances
    def _draw(self, blk: int) -> tuple[np.ndarray, np.ndarray]:
        """Block ``blk``: demands d [BLOCK, 6] (L/s) and sensor noise v [BLOCK, 23]."""
        c, n = self.config, BLOCK
        t = (blk * n + np.arange(n)) * c.dt
        pattern = 1.0 + c.pattern_amplitude * np.sin(2.0 * math.pi * t / c.pattern_period)
        rel = np.zeros((n, N_J))
        if c.demand_sd > 0:
            rel = ou_block(block_rng(self.entropy, _OU, blk), n, np.full(N_J, c.demand_sd),
                           c.demand_tau, c.dt, self._ou_last)  # fmt: skip
            self._ou_last = rel[-1]
        extra = np.tile(self._extra_demand, (n, 1))
        if c.switch_rate > 0:
            rng = block_rng(self.entropy, _SWITCH, blk)
            events = np.flatnonzero(poisson_events(rng, n, c.switch_rate, c.dt))
            where = rng.integers(0, N_J, n)
            for i in events:  # a large consumer at a junction switches on, or off again
                j = where[i]
                on = extra[i, j] == 0.0
                extra[i:, j] = c.switch_size * self._base[j] if on else 0.0
            self._extra_demand = extra[-1].copy()
        d = np.maximum(self._base * pattern[:, None] * (1.0 + rel) + extra, 0.0)
        v = sensor_block(c, self.entropy, blk, n, self.noise_sd, _V, _SPIKES)
        return d, v

    # -------------------------------------------------------------- hydraulics
    def _solve(self, d: np.ndarray, tank_head: float, pump: bool) -> tuple[np.ndarray, np.ndarray]:
        """Pipe flows Q [n, 10] and junction heads H [n, 6] for demands d [n, 6] (Newton on
        the junction heads, every sample of the chunk at once)."""
        c, A, r = self.config, self._A, self._r
        n = d.shape[0]
        H = np.tile(self._H, (n, 1))
        fixed = np.array([c.reservoir_head + (c.pump_head if pump else 0.0), tank_head])

        def drops(Hj: np.ndarray) -> np.ndarray:
            """Head differences [n, 10] along the pipes: nodes 0 (reservoir), 1..6, 7 (tank)."""
            nodes = np.concatenate([np.full((n, 1), fixed[0]), Hj, np.full((n, 1), fixed[1])], 1)
            return nodes[:, _FROM] - nodes[:, _TO]

        open_ = np.ones(len(PIPES))
        open_[0] = 1.0 if pump else 0.0  # the check valve closes the main with the pump off
        for _ in range(30):
            Q, dQ = _flow(drops(H), r)
            Q, dQ = Q * open_, dQ * open_
            F = Q @ A.T - d  # junction imbalance [n, 6]
            J = -np.einsum("jp,np,ip->nji", A, dQ, A)  # d F / d H
            step = np.linalg.solve(J, F[..., None])[..., 0]
            H = H - step
            if float(np.max(np.abs(F))) < 1e-9:
                break
        self._H = H[-1].copy()
        Q, _ = _flow(drops(H), r)
        return Q * open_, H

    def _advance(self, j: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        d, v = self._streams.take(j, n)
        X = np.empty((n, 2))
        Q = np.empty((n, len(PIPES)))
        Hj = np.empty((n, N_J))
        level = np.empty(n)
        lv, pump = float(self.x[0]), bool(self.x[1])
        for lo in range(0, n, CHUNK):
            hi = min(lo + CHUNK, n)
            if pump and lv >= c.level_off:
                pump = False
            elif not pump and lv <= c.level_on:
                pump = True
            q, h = self._solve(d[lo:hi], c.tank_elevation + lv, pump)
            # the tank integrates pipe 9's inflow, sample by sample
            lvls = lv + np.cumsum(q[:, 9]) * 1e-3 * c.dt / c.tank_area
            level[lo:hi] = np.r_[lv, lvls[:-1]]
            X[lo:hi, 0] = level[lo:hi]
            X[lo:hi, 1] = float(pump)
            Q[lo:hi] = q
            Hj[lo:hi] = h
            lv = float(lvls[-1])
        self.x = np.array([lv, float(pump)])
        Y = np.hstack([Q, d, Hj, level[:, None]]) + v
        if c.quantise:
            Y = quantise(Y, self._quant)
        return X, Y
