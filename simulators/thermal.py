"""Three-zone building thermal loop: an RC network under PI heating control, a slow linear plant
with saturating actuators, weather and occupancy disturbances. Not a power system.

Model (per zone i = 1, 2, 3: air temperature T_i and envelope temperature E_i, the two-state
"TiTe" grey-box model of Bacher and Madsen, "Identifying suitable models for the heat dynamics
of buildings", Energy and Buildings 43:1511-1522, 2011; zones in a row coupled air to air):

    C_i dT_i/dt = (E_i - T_i)/R_ie + sum_j (T_j - T_i)/R_zz + u_i + q_i
    C_e dE_i/dt = (T_i - E_i)/R_ie + (T_out - E_i)/R_ea

u_i heater power [kW] (PI controlled, saturated to [0, u_max]), q_i internal gains [kW],
T_out outdoor temperature [degC]. The values are ours, of the order Bacher and Madsen identify
for a small single-storey building: C_i = 0.1 kWh/degC (360 kJ/degC, air and furniture),
C_e = 3 kWh/degC, R_ie = 1 degC/kW, R_ea = 8 degC/kW, R_zz = 2 degC/kW; time constants
C_i R_ie = 6 min and C_e R_ea = 24 h.

Discretisation: exact zero-order hold of the linear part over each sample (matrix exponential
of the augmented [[A, B], [0, 0]]), inputs [u, T_out, q] held over the sample.

Control (ours): per zone PI on the measured air temperature, u_i = Kp (e_i + I_i/Ti), e_i =
r_i - T_i measured, Kp = 2 kW/degC, Ti = 900 s, conditional integration while saturated,
u_max = 5 kW.

Disturbances and sensors (ours, sized by :class:`ThermalConfig`): T_out = T_mean + daily
sinusoid (amplitude ``tout_daily``, random phase) + OU (sd ``tout_sd``, correlation
``tout_tau``); internal gains per zone: a switched occupancy gain of ``occupancy_gain`` kW
toggled by a Poisson process (rate ``occupancy_rate`` per zone, stationary start) plus OU (sd
``gain_sd``, correlation ``gain_tau``); setpoint changes (Poisson, rate ``setpoint_rate``)
redraw a random zone's reference as ``setpoint`` + s, s uniform on {-1, 0, +1}
``setpoint_step``; sensors: temperatures with sd ``sigma_T`` (Student-t when ``heavy_tails``)
quantised to ``quant_T`` = 0.0625 degC (the 12-bit resolution of a DS18B20 digital
thermometer, Maxim datasheet), heater power meters with sd ``sigma_u``, bad-data spikes.

x = [T_1, T_2, T_3, E_1, E_2, E_3] (degC); y = [T_1, T_2, T_3] measured (+ [u_1, u_2, u_3]
in kW when ``measure_power``, the default). Default rate 50 Hz to match the service. The
default 30-minute burn-in (90,000 samples) makes construction take 2-3 s; pass a shorter
``burn_in_s`` in tests.
"""

from __future__ import annotations

import numpy as np
from pydantic import ConfigDict, Field
from scipy.linalg import expm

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

_INIT, _TOUT, _GAIN, _OCC, _SETPOINT, _V, _SPIKES = range(7)
N_ZONE = 3
KWH = 3600.0  # kJ per kWh


class ThermalConfig(SensorConfig):
    """Parameters of :class:`ThermalZones` (all ours, module docstring); unknown fields are
    refused."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt: float = Field(0.02, gt=0, description="sample period [s] (50 Hz, as the service).")
    C_i: float = Field(0.1, gt=0, description="zone air capacity [kWh/degC].")
    C_e: float = Field(3.0, gt=0, description="envelope capacity [kWh/degC].")
    R_ie: float = Field(1.0, gt=0, description="air-envelope resistance [degC/kW].")
    R_ea: float = Field(8.0, gt=0, description="envelope-outdoor resistance [degC/kW].")
    R_zz: float = Field(2.0, gt=0, description="zone-zone resistance [degC/kW].")
    Kp: float = Field(2.0, ge=0, description="PI gain [kW/degC].")
    Ti: float = Field(900.0, gt=0, description="PI integral time [s].")
    u_max: float = Field(5.0, gt=0, description="heater limit [kW].")
    setpoint: float = Field(21.0, description="nominal air temperature reference [degC].")
    setpoint_steps: bool = Field(True, description="Poisson setpoint changes.")
    setpoint_rate: float = Field(1.0 / 1800.0, ge=0, description="setpoint events per second.")
    setpoint_step: float = Field(1.0, ge=0, description="setpoint offset unit [degC].")
    tout_mean: float = Field(5.0, description="mean outdoor temperature [degC].")
    tout_daily: float = Field(4.0, ge=0, description="daily outdoor amplitude [degC].")
    tout_ou: bool = Field(True, description="OU weather fluctuation.")
    tout_sd: float = Field(1.0, ge=0, description="its sd [degC].")
    tout_tau: float = Field(1800.0, gt=0, description="its correlation time [s].")
    gains_ou: bool = Field(True, description="OU internal-gain fluctuation.")
    gain_sd: float = Field(0.1, ge=0, description="its sd [kW].")
    gain_tau: float = Field(300.0, gt=0, description="its correlation time [s].")
    occupancy: bool = Field(True, description="switched occupancy gains.")
    occupancy_gain: float = Field(0.5, ge=0, description="gain when occupied [kW].")
    occupancy_rate: float = Field(1.0 / 1800.0, ge=0, description="toggles per second per zone.")
    sigma_T: float = Field(0.05, ge=0, description="temperature sensor sd [degC].")
    measure_power: bool = Field(True, description="also output the heater powers.")
    sigma_u: float = Field(0.02, ge=0, description="power meter sd [kW].")
    quant_T: float = Field(0.0625, ge=0, description="temperature step [degC] (DS18B20).")
    quant_u: float = Field(0.01, ge=0, description="power step [kW].")
    burn_in_s: float = Field(1800.0, ge=0, description="seconds run before sample 0.")


def thermal_matrices(c: ThermalConfig) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A [6, 6], B [6, 7]) of x = [T, E], inputs [u_1..3, T_out, q_1..3], time in
    seconds (capacities converted to kJ/degC)."""
    Ci, Ce = c.C_i * KWH, c.C_e * KWH
    A = np.zeros((2 * N_ZONE, 2 * N_ZONE))
    B = np.zeros((2 * N_ZONE, 2 * N_ZONE + 1))
    for i in range(N_ZONE):
        T, E = i, N_ZONE + i
        # C_i T' = (E - T)/R_ie + sum_j (T_j - T)/R_zz + u + q
        A[T, E] += 1 / (c.R_ie * Ci)
        A[T, T] -= 1 / (c.R_ie * Ci)
        for j in (i - 1, i + 1):
            if 0 <= j < N_ZONE:
                A[T, j] += 1 / (c.R_zz * Ci)
                A[T, T] -= 1 / (c.R_zz * Ci)
        B[T, i] = B[T, N_ZONE + 1 + i] = 1 / Ci
        # C_e E' = (T - E)/R_ie + (T_out - E)/R_ea
        A[E, T] += 1 / (c.R_ie * Ce)
        A[E, E] -= 1 / (c.R_ie * Ce) + 1 / (c.R_ea * Ce)
        B[E, N_ZONE] = 1 / (c.R_ea * Ce)
    return A, B


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    Md = expm(M * dt)
    return Md[:n, :n], Md[:n, n:]


class ThermalZones(BlockPlant):
    """Three-zone building under PI heating with weather, occupancy and setpoint disturbances.

    Parameters
    ----------
    config
        a :class:`ThermalConfig` (default: module docstring).
    seed
        seed of all random streams (``None``: fresh entropy).
    **fields
        overrides of config fields.

    Attributes: ``dt``, ``noise_sd``, ``channel_names``, ``nstates`` = 6, ``noutputs``,
    ``A``, ``B`` (continuous), ``Ad``, ``Bd`` (ZOH), ``u_trace`` [N, 3], ``w_trace`` [N, 4]
    (T_out and q of the last ``simulate``).

    Examples
    --------
    >>> plant = ThermalZones(seed=0)
    >>> x, y = plant.simulate(100)
    >>> y.shape, plant.channel_names[:3]
    ((100, 6), ('T1', 'T2', 'T3'))
    """

    def __init__(self, config: ThermalConfig | None = None, seed: int | None = None, **fields):
        config = with_fields(ThermalConfig, config, fields)
        super().__init__(seed)
        self.config = c = config
        self.dt = c.dt
        self.nstates = 2 * N_ZONE
        self.A, self.B = thermal_matrices(c)
        self.Ad, self.Bd = zoh(self.A, self.B, c.dt)
        names = [f"T{i}" for i in range(1, N_ZONE + 1)]
        sd, q = [c.sigma_T] * N_ZONE, [c.quant_T] * N_ZONE
        if c.measure_power:
            names += [f"u{i}" for i in range(1, N_ZONE + 1)]
            sd += [c.sigma_u] * N_ZONE
            q += [c.quant_u] * N_ZONE
        self.channel_names = tuple(names)
        self.noutputs = len(names)
        self.noise_sd = np.array(sd)
        self._quant = np.array(q)
        init = block_rng(self.entropy, _INIT, 0)
        self.phase = init.uniform(0, 2 * np.pi)
        self._occ = init.random(N_ZONE) < 0.5
        self._offset = c.setpoint_step * (
            init.integers(-1, 2, N_ZONE) if c.setpoint_steps else np.zeros(N_ZONE)
        )
        self._tout_last = self._gain_last = None
        self._streams = BlockStream(self._draw)
        self.u_trace = np.empty((0, N_ZONE))
        self.w_trace = np.empty((0, N_ZONE + 1))
        # start at the steady state of the mean inputs with the heaters meeting the reference
        r = c.setpoint + self._offset
        self.x, u = self._steady(r, c.tout_mean)
        self._I = c.Ti * u / c.Kp if c.Kp > 0 else np.zeros(N_ZONE)
        self._burn_in(int(round(c.burn_in_s / c.dt)))

    def _steady(self, r: np.ndarray, tout: float) -> tuple[np.ndarray, np.ndarray]:
        """State [6] and heater powers [3] holding air temperatures r at outdoor tout."""
        # 0 = A x + B [u, tout, 0]: unknowns E (3) and u (3), T = r known
        n = N_ZONE
        A, B = self.A, self.B
        M = np.hstack([A[:, n:], B[:, :n]])
        rhs = -(A[:, :n] @ r + B[:, n] * tout)
        sol = np.linalg.solve(M, rhs)
        return np.r_[r, sol[:n]], np.clip(sol[n:], 0.0, self.config.u_max)

    def _draw(self, blk: int):
        c, n = self.config, BLOCK
        t = (blk * BLOCK + np.arange(n)) * c.dt
        tout = c.tout_mean + c.tout_daily * np.sin(2 * np.pi * t / 86400.0 + self.phase)
        if c.tout_ou:
            ou = ou_block(
                block_rng(self.entropy, _TOUT, blk),
                n,
                np.array([c.tout_sd]),
                c.tout_tau,
                c.dt,
                self._tout_last,
            )
            self._tout_last = ou[-1]
            tout = tout + ou[:, 0]
        q = np.zeros((n, N_ZONE))
        if c.gains_ou:
            g = ou_block(
                block_rng(self.entropy, _GAIN, blk),
                n,
                np.full(N_ZONE, c.gain_sd),
                c.gain_tau,
                c.dt,
                self._gain_last,
            )
            self._gain_last = g[-1]
            q += g
        if c.occupancy:
            rng = block_rng(self.entropy, _OCC, blk)
            tog = np.stack(
                [poisson_events(rng, n, c.occupancy_rate, c.dt) for _ in range(N_ZONE)], axis=1
            )
            occ = self._occ ^ (np.cumsum(tog, axis=0) % 2).astype(bool)
            self._occ = occ[-1]
            q += c.occupancy_gain * occ
        offset = np.tile(self._offset, (n, 1)).astype(np.float64)
        if c.setpoint_steps:
            rng = block_rng(self.entropy, _SETPOINT, blk)
            events = np.flatnonzero(poisson_events(rng, n, c.setpoint_rate, c.dt))
            zone = rng.integers(0, N_ZONE, n)
            value = c.setpoint_step * rng.integers(-1, 2, n)
            for i in events:
                offset[i:, zone[i]] = value[i]
            self._offset = offset[-1].copy()
        r = c.setpoint + offset
        v = sensor_block(c, self.entropy, blk, n, self.noise_sd, _V, _SPIKES)
        return np.column_stack([tout, q]), r, v

    def _advance(self, j: int, n: int):
        c = self.config
        w, r, v = self._streams.take(j, n)
        nz = N_ZONE
        Ad, Bu, Bw = self.Ad, self.Bd[:, :nz], self.Bd[:, nz:]
        # disturbance part of the ZOH update, for all samples at once: Bw [T_out, q]
        drive = w @ Bw.T
        qT = c.quant_T if c.quantise else 0.0
        X = np.empty((n, 2 * nz))
        YT = np.empty((n, nz))
        U = np.empty((n, nz))
        x, I_ = self.x, self._I.copy()
        Kp, Ti, umax, dt = c.Kp, c.Ti, c.u_max, c.dt
        for i in range(n):
            X[i] = x
            # measured air temperatures y = Q(T + v)
            m = x[:nz] + v[i, :nz]
            if qT > 0:
                m = qT * np.round(m / qT)
            YT[i] = m
            # u = Kp (e + I/Ti), saturated, conditional integration
            e = r[i] - m
            u = Kp * (e + I_ / Ti)
            free = (u > 0.0) & (u < umax)
            I_ = I_ + np.where(free, e * dt, 0.0)
            u = np.clip(u, 0.0, umax)
            U[i] = u
            # x[k+1] = Ad x[k] + Bd [u; T_out; q]
            x = Ad @ x + Bu @ u + drive[i]
        self.x, self._I = x, I_
        self.u_trace, self.w_trace = U, w
        if not c.measure_power:
            return X, YT
        Yu = U + v[:, nz:]
        if c.quantise:
            Yu = quantise(Yu, c.quant_u)
        return X, np.hstack([YT, Yu])
