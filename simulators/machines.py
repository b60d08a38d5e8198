"""IEEE 14-bus grid with machine, exciter and governor dynamics on the AC network.

A second grid model, independent of :mod:`.ieee14`'s swing equation (eq. 13, the paper's and
:mod:`.realistic`'s): the AC network of ``pypower.case14`` (resistances, line charging,
transformer taps, ``makeYbus``), its five machines (buses 1 and 2 generators, 3, 6 and 8
synchronous condensers) as one-axis (flux-decay) models behind a transient reactance, each
with a static exciter (AVR), the two generators with a droop governor and a turbine lag and
a slow AGC, and the loads as admittances that fluctuate, step and drift. The detector was
not built on it; it is here as a check of what an independent power-system simulator gives.

Per machine ``i`` (per unit on 100 MVA, ``omega_s = 2 pi 60``; Sauer and Pai, "Power System
Dynamics and Stability", the flux-decay model with ``x'q = x'd``), internal EMF
``E_i = E'q_i exp(j delta_i)`` and ``I = Y_red E`` the currents of the network reduced to the
internal nodes (Kron, loads as admittances):

    d delta / dt   = omega_s dw
    2 H d dw / dt  = Pm - Pe - D dw,                Pe = Re(E conj(I))
    T'd0 dE'q / dt = -E'q - (xd - x'd) Id + Efd,     Id + j Iq = I exp(-j (delta - pi/2))
    TA dEfd / dt   = -Efd + KA (Vref - |Vt|),        Vt = E - j x'd I,  0 <= Efd <= 6
    TG dPm / dt    = -Pm + Pref - dw / R             (generators 1, 2; condensers Pm = 0)
    dPref / dt     = -beta Ki dw_coi                 (AGC, participation beta = 0.7, 0.3)

integrated by RK4 at ``dt / 2`` with the loads held over each sample. The operating point is
case14's AC power flow (``runpf``): terminal voltages and angles give ``E``, ``Efd``,
``Vref``, ``Pm``; the loads are the admittances that draw case14's PD + j QD at its voltages.

Loads (every term on/off and sized in :class:`MachineGridConfig`, constant power factor):
an OU fluctuation per load bus (``load_sd`` of its PD, ``load_tau``), Poisson-switched load
steps (``step_rate``, ``step_size``), and a slow drift of all loads (``drift_amplitude``,
``drift_period``); the generators' AGC follows the imbalance. Sensors: each channel's noise
``noise_fraction`` of its own spread in a noise-free pilot run (PMU-grade), Student-t,
quantised at half a noise sd, rare spikes (:class:`~.disturbances.SensorConfig`).

Outputs (54): the five machines' speed deviations ``dw`` [pu], terminal voltages ``|Vt|``,
active and reactive power at the terminals ``Pe`` and ``Qe``, field voltages ``Efd``; the
nine other buses' voltage magnitudes; the twenty branches' active power at their from-end.
Measured (seed 1, 5 minutes): frequency sd 33 mHz (largest deviation 0.12 Hz), line-flow sd
0.01-0.03 pu; 0.5 ms a sample (RK4 in numpy), so an hour of 50 Hz data takes about 100 s.

Machine and control constants (documented choices, not from data; typical of Kundur's and
Sauer and Pai's examples, on the system base): ``H`` = :data:`~.ieee14.GENERATOR_H`;
``x'd`` 0.06, 0.12, 0.25, 0.25, 0.25; ``xd`` 6 ``x'd``; ``T'd0`` 7, 6, 5, 5, 5 s; ``D`` 10;
``KA`` 30, ``TA`` 0.05 s; ``R`` 0.02 and 0.04 (5 % on about 250 and 125 MVA), ``TG``
0.5 s; ``Ki`` 3 (the AGC restores frequency with a time constant of about 40 s).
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
    with_fields,
)
from .ieee14 import GENERATOR_H

# stream ids of the independent random streams
_INIT, _OU, _STEPS, _V, _SPIKES = range(5)

OMEGA_S = 2 * np.pi * 60.0
#: machine buses (1-based), the generators among them (governor, AGC) and their AGC shares
MACHINE_BUSES = (1, 2, 3, 6, 8)
GOVERNED = (0, 1)
AGC_SHARE = np.array([0.7, 0.3, 0.0, 0.0, 0.0])
XD_PRIME = np.array([0.06, 0.12, 0.25, 0.25, 0.25])
XD = 6.0 * XD_PRIME
TD0_PRIME = np.array([7.0, 6.0, 5.0, 5.0, 5.0])
#: lumps the damper windings and stabilisers: the swing modes (1.5-3.2 Hz) at 3-5 % damping
DAMPING = 10.0
KA, TA, EFD_MAX = 30.0, 0.05, 6.0
#: droop on the system base (5 % on about 250 and 125 MVA of the two generators)
DROOP = np.array([0.02, 0.04, 1.0, 1.0, 1.0])
TG, KI = 0.5, 3.0
#: states per machine: delta, dw, E'q, Efd, Pm, Pref
NS = 6
#: RK4 steps per sample (the fastest modes, the exciter's 1/TA = 20/s and the swing of the
#: machine at bus 1, are well inside RK4's stability region at dt / 2 = 0.01 s)
SUBSTEPS = 2


class MachineGridConfig(SensorConfig):
    """Parameters of :class:`MachineGrid` (our choices; unknown fields are refused)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt: float = Field(0.02, gt=0, description="sample period [s] (50 Hz); RK4 at dt / 2.")
    load_ou: bool = Field(True, description="OU fluctuation of each load.")
    load_sd: float = Field(0.05, ge=0, description="OU sd relative to the load's case14 PD.")
    load_tau: float = Field(10.0, gt=0, description="OU correlation time [s].")
    load_steps: bool = Field(True, description="Poisson-switched load steps.")
    step_rate: float = Field(1.0 / 60.0, ge=0, description="load-step events per second.")
    step_size: float = Field(0.05, ge=0, description="size of a load step [pu] (5 MW).")
    drift: bool = Field(True, description="slow sinusoidal drift of all loads.")
    drift_amplitude: float = Field(0.1, ge=0, lt=1, description="relative drift amplitude.")
    drift_period: float = Field(900.0, gt=0, description="drift period [s] (15 min).")
    noise_fraction: float = Field(
        0.1, gt=0, description="sensor sd as this fraction of each channel's noise-free sd."
    )
    pilot_s: float = Field(300.0, gt=0, description="noise-free run that sizes the noise.")
    burn_in_s: float = Field(60.0, ge=0, description="seconds run before sample 0.")


def _case14_operating_point() -> dict:
    """case14's AC power flow, its bus admittance matrix and its branch data."""
    from pypower.api import ppoption, runpf
    from pypower.case14 import case14
    from pypower.ext2int import ext2int
    from pypower.makeYbus import makeYbus

    res, ok = runpf(case14(), ppoption(VERBOSE=0, OUT_ALL=0))
    if not ok:
        raise SimulatorError("case14 power flow did not converge")
    ppc = ext2int(res)
    Ybus, Yf, _ = makeYbus(ppc["baseMVA"], ppc["bus"], ppc["branch"])
    bus = ppc["bus"]
    V = bus[:, 7] * np.exp(1j * np.deg2rad(bus[:, 8]))
    base = ppc["baseMVA"]
    S_load = (bus[:, 2] + 1j * bus[:, 3]) / base
    return {
        "Ybus": np.asarray(Ybus.todense()),
        "Yf": np.asarray(Yf.todense()),
        "V": V,
        "S_load": S_load,
        "lines": [(int(r[0]) + 1, int(r[1]) + 1) for r in ppc["branch"]],
        "from": ppc["branch"][:, 0].astype(int),
    }


class MachineGrid(BlockPlant):
    """The IEEE 14-bus AC grid with machine, exciter and governor dynamics (module doc).

    Examples
    --------
    >>> plant = MachineGrid(seed=0, pilot_s=20.0, burn_in_s=0.0)
    >>> x, y = plant.simulate(100)
    >>> x.shape, y.shape, plant.dt, plant.channel_names[:2]
    ((100, 30), (100, 54), 0.02, ('dw_1', 'dw_2'))
    """

    def __init__(
        self,
        config: MachineGridConfig | None = None,
        seed: int | None = None,
        *,
        _quiet: bool = False,
        **fields,
    ) -> None:
        config = with_fields(MachineGridConfig, config, fields)
        super().__init__(seed)
        self.config = c = config
        self.dt = c.dt
        op = _case14_operating_point()
        self.lines = op["lines"]
        gen = np.array(MACHINE_BUSES) - 1
        self._gen = gen
        self._other = np.setdiff1d(np.arange(op["V"].size), gen)
        self._Yf, self._from = op["Yf"], op["from"]
        # loads: the admittances that draw PD + j QD at the power-flow voltages (pf held)
        V0, S_load = op["V"], op["S_load"]
        self._y_load0 = np.conj(S_load) / np.abs(V0) ** 2
        self._load_buses = np.flatnonzero(S_load.real > 0)
        self._Pd = S_load.real[self._load_buses]
        # the network seen from the internal nodes: Ybus plus the transient reactances
        self._y_gen = 1.0 / (1j * XD_PRIME)
        self._Ynet = op["Ybus"].copy()
        self._Ynet[gen, gen] += self._y_gen
        # the operating point: machine powers, terminal currents, EMFs, Efd, Vref, Pm
        S_gen = (V0 * np.conj(op["Ybus"] @ V0) + S_load)[gen]
        Vt = V0[gen]
        I = np.conj(S_gen / Vt)
        E = Vt + 1j * XD_PRIME * I
        delta, Eq = np.angle(E), np.abs(E)
        Id = (I * np.exp(-1j * (delta - np.pi / 2))).real
        Efd = Eq + (XD - XD_PRIME) * Id
        self._Vref = np.abs(Vt) + Efd / KA
        Pm = np.where(np.isin(np.arange(gen.size), GOVERNED), S_gen.real, 0.0)
        x0 = np.zeros((gen.size, NS))
        x0[:, 0], x0[:, 2], x0[:, 3], x0[:, 4], x0[:, 5] = delta, Eq, Efd, Pm, Pm
        self._H = np.array([GENERATOR_H[b] for b in MACHINE_BUSES])
        self._governed = np.isin(np.arange(gen.size), GOVERNED)
        self.nstates = NS * gen.size
        self.channel_names = (
            tuple(f"{q}_{b}" for q in ("dw", "Vt", "Pe", "Qe", "Efd") for b in MACHINE_BUSES)
            + tuple(f"V_{b + 1}" for b in self._other)
            + tuple(f"P_{i}-{j}" for i, j in self.lines)
        )
        self.noutputs = len(self.channel_names)
        self.loads = GridLoads(c.load_sd * self._Pd, block_rng(self.entropy, _INIT, 0), _OU, _STEPS)
        self._quiet = _quiet
        self.noise_sd = np.zeros(self.noutputs)
        if not _quiet:
            # each channel's noise a fraction of its own spread in a noise-free pilot run
            # (the same seed and disturbances, without the sensors)
            pilot = MachineGrid(c.model_copy(update={"poll_every": 1}), seed, _quiet=True)
            spread = pilot.simulate(int(round(c.pilot_s / c.dt)))[1].std(axis=0)
            self.noise_sd = c.noise_fraction * np.where(spread > 0, spread, 1e-9)
        self.quant = 0.5 * self.noise_sd
        self._streams = BlockStream(self._draw)
        self.x = x0.ravel()
        self._burn_in(int(round(c.burn_in_s / c.dt)))

    # -------------------------------------------------------------- disturbances
    def _draw(self, blk: int) -> tuple[np.ndarray, np.ndarray]:
        """Block ``blk``: the load scale of each load bus [BLOCK, loads] (1: case14's) and the
        sensor noise plus spikes [BLOCK, 54] (zero in the pilot run)."""
        c, n = self.config, BLOCK
        t = (blk * BLOCK + np.arange(n)) * c.dt
        dP = self.loads.deviations(c, self.entropy, blk, n)
        scale = np.maximum(self.loads.drift(c, t)[:, None] + dP / self._Pd, 0.05)
        v = (
            np.zeros((n, self.noutputs))
            if self._quiet
            else sensor_block(c, self.entropy, blk, n, self.noise_sd, _V, _SPIKES)
        )
        return scale, v

    # -------------------------------------------------------------- network and dynamics
    def _reduce(self, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network reduced to the internal nodes for load scales ``scale``, and the map
        from the internal EMFs to the bus voltages (Kron reduction)."""
        y_load = self._y_load0.copy()
        y_load[self._load_buses] *= scale
        Y = self._Ynet + np.diag(y_load)
        n_bus = Y.shape[0]
        gen = self._gen
        # internal nodes i (EMF E), buses b: [I_i; 0] = [[y, -y P]; [-P' y, Y]] [E; V]
        A = np.zeros((gen.size, n_bus), dtype=complex)
        A[np.arange(gen.size), gen] = -self._y_gen
        V_of_E = -np.linalg.solve(Y, A.T)  # V = V_of_E @ E
        Y_red = np.diag(self._y_gen) + A @ V_of_E
        return Y_red, V_of_E

    def _rates(self, x: np.ndarray, Y_red: np.ndarray) -> tuple[np.ndarray, tuple]:
        """dx/dt of the machine states x [5, 6], and the electrical quantities."""
        delta, dw, Eq, Efd, Pm, Pref = x.T
        E = Eq * np.exp(1j * delta)
        I = Y_red @ E
        S = E * np.conj(I)
        Pe = S.real
        Id = (I * np.exp(-1j * (delta - np.pi / 2))).real
        Vt = E - 1j * XD_PRIME * I
        vt = np.abs(Vt)
        dx = np.empty_like(x)
        dx[:, 0] = OMEGA_S * dw
        dx[:, 1] = (Pm - Pe - DAMPING * dw) / (2 * self._H)
        dx[:, 2] = (-Eq - (XD - XD_PRIME) * Id + Efd) / TD0_PRIME
        dEfd = (-Efd + KA * (self._Vref - vt)) / TA
        dx[:, 3] = np.where((Efd <= 0) & (dEfd < 0) | (Efd >= EFD_MAX) & (dEfd > 0), 0, dEfd)
        coi = (self._H * dw).sum() / self._H.sum()
        dx[:, 4] = np.where(self._governed, (-Pm + Pref - dw / DROOP) / TG, 0.0)
        dx[:, 5] = -AGC_SHARE * KI * coi
        return dx, (E, I, Vt, vt, S)

    def _advance(self, j: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        scale, v = self._streams.take(j, n)
        h = self.config.dt / SUBSTEPS
        X = np.empty((n, self.nstates))
        Yc = np.empty((n, self.noutputs))
        x = self.x.reshape(-1, NS).copy()
        for i in range(n):
            X[i] = x.ravel()
            Y_red, V_of_E = self._reduce(scale[i])
            _, (E, I, Vt, vt, _) = self._rates(x, Y_red)
            S = Vt * np.conj(I)  # at the terminals
            V = V_of_E @ E
            flows = (V[self._from] * np.conj(self._Yf @ V)).real
            Yc[i] = np.concatenate(
                (x[:, 1], vt, S.real, S.imag, x[:, 3], np.abs(V[self._other]), flows)
            )
            for _ in range(SUBSTEPS):  # RK4, the loads held over the sample
                k1 = self._rates(x, Y_red)[0]
                k2 = self._rates(x + 0.5 * h * k1, Y_red)[0]
                k3 = self._rates(x + 0.5 * h * k2, Y_red)[0]
                k4 = self._rates(x + h * k3, Y_red)[0]
                x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
                x[:, 3] = np.clip(x[:, 3], 0.0, EFD_MAX)
            if not np.all(np.isfinite(x)):
                raise SimulatorError("the machine grid diverged")
        self.x = x.ravel()
        Y = Yc + v
        if not self._quiet and self.config.quantise:
            Y = quantise(Y, self.quant)
        return X, Y
