"""Extended Kalman filter in Joseph form (eq. 11-12), the primary detector of Sec. IV-B.

Symbols (paper -> filterpy): ``x_hat`` = x_hat_p (x), ``P`` (P), ``F_k`` (F), ``H_k`` (H),
``Sigma_w`` = Q, ``Sigma_v`` = R, ``S_k`` (S), ``K_k`` (K), ``G_k = I - K_k H_k``,
``z_p`` = y~ - h(x_hat[k|k-1]) (filterpy's residual ``y``; the paper's y is the measurement).
The test statistic is g_p[k] = z_p' S_k^-1 z_p against tau_p = chi2.ppf(1 - alpha_p, m)
(Prop. 1, S_k in place of Sigma_p as in Theorem 2).

Index convention: F_k = df/dx at x_hat[k-1|k-1] (used to predict step k), H_k = dh/dx at
x_hat[k|k-1].
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .base import SimulatorError, as_matrix
from .observer import ObserverStep, chi2_tau


class EKFStep(NamedTuple):
    """The whole of one EKF step (:attr:`ExtendedKalmanFilter.last`)."""

    x_hat: np.ndarray  # x_hat_p[k|k-1], the estimate before y~[k]
    z_p: np.ndarray
    g_p: float
    x_post: np.ndarray  # x_hat_p[k|k]
    S_k: np.ndarray
    K_k: np.ndarray
    F_k: np.ndarray
    H_k: np.ndarray


class ExtendedKalmanFilter:
    """EKF (eq. 11-12) with the chi-square test; one trial, stepped with :meth:`update`.

    Parameters
    ----------
    f, h
        transition and measurement functions of one state [n].
    F_jac, H_jac
        their Jacobians at one state.
    Sigma_w, Sigma_v
        process and measurement noise covariances.
    x_hat0, P0
        the posterior x_hat[0|0]... of the step before the first measurement: the first
        :meth:`update` predicts from them. ``P0`` defaults to ``Sigma_w + 1e-6 I``.
    alpha_p
        nominal false-alarm rate (paper: 0.001 -> tau_p = 65.247 for m = 34).
    predict_first
        if False the first update uses x_hat0, P0 as the prior x_hat[0|-1], P[0|-1].
    """

    def __init__(
        self,
        f: Callable[[np.ndarray], np.ndarray],
        h: Callable[[np.ndarray], np.ndarray],
        F_jac: Callable[[np.ndarray], np.ndarray],
        H_jac: Callable[[np.ndarray], np.ndarray],
        *,
        Sigma_w,
        Sigma_v,
        x_hat0,
        P0=None,
        alpha_p: float = 0.001,
        predict_first: bool = False,
    ) -> None:
        self.f, self.h, self.F_jac, self.H_jac = f, h, F_jac, H_jac
        self.x_hat = as_matrix("x_hat0", x_hat0, (None,)).copy()
        n = self.x_hat.size
        self.Sigma_w = as_matrix("Sigma_w", Sigma_w, (n, n))
        self.Sigma_v = as_matrix("Sigma_v", Sigma_v, (None, None))
        m = self.Sigma_v.shape[0]
        self.P = (self.Sigma_w + 1e-6 * np.eye(n)) if P0 is None else as_matrix("P0", P0, (n, n))
        self.P = self.P.copy()
        self.nstates, self.noutputs = n, m
        self.alpha_p = alpha_p
        self.tau_p = chi2_tau(m, alpha_p)
        self._predict_next = predict_first
        self.last: EKFStep | None = None
        self.k = 0

    def predict(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Prior of the next step: (x_hat[k|k-1], P[k|k-1], F_k) without changing the filter."""
        if not self._predict_next:
            return self.x_hat, self.P, np.eye(self.nstates)
        F_k = self.F_jac(self.x_hat)
        # x_hat[k|k-1] = f(x_hat[k-1|k-1])
        x_prior = self.f(self.x_hat)
        # P[k|k-1] = F_k P[k-1|k-1] F_k' + Sigma_w
        P_prior = F_k @ self.P @ F_k.T + self.Sigma_w
        return x_prior, P_prior, F_k

    def gain(self, x_prior: np.ndarray, P_prior: np.ndarray):
        """(H_k, S_k, K_k) at a prior (eq. 11)."""
        H_k = self.H_jac(x_prior)
        # S_k = H_k P[k|k-1] H_k' + Sigma_v
        S_k = H_k @ P_prior @ H_k.T + self.Sigma_v
        # K_k = P[k|k-1] H_k' S_k^-1   (S_k symmetric: solve instead of inverting)
        K_k = np.linalg.solve(S_k, H_k @ P_prior).T
        return H_k, S_k, K_k

    def update(self, y_tilde) -> ObserverStep:
        """Consume y~[k]: predict (eq. 11), test, correct in Joseph form (eq. 12).

        Returns (x_hat[k|k-1], z_p[k], g_p[k]) like the Luenberger observer; the full step
        (posterior, S_k, K_k, F_k, H_k) is kept in :attr:`last`.
        """
        y_tilde = np.asarray(y_tilde, dtype=np.float64)
        if y_tilde.shape != (self.noutputs,):
            raise SimulatorError(f"y_tilde must have shape ({self.noutputs},), got {y_tilde.shape}")
        x_prior, P_prior, F_k = self.predict()
        H_k, S_k, K_k = self.gain(x_prior, P_prior)
        # z_p[k] = y~[k] - h(x_hat[k|k-1])
        z_p = y_tilde - self.h(x_prior)
        # g_p[k] = z_p' S_k^-1 z_p
        g_p = float(z_p @ np.linalg.solve(S_k, z_p))
        # x_hat[k|k] = x_hat[k|k-1] + K_k z_p[k]
        self.x_hat = x_prior + K_k @ z_p
        # P[k|k] = G_k P[k|k-1] G_k' + K_k Sigma_v K_k'   (Joseph form: stays symmetric PSD)
        G_k = np.eye(self.nstates) - K_k @ H_k
        P_post = G_k @ P_prior @ G_k.T + K_k @ self.Sigma_v @ K_k.T
        self.P = 0.5 * (P_post + P_post.T)
        self._predict_next = True
        self.k += 1
        self.last = EKFStep(x_prior, z_p, g_p, self.x_hat.copy(), S_k, K_k, F_k, H_k)
        return ObserverStep(x_prior, z_p, g_p)

    def copy(self) -> ExtendedKalmanFilter:
        """An independent filter in the same state (the attacker's copies, Theorem 2)."""
        new = object.__new__(ExtendedKalmanFilter)
        new.__dict__.update(self.__dict__)
        new.x_hat, new.P = self.x_hat.copy(), self.P.copy()
        return new


def ekf_for(plant, alpha_p: float = 0.001, x_hat0=None, P0=None) -> ExtendedKalmanFilter:
    """The operator's EKF for an :class:`~fmguard.simulators.ieee14.IEEE14` plant (knows the
    model)."""
    return ExtendedKalmanFilter(
        plant.f,
        plant.h_out,
        plant.F_jac,
        plant.H_jac,
        Sigma_w=plant.Sigma_w,
        Sigma_v=plant.Sigma_v,
        x_hat0=plant.x0 if x_hat0 is None else x_hat0,
        P0=P0,
        alpha_p=alpha_p,
    )
