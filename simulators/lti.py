"""The paper's undamped mass-spring plant (Sec. IV-A), an LTI system of the form (1).

    x[k+1] = A x[k] + w[k],   y[k] = C x[k] + v[k]
    A = [[cos(omega dt), sin(omega dt)/omega], [-omega sin(omega dt), cos(omega dt)]]

with omega = 0.3, dt = 1, x[0] = [1, 0]', three sensors C = [[1, 0], [0.31, -0.48],
[-0.21, 0.43]] (or the single sensor C = [1, 0] of Sec. IV-A.3/4), v ~ N(0, sigma^2 I) with
sigma = 0.01 and no process noise unless ``sigma_w`` is given (w ~ N(0, sigma_w^2 I)).

Time is 0-based: the first :meth:`MassSpring.step` returns y[0] = C x[0] + v[0].
"""

from __future__ import annotations

import numpy as np

from .base import Plant, SimulatorError, as_matrix

#: the three sensors of Sec. IV-A
C_THREE = np.array([[1.0, 0.0], [0.31, -0.48], [-0.21, 0.43]])
#: the single sensor of Sec. IV-A.3 and IV-A.4
C_SINGLE = np.array([[1.0, 0.0]])


def mass_spring_A(omega: float = 0.3, dt: float = 1.0) -> np.ndarray:
    """Exact discretisation of the undamped oscillator x'' = -omega^2 x (Sec. IV-A)."""
    if omega <= 0 or dt <= 0:
        raise SimulatorError(f"omega and dt must be > 0, got omega={omega}, dt={dt}")
    c, s = np.cos(omega * dt), np.sin(omega * dt)
    return np.array([[c, s / omega], [-omega * s, c]])


class MassSpring(Plant):
    """Mass-spring plant, steppable and batchable over independent trials.

    Parameters
    ----------
    omega, dt
        natural frequency and sampling period (paper: 0.3 and 1).
    C
        output matrix [m, 2], ``"three"`` (default, paper's C) or ``"single"`` (C = [1 0]).
    x0
        initial state (paper: [1, 0]).
    sigma
        measurement-noise standard deviation (paper: 0.01), Sigma_v = sigma^2 I.
    sigma_w
        process-noise standard deviation (paper: 0, no process noise), Sigma_w = sigma_w^2 I.
    trials
        ``None`` for one plant (y has shape [m]); an int B simulates B independent trials at
        once (y has shape [B, m]), each with its own noise.
    seed
        seed of the noise generator (numpy ``default_rng``).

    Examples
    --------
    >>> plant = MassSpring(seed=0)
    >>> plant.step().shape, plant.k
    ((3,), 1)
    """

    def __init__(
        self,
        omega: float = 0.3,
        dt: float = 1.0,
        C: str | np.ndarray = "three",
        x0=(1.0, 0.0),
        sigma: float = 0.01,
        sigma_w: float = 0.0,
        trials: int | None = None,
        seed: int | None = None,
    ) -> None:
        if isinstance(C, str):
            if C not in ("three", "single"):
                raise SimulatorError(f"C must be 'three', 'single' or a matrix, got {C!r}")
            C = C_THREE if C == "three" else C_SINGLE
        if sigma < 0 or sigma_w < 0:
            raise SimulatorError("sigma and sigma_w must be >= 0")
        if trials is not None and trials < 1:
            raise SimulatorError(f"trials must be >= 1, got {trials}")
        self.omega, self.dt, self.sigma, self.sigma_w = omega, dt, sigma, sigma_w
        self.trials = trials
        self.A = mass_spring_A(omega, dt)
        self.C = as_matrix("C", C, (None, 2))
        self.nstates, self.noutputs = 2, self.C.shape[0]
        self.x0 = as_matrix("x0", x0, (2,))
        self.Sigma_v = sigma**2 * np.eye(self.noutputs)
        self.Sigma_w = sigma_w**2 * np.eye(self.nstates)
        self.rng = np.random.default_rng(seed)
        shape = (self.nstates,) if trials is None else (trials, self.nstates)
        self.x = np.broadcast_to(self.x0, shape).copy()
        self.k = 0

    def _noise(self, std: float, n: int) -> np.ndarray:
        shape = (n,) if self.trials is None else (self.trials, n)
        return std * self.rng.standard_normal(shape) if std > 0 else np.zeros(shape)

    def step(self) -> np.ndarray:
        """Return y[k] = C x[k] + v[k] and advance x[k+1] = A x[k] + w[k] (eq. 1)."""
        # y[k] = C x[k] + v[k]
        y = self.x @ self.C.T + self._noise(self.sigma, self.noutputs)
        # x[k+1] = A x[k] + w[k]
        self.x = self.x @ self.A.T + self._noise(self.sigma_w, self.nstates)
        self.k += 1
        return y
