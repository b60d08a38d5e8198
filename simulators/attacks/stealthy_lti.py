"""Theorem 1: the maximum-impact attack that stays stealthy against the chi-square test.

Budget (eq. 15): Delta tau* = sup{lambda >= 0 : 1 - F_{chi2(m, lambda)}(tau_p) <= alpha_p +
Delta alpha_p}, from the non-central chi-square (scipy.stats.ncx2), *not* a fixed fraction of
tau_p (the authors' scripts used 0.03/0.09/0.1 x tau; field notes, section 2).

Attack: a*[k] = C eps_p[k] + delta*[k], with eps_p[k+1] = A eps_p[k] + K delta*[k],
eps_p[k_a] = 0, delta*[k] = sqrt(Delta tau*) Sigma_p c[k] / sqrt(c[k]' Sigma_p c[k]),
c[k] = K' (A^(T-1-k))' w, for k = k_a..T-1. The resulting deviation is deterministic:
E[w' eps_p[T]] = sum_k c[k]' delta*[k] = sqrt(Delta tau*) sum_k sqrt(c[k]' Sigma_p c[k]).

Window: the attack acts on k_a <= k <= T - 1 and the objective is eps_p at T (the estimate
x_hat_p[T] depends on z_p up to T - 1). The paper's "k_a = 81 to k_2 = 100" is k_a = 81,
T = 101. After T - 1 the attacker stops (y~ = y): the deviation it leaves gives
z_p = z - C eps_p for a few steps (decaying as (A - K C)^k), which g_p sees; the metrics of
:mod:`fmguard.simulators.reproduce` count the attack window only, and the figures show the exit.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq
from scipy.stats import chi2, ncx2

from ..base import SimulatorError, as_matrix


def budget_alarm_probability(m: int, tau_p: float, lam: float) -> float:
    """P(g_p^a > tau_p) = 1 - F_{chi2(m, lambda)}(tau_p) (proof of Theorem 1)."""
    if lam < 0:
        raise SimulatorError(f"lambda must be >= 0, got {lam}")
    return float(chi2.sf(tau_p, m) if lam == 0 else ncx2.sf(tau_p, m, lam))


def attack_budget(m: int, tau_p: float, alpha_p: float, delta_alpha_p: float) -> float:
    """Delta tau* of eq. (15): the largest non-centrality with alarm rate <= alpha + d_alpha."""
    if delta_alpha_p < 0:
        raise SimulatorError(f"delta_alpha_p must be >= 0, got {delta_alpha_p}")
    target = alpha_p + delta_alpha_p
    if not 0 < target < 1:
        raise SimulatorError(f"alpha_p + delta_alpha_p must be in (0, 1), got {target}")
    if budget_alarm_probability(m, tau_p, 0.0) >= target:
        return 0.0
    hi = 1.0
    while budget_alarm_probability(m, tau_p, hi) < target:
        hi *= 2.0
    # the alarm probability is strictly increasing in lambda: the sup is the root
    return float(
        brentq(
            lambda lam: budget_alarm_probability(m, tau_p, lam) - target,
            0.0,
            hi,
            xtol=1e-12,
            rtol=1e-12,
        )
    )


def optimal_delta(c: np.ndarray, Sigma: np.ndarray, budget: float) -> np.ndarray:
    """delta* = sqrt(budget) Sigma c / sqrt(c' Sigma c): argmax c'delta s.t. delta'Sigma^-1 delta
    <= budget (Cauchy-Schwarz in the Sigma^-1 inner product)."""
    Sc = Sigma @ c
    norm = float(np.sqrt(c @ Sc))
    if norm == 0.0:
        return np.zeros_like(c)
    return np.sqrt(budget) * Sc / norm


class StealthyLTIAttack:
    """The Theorem 1 attack against a Luenberger observer (steppable, batch-friendly).

    Parameters
    ----------
    A, C, K, Sigma_p
        the operator's model, gain and residual covariance (the attacker knows them all).
    tau_p, alpha_p, delta_alpha_p
        the operator's threshold and rate, and the allowed increase (eq. 8). Paper: Delta tau*
        = 0.385 for m = 3, i.e. delta_alpha_p = 0.0044.
    w
        weighting vector of the objective E[w' eps_p[T]].
    k_a, T
        attack on k_a..T-1, objective at T.
    """

    def __init__(
        self,
        A,
        C,
        K,
        Sigma_p,
        *,
        tau_p: float,
        alpha_p: float,
        delta_alpha_p: float,
        w,
        k_a: int,
        T: int,
    ) -> None:
        self.A = as_matrix("A", A, (None, None))
        n = self.A.shape[0]
        self.C = as_matrix("C", C, (None, n))
        m = self.C.shape[0]
        self.K = as_matrix("K", K, (n, m))
        self.Sigma_p = as_matrix("Sigma_p", Sigma_p, (m, m))
        self.w = as_matrix("w", w, (n,))
        if not 0 <= k_a < T:
            raise SimulatorError(f"need 0 <= k_a < T, got k_a={k_a}, T={T}")
        self.k_a, self.T = k_a, T
        self.tau_p, self.alpha_p, self.delta_alpha_p = tau_p, alpha_p, delta_alpha_p
        self.budget = attack_budget(m, tau_p, alpha_p, delta_alpha_p)
        # c[k] = K' (A^(T-1-k))' w
        self.c = np.empty((T - k_a, m))
        lam = self.w.copy()  # (A^j)' w for j = 0, 1, ...
        for k in range(T - 1, k_a - 1, -1):
            self.c[k - k_a] = self.K.T @ lam
            lam = self.A.T @ lam
        self.delta = np.array([optimal_delta(c, self.Sigma_p, self.budget) for c in self.c])
        # eps_p[k+1] = A eps_p[k] + K delta[k], eps_p[k_a] = 0 (deterministic)
        self.eps = np.zeros((T - k_a + 1, n))
        for i, d in enumerate(self.delta):
            self.eps[i + 1] = self.A @ self.eps[i] + self.K @ d
        # a*[k] = C eps_p[k] + delta*[k]
        self.a = self.eps[:-1] @ self.C.T + self.delta

    @classmethod
    def from_observer(
        cls,
        observer,
        *,
        delta_alpha_p: float,
        w,
        k_a: int,
        T: int,
        alpha_p: float | None = None,
    ) -> StealthyLTIAttack:
        """The attack against ``observer`` (a
        :class:`~fmguard.simulators.observer.LuenbergerObserver`), whose A, C, K, Sigma_p, tau_p
        and (unless ``alpha_p`` is given) alpha_p it knows."""
        return cls(
            observer.A,
            observer.C,
            observer.K,
            observer.Sigma_p,
            tau_p=observer.tau_p,
            alpha_p=observer.alpha_p if alpha_p is None else alpha_p,
            delta_alpha_p=delta_alpha_p,
            w=w,
            k_a=k_a,
            T=T,
        )

    @property
    def expected_deviation(self) -> float:
        """E[w' eps_p[T]] = sum_k c[k]' delta*[k] (closed form of Theorem 1)."""
        return float(np.sum(self.c * self.delta))

    def active(self, k: int) -> bool:
        return self.k_a <= k < self.T

    def apply(self, k: int, y) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        return y + self.a[k - self.k_a] if self.active(k) else y
