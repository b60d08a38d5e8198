"""Luenberger observer (eq. 9) and the primary chi-square detector (eq. 3, Prop. 1).

Symbols (paper): ``A, C`` plant, ``K`` observer gain, ``x_hat`` = x_hat_p[k],
``z_p`` residual, ``Sigma_p`` residual covariance, ``g_p = z_p' Sigma_p^-1 z_p``,
``tau_p`` threshold for the nominal false-alarm rate ``alpha_p``.

Sigma_p is analytic (not estimated from a few samples, as the authors' scripts did). With the
observer error e[k] = x[k] - x_hat[k]:

    e[k+1] = (A - K C) e[k] + w[k] - K v[k]
    P_e = (A - K C) P_e (A - K C)' + Sigma_w + K Sigma_v K'      (discrete Lyapunov)
    z_p[k] = C e[k] + v[k]  ->  Sigma_p = C P_e C' + Sigma_v

e[k] depends on v[0..k-1] only, so the two terms are independent (the paper's Remark after
Prop. 1, Sigma_p = Sigma_v + Sigma_eps). Both are stationary values: the observer's initial
transient decays as rho(A - K C)^k (0.51^k for the paper's poles).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.linalg import solve_discrete_lyapunov
from scipy.signal import place_poles
from scipy.stats import chi2

from .base import SimulatorError, as_matrix

#: the paper's observer poles (Sec. IV-A)
PAPER_POLES = (0.5 + 0.1j, 0.5 - 0.1j)


def chi2_tau(m: int, alpha: float) -> float:
    """Prop. 1: tau = 2 P^-1(m/2, 1 - alpha) = chi2.ppf(1 - alpha, m)."""
    if not 0 < alpha < 1:
        raise SimulatorError(f"alpha must be in (0, 1), got {alpha}")
    if m < 1:
        raise SimulatorError(f"m must be >= 1, got {m}")
    return float(chi2.ppf(1.0 - alpha, m))


def luenberger_gain(A: np.ndarray, C: np.ndarray, poles=PAPER_POLES) -> np.ndarray:
    """Observer gain K with eig(A - K C) = poles, by duality: place_poles(A', C')."""
    A = as_matrix("A", A, (None, None))
    C = as_matrix("C", C, (None, A.shape[0]))
    # eig(A' - C' K') = eig(A - K C)
    return place_poles(A.T, C.T, np.asarray(poles)).gain_matrix.T


def residual_covariance(
    A: np.ndarray, C: np.ndarray, K: np.ndarray, Sigma_v: np.ndarray, Sigma_w: np.ndarray
) -> np.ndarray:
    """Stationary Sigma_p = C P_e C' + Sigma_v, P_e from the error Lyapunov equation."""
    A_cl = A - K @ C
    if np.max(np.abs(np.linalg.eigvals(A_cl))) >= 1.0 - 1e-9:
        raise SimulatorError("A - K C is not Schur stable: no stationary residual covariance")
    # P_e = (A - KC) P_e (A - KC)' + Sigma_w + K Sigma_v K'
    P_e = solve_discrete_lyapunov(A_cl, Sigma_w + K @ Sigma_v @ K.T)
    # Sigma_p = C P_e C' + Sigma_v
    return C @ P_e @ C.T + Sigma_v


class ObserverStep(NamedTuple):
    """What the operator sees at step k: x_hat_p[k] (before y[k]), z_p[k], g_p[k]."""

    x_hat: np.ndarray
    z_p: np.ndarray
    g_p: np.ndarray | float


class LuenbergerObserver:
    """Eq. (9) with the chi-square test (3); one trial (x_hat [n]) or a batch ([B, n]).

    Parameters
    ----------
    A, C
        plant matrices.
    K
        observer gain; ``None`` places the poles ``poles`` (paper: 0.5 +- 0.1j).
    Sigma_v, Sigma_w
        noise covariances, for the analytic Sigma_p (module docstring).
    alpha_p
        nominal false-alarm rate; tau_p from Prop. 1 (paper: 0.005 -> 12.838 for m = 3).
    x_hat0
        initial estimate (default zeros: the operator does not know x[0]).
    trials
        batch size B, or ``None`` for a single trial.

    Examples
    --------
    >>> from fmguard.simulators.lti import MassSpring
    >>> plant = MassSpring(seed=1)
    >>> obs = LuenbergerObserver(plant.A, plant.C, Sigma_v=plant.Sigma_v, x_hat0=plant.x0)
    >>> round(obs.tau_p, 3)
    12.838
    >>> x_hat, z_p, g_p = obs.update(plant.step())
    """

    def __init__(
        self,
        A,
        C,
        K=None,
        *,
        Sigma_v,
        Sigma_w=None,
        alpha_p: float = 0.005,
        poles=PAPER_POLES,
        x_hat0=None,
        trials: int | None = None,
        Sigma_p=None,
    ) -> None:
        self.A = as_matrix("A", A, (None, None))
        n = self.A.shape[0]
        self.C = as_matrix("C", C, (None, n))
        m = self.C.shape[0]
        self.K = luenberger_gain(self.A, self.C, poles) if K is None else as_matrix("K", K, (n, m))
        self.Sigma_v = as_matrix("Sigma_v", Sigma_v, (m, m))
        self.Sigma_w = (
            np.zeros((n, n)) if Sigma_w is None else as_matrix("Sigma_w", Sigma_w, (n, n))
        )
        self.Sigma_p = (
            residual_covariance(self.A, self.C, self.K, self.Sigma_v, self.Sigma_w)
            if Sigma_p is None
            else as_matrix("Sigma_p", Sigma_p, (m, m))
        )
        self.Sigma_p_inv = np.linalg.inv(self.Sigma_p)
        self.alpha_p = alpha_p
        self.tau_p = chi2_tau(m, alpha_p)
        x0 = np.zeros(n) if x_hat0 is None else as_matrix("x_hat0", x_hat0, (n,))
        self.trials = trials
        self.x_hat = x0.copy() if trials is None else np.tile(x0, (trials, 1))
        self.nstates, self.noutputs = n, m
        self.k = 0

    def update(self, y_tilde) -> ObserverStep:
        """Consume y~[k]; return (x_hat_p[k], z_p[k], g_p[k]) and advance to x_hat_p[k+1]."""
        y_tilde = np.asarray(y_tilde, dtype=np.float64)
        if y_tilde.shape != self.x_hat.shape[:-1] + (self.noutputs,):
            raise SimulatorError(
                f"y_tilde must have shape {self.x_hat.shape[:-1] + (self.noutputs,)}, "
                f"got {y_tilde.shape}"
            )
        x_hat = self.x_hat
        # z_p[k] = y~[k] - C x_hat_p[k]
        z_p = y_tilde - x_hat @ self.C.T
        # g_p[k] = z_p' Sigma_p^-1 z_p
        g_p = np.einsum("...i,ij,...j->...", z_p, self.Sigma_p_inv, z_p)
        # x_hat_p[k+1] = A x_hat_p[k] + K z_p[k]
        self.x_hat = x_hat @ self.A.T + z_p @ self.K.T
        self.k += 1
        return ObserverStep(x_hat, z_p, g_p if g_p.ndim else float(g_p))

    def alarm(self, g_p) -> np.ndarray | bool:
        """Eq. (3): alarm when g_p > tau_p."""
        return np.asarray(g_p) > self.tau_p
