"""The residual covariance ``sigma_hat``: Algorithm 1's estimator, shrinkage, slow tracking.

Algorithm 1, line 7 estimates ``sigma_hat = 1/(T_c - 1) sum r r'`` from ``T_c`` residuals
(:func:`sample_covariance`, the ``paper`` profile). With ``m = 34`` channels and a few hundred
residuals its smallest eigenvalues are biased low, and the test ``g_s = r' sigma_hat^-1 r``
weighs those directions most: measured on IEEE-14 trajectories, the smallest-eigenvalue
directions carried 1.4-2.5x their calibrated variance in the minutes after calibration (field
notes 6). :func:`ledoit_wolf` shrinks the correlation matrix towards the identity with the
Ledoit-Wolf (2004) intensity, which is estimated from the data and tends to 0 as ``T_c``
grows; channels keep their own variances. :class:`CovarianceTracker` follows a slowly
changing covariance on non-alarmed residuals (an exponentially weighted estimate whose
inverse is updated by Sherman-Morrison in ``O(m^2)`` per step).
"""

from __future__ import annotations

import numpy as np
from numba import njit


def sample_covariance(R: np.ndarray) -> np.ndarray:
    """Algorithm 1, line 7: ``sigma_hat = 1/(T_c - 1) sum_k r[k] r[k]'`` for ``R`` [T_c, m].

    Not centred, exactly as the paper writes it; the ``"exact"`` threshold is derived for this
    estimator (:mod:`fmguard.engine.thresholds`). Batched over leading axes.
    """
    R = np.asarray(R, dtype=np.float64)
    T_c = R.shape[-2]
    return np.swapaxes(R, -1, -2) @ R / (T_c - 1)


def ledoit_wolf(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Ledoit-Wolf shrinkage of the (uncentred) residual correlation towards the identity.

    With ``Z = R D^-1`` (``D`` the channels' residual sd), ``S = Z'Z / n`` and ``F = I``:
    ``rho = min(b2, d2) / d2`` with ``d2 = ||S - I||_F^2 / m`` and
    ``b2 = 1/n^2 sum_k ||z_k z_k' - S||_F^2 / m`` (Ledoit & Wolf 2004, Lemma 3.2 and
    Theorem 3.2 with the identity target, exact here since ``diag(S) = 1``); returns
    ``(D ((1 - rho) S + rho I) D, rho)``. Scale-equivariant per channel; positive definite
    whenever ``rho > 0``.

    >>> rng = np.random.default_rng(0)
    >>> R = rng.normal(size=(40, 30))  # fewer samples than 2 m: strong shrinkage
    >>> S, rho = ledoit_wolf(R)
    >>> bool(0.3 < rho < 1.0), bool(np.linalg.cond(S) < np.linalg.cond(R.T @ R))
    (True, True)
    """
    R = np.asarray(R, dtype=np.float64)
    n, m = R.shape
    d = np.sqrt(np.mean(R * R, axis=0))
    d = np.where(d > 0, d, 1.0)
    Z = R / d
    S = Z.T @ Z / n
    if m == 1:
        return np.array([[d[0] ** 2]]), 0.0
    d2 = float(np.sum((S - np.eye(m)) ** 2)) / m
    # sum_k ||z_k z_k' - S||^2 = sum_k ||z_k||^4 - n ||S||^2
    b2 = (float(np.sum(np.sum(Z * Z, axis=1) ** 2)) - n * float(np.sum(S * S))) / (n * n * m)
    rho = 0.0 if d2 <= 0 else float(np.clip(b2 / d2, 0.0, 1.0))
    shrunk = (1.0 - rho) * S + rho * np.eye(m)
    return shrunk * np.outer(d, d), rho


@njit(cache=True)
def residual_statistic(
    y: np.ndarray, y_hat: np.ndarray, inv: np.ndarray, r: np.ndarray, u: np.ndarray
) -> float:
    """Algorithm 1, lines 9-10 in one compiled pass: ``r = y - y_hat``, ``u = sigma^-1 r``
    (into ``r`` and ``u``) and returns ``g_s = r' u``.

    The same quantities as numpy's ``inv @ r`` and ``r @ u``, summed in index order where
    BLAS sums in its own (so ``g_s`` may differ from them in the last bits); one call instead
    of three at about 1.5 us each (``m = 34``).
    """
    m = y.shape[0]
    for i in range(m):
        r[i] = y[i] - y_hat[i]
    g = 0.0
    for i in range(m):
        s = 0.0
        for j in range(m):
            s += inv[i, j] * r[j]
        u[i] = s
        g += r[i] * s
    return g


@njit(cache=True)
def _track_step(
    sigma: np.ndarray, inv: np.ndarray, r: np.ndarray, u: np.ndarray, lam: float, a: float
) -> None:
    """:meth:`CovarianceTracker.update` in place, compiled (one pass, no temporaries).

    ``sigma[i, j] = sigma[i, j] (1 - lam) + lam (r_i r_j)`` and
    ``inv[i, j] = (inv[i, j] - a (u_i u_j)) / (1 - lam)`` with ``a = c / (1 + c g)``: the same
    operations, in the same order, as the numpy form (:meth:`CovarianceTracker.update_reference`).
    """
    m = r.shape[0]
    keep = 1.0 - lam
    for i in range(m):
        ri = r[i]
        ui = u[i]
        for j in range(m):
            sigma[i, j] = sigma[i, j] * keep + lam * (ri * r[j])
            inv[i, j] = (inv[i, j] - a * (ui * u[j])) / keep


@njit(cache=True)
def _scale_add_outer(sigma: np.ndarray, r: np.ndarray, lam: float) -> None:
    """``sigma <- sigma (1 - lam) + lam r r'`` in place (the refresh steps' covariance)."""
    m = r.shape[0]
    keep = 1.0 - lam
    for i in range(m):
        ri = r[i]
        for j in range(m):
            sigma[i, j] = sigma[i, j] * keep + lam * (ri * r[j])


#: the smallest eigenvalue the tracked ``sigma`` may reach, in units of the variances it was
#: calibrated with (:class:`CovarianceTracker`)
FLOOR = 1e-6


class CovarianceTracker:
    """``sigma_hat`` and its inverse followed on non-alarmed residuals (exponential forgetting).

    ``sigma <- (1 - lam) sigma + lam r r'`` with ``lam = 1 - 2^(-1/halflife)``; by
    Sherman-Morrison, with ``u = sigma^-1 r``, ``g = r' u`` and ``c = lam / (1 - lam)``,
    ``sigma^-1 <- (sigma^-1 - c u u' / (1 + c g)) / (1 - lam)``: ``O(m^2)``, and ``g`` is the
    test statistic already computed for the step. The inverse is recomputed from ``sigma``
    every ``refresh`` updates so round-off cannot accumulate.

    The trade-off (stated, and measured by ``fmguard evaluate``'s slow attacks): an attacker
    who grows the residual covariance more slowly than ``halflife`` allows, and never trips a
    test on the way, is absorbed. Residuals of alarmed steps are never used.

    **The floor.** Forgetting also forgets the calibration's shrinkage: where the residuals
    stay in a subspace (two channels that carry the same value, a feed the forecaster predicts
    exactly), ``sigma`` decays by ``2^(-1/halflife)`` a step in the other directions, and after
    some 50 half-lives it is singular in floating point: the refresh's inversion raised and
    failed the service's round for every stream in it (found by the flood test: four equal
    channels, a period-7 sawtooth that ``ar`` predicts exactly, ``halflife`` 400). At each
    refresh ``sigma`` is held at or above :data:`FLOOR` times the calibrated variances (its
    smallest eigenvalue in units of them; :attr:`floored` counts the refreshes that raised it),
    and refreshes come at least every two half-lives, so between them it stays above a
    quarter of that. Healthy data never reaches it: ``sigma`` is unchanged there, bit for bit.

    :meth:`update` runs both rank-1 updates in one compiled pass (:func:`_track_step`, ~1 us
    at ``m = 34`` against ~8 us for the numpy form, :meth:`update_reference`, which it equals
    bit for bit: the same operations in the same order).
    """

    def __init__(
        self,
        sigma: np.ndarray,
        halflife: float,
        refresh: int = 1000,
        offset: int = 0,
    ) -> None:
        """``sigma``: the calibrated covariance it starts from (the floor's units).
        ``refresh``: updates between refreshes, at most ``2 halflife``. ``offset``: the
        refresh falls on the updates ``n`` with ``(n + offset) % refresh == 0`` (streams that
        started together refresh at different steps:
        :attr:`fmguard.engine.StreamDetector.stagger`)."""
        self.sigma = np.array(sigma, dtype=np.float64)
        self.inv = np.linalg.inv(self.sigma)
        self.lam = 1.0 - 2.0 ** (-1.0 / halflife)
        # at most two half-lives between refreshes: the floor then holds to within 1/4
        self.refresh = max(1, min(refresh, int(2 * halflife)))
        self.offset = offset
        self.updates = 0
        #: the calibrated standard deviations (the floor's units)
        self.sd = np.sqrt(np.diag(self.sigma)).copy()
        #: refreshes at which ``sigma`` was raised to the floor
        self.floored = 0

    def refresh_due(self) -> bool:
        """Whether the next :meth:`update` is a refresh (its inverse from ``sigma``)."""
        return (self.updates + 1 + self.offset) % self.refresh == 0

    def update(self, r: np.ndarray, g: float, u: np.ndarray | None = None) -> None:
        """Fold in residual ``r`` whose statistic ``g = r' sigma^-1 r`` the caller computed
        (``u = sigma^-1 r`` too, when it has it)."""
        lam = self.lam
        r = np.ascontiguousarray(r, dtype=np.float64)
        self.updates += 1
        if (self.updates + self.offset) % self.refresh == 0:
            _scale_add_outer(self.sigma, r, lam)
            self._refresh()
            return
        if u is None:
            u = self.inv @ r
        c = lam / (1.0 - lam)
        a = c / (1.0 + c * g)
        if not (self.sigma.flags.c_contiguous and self.inv.flags.c_contiguous):
            self.sigma = np.ascontiguousarray(self.sigma)  # e.g. restored from a snapshot
            self.inv = np.ascontiguousarray(self.inv)
        _track_step(self.sigma, self.inv, r, np.ascontiguousarray(u, dtype=np.float64), lam, a)

    def update_reference(self, r: np.ndarray, g: float, u: np.ndarray | None = None) -> None:
        """:meth:`update` in numpy (the specification the compiled pass is tested against)."""
        lam = self.lam
        self.sigma *= 1.0 - lam
        self.sigma += lam * np.outer(r, r)
        self.updates += 1
        if (self.updates + self.offset) % self.refresh == 0:
            self._refresh()
            return
        if u is None:
            u = self.inv @ r
        c = lam / (1.0 - lam)
        self.inv -= (c / (1.0 + c * g)) * np.outer(u, u)
        self.inv /= 1.0 - lam

    def _refresh(self) -> None:
        """The inverse from ``sigma``, once ``sigma`` is at or above the floor (class
        docstring): its smallest eigenvalue in calibrated units raised to :data:`FLOOR` by
        adding ``(FLOOR - lo)`` times the calibrated variances, where it is below."""
        sd = self.sd
        lo = float(np.linalg.eigvalsh(self.sigma / np.outer(sd, sd))[0])
        if not lo >= FLOOR:
            if np.isfinite(lo):
                self.sigma += (FLOOR - lo) * np.diag(sd * sd)
            else:  # not finite (no finite residual makes it so): the calibrated variances
                self.sigma = np.diag(sd * sd)
            self.floored += 1
        self.inv = np.linalg.inv(self.sigma)
