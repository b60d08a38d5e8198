"""Theorem 2: the stealthy maximum-impact attack against an EKF detector (nonlinear plant).

The attacker runs two copies of the operator's EKF (it knows the model, the noise covariances
and the initial estimate, so its copies equal the operator's filter): a *nominal* copy fed the
true y and an *attacked* copy fed y~. The attacked copy is exactly the operator's filter, so
the attacker knows x_hat^a[k|k-1] and the operator's S_k. At each attack step

    a*[k] = h(x_hat[k|k-1] + eps_p[k|k-1]) - h(x_hat[k|k-1]) + delta*[k]
    delta*[k] = sqrt(Delta tau*) S_k c[k] / sqrt(c[k]' S_k c[k])

so that z_p^a[k] = z_p[k] + delta*[k] and g_p^a = (z_p + delta*)' S_k^-1 (z_p + delta*) has
non-centrality delta*' S_k^-1 delta* = Delta tau* (same budget as Theorem 1). S_k is taken from
the attacked copy (the operator's actual test covariance) rather than the nominal one.

The backward recursion, derived again (the paper's statement carries the LTI predictor form
over to the filter form and drops one Jacobian): with eps[k|k] = eps[k|k-1] + K_k delta[k] and
eps[k+1|k] = F_{k+1} eps[k|k] (F_{k+1} = df/dx at x_hat[k|k]), the objective
w' eps_p[T|T-1] = sum_k c[k]' delta[k] with

    lambda[T] = w,   s[k] = F_{k+1}' lambda[k+1],   c[k] = K_k' s[k],   lambda[k] = s[k]

(the paper writes c[k] = K_k' lambda[k+1], lambda[k] = F_k' lambda[k+1]).

Future gains in a streaming setting: c[k] needs K_k and F_{k+1} for k up to T - 1 before they
happen. At k_a the attacker precomputes them (``lookahead="predict"``, default) by running its
nominal copy's covariance recursion forward along the predicted mean (x_hat[j|j-1] =
f(x_hat[j-1|j-1]), no measurement, so the mean follows f) with Jacobians at those predicted
states; or (``lookahead="freeze"``) freezes F and K at the current linearisation. Both are
approximations that hold when the EKF has converged and the deviation stays small (the
theorem's own assumptions); the tests check stealthiness against the real EKF detector.
"""

from __future__ import annotations

import numpy as np

from ..base import SimulatorError, as_matrix
from ..ekf import ExtendedKalmanFilter
from .stealthy_lti import attack_budget, optimal_delta


class StealthyEKFAttack:
    """Theorem 2 attack, stepped with :meth:`apply` on every step from k = 0 (one trial).

    Parameters
    ----------
    ekf
        the operator's EKF in its initial state (copied twice; never modified).
    delta_alpha_p
        allowed increase of the alarm rate; budget from eq. (15) with the EKF's tau_p, alpha_p.
        Paper: Delta tau* = 5.87 for m = 34, alpha_p = 0.001, i.e. delta_alpha_p = 0.0092.
    w
        weighting vector of the objective w' eps_p[T|T-1].
    k_a, T
        attack on k_a..T-1 (paper: 111..161, T = 162).
    lookahead
        "predict" or "freeze" (module docstring).
    """

    def __init__(
        self,
        ekf: ExtendedKalmanFilter,
        *,
        delta_alpha_p: float,
        w,
        k_a: int,
        T: int,
        lookahead: str = "predict",
    ) -> None:
        if lookahead not in ("predict", "freeze"):
            raise SimulatorError(f"lookahead must be 'predict' or 'freeze', got {lookahead!r}")
        if not 0 < k_a < T:
            raise SimulatorError(f"need 0 < k_a < T, got k_a={k_a}, T={T}")
        self.nominal = ekf.copy()
        self.attacked = ekf.copy()
        self.w = as_matrix("w", w, (ekf.nstates,))
        self.k_a, self.T, self.lookahead = k_a, T, lookahead
        self.budget = attack_budget(ekf.noutputs, ekf.tau_p, ekf.alpha_p, delta_alpha_p)
        self.c: np.ndarray | None = None
        #: sum_k c[k]' delta*[k] so far: the linearised prediction of w' eps_p[T|T-1]
        self.predicted_deviation = 0.0
        self._k_next = 0

    def active(self, k: int) -> bool:
        return self.k_a <= k < self.T

    def _plan(self) -> np.ndarray:
        """c[k_a..T-1] from the gains the attacker expects (module docstring)."""
        f, n = self.nominal, self.nominal.nstates
        x_post, P_post = f.x_hat.copy(), f.P.copy()
        Fs, Ks = {}, {}
        for j in range(self.k_a, self.T + 1):
            if self.lookahead == "freeze" and j > self.k_a:
                Fs[j], Ks[j] = Fs[self.k_a], Ks[self.k_a]
                continue
            F_j = f.F_jac(x_post)
            x_prior = f.f(x_post)
            P_prior = F_j @ P_post @ F_j.T + f.Sigma_w
            H_j, S_j, K_j = f.gain(x_prior, P_prior)
            G_j = np.eye(n) - K_j @ H_j
            x_post = x_prior  # expected innovation is zero
            P_post = G_j @ P_prior @ G_j.T + K_j @ f.Sigma_v @ K_j.T
            Fs[j], Ks[j] = F_j, K_j
        c = np.empty((self.T - self.k_a, f.noutputs))
        lam = self.w.copy()  # lambda[T] = w
        for k in range(self.T - 1, self.k_a - 1, -1):
            s = Fs[k + 1].T @ lam  # s[k] = F_{k+1}' lambda[k+1]
            c[k - self.k_a] = Ks[k].T @ s  # c[k] = K_k' s[k]
            lam = s  # lambda[k] = s[k]
        return c

    def apply(self, k: int, y) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        if k != self._k_next:
            raise SimulatorError(f"apply must see every step in order: expected k={self._k_next}")
        self._k_next += 1
        y_tilde = y
        if self.active(k):
            if self.c is None:
                self.c = self._plan()
            x_n, _, _ = self.nominal.predict()
            x_a, P_a, _ = self.attacked.predict()
            _, S_k, _ = self.attacked.gain(x_a, P_a)
            c = self.c[k - self.k_a]
            delta = optimal_delta(c, S_k, self.budget)
            self.predicted_deviation += float(c @ delta)
            # a*[k] = h(x_hat + eps) - h(x_hat) + delta*[k]
            y_tilde = y + self.nominal.h(x_a) - self.nominal.h(x_n) + delta
        self.nominal.update(y)
        self.attacked.update(y_tilde)
        return y_tilde

    def deviation(self) -> float:
        """w' eps_p[k|k-1] of the next prior (the objective once k = T)."""
        x_n, _, _ = self.nominal.predict()
        x_a, _, _ = self.attacked.predict()
        return float(self.w @ (x_a - x_n))
