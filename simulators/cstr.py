"""An exothermic continuous stirred-tank reactor under PI temperature and level control, with
sticky control valves and a sampled analyser: a process plant built apart from the detector,
to check its false-alarm rate on data it was not designed on.

Reaction and reactor (the exothermic CSTR example of Seborg, Edgar, Mellichamp and Doyle,
*Process Dynamics and Control*, Wiley; its values, converted from minutes to seconds): first
order irreversible A -> B, rate r = k(T) C_A, k(T) = k0 exp(-E/(R T)), k0 = 7.2e10 1/min =
1.2e9 1/s, E/R = 8750 K, heat of reaction -5e4 J/mol, liquid density 1000 g/L and heat
capacity 0.239 J/(g K) (rho cp = 239 J/(L K)), feed 100 L/min = 1.667 L/s of C_Af = 1 mol/L at
T_f = 350 K into V = 100 L. At T = 350 K, k = 1/min and C_A = 0.5 mol/L, Seborg's operating
point, which we keep as the setpoint. Balances (volume V = A h, outlet flow q_o):

    dC_A/dt = q_f/V (C_Af - C_A) - k(T) C_A
    dT/dt   = q_f/V (T_f - T) + (-dH)/(rho cp) k(T) C_A - UA(h) (T - T_j) / (rho cp V)
    dT_j/dt = q_c/V_j (T_cin - T_j) + UA(h) (T - T_j) / (rho_j cp_j V_j)
    dh/dt   = (q_f - q_o) / A,      q_o = Cv_o (x_o / 100) sqrt(h)

What is ours (Seborg's example holds the coolant temperature as the input and has no level):

- **Jacket** (the standard well-mixed jacket energy balance): V_j = 10 L of water (rho_j cp_j =
  4184 J/(L K)) fed with coolant at T_cin = 330 K (tempered water) through a linear-trim valve,
  q_c = q_c,max x_c / 100, q_c,max = 2.5 L/s. Seborg's UA = 5e4 J/(min K) (833 W/K) makes his
  point open-loop unstable (a saddle, unstable time constant ~20 s); we take UA = 4 kW/K at the
  nominal level, which with the jacket's own dynamics leaves the point open-loop stable but
  lightly damped (eigenvalues -0.010 +- 0.030j and -0.27 1/s at the nominal coolant flow: an
  exothermic reactor near its stability boundary, not a runaway; the level adds -0.008 1/s). UA
  scales with the wetted area, UA(h) = UA h / h_sp (so UA / V is constant).
- **Level**: a vessel of A = 100 L/m (0.1 m^2) at h_sp = 1 m (V = 100 L), draining by gravity
  through an outlet valve, q_o = Cv_o (x_o / 100) sqrt(h) with Cv_o = 3.33 L/(s m^0.5) (half
  open at the nominal point).
- **Control**: PI on the measured reactor temperature moving the coolant valve (more coolant
  when hot), x_c command u_c = u_c0 + Kc (e + I / Ti), e = T_meas - T_sp; PI on the measured
  level moving the outlet valve, likewise. Both read the same noisy, quantised measurements as
  the detector; commands saturate to [0, 100] % with conditional integration (the integral is
  frozen while the command saturates). The biases u_c0, u_o0 are the nominal valve positions.
- **Valve stiction** (``stiction``): the two-parameter data-driven model of He, Wang, Pottmann
  and Qin, "A curve fitting method for detecting valve stiction in oscillating control loops",
  Ind. Eng. Chem. Res. 46:4549-4560, 2007: with command u and stem position x,
  ``if |u - x_prev| > f_s: x = u - sign(u - x_prev) f_d, else x = x_prev`` (static band f_s,
  dynamic band f_d < f_s, in % of travel). The stem sticks until the command has moved f_s
  from it, then slips, so the position is piecewise constant with jumps of at least
  f_s - f_d, and the PI loops hunt in the stick-slip limit cycle typical of sticky valves
  under integral action (Choudhury, Thornhill and Shah, "Modelling valve stiction", Control
  Eng. Practice 13:641-658, 2005). Values ours, a mildly sticky valve (bands under 1 % of
  travel): coolant valve f_s = 1.0 %, f_d = 0.4 %; outlet valve 0.6 %, 0.2 %.
- **Disturbances** (all ours, from the first sample: the OU processes start stationary, the
  feed-rate level is drawn from its stationary law): feed temperature and feed concentration
  as OU processes (sd ``feed_T_sd`` = 1 K, correlation ``feed_T_tau`` = 30 s; sd
  ``feed_C_sd`` = 0.02 mol/L, ``feed_C_tau`` = 45 s; :mod:`.disturbances`); feed-flow steps
  (upstream rate changes) as a Poisson process of rate ``feed_step_rate`` (3 per hour), each
  moving the feed to one of the two other levels q_f (1 + s ``feed_step``), s in {-1, 0, +1},
  ``feed_step`` = 5 %; the coolant supply temperature drifting as a slow OU (sd
  ``coolant_sd`` = 1 K, correlation ``coolant_tau`` = 20 min: the cooling-water header
  wanders over the hour).
- **Sensors** (the 8 output channels, values ours): reactor and jacket thermocouples ``T``,
  ``Tj`` [K] (Gaussian sd 0.03 K, quantised to 0.01 K); ``level`` [m] (Gaussian sd 2 mm,
  quantised to 0.1 mm); coolant and feed flow meters ``Fc``, ``Ff`` [L/s] (sd 0.01 L/s,
  Student-t when ``heavy_tails``, the default, quantised to 0.001 L/s, with bad-data spikes of
  ``spike_size`` sd at ``spike_prob`` per sample: :class:`~.disturbances.SensorConfig`); the
  two valve positions ``xc``, ``xo`` [%] as their digital positioners report them: the stem
  is read (sd 0.1 %, quantised to 0.1 %) when it comes to rest after a move, and the report
  repeats exactly while it is stuck; a concentration analyser ``CA`` [mol/L] with a
  first-order sample-line lag (``analyser_tau`` = 10 s) that takes a reading (sd 0.005
  mol/L, quantised to 1e-4) every ``analyser_period`` = 2 s and holds it in between
  (sample-and-hold: 100 identical samples at 50 Hz; the updates fall on internal samples that
  are multiples of 100, burn-in included). Only the flow meters are heavy-tailed or spiked.
  ``noise_sd`` is each channel's measurement sd (for the held channels that of one reading).

Integration: classical RK4 over each sample with the valve positions and the disturbances
held (zero-order hold); dt = 0.02 s is ~180 times below the fastest time constant (the
jacket, 3.7 s), so RK4's error is far below the sensor noise. One Python loop per sample (the
controllers and the valves are sequential); the disturbances, the sensor noise, the holds and
the analyser lag are vectorised per block. An hour of 50 Hz data takes about 2.5-4.5 s
(2-minute runs extrapolated, 2 shared cores).

x = [C_A (mol/L), T (K), T_j (K), h (m)]; y = [T, Tj, level, Fc, Ff, xc, xo, CA]. Default rate
50 Hz to match the service. The plant starts at rest at the steady state of its initial feed
level (stems and PI integrals to match); the default 5-minute burn-in (15,000 samples) lets the
loops and the valves settle into their stick-slip regime; pass a shorter ``burn_in_s`` in
tests.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import ConfigDict, Field
from scipy.signal import lfilter

from .base import SimulatorError
from .disturbances import (
    BLOCK,
    BlockPlant,
    BlockStream,
    SensorConfig,
    block_rng,
    ou_block,
    poisson_events,
    quantise,
    sensor_noise,
    spikes,
    with_fields,
)

_INIT, _TF, _CAF, _FEED, _TCIN, _VG, _VT, _SPIKES = range(8)

#: the output channels, in order
CHANNELS = ("T", "Tj", "level", "Fc", "Ff", "xc", "xo", "CA")
#: indices of the flow meters (heavy-tailed, spiked), the valve reports and the analyser
_FLOWS, _VALVES, _AN = (3, 4), (5, 6), 7


class CSTRConfig(SensorConfig):
    """Parameters of :class:`CSTR`: Seborg's reaction and vessel, our jacket, level, control,
    valves, disturbances and sensors (module docstring). Unknown fields are refused."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt: float = Field(0.02, gt=0, description="sample period [s] (50 Hz, as the service).")
    # reaction and feed (Seborg et al.)
    k0: float = Field(1.2e9, gt=0, description="pre-exponential factor [1/s] (7.2e10 1/min).")
    E_R: float = Field(8750.0, gt=0, description="activation temperature E/R [K].")
    dH: float = Field(-5e4, description="heat of reaction [J/mol] (< 0: exothermic).")
    rho_cp: float = Field(239.0, gt=0, description="reactor liquid rho cp [J/(L K)].")
    C_Af: float = Field(1.0, gt=0, description="nominal feed concentration [mol/L].")
    T_f: float = Field(350.0, gt=0, description="nominal feed temperature [K].")
    q_f: float = Field(100.0 / 60.0, gt=0, description="nominal feed flow [L/s] (100 L/min).")
    # vessel, level and outlet (ours)
    area: float = Field(100.0, gt=0, description="vessel cross-section [L/m] (0.1 m^2).")
    level_sp: float = Field(1.0, gt=0, description="level setpoint [m] (V = 100 L).")
    cv_out: float = Field(10.0 / 3.0, gt=0, description="outlet valve Cv, open [L/(s m^0.5)].")
    # jacket (ours)
    UA: float = Field(4000.0, gt=0, description="heat transfer UA at level_sp [W/K].")
    V_j: float = Field(10.0, gt=0, description="jacket volume [L].")
    rho_cp_j: float = Field(4184.0, gt=0, description="coolant rho cp [J/(L K)] (water).")
    T_cin: float = Field(330.0, gt=0, description="nominal coolant supply temperature [K].")
    qc_max: float = Field(2.5, gt=0, description="coolant flow, valve fully open [L/s].")
    # control (ours)
    T_sp: float = Field(350.0, gt=0, description="reactor temperature setpoint [K].")
    Kc_T: float = Field(4.0, ge=0, description="temperature PI gain [% per K].")
    Ti_T: float = Field(60.0, gt=0, description="temperature PI integral time [s].")
    Kc_h: float = Field(50.0, ge=0, description="level PI gain [% per m].")
    Ti_h: float = Field(300.0, gt=0, description="level PI integral time [s].")
    # valve stiction (He et al. 2007)
    stiction: bool = Field(True, description="stick-slip valves (else they follow the command).")
    cool_fs: float = Field(1.0, ge=0, description="coolant valve static band f_s [%].")
    cool_fd: float = Field(0.4, ge=0, description="coolant valve dynamic band f_d [%].")
    out_fs: float = Field(0.6, ge=0, description="outlet valve static band f_s [%].")
    out_fd: float = Field(0.2, ge=0, description="outlet valve dynamic band f_d [%].")
    # disturbances (ours)
    feed_T_ou: bool = Field(True, description="OU feed temperature.")
    feed_T_sd: float = Field(1.0, ge=0, description="its sd [K].")
    feed_T_tau: float = Field(30.0, gt=0, description="its correlation time [s].")
    feed_C_ou: bool = Field(True, description="OU feed concentration.")
    feed_C_sd: float = Field(0.02, ge=0, description="its sd [mol/L].")
    feed_C_tau: float = Field(45.0, gt=0, description="its correlation time [s].")
    feed_steps: bool = Field(True, description="Poisson feed-flow steps.")
    feed_step_rate: float = Field(3.0 / 3600.0, ge=0, description="feed steps per second.")
    feed_step: float = Field(0.05, ge=0, lt=1, description="feed level unit, of q_f.")
    coolant_drift: bool = Field(True, description="slow OU coolant supply temperature.")
    coolant_sd: float = Field(1.0, ge=0, description="its sd [K].")
    coolant_tau: float = Field(1200.0, gt=0, description="its correlation time [s].")
    # sensors (ours)
    sigma_T: float = Field(0.03, gt=0, description="thermocouple sd [K] (Gaussian).")
    quant_T: float = Field(0.01, ge=0, description="thermocouple step [K].")
    sigma_level: float = Field(0.002, gt=0, description="level sensor sd [m] (Gaussian).")
    quant_level: float = Field(1e-4, ge=0, description="level step [m].")
    sigma_flow: float = Field(0.01, gt=0, description="flow meter sd [L/s] (heavy_tails).")
    quant_flow: float = Field(0.001, ge=0, description="flow step [L/s].")
    sigma_valve: float = Field(0.1, gt=0, description="valve position reading sd [%].")
    quant_valve: float = Field(0.1, ge=0, description="valve position step [%].")
    sigma_CA: float = Field(0.005, gt=0, description="analyser reading sd [mol/L].")
    quant_CA: float = Field(1e-4, ge=0, description="analyser step [mol/L].")
    analyser_period: float = Field(2.0, gt=0, description="analyser update period [s].")
    analyser_tau: float = Field(10.0, gt=0, description="analyser sample-line lag [s].")
    spike_prob: float = Field(2e-5, ge=0, le=1, description="flow meter spikes per sample.")
    burn_in_s: float = Field(300.0, ge=0, description="seconds run before sample 0.")


def steady_state(c: CSTRConfig, q_f: float | None = None) -> tuple[np.ndarray, float, float]:
    """The operating point: state [C_A, T, T_j, h] at T = T_sp, h = level_sp, feed flow
    ``q_f`` (default the nominal ``c.q_f``) and the nominal feed and coolant supply, with the
    coolant and outlet valve positions [%] that hold it (the balances of the module docstring
    set to zero, solved in closed form)."""
    T, h = c.T_sp, c.level_sp
    qf = c.q_f if q_f is None else q_f
    V = c.area * h
    k = c.k0 * math.exp(-c.E_R / T)
    Ca = c.C_Af / (1.0 + k * V / qf)
    # heat the jacket must take: reaction heat plus the feed's sensible heat
    Q = -c.dH * k * Ca * V + c.rho_cp * qf * (c.T_f - T)
    Tj = T - Q / c.UA
    if Tj <= c.T_cin:
        raise SimulatorError(f"jacket at {Tj:.1f} K cannot be cooled by coolant at {c.T_cin} K")
    xc = 100.0 * Q / (c.rho_cp_j * (Tj - c.T_cin)) / c.qc_max
    xo = 100.0 * qf / (c.cv_out * math.sqrt(h))
    if not (0.0 < xc < 100.0 and 0.0 < xo < 100.0):
        raise SimulatorError(f"nominal valve positions {xc:.1f} %, {xo:.1f} % not in (0, 100)")
    return np.array([Ca, T, Tj, h]), xc, xo


def _held(values: np.ndarray, new: np.ndarray, last: float) -> np.ndarray:
    """values[i] where ``new[i]``, else the value at the latest earlier ``new`` (``last``
    before the first)."""
    idx = np.where(new, np.arange(len(new)), -1)
    np.maximum.accumulate(idx, out=idx)
    return np.where(idx >= 0, values[np.maximum(idx, 0)], last)


class CSTR(BlockPlant):
    """The jacketed exothermic CSTR of the module docstring.

    Parameters
    ----------
    config
        a :class:`CSTRConfig` (default: module docstring).
    seed
        seed of all random streams (``None``: fresh entropy).
    **fields
        overrides of config fields.

    Attributes: ``dt``, ``noise_sd`` [8], ``channel_names``, ``nstates`` = 4, ``noutputs`` = 8,
    ``x0`` (the steady state it starts from, at the initial feed level), ``u_trace`` [N, 2] (PI
    commands, %), ``valve_trace`` [N, 2] (stem positions, %) and ``w_trace`` [N, 4] (q_f, C_Af,
    T_f, T_cin) of the last ``simulate``.

    Examples
    --------
    >>> plant = CSTR(seed=0, burn_in_s=10.0)
    >>> x, y = plant.simulate(500)
    >>> y.shape, plant.channel_names
    ((500, 8), ('T', 'Tj', 'level', 'Fc', 'Ff', 'xc', 'xo', 'CA'))
    >>> bool(np.all(np.abs(x[:, 1] - 350.0) < 2.0))      # the PI loop holds T near 350 K
    True
    >>> len(np.unique(y[:100, 7])), len(np.unique(y[:, 7]))   # the analyser's 2 s holds
    (1, 5)
    """

    def __init__(self, config: CSTRConfig | None = None, seed: int | None = None, **fields):
        config = with_fields(CSTRConfig, config, fields)
        super().__init__(seed)
        self.config = c = config
        if c.cool_fd > c.cool_fs or c.out_fd > c.out_fs:
            raise SimulatorError("valve dynamic bands f_d must not exceed the static bands f_s")
        self.dt = c.dt
        self.nstates = 4
        self.channel_names = CHANNELS
        self.noutputs = len(CHANNELS)
        sd = (c.sigma_T, c.sigma_T, c.sigma_level, c.sigma_flow, c.sigma_flow, c.sigma_valve)
        self.noise_sd = np.array([*sd, c.sigma_valve, c.sigma_CA])
        q = (c.quant_T, c.quant_T, c.quant_level, c.quant_flow, c.quant_flow, c.quant_valve)
        self._quant = np.array([*q, c.quant_valve, c.quant_CA])
        self._period = int(round(c.analyser_period / c.dt))
        if self._period < 1:
            raise SimulatorError("analyser_period must be at least one sample")
        init = block_rng(self.entropy, _INIT, 0)
        self._feed_level = int(init.integers(-1, 2)) if c.feed_steps else 0
        _, *u0 = steady_state(c)
        self._u0 = tuple(u0)  # PI biases: the nominal valve positions
        # start at rest at the initial feed level: stems there, integrals to match
        self.x0, xc, xo = steady_state(c, c.q_f * (1.0 + c.feed_step * self._feed_level))
        self.x = self.x0.copy()
        self._valve = [xc, xo]  # stem positions
        self._I = [
            Ti * (x - b) / K if K > 0 else 0.0
            for Ti, x, b, K in ((c.Ti_T, xc, u0[0], c.Kc_T), (c.Ti_h, xo, u0[1], c.Kc_h))
        ]  # PI integrals
        self._ou_last: dict[int, np.ndarray | None] = {_TF: None, _CAF: None, _TCIN: None}
        self._lag = float(self.x0[0])  # analyser sample-line state
        self._held_valve = np.array([xc, xo])  # last reported stem positions (before noise)
        self._held_noise = c.sigma_valve * init.standard_normal(2)  # the positioners' readings
        self._held_an = float(self.x0[0])
        self._streams = BlockStream(self._draw)
        self.u_trace = np.empty((0, 2))
        self.valve_trace = np.empty((0, 2))
        self.w_trace = np.empty((0, 4))
        self._burn_in(int(round(c.burn_in_s / c.dt)))

    # -------------------------------------------------------------- disturbances
    def _ou(self, on: bool, stream: int, blk: int, sd: float, tau: float) -> np.ndarray:
        """One OU stream's block [BLOCK] (zeros when off), carried across blocks."""
        if not on or sd == 0:
            return np.zeros(BLOCK)
        u = ou_block(block_rng(self.entropy, stream, blk), BLOCK, np.array([sd]), tau,
                     self.config.dt, self._ou_last[stream])[:, 0]  # fmt: skip
        self._ou_last[stream] = u[-1:]
        return u

    def _draw(self, blk: int) -> tuple[np.ndarray, np.ndarray]:
        """Block ``blk``: disturbances w [BLOCK, 4] = (q_f, C_Af, T_f, T_cin) and sensor noise
        plus spikes v [BLOCK, 8]."""
        c, n = self.config, BLOCK
        level = np.full(n, self._feed_level, dtype=np.float64)
        if c.feed_steps:
            rng = block_rng(self.entropy, _FEED, blk)
            events = np.flatnonzero(poisson_events(rng, n, c.feed_step_rate, c.dt))
            up = rng.random(n) < 0.5
            cur = self._feed_level
            for i in events:  # a few per hour: move to one of the two other levels
                others = [s for s in (-1, 0, 1) if s != cur]
                cur = others[int(up[i])]
                level[i:] = cur
            self._feed_level = cur
        w = np.column_stack([
            c.q_f * (1.0 + c.feed_step * level),
            c.C_Af + self._ou(c.feed_C_ou, _CAF, blk, c.feed_C_sd, c.feed_C_tau),
            c.T_f + self._ou(c.feed_T_ou, _TF, blk, c.feed_T_sd, c.feed_T_tau),
            c.T_cin + self._ou(c.coolant_drift, _TCIN, blk, c.coolant_sd, c.coolant_tau),
        ])  # fmt: skip
        # Gaussian for every channel; the flow meters' replaced by Student-t when heavy_tails
        v = sensor_noise(block_rng(self.entropy, _VG, blk), n, self.noise_sd, None)
        flows = list(_FLOWS)
        if c.heavy_tails:
            v[:, flows] = sensor_noise(block_rng(self.entropy, _VT, blk), n,
                                       self.noise_sd[flows], c.noise_dof)  # fmt: skip
        if c.spikes:
            v[:, flows] += spikes(block_rng(self.entropy, _SPIKES, blk), n, len(flows),
                                  c.spike_prob, c.spike_size * self.noise_sd[flows])  # fmt: skip
        return w, v

    # -------------------------------------------------------------- dynamics
    def _advance(self, j: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        w, v = self._streams.take(j, n)
        dt, hd, w6 = c.dt, 0.5 * c.dt, c.dt / 6.0
        k0, ER, gr = c.k0, c.E_R, -c.dH / c.rho_cp
        A, cvo, Vj = c.area, c.cv_out / 100.0, c.V_j
        ua_v = c.UA / (c.area * c.level_sp) / c.rho_cp  # UA(h) / (rho cp V), constant
        ua_j = c.UA / c.level_sp / (c.rho_cp_j * c.V_j)  # UA(h) / (rho_j cp_j V_j) per m
        cq = c.qc_max / 100.0
        exp, sqrt = math.exp, math.sqrt
        qT = c.quant_T if c.quantise else 0.0
        qh = c.quant_level if c.quantise else 0.0
        Tsp, hsp = c.T_sp, c.level_sp
        KT, TiT, Kh, Tih = c.Kc_T, c.Ti_T, c.Kc_h, c.Ti_h
        uc0, uo0 = self._u0
        stick = c.stiction
        cfs, cfd, ofs, ofd = c.cool_fs, c.cool_fd, c.out_fs, c.out_fd

        X = np.empty((n, 4))
        YT = np.empty(n)
        Yh = np.empty(n)
        U = np.empty((n, 2))
        P = np.empty((n, 2))
        Ca, T, Tj, h = (float(z) for z in self.x)
        IT, Ih = self._I
        xc, xo = self._valve
        wl, vT, vh = w.tolist(), v[:, 0].tolist(), v[:, 2].tolist()
        for i in range(n):
            X[i] = (Ca, T, Tj, h)
            qf, Caf, Tf, Tcin = wl[i]
            # measured T and level, as the detector sees them; the controllers read these
            Tm = T + vT[i]
            hm = h + vh[i]
            if qT > 0:
                Tm = qT * round(Tm / qT)
            if qh > 0:
                hm = qh * round(hm / qh)
            YT[i], Yh[i] = Tm, hm
            # PI commands (both direct acting), conditional integration
            e = Tm - Tsp
            uc = uc0 + KT * (e + IT / TiT)
            if 0.0 < uc < 100.0:
                IT += e * dt
            uc = 0.0 if uc < 0.0 else (100.0 if uc > 100.0 else uc)
            e = hm - hsp
            uo = uo0 + Kh * (e + Ih / Tih)
            if 0.0 < uo < 100.0:
                Ih += e * dt
            uo = 0.0 if uo < 0.0 else (100.0 if uo > 100.0 else uo)
            U[i] = (uc, uo)
            # stems: stick-slip (He et al. 2007) or following the command
            if stick:
                d = uc - xc
                if d > cfs:
                    xc = uc - cfd
                elif d < -cfs:
                    xc = uc + cfd
                d = uo - xo
                if d > ofs:
                    xo = uo - ofd
                elif d < -ofs:
                    xo = uo + ofd
                xc = 0.0 if xc < 0.0 else (100.0 if xc > 100.0 else xc)
                xo = 0.0 if xo < 0.0 else (100.0 if xo > 100.0 else xo)
            else:
                xc, xo = uc, uo
            P[i] = (xc, xo)
            qc, co = cq * xc, cvo * xo

            # RK4 of the balances with valves and disturbances held over the sample
            def f(Ca, T, Tj, h, qf=qf, Caf=Caf, Tf=Tf, Tcin=Tcin, qc=qc, co=co):
                r = k0 * exp(-ER / T) * Ca
                dil = qf / (A * h)
                return (
                    dil * (Caf - Ca) - r,
                    dil * (Tf - T) + gr * r - ua_v * (T - Tj),
                    qc / Vj * (Tcin - Tj) + ua_j * h * (T - Tj),
                    (qf - co * sqrt(h)) / A,
                )

            a1, b1, c1, d1 = f(Ca, T, Tj, h)
            a2, b2, c2, d2 = f(Ca + hd * a1, T + hd * b1, Tj + hd * c1, h + hd * d1)
            a3, b3, c3, d3 = f(Ca + hd * a2, T + hd * b2, Tj + hd * c2, h + hd * d2)
            a4, b4, c4, d4 = f(Ca + dt * a3, T + dt * b3, Tj + dt * c3, h + dt * d3)
            Ca += w6 * (a1 + 2.0 * (a2 + a3) + a4)
            T += w6 * (b1 + 2.0 * (b2 + b3) + b4)
            Tj += w6 * (c1 + 2.0 * (c2 + c3) + c4)
            h += w6 * (d1 + 2.0 * (d2 + d3) + d4)
        if not all(map(math.isfinite, (Ca, T, Tj, h))) or h <= 0.0:
            raise SimulatorError(f"the reactor left its physical range at sample {j + n}")
        self.x = np.array([Ca, T, Tj, h])
        self._I, self._valve = [IT, Ih], [xc, xo]
        self.u_trace, self.valve_trace, self.w_trace = U, P, w
        return X, self._outputs(j, n, X, YT, Yh, P, w, v)

    # -------------------------------------------------------------- sensors
    def _outputs(self, j, n, X, YT, Yh, P, w, v) -> np.ndarray:
        """The 8 channels [n, 8] from the states, the stems and the disturbances."""
        c = self.config
        Y = np.empty((n, 8))
        Y[:, 0], Y[:, 2] = YT, Yh
        Y[:, 1] = X[:, 2] + v[:, 1]
        Y[:, 3] = c.qc_max / 100.0 * P[:, 0] + v[:, 3]
        Y[:, 4] = w[:, 0] + v[:, 4]
        # positioners: a new reading when the stem has moved, repeated while it is stuck
        prev = np.vstack([self._held_valve, P[:-1]])
        for col, k in enumerate(_VALVES):
            moved = P[:, col] != prev[:, col]
            noise = _held(v[:, k], moved, self._held_noise[col])
            self._held_noise[col] = noise[-1]
            Y[:, k] = P[:, col] + noise
        self._held_valve = P[-1].copy()
        # analyser: first-order sample-line lag (exact for C_A held over each sample), read
        # every period samples of the internal clock, held in between
        a = math.exp(-c.dt / c.analyser_tau)
        after, _ = lfilter([1.0 - a], [1.0, -a], X[:, 0], zi=[a * self._lag])
        lag = np.r_[self._lag, after[:-1]]  # the line's state at each sample
        self._lag = float(after[-1])
        update = (j + np.arange(n)) % self._period == 0
        reading = lag + v[:, _AN]
        if c.quantise:
            reading = quantise(reading, self._quant[_AN])
        Y[:, _AN] = _held(reading, update, self._held_an)
        self._held_an = float(Y[-1, _AN])
        if c.quantise:
            Y[:, :_AN] = quantise(Y[:, :_AN], self._quant[:_AN])
        return Y
