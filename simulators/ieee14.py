"""IEEE 14-bus swing dynamics (Sec. IV-B, eq. 13), forward Euler, with analytic Jacobians.

    m_i p_i'' + h_i p_i' = P_i - sum_{j in N_i} B_ij sin(p_i - p_j)           (eq. 13)

Network: the 14 buses and 20 branches of ``pypower.case14`` (the IEEE 14-bus power-flow case,
baseMVA 100), B_ij = 1/x_ij in per unit (transformer taps and resistances ignored, as in the
paper's DC-style model). Branch order is pypower's: 1-2, 1-5, 2-3, 2-4, 2-5, 3-4, 4-5, 4-7,
4-9, 5-6, 6-11, 6-12, 6-13, 7-8, 7-9, 9-10, 9-14, 10-11, 12-13, 13-14. (The authors' scripts
used x instead of 1/x, repeated 0.25202 for branch 6-11 and omitted B from the flows; field
notes, section 2.) The paper's equation has no injection: ``P`` defaults to zero.

State (27): x = [delta_2..delta_14, omega_1..omega_14], delta_i = p_i - p_1 (bus 1 is the
angle reference, p_1 = 0 in the relative frame), omega_i = p_i'. Outputs (34):
y = [omega_1..omega_14, F_1..F_20], F_l = B_l sin(p_i - p_j) for branch l = (i, j).

Forward Euler with dt = 0.02 s:  x[k+1] = f(x[k]) + w[k],

    delta[k+1] = delta[k] + dt (omega_{2..14}[k] - omega_1[k])
    omega[k+1] = omega[k] + dt M^-1 (P - D omega[k] - E' B sin(E p[k]))

with E the 20x14 branch-bus incidence matrix (+1 at i, -1 at j).

Inertia and damping (documented choices):
- generator buses 1, 2, 3, 6, 8: H = 4.0, 6.5, 5.0, 5.0, 5.0 s, the GENROU inertia constants of
  the IEEE 14-bus dynamic case shipped by ANDES (``andes/cases/ieee14/ieee14.dyr``, CURENT);
  m_i = 2 H_i. That file sets the machine damping D = 0 (damping comes from the controllers it
  also models, which eq. 13 does not), so h_i = 2 pu is our choice for generator buses.
- load buses: small inertia m_i = 0.2 and load damping h_i = 2 pu (frequency-dependent load,
  as in structure-preserving models); our choice, not from data.
- m_i = 2 H_i is the swing equation with frequency in per unit of the 60 Hz base (time in s).
  The physical m_i = 2 H_i / (2 pi 60) would make forward Euler at dt = 0.02 s unstable
  (spectral radius ~36); with the values above rho(F) = 0.9988 at the synchronous state and
  the swing modes lie between ~0.07 and ~2.7 Hz.

Excitation (so that detection is non-trivial): x[0] takes the case14 power-flow angles (column
VA, relative to bus 1) with zero frequencies, so the network swings from that state towards
synchrony, and process noise w ~ N(0, Sigma_w) with Sigma_w = diag(0_13, sigma_w^2 1_14),
sigma_w = 0.01 per step on the frequencies, keeps it excited (stationary frequency standard
deviations ~0.03-0.06, comparable to the measurement noise sigma_omega = 0.035). The
measurement noise is the paper's: Sigma_v = diag(0.035^2 1_14, 0.05^2 1_20).
"""

from __future__ import annotations

import numpy as np

from .base import Plant, SimulatorError, as_matrix

N_BUS = 14
N_LINE = 20
N_STATE = 2 * N_BUS - 1
N_OUT = N_BUS + N_LINE
#: generator buses (1-based) and their GENROU inertia constants H [s] (ANDES ieee14.dyr)
GENERATOR_H = {1: 4.0, 2: 6.5, 3: 5.0, 6: 5.0, 8: 5.0}
GENERATOR_DAMPING = 2.0
LOAD_INERTIA = 0.2
LOAD_DAMPING = 2.0


def case14_network() -> dict:
    """Branches (1-based bus pairs), reactances x, B = 1/x and power-flow angles from pypower."""
    from pypower.case14 import case14

    case = case14()
    branch = case["branch"]
    lines = [(int(r[0]), int(r[1])) for r in branch]
    x = branch[:, 3].astype(np.float64)
    va = np.deg2rad(case["bus"][:, 8].astype(np.float64))
    return {"lines": lines, "x": x, "B": 1.0 / x, "angles": va - va[0], "baseMVA": case["baseMVA"]}


class IEEE14(Plant):
    """The 14-bus swing model: f, h, their Jacobians, and a steppable noisy plant.

    Parameters
    ----------
    dt
        Euler step (paper: 0.02 s).
    sigma_omega, sigma_f
        measurement-noise standard deviations (paper: 0.035, 0.050).
    sigma_w
        process-noise standard deviation on the frequencies per step (ours: 0.01).
    m, h
        per-bus inertia and damping [14]; defaults in the module docstring.
    P
        per-bus injections [14] (default 0: the paper's eq. 13 has none).
    x0
        initial state [27] (default: case14 power-flow angles, zero frequencies).
    trials
        ``None`` for one plant, or B for a batch of independent trials (states [B, 27]).
    seed
        noise seed.
    """

    def __init__(
        self,
        dt: float = 0.02,
        sigma_omega: float = 0.035,
        sigma_f: float = 0.05,
        sigma_w: float = 0.01,
        m=None,
        h=None,
        P=None,
        x0=None,
        trials: int | None = None,
        seed: int | None = None,
    ) -> None:
        if dt <= 0:
            raise SimulatorError(f"dt must be > 0, got {dt}")
        if min(sigma_omega, sigma_f, sigma_w) < 0:
            raise SimulatorError("noise standard deviations must be >= 0")
        net = case14_network()
        self.lines, self.B, self.x_line = net["lines"], net["B"], net["x"]
        self.dt = dt
        E = np.zeros((N_LINE, N_BUS))
        for l, (i, j) in enumerate(self.lines):
            E[l, i - 1], E[l, j - 1] = 1.0, -1.0
        self.E = E
        # p = R delta: p_1 = 0, p_i = delta_i
        self.R = np.vstack([np.zeros((1, N_BUS - 1)), np.eye(N_BUS - 1)])
        # delta' = T omega = omega_{2..14} - omega_1
        self.T = np.hstack([-np.ones((N_BUS - 1, 1)), np.eye(N_BUS - 1)])
        gen = np.array([b in GENERATOR_H for b in range(1, N_BUS + 1)])
        H = np.array([GENERATOR_H.get(b, 0.0) for b in range(1, N_BUS + 1)])
        default_m = np.where(gen, 2.0 * H, LOAD_INERTIA)
        default_h = np.where(gen, GENERATOR_DAMPING, LOAD_DAMPING)
        self.m = default_m if m is None else as_matrix("m", m, (N_BUS,))
        self.h = default_h if h is None else as_matrix("h", h, (N_BUS,))
        if np.any(self.m <= 0) or np.any(self.h < 0):
            raise SimulatorError("inertias must be > 0 and dampings >= 0")
        self.P = np.zeros(N_BUS) if P is None else as_matrix("P", P, (N_BUS,))
        self.sigma_omega, self.sigma_f, self.sigma_w = sigma_omega, sigma_f, sigma_w
        self.Sigma_v = np.diag(np.r_[np.full(N_BUS, sigma_omega**2), np.full(N_LINE, sigma_f**2)])
        self.Sigma_w = np.diag(np.r_[np.zeros(N_BUS - 1), np.full(N_BUS, sigma_w**2)])
        self.x0 = (
            np.r_[net["angles"][1:], np.zeros(N_BUS)]
            if x0 is None
            else as_matrix("x0", x0, (N_STATE,))
        )
        self.nstates, self.noutputs = N_STATE, N_OUT
        self.trials = trials
        self.rng = np.random.default_rng(seed)
        self.x = self.x0.copy() if trials is None else np.tile(self.x0, (trials, 1))
        self.k = 0

    # ------------------------------------------------------------------ model
    def angles(self, x: np.ndarray) -> np.ndarray:
        """Bus angles p [.., 14] (p_1 = 0) from the state."""
        return x[..., : N_BUS - 1] @ self.R.T

    def f(self, x: np.ndarray) -> np.ndarray:
        """Forward-Euler transition f(x) (module docstring); x [.., 27]."""
        delta, omega = x[..., : N_BUS - 1], x[..., N_BUS - 1 :]
        flows = np.sin(self.angles(x) @ self.E.T) * self.B  # B_l sin(p_i - p_j)
        # delta[k+1] = delta + dt (omega_i - omega_1)
        delta_next = delta + self.dt * (omega @ self.T.T)
        # omega[k+1] = omega + dt M^-1 (P - D omega - E' B sin(E p))
        omega_next = omega + self.dt * (self.P - self.h * omega - flows @ self.E) / self.m
        return np.concatenate([delta_next, omega_next], axis=-1)

    def h_out(self, x: np.ndarray) -> np.ndarray:
        """Measurement function h(x) = [omega (14), B sin(E p) (20)]."""
        flows = np.sin(self.angles(x) @ self.E.T) * self.B
        return np.concatenate([x[..., N_BUS - 1 :], flows], axis=-1)

    def F_jac(self, x: np.ndarray) -> np.ndarray:
        """Analytic Jacobian df/dx [27, 27] at one state x [27]."""
        cos_b = np.cos(self.E @ self.angles(x)) * self.B
        # d(E' B sin(E R delta))/d delta = E' diag(B cos) E R
        L_red = self.E.T @ (cos_b[:, None] * self.E) @ self.R
        n1 = N_BUS - 1
        F = np.eye(N_STATE)
        F[:n1, n1:] += self.dt * self.T
        F[n1:, :n1] -= self.dt * L_red / self.m[:, None]
        F[n1:, n1:] -= self.dt * np.diag(self.h / self.m)
        return F

    def H_jac(self, x: np.ndarray) -> np.ndarray:
        """Analytic Jacobian dh/dx [34, 27] at one state x [27]."""
        cos_b = np.cos(self.E @ self.angles(x)) * self.B
        H = np.zeros((N_OUT, N_STATE))
        H[:N_BUS, N_BUS - 1 :] = np.eye(N_BUS)
        H[N_BUS:, : N_BUS - 1] = (cos_b[:, None] * self.E) @ self.R
        return H

    # ------------------------------------------------------------------ plant
    def _noise(self, std: np.ndarray) -> np.ndarray:
        shape = std.shape if self.trials is None else (self.trials,) + std.shape
        return std * self.rng.standard_normal(shape)

    def step(self) -> np.ndarray:
        """Return y[k] = h(x[k]) + v[k] and advance x[k+1] = f(x[k]) + w[k] (eq. 1)."""
        # y[k] = h(x[k]) + v[k]
        y = self.h_out(self.x) + self._noise(np.sqrt(np.diag(self.Sigma_v)))
        # x[k+1] = f(x[k]) + w[k]
        self.x = self.f(self.x) + self._noise(np.sqrt(np.diag(self.Sigma_w)))
        self.k += 1
        return y
