"""Adaptive attacker with black-box query access to g_s (Sec. IV-A.4), by SPSA.

The attacker of Theorem 1 ignores the secondary detector; this one also queries it. It keeps
the Theorem 1 structure a[k] = C eps_p[k] + delta[k] (so g_p sees z_p + delta[k]) and searches
over delta, parametrised per step as delta[k] = sqrt(Delta tau*) L_p u[k] with
L_p L_p' = Sigma_p and |u[k]| <= 1, which is exactly the g_p-stealthy set of Theorem 1.

- warm start: u from delta* of Theorem 1 (|u[k]| = 1).
- objective (minimised): -J(u) / J(u_0) + mu * mean_k relu(g_s[k] - tau_s) / tau_s, where
  J(u) = sum_k c[k]' delta[k] = w' eps_p[T] is the deviation of the attack *as injected* (LTI:
  exact, since eps_p follows eps[k+1] = A eps[k] + K delta[k] for the delta actually sent), and
  g_s comes from a query of the secondary detector on the candidate y~.
- SPSA (Spall): 20 iterations, gains a_j = a0 / (j + 1 + A_s)^0.602, c_j = c0 / (j + 1)^0.101,
  Rademacher perturbations, projection onto |u[k]| <= 1.
- scaling: the final u is scaled by the largest s in [0, 1] (bisection) whose query keeps the
  number of g_s alarms in the window within the empirical FAR constraint: at most
  max(floor(alpha_s * n), the alarms the detector raises on the unattacked window).

The same search adapts to every test of the default profile when the query returns each
step's largest test margin (:func:`fmguard.engine.margins.overall_margin`, above 1 exactly
where the detector alarms) and ``tau_s`` is 1: ``fmguard reproduce lti-adaptive`` reports
both attackers (``deviation_adaptive``, and ``all_tests_deviation`` for this one).

The authors' script scores a different sequence than it injects; here the deviation reported is
recomputed from the scaled attack that is injected (and the reproduction checks it against an
observer run).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..base import SimulatorError
from .stealthy_lti import StealthyLTIAttack

#: query(a) -> g_s: a [P, n, m] candidate offsets for P (trial, candidate) rows, g_s [P, n]
Query = Callable[[np.ndarray, np.ndarray], np.ndarray]


class SPSAAttacker:
    """Batch of adaptive attackers (one per trial) sharing the Theorem 1 warm start."""

    def __init__(
        self,
        base: StealthyLTIAttack,
        *,
        alpha_s: float,
        tau_s: np.ndarray,
        iterations: int = 20,
        a0: float = 0.3,
        c0: float = 0.2,
        A_s: float = 2.0,
        mu: float = 10.0,
        bisection_steps: int = 8,
        seed: int | None = None,
    ) -> None:
        if iterations < 1:
            raise SimulatorError(f"iterations must be >= 1, got {iterations}")
        self.base = base
        self.alpha_s, self.tau_s = alpha_s, np.asarray(tau_s, dtype=np.float64)
        self.iterations, self.a0, self.c0, self.A_s, self.mu = iterations, a0, c0, A_s, mu
        self.bisection_steps = bisection_steps
        self.rng = np.random.default_rng(seed)
        self.L_p = np.linalg.cholesky(base.Sigma_p)
        self.scale_delta = np.sqrt(base.budget)
        self.n, self.m = base.c.shape
        self.queries = 0
        self.history: list[dict] = []

    # ------------------------------------------------------------------ structure
    def delta_of(self, u: np.ndarray) -> np.ndarray:
        """delta[k] = sqrt(Delta tau*) L_p u[k]; u [..., n, m]."""
        return self.scale_delta * u @ self.L_p.T

    def attack_of(self, u: np.ndarray) -> np.ndarray:
        """a[k] = C eps[k] + delta[k] with eps[k+1] = A eps[k] + K delta[k], eps[k_a] = 0."""
        b = self.base
        delta = self.delta_of(u)
        eps = np.zeros(u.shape[:-2] + (b.A.shape[0],))
        a = np.empty_like(delta)
        for i in range(self.n):
            a[..., i, :] = eps @ b.C.T + delta[..., i, :]
            eps = eps @ b.A.T + delta[..., i, :] @ b.K.T
        return a

    def deviation(self, u: np.ndarray) -> np.ndarray:
        """J(u) = sum_k c[k]' delta[k] = w' eps_p[T] of the attack built from u."""
        return np.einsum("...km,km->...", self.delta_of(u), self.base.c)

    @staticmethod
    def project(u: np.ndarray) -> np.ndarray:
        norm = np.linalg.norm(u, axis=-1, keepdims=True)
        return u / np.maximum(norm, 1.0)

    def warm_start(self, trials: int) -> np.ndarray:
        u0 = np.linalg.solve(self.L_p, self.base.delta.T).T / self.scale_delta
        return np.broadcast_to(u0, (trials, self.n, self.m)).copy()

    # ------------------------------------------------------------------ search
    def _loss(self, u: np.ndarray, g_s: np.ndarray, rows: np.ndarray, J0: float) -> np.ndarray:
        tau = self.tau_s[rows][:, None]
        penalty = np.mean(np.maximum(g_s - tau, 0.0) / tau, axis=1)
        return -self.deviation(u) / J0 + self.mu * penalty

    def design(self, query: Query) -> np.ndarray:
        """Run SPSA and the FAR scaling for every trial; return the final u [trials, n, m]."""
        trials = self.tau_s.size
        u = self.warm_start(trials)
        J0 = float(self.deviation(u[0]))
        if J0 <= 0:
            return np.zeros_like(u)
        rows = np.arange(trials)
        both = np.r_[rows, rows]
        for j in range(self.iterations):
            a_j = self.a0 / (j + 1 + self.A_s) ** 0.602
            c_j = self.c0 / (j + 1) ** 0.101
            D = self.rng.choice([-1.0, 1.0], size=u.shape)
            u_pm = np.concatenate([self.project(u + c_j * D), self.project(u - c_j * D)])
            g = query(self.attack_of(u_pm), both)
            self.queries += 2
            loss = self._loss(u_pm, g, both, J0)
            grad = ((loss[:trials] - loss[trials:]) / (2 * c_j))[:, None, None] * D
            u = self.project(u - a_j * grad)
            self.history.append({"iteration": j, "loss_plus": loss[:trials].tolist()})
        return self.scale_to_far(u, query)

    def scale_to_far(self, u: np.ndarray, query: Query) -> np.ndarray:
        """Largest s in [0, 1] per trial whose g_s alarms in the window stay within the
        empirical FAR constraint: at most max(floor(alpha_s n), alarms with no attack) (the
        attacker cannot remove the detector's own false alarms, so it may match them)."""
        trials = u.shape[0]
        rows = np.arange(trials)

        def alarms(s: np.ndarray) -> np.ndarray:
            g = query(self.attack_of(s[:, None, None] * u), rows)
            self.queries += 1
            return np.sum(g > self.tau_s[:, None], axis=1)

        allowed = np.maximum(int(np.floor(self.alpha_s * self.n)), alarms(np.zeros(trials)))

        def ok(s: np.ndarray) -> np.ndarray:
            return alarms(s) <= allowed

        lo, hi = np.zeros(trials), np.ones(trials)
        full = ok(hi)
        lo[full] = 1.0
        for _ in range(self.bisection_steps):
            mid = 0.5 * (lo + hi)
            good = ok(mid)
            lo = np.where(full, 1.0, np.where(good, mid, lo))
            hi = np.where(full, 1.0, np.where(good, hi, mid))
        self.scale = lo
        return lo[:, None, None] * u
