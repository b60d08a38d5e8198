"""Quadruple-tank process (Johansson 2000), a non-power plant for the detector: four coupled
tanks, two pumps, nonlinear square-root outflows, decentralised PI level control.

Model (Johansson, "The quadruple-tank process: a multivariable laboratory process with an
adjustable zero", IEEE Trans. Control Syst. Technol. 8(3):456-465, 2000, eq. 1):

    dh1/dt = -a1/A1 sqrt(2 g h1) + a3/A1 sqrt(2 g h3) + gamma1 k1/A1 v1
    dh2/dt = -a2/A2 sqrt(2 g h2) + a4/A2 sqrt(2 g h4) + gamma2 k2/A2 v2
    dh3/dt = -a3/A3 sqrt(2 g h3)                       + (1 - gamma2) k2/A3 v2
    dh4/dt = -a4/A4 sqrt(2 g h4)                       + (1 - gamma1) k1/A4 v1

Parameters (Johansson 2000, Table I and the minimum-phase operating point P- of Table II):
A1 = A3 = 28 cm^2, A2 = A4 = 32 cm^2, a1 = a3 = 0.071 cm^2, a2 = a4 = 0.057 cm^2, kc = 0.50 V/cm,
g = 981 cm/s^2, k1 = 3.33, k2 = 3.35 cm^3/(V s), gamma1 = 0.70, gamma2 = 0.60, v1 = v2 = 3.00 V.
Table II lists the measured levels (12.4, 12.7, 1.8, 1.4) cm at P-; the model's own steady
state at 3 V, which we use (:func:`steady_state`), is (12.26, 12.78, 1.63, 1.41) cm.
Linearisation about it (Johansson eq. 2-3, :func:`linearised`): time constants
T_i = A_i/a_i sqrt(2 h_i^0 / g) of about (62, 90, 23, 30) s.

Control (Johansson 2000, Sec. V, minimum-phase case): decentralised PI, v1 from y1 = kc h1 and
v2 from y2 = kc h2, (K1, Ti1) = (3.0, 30 s), (K2, Ti2) = (2.7, 40 s), about the nominal
voltages: v_i = v0_i + K_i (e_i + I_i / Ti_i), e_i = kc (r_i - h_i measured), I_i' = e_i.
Our choices: the controller reads the same noisy, quantised measurement as the detector; pump
voltages saturate to [v_min, v_max] = [0, 10] V with conditional integration (the integral is
frozen while the command saturates); ``control=False`` runs open loop at v0.

Integration: classical RK4 over each sample with the pump voltage held (zero-order hold),
levels clipped at 0 (a tank cannot go below empty; sqrt of the clipped level).

Disturbances and sensors (ours, sized by :class:`QuadTankConfig`): pump-voltage fluctuation
as an OU process per pump (sd ``pump_sd`` V, correlation time ``pump_tau`` s), added to the
command before saturation; setpoint steps as one Poisson process (rate ``setpoint_rate``) whose
events redraw the level reference of a uniformly drawn loop as h_i^0 + s with s uniform on
{-1, 0, +1} ``setpoint_step`` cm (the start reference is drawn from the same law); level
sensors with sd ``sigma_h`` (Student-t when ``heavy_tails``), quantised to ``quant_h``, with
bad-data spikes; optionally the two pump flows q_i = k_i v_i as extra outputs.

x = [h1, h2, h3, h4] (cm); y = [h1, h2, h3, h4] (cm) measured (+ [q1, q2] in cm^3/s when
``measure_flows``). Default rate 50 Hz to match the service (the tanks themselves are slow:
a minute of data is about one time constant).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import ConfigDict, Field

from .base import SimulatorError, as_matrix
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

_INIT, _OU, _SETPOINT, _V, _SPIKES = range(5)

Pair = tuple[float, float]
Quad = tuple[float, float, float, float]


class QuadTankConfig(SensorConfig):
    """Parameters of :class:`QuadTank`: Johansson's (2000) physics at the minimum-phase point
    and our disturbance and sensor defaults (all on, moderate). Unknown fields are refused."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt: float = Field(0.02, gt=0, description="sample period [s] (50 Hz, as the service).")
    A: Quad = Field((28.0, 32.0, 28.0, 32.0), description="tank areas [cm^2] (Johansson).")
    a: Quad = Field((0.071, 0.057, 0.071, 0.057), description="outlet areas [cm^2] (Johansson).")
    k: Pair = Field((3.33, 3.35), description="pump gains [cm^3/(V s)] (Johansson, P-).")
    gamma: Pair = Field((0.70, 0.60), description="valve splits (Johansson, P-).")
    kc: float = Field(0.5, gt=0, description="level sensor gain [V/cm] (Johansson).")
    g: float = Field(981.0, gt=0, description="gravity [cm/s^2].")
    v0: Pair = Field((3.0, 3.0), description="nominal pump voltages [V] (Johansson, P-).")
    control: bool = Field(True, description="decentralised PI level control (else open loop).")
    K: Pair = Field((3.0, 2.7), description="PI gains (Johansson, minimum phase).")
    Ti: Pair = Field((30.0, 40.0), description="PI integral times [s] (Johansson).")
    v_min: float = Field(0.0, description="pump voltage lower limit [V] (ours).")
    v_max: float = Field(10.0, description="pump voltage upper limit [V] (ours).")
    pump_ou: bool = Field(True, description="OU fluctuation of the pump voltages.")
    pump_sd: float = Field(0.2, ge=0, description="stationary sd of the pump fluctuation [V].")
    pump_tau: float = Field(5.0, gt=0, description="its correlation time [s].")
    setpoint_steps: bool = Field(True, description="Poisson setpoint changes (closed loop).")
    setpoint_rate: float = Field(1.0 / 300.0, ge=0, description="setpoint events per second.")
    setpoint_step: float = Field(1.0, ge=0, description="setpoint offset unit [cm].")
    sigma_h: float = Field(0.05, ge=0, description="level sensor sd [cm].")
    measure_flows: bool = Field(False, description="also output the pump flows q = k v.")
    sigma_q: float = Field(0.1, ge=0, description="flow sensor sd [cm^3/s].")
    quant_h: float = Field(0.02, ge=0, description="level quantisation step [cm].")
    quant_q: float = Field(0.05, ge=0, description="flow quantisation step [cm^3/s].")
    burn_in_s: float = Field(300.0, ge=0, description="seconds run before sample 0.")


def steady_state(c: QuadTankConfig, v: Pair) -> np.ndarray:
    """Levels h [4] at which constant pump voltages v [V] balance the outflows (eq. 1 = 0):
    a_i sqrt(2 g h_i) = inflow_i, with tank 1 fed by gamma1 k1 v1 and tank 3's outflow."""
    a1, a2, a3, a4 = c.a
    (k1, k2), (g1, g2) = c.k, c.gamma
    q3 = (1 - g2) * k2 * v[1]
    q4 = (1 - g1) * k1 * v[0]
    q1 = g1 * k1 * v[0] + q3
    q2 = g2 * k2 * v[1] + q4
    return np.array([q1 / a1, q2 / a2, q3 / a3, q4 / a4]) ** 2 / (2 * c.g)


def steady_voltage(c: QuadTankConfig, r: Pair) -> np.ndarray:
    """Pump voltages v [2] whose steady state has h1 = r1, h2 = r2 (both outflows linear in v):
    a1 sqrt(2 g r1) = gamma1 k1 v1 + (1 - gamma2) k2 v2, a2 sqrt(2 g r2) = (1 - gamma1) k1 v1 +
    gamma2 k2 v2."""
    (k1, k2), (g1, g2) = c.k, c.gamma
    M = np.array([[g1 * k1, (1 - g2) * k2], [(1 - g1) * k1, g2 * k2]])
    out = np.array([c.a[0] * math.sqrt(2 * c.g * r[0]), c.a[1] * math.sqrt(2 * c.g * r[1])])
    return np.linalg.solve(M, out)


def linearised(c: QuadTankConfig, h0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of the deviations about steady levels h0 (Johansson eq. 2):
    T_i = A_i/a_i sqrt(2 h_i^0 / g)."""
    Ar, ar = np.array(c.A), np.array(c.a)
    (k1, k2), (g1, g2) = c.k, c.gamma
    T = Ar / ar * np.sqrt(2 * h0 / c.g)
    A = np.diag(-1.0 / T)
    A[0, 2] = Ar[2] / (Ar[0] * T[2])
    A[1, 3] = Ar[3] / (Ar[1] * T[3])
    B = np.array(
        [
            [g1 * k1 / Ar[0], 0.0],
            [0.0, g2 * k2 / Ar[1]],
            [0.0, (1 - g2) * k2 / Ar[2]],
            [(1 - g1) * k1 / Ar[3], 0.0],
        ]
    )
    return A, B


class QuadTank(BlockPlant):
    """Johansson's quadruple-tank process under PI control with realistic disturbances.

    Parameters
    ----------
    config
        a :class:`QuadTankConfig` (default: module docstring).
    seed
        seed of all random streams (``None``: fresh entropy); same seed, same trajectory,
        whether read by ``step()`` or ``simulate(N)``.
    x0
        initial levels [4] (default: the steady state of the initial reference, or of v0 open
        loop); the burn-in then runs from there.
    **fields
        overrides of config fields, e.g. ``QuadTank(seed=0, measure_flows=True)``.

    Attributes: ``dt``, ``noise_sd`` [4 or 6], ``channel_names``, ``nstates`` = 4,
    ``noutputs``, ``h0`` (steady levels at v0), ``u_trace`` [N, 2] and ``r_trace`` [N, 2] (pump
    voltages and level references of the last ``simulate``).

    Examples
    --------
    >>> plant = QuadTank(seed=0)
    >>> x, y = plant.simulate(3000)
    >>> x.shape, y.shape, bool((x >= 0).all())
    ((3000, 4), (3000, 4), True)
    """

    def __init__(
        self,
        config: QuadTankConfig | None = None,
        seed: int | None = None,
        x0=None,
        **fields,
    ) -> None:
        config = with_fields(QuadTankConfig, config, fields)
        super().__init__(seed)
        self.config = c = config
        self.dt = c.dt
        self.nstates = 4
        self.h0 = steady_state(c, c.v0)
        names = ["h1", "h2", "h3", "h4"]
        sd = [c.sigma_h] * 4
        q = [c.quant_h] * 4
        if c.measure_flows:
            names += ["q1", "q2"]
            sd += [c.sigma_q] * 2
            q += [c.quant_q] * 2
        self.channel_names = tuple(names)
        self.noutputs = len(names)
        self.noise_sd = np.array(sd)
        self._quant = np.array(q)
        init = block_rng(self.entropy, _INIT, 0)
        self._offset = c.setpoint_step * (
            init.integers(-1, 2, 2) if c.setpoint_steps else np.zeros(2)
        )
        self._u_last = None
        self._streams = BlockStream(self._draw)
        self.u_trace = np.empty((0, 2))
        self.r_trace = np.empty((0, 2))
        r = self.h0[:2] + self._offset
        v = steady_voltage(c, tuple(r)) if c.control else np.array(c.v0)
        # integral state that makes the PI command equal v at zero error
        self._I = [Ti * (vi - v0) / K for Ti, vi, v0, K in zip(c.Ti, v, c.v0, c.K, strict=True)]
        self.x = steady_state(c, tuple(v)) if x0 is None else as_matrix("x0", x0, (4,))
        if np.any(self.x < 0):
            raise SimulatorError("tank levels x0 must be >= 0")
        self._burn_in(int(round(c.burn_in_s / c.dt)))

    # -------------------------------------------------------------- disturbances
    def _draw(self, blk: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Block ``blk``: pump fluctuation dv [BLOCK, 2], references r [BLOCK, 2], sensor
        noise plus spikes v [BLOCK, noutputs]."""
        c, n = self.config, BLOCK
        dv = np.zeros((n, 2))
        if c.pump_ou:
            dv = ou_block(
                block_rng(self.entropy, _OU, blk),
                n,
                np.full(2, c.pump_sd),
                c.pump_tau,
                c.dt,
                self._u_last,
            )
            self._u_last = dv[-1]
        offset = np.tile(self._offset, (n, 1)).astype(np.float64)
        if c.setpoint_steps:
            rng = block_rng(self.entropy, _SETPOINT, blk)
            events = np.flatnonzero(poisson_events(rng, n, c.setpoint_rate, c.dt))
            loop = rng.integers(0, 2, n)
            value = c.setpoint_step * rng.integers(-1, 2, n)
            for i in events:  # rare: a few per block at most
                offset[i:, loop[i]] = value[i]
            self._offset = offset[-1].copy()
        r = self.h0[:2] + offset
        v = sensor_block(c, self.entropy, blk, n, self.noise_sd, _V, _SPIKES)
        return dv, r, v

    # -------------------------------------------------------------- dynamics
    def _advance(self, j: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        dv, r, v = self._streams.take(j, n)
        (A1, A2, A3, A4), (a1, a2, a3, a4) = c.A, c.a
        (k1, k2), (g1, g2) = c.k, c.gamma
        s2g = math.sqrt(2 * c.g)
        # outflow coefficients a_i sqrt(2g)/A_i, inflow coefficients per volt
        c1, c2, c3, c4 = a1 * s2g / A1, a2 * s2g / A2, a3 * s2g / A3, a4 * s2g / A4
        c31, c42 = a3 * s2g / A1, a4 * s2g / A2
        b1, b2 = g1 * k1 / A1, g2 * k2 / A2
        b3, b4 = (1 - g2) * k2 / A3, (1 - g1) * k1 / A4
        dt, kc, vmin, vmax = c.dt, c.kc, c.v_min, c.v_max
        (K1, K2), (T1, T2), (v01, v02) = c.K, c.Ti, c.v0
        qh = c.quant_h if c.quantise else 0.0
        sq = math.sqrt

        def f(h1, h2, h3, h4, u1, u2):
            s1, s2 = sq(h1 if h1 > 0 else 0.0), sq(h2 if h2 > 0 else 0.0)
            s3, s4 = sq(h3 if h3 > 0 else 0.0), sq(h4 if h4 > 0 else 0.0)
            return (
                -c1 * s1 + c31 * s3 + b1 * u1,
                -c2 * s2 + c42 * s4 + b2 * u2,
                -c3 * s3 + b3 * u2,
                -c4 * s4 + b4 * u1,
            )

        X = np.empty((n, 4))
        Yh = np.empty((n, 4))
        U = np.empty((n, 2))
        h1, h2, h3, h4 = (float(z) for z in self.x)
        I1, I2 = self._I
        vl, dvl, rl = v[:, :4].tolist(), dv.tolist(), r.tolist()
        for i in range(n):
            X[i] = (h1, h2, h3, h4)
            # measured levels y = Q(h + v)
            m = [h1 + vl[i][0], h2 + vl[i][1], h3 + vl[i][2], h4 + vl[i][3]]
            if qh > 0:
                m = [qh * round(z / qh) for z in m]
            Yh[i] = m
            d1, d2 = dvl[i]
            if c.control:
                # v = v0 + K (e + I/Ti), e = kc (r - y)
                e1, e2 = kc * (rl[i][0] - m[0]), kc * (rl[i][1] - m[1])
                u1 = v01 + K1 * (e1 + I1 / T1) + d1
                u2 = v02 + K2 * (e2 + I2 / T2) + d2
                # conditional integration: freeze I while the command saturates
                if vmin < u1 < vmax:
                    I1 += e1 * dt
                if vmin < u2 < vmax:
                    I2 += e2 * dt
            else:
                u1, u2 = v01 + d1, v02 + d2
            u1 = vmin if u1 < vmin else (vmax if u1 > vmax else u1)
            u2 = vmin if u2 < vmin else (vmax if u2 > vmax else u2)
            U[i] = (u1, u2)
            # RK4 with the voltages held over the sample
            k1_ = f(h1, h2, h3, h4, u1, u2)
            hd = 0.5 * dt
            k2_ = f(h1 + hd * k1_[0], h2 + hd * k1_[1], h3 + hd * k1_[2], h4 + hd * k1_[3], u1, u2)
            k3_ = f(h1 + hd * k2_[0], h2 + hd * k2_[1], h3 + hd * k2_[2], h4 + hd * k2_[3], u1, u2)
            k4_ = f(h1 + dt * k3_[0], h2 + dt * k3_[1], h3 + dt * k3_[2], h4 + dt * k3_[3], u1, u2)
            w = dt / 6.0
            h1 = max(h1 + w * (k1_[0] + 2 * k2_[0] + 2 * k3_[0] + k4_[0]), 0.0)
            h2 = max(h2 + w * (k1_[1] + 2 * k2_[1] + 2 * k3_[1] + k4_[1]), 0.0)
            h3 = max(h3 + w * (k1_[2] + 2 * k2_[2] + 2 * k3_[2] + k4_[2]), 0.0)
            h4 = max(h4 + w * (k1_[3] + 2 * k2_[3] + 2 * k3_[3] + k4_[3]), 0.0)
        self.x = np.array([h1, h2, h3, h4])
        self._I = [I1, I2]
        self.u_trace, self.r_trace = U, r
        if not c.measure_flows:
            return X, Yh
        # q_i = k_i v_i, measured with noise and quantisation
        Yq = U * np.array(c.k) + v[:, 4:]
        if c.quantise:
            Yq = quantise(Yq, c.quant_q)
        return X, np.hstack([Yh, Yq])
