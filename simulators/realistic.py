"""IEEE 14-bus swing dynamics under realistic operation: loaded, fluctuating, drifting, with
heavy-tailed quantised sensors and bad data. Data the detector was not designed on.

Network and dynamics are :class:`~fmguard.simulators.ieee14.IEEE14`'s, unchanged: the 14 buses
and 20 branches of ``pypower.case14``, B_ij = 1/x_ij, inertias and dampings as documented
there, forward Euler at dt = 0.02 s, y = [omega_1..omega_14, F_1..F_20] in R^34 (eq. 13 with
an injection P[k]):

    delta[k+1] = delta[k] + dt (omega_{2..14}[k] - omega_1[k])
    omega[k+1] = omega[k] + dt M^-1 (P[k] - D omega[k] - E' B sin(E p[k])) + w[k]
    y[k]       = Q( h(x[k]) + v[k] + s[k] )

What is added (every term on/off and sized in :class:`RealisticIEEE14Config`):

- **Operating point** (``loaded``): P0 = (Pg - Pd)/baseMVA of ``pypower.case14`` (gen column
  PG, bus column PD), with slack bus 1 taking the balance of the lossless model (219.0 MW
  instead of case14's 232.4 MW, which include 13.4 MW of losses). The paper's eq. 13 has no
  injection (``loaded=False`` gives P0 = 0, IEEE14's default).
- **Fluctuating loads** (``load_ou``): each of the 11 load buses of case14 (PD > 0: buses 2-6,
  9-14) draws an extra u_i[k], an OU process (:mod:`.disturbances`) with stationary sd
  ``load_sd`` [pu] and correlation time ``load_tau`` [s], independent across buses, started
  from its stationary law.
- **Load steps** (``load_steps``): a switched load of ``step_size`` [pu] at each load bus; events
  arrive as one Poisson process of rate ``step_rate`` [1/s] over the whole grid, each toggling
  the switch of a uniformly drawn load bus. Each switch starts on or off with probability 1/2
  (its stationary law) and is centred, so it adds +-step_size/2.
- **Drift of the operating point** (``drift``): all of P0 (generation and load together, i.e. the
  dispatch follows the slow load trend) is scaled by 1 + A sin(2 pi t / T_d + phi), A =
  ``drift_amplitude``, T_d = ``drift_period`` [s], phi uniform (random phase: stationary).
- The imbalance of the fast load terms (OU, steps) is not dispatched: it is absorbed through the
  damping terms D omega (load damping and generator droop of the model), as a frequency offset
  of about sum(dP)/sum(h).
- **Process noise** w[k] ~ N(0, sigma_w^2) on the frequencies, as IEEE14 but with sigma_w =
  0.001 instead of 0.01 (ours): IEEE14's 0.01 per step is, at bus 1 (m = 8), a white power
  noise of sd 4 pu that swings the 1-2 flow by ~30 sigma_f; here the loads carry the
  variability and w only keeps the swing modes excited.
- **Sensor noise** v[k] with IEEE14's (the paper's) sd sigma_omega = 0.035, sigma_f = 0.05;
  Student-t with ``noise_dof`` degrees of freedom scaled to the same sd when ``heavy_tails``.
- **Quantisation** Q (``quantise``): steps ``quant_omega``, ``quant_flow``.
- **Bad data** s[k] (``spikes``): each sample of each channel, with probability ``spike_prob``,
  +-``spike_size`` noise sd.
- **Burn-in**: the state starts at the equilibrium of the initial injection (all frequencies at
  sum(P)/sum(h), angles solving the lossless power flow by Newton) and runs ``burn_in_s``
  seconds before sample 0, so the swing response to w and the loads is stationary too.

Size at the defaults (one hour, seed 1, noise-free outputs): line-flow sd 0.6-4.3 sigma_f
(median 1.3), frequency sd ~0.4-0.6 sigma_omega, largest branch angle 14 degrees, |omega| <
0.12; an hour of 50 Hz data takes 3-7 s (2 shared cores).

The inertia and damping values, the load-process parameters and all the defaults below are our
choices (documented per field), not from data; pypower case14 is the source of the network and
the operating point only.
"""

from __future__ import annotations

import numpy as np
from pydantic import ConfigDict, Field

from .base import SimulatorError
from .disturbances import (
    BLOCK,
    BlockPlant,
    BlockStream,
    GridLoads,
    SensorConfig,
    block_rng,
    quantise,
    sensor_block,
    sensor_noise,
    with_fields,
)
from .ieee14 import IEEE14, N_BUS, N_LINE, N_OUT, N_STATE

# stream ids of the independent random streams
_INIT, _OU, _STEPS, _W, _V, _SPIKES = range(6)


class RealisticIEEE14Config(SensorConfig):
    """Parameters of :class:`RealisticIEEE14`; the defaults switch every feature on at a
    moderate level (our choices). Unknown fields are refused."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt: float = Field(0.02, gt=0, description="Euler step [s] (paper: 0.02 s, 50 Hz).")
    sigma_omega: float = Field(0.035, ge=0, description="frequency sensor sd (paper: 0.035).")
    sigma_f: float = Field(0.05, ge=0, description="line-flow sensor sd [pu] (paper: 0.05).")
    sigma_w: float = Field(
        0.001, ge=0, description="process noise sd on the frequencies per step (IEEE14: 0.01)."
    )
    loaded: bool = Field(True, description="operate at the case14 dispatch (else P0 = 0).")
    load_ou: bool = Field(True, description="OU load fluctuation on each load bus.")
    load_sd: float = Field(
        0.25, ge=0, description="stationary sd of each OU load, relative to its case14 PD."
    )
    load_tau: float = Field(5.0, gt=0, description="OU correlation time [s].")
    load_steps: bool = Field(True, description="Poisson-switched load steps.")
    step_rate: float = Field(1.0 / 60.0, ge=0, description="load-step events per second.")
    step_size: float = Field(0.1, ge=0, description="size of a load step [pu] (10 MW).")
    drift: bool = Field(True, description="slow sinusoidal drift of the dispatch.")
    drift_amplitude: float = Field(0.1, ge=0, lt=1, description="relative drift amplitude.")
    drift_period: float = Field(900.0, gt=0, description="drift period [s] (15 min).")
    quant_omega: float = Field(0.005, ge=0, description="frequency quantisation step.")
    quant_flow: float = Field(0.01, ge=0, description="flow quantisation step [pu] (1 MW).")
    burn_in_s: float = Field(60.0, ge=0, description="seconds run before sample 0.")
    noise_fraction: float | None = Field(
        None,
        gt=0,
        description="sensor sd as this fraction of each channel's noise-free sd (PMU-grade "
        "sensors; None: sigma_omega, sigma_f); quantisation steps become half a sensor sd",
    )
    pilot_s: float = Field(600.0, gt=0, description="noise-free run that sizes noise_fraction.")


def channel_names_ieee14(lines) -> tuple[str, ...]:
    """``omega_1..omega_14`` then ``F_i-j`` per branch (pypower's order)."""
    return tuple(f"omega_{i}" for i in range(1, N_BUS + 1)) + tuple(f"F_{i}-{j}" for i, j in lines)


def case14_injections() -> tuple[np.ndarray, np.ndarray]:
    """Balanced lossless injections P0 [14] (pu, slack bus 1) and the loads PD [14] (pu)."""
    from pypower.case14 import case14

    case = case14()
    base = case["baseMVA"]
    Pd = case["bus"][:, 2].astype(np.float64) / base
    P = -Pd.copy()
    for row in case["gen"]:
        P[int(row[0]) - 1] += row[1] / base
    P[0] -= P.sum()  # slack bus 1 balances the lossless model
    return P, Pd


class RealisticIEEE14(BlockPlant):
    """IEEE 14-bus plant under fluctuating, stepping, drifting load with realistic sensors.

    Parameters
    ----------
    config
        a :class:`RealisticIEEE14Config` (default: all features on, module docstring).
    seed
        seed of all random streams (``None``: fresh entropy). The same seed gives the same
        trajectory whether read by ``step()`` or ``simulate(N)`` in any split; each feature has
        its own stream, so switching one off leaves the others' draws unchanged.
    **fields
        overrides of config fields, e.g. ``RealisticIEEE14(seed=0, spikes=False)``.

    Attributes: ``dt``, ``noise_sd`` [34], ``channel_names``, ``nstates`` = 27,
    ``noutputs`` = 34, ``base`` (the :class:`IEEE14` whose network and dynamics are used),
    ``P0`` [14], ``P_trace`` [N, 14] (the injections of the last ``simulate``).

    Examples
    --------
    >>> plant = RealisticIEEE14(seed=0)
    >>> x, y = plant.simulate(500)
    >>> x.shape, y.shape, plant.dt
    ((500, 27), (500, 34), 0.02)
    """

    def __init__(
        self, config: RealisticIEEE14Config | None = None, seed: int | None = None, **fields
    ) -> None:
        config = with_fields(RealisticIEEE14Config, config, fields)
        super().__init__(seed)
        self.config = c = config
        self.base = IEEE14(dt=c.dt, sigma_omega=c.sigma_omega, sigma_f=c.sigma_f, sigma_w=c.sigma_w)
        self.dt = c.dt
        self.nstates, self.noutputs = N_STATE, N_OUT
        self.channel_names = channel_names_ieee14(self.base.lines)
        self.noise_sd = np.r_[np.full(N_BUS, c.sigma_omega), np.full(N_LINE, c.sigma_f)]
        self.quant = np.r_[np.full(N_BUS, c.quant_omega), np.full(N_LINE, c.quant_flow)]
        if c.noise_fraction is not None:
            # PMU-grade sensors: each channel's noise a fixed fraction of its own spread, measured
            # on a noise-free run of the same plant (its own seed: the spread, not the path)
            quiet = c.model_copy(
                update={
                    "noise_fraction": None,
                    "sigma_omega": 0.0,
                    "sigma_f": 0.0,
                    "spikes": False,
                    "quantise": False,
                    "poll_every": 1,  # the spread of the plant, every step of it
                }  # fmt: skip
            )
            spread = RealisticIEEE14(quiet, seed=seed).simulate(int(c.pilot_s / c.dt))[1].std(0)
            self.noise_sd = c.noise_fraction * spread
            self.quant = 0.5 * self.noise_sd
        P0, self.Pd = case14_injections()
        self.load_mask = self.Pd > 0
        self.P0 = P0 if c.loaded else np.zeros(N_BUS)
        self.load_buses = np.flatnonzero(self.load_mask) + 1
        #: OU sd per load bus [pu]: load_sd times the bus's nominal load
        self.load_sd = c.load_sd * self.Pd[self.load_mask]
        self.loads = GridLoads(self.load_sd, block_rng(self.entropy, _INIT, 0), _OU, _STEPS)
        # constant parts of the recursion
        b = self.base
        self._E, self._ET, self._B = b.E, np.ascontiguousarray(b.E.T), b.B
        self._dt_m, self._h = c.dt / b.m, b.h
        self._streams = BlockStream(self._draw)
        self.P_trace = np.empty((0, N_BUS))
        P_init = self._streams.take(0, 1)[0][0]
        self.x = self.equilibrium(P_init)
        self._burn_in(int(round(c.burn_in_s / c.dt)))

    # -------------------------------------------------------------- disturbances
    def _draw(self, blk: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Block ``blk``: injections P [BLOCK, 14], process noise w [BLOCK, 14] and sensor
        noise plus spikes v [BLOCK, 34]."""
        c, n = self.config, BLOCK
        t = (blk * BLOCK + np.arange(n)) * c.dt
        # dispatch and load together: P0 (1 + A sin(2 pi t / T_d + phi))
        P = np.outer(self.loads.drift(c, t), self.P0)
        dload = self.loads.deviations(c, self.entropy, blk, n)
        P[:, self.load_mask] -= dload  # more load = less injection
        w = sensor_noise(block_rng(self.entropy, _W, blk), n, np.full(N_BUS, c.sigma_w), None)
        v = sensor_block(c, self.entropy, blk, n, self.noise_sd, _V, _SPIKES)
        return P, w, v

    # -------------------------------------------------------------- dynamics
    def equilibrium(self, P: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        """The synchronous equilibrium x [27] of injection P [14]: all frequencies at
        omega_s = sum(P)/sum(h), angles solving E' B sin(E p) = P - h omega_s (Newton from the
        case14 angles)."""
        b = self.base
        omega_s = P.sum() / b.h.sum()
        target = (P - b.h * omega_s)[1:]
        delta = b.x0[: N_BUS - 1].copy()
        for _ in range(50):
            x = np.r_[delta, np.zeros(N_BUS)]
            p = b.angles(x)
            r = (b.E.T @ (b.B * np.sin(b.E @ p)))[1:] - target
            if np.max(np.abs(r)) < tol:
                break
            J = (b.E.T @ ((b.B * np.cos(b.E @ p))[:, None] * b.E) @ b.R)[1:]
            delta -= np.linalg.solve(J, r)
        else:
            raise SimulatorError("no power-flow solution for the initial injection")
        return np.r_[delta, np.full(N_BUS, omega_s)]

    def _advance(self, j: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        P, w, v = self._streams.take(j, n)
        E, ET, B, dt, dt_m, h = self._E, self._ET, self._B, c.dt, self._dt_m, self._h
        X = np.empty((n, N_STATE))
        Yc = np.empty((n, N_OUT))
        x = self.x
        p = np.zeros(N_BUS)
        nd = N_BUS - 1
        for i in range(n):
            X[i] = x
            delta, omega = x[:nd], x[nd:]
            p[1:] = delta
            flows = B * np.sin(E @ p)  # F_l = B_l sin(p_i - p_j)
            Yc[i, :N_BUS] = omega
            Yc[i, N_BUS:] = flows
            # delta[k+1] = delta + dt (omega_i - omega_1)
            # omega[k+1] = omega + dt M^-1 (P - D omega - E' B sin(E p)) + w
            x = np.concatenate(
                (
                    delta + dt * (omega[1:] - omega[0]),
                    omega + dt_m * (P[i] - h * omega - ET @ flows) + w[i],
                )
            )
        self.x = x
        self.P_trace = P
        Y = Yc + v
        if c.quantise:
            Y = quantise(Y, self.quant)
        return X, Y
