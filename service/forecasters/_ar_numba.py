"""The compiled kernel of the ``ar`` forecaster (``kernel="numba"``): one pass over the rows.

:func:`ar_rows` does, for each context row, everything the numpy reference of
:class:`~fmguard.forecasters.ar.ARForecaster` does with batched array calls
(``_forecast_stateful``, ``_predict``, ``_stabilise``, ``_project_from_hint``), in one loop
that keeps a row's numbers in registers and cache instead of 40-odd ``[N, ...]`` temporaries:

1. the shift check of the sliding-window state (seam value and weighted bit checksum,
   ``_SlidingSums``), the drift and mostly-constant tests, the refresh period;
2. either the rank-two update of the lag Gram and lag sums
   (``G_w += r_new r_new' - r_old r_old'``) or their refit from the window;
3. the ridge normal equations of least squares, ``(X'X + lambda D) beta = X'y`` with
   ``X = [1, w[t-1], ..., w[t-p]]``, solved by a Cholesky factorisation ``X'X + lambda D = R'R``
   (the matrix is symmetric positive definite: a Gram matrix plus a positive ridge on the lags;
   forward then back substitution, ``(p+1)^3 / 6`` multiply-adds);
4. the stability screen (Schur-Cohn step-down recursion) and, for a flagged fit with the root
   remembered from its last flagged step, the ``O(p^2)`` certified projection from that root
   (Newton, deflation, Schur-Cohn test of the quotient), exactly the decisions of the
   reference's ``_project_from_hint``;
5. the intercept refit of a projected fit and the forecast recursion.

A row the kernel cannot finish on its own is marked in ``rest`` and left to the numpy
reference ``_predict`` (from the sums the kernel wrote): a fit flagged unstable with no
certified hint (it needs the eigenvalues of its companion matrix, the reference's eigenvalue
path, which also remembers the outside root for the next step), or a Cholesky pivot that is
not positive (round-off on a numerically singular system; LU in the reference still answers).
Measured on the IEEE 14-bus bench (3,400 rows, L = 50): ~25 such rows per step, mostly rows
just refitted (a refit drops the hint, as in the reference).

The function is compiled with ``cache=True`` (the machine code is kept in ``__pycache__`` next
to this file, or under ``$NUMBA_CACHE_DIR``, or the user's cache directory) and ``nogil=True``
(so the caller may run row blocks in parallel threads); ``fastmath`` is off, so a row's numbers
do not depend on the row block it is in. Where no cache directory is writable, the kernel is
compiled in each process instead (:data:`CACHED` says which).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numba.core import types
from numba.np.linalg import _LAPACK

#: whether the compiled kernels are cached on disk (False: no writable cache directory)
CACHED = True

# LAPACK dgeev (eigenvalues of a general real matrix, as np.linalg.eigvals calls it), through
# the helper numba's own np.linalg.eigvals uses: numba's eigvals refuses a real matrix with
# complex eigenvalues ("domain change") unless numpy >= 2.5, and calling scipy's LAPACK through
# ctypes would make the kernel uncacheable. Internal to numba (``numba.np.linalg._LAPACK``,
# present 0.5x-0.68): if it moves, this module fails to import and ``ar`` uses numpy.
_rgeev = _LAPACK().numba_ez_rgeev(types.float64)
_KIND_D = ord("d")
_JOB_N = ord("N")

_TINY = 2.2250738585072014e-308  # np.finfo(float).tiny: the ridge's floor


def _jit(fn: Callable[..., Any]) -> Any:
    """``numba.njit`` with an on-disk cache where one can be written, else without."""
    global CACHED
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        CACHED = False
        return numba.njit(nogil=True, error_model="numpy")(fn)


@_jit
def _step_down_unstable(coef: np.ndarray, sign: float, w: np.ndarray) -> bool:
    """Whether ``1 + sum_i a_i z^-i`` (``a = sign * coef``) may have a root on or outside the
    unit circle: some reflection coefficient ``k`` of the Schur-Cohn step-down recursion
    ``a_i <- (a_i - k a_{m-i}) / (1 - k^2)`` has ``|k| >= 1`` (the reference's
    ``_maybe_unstable``, for one row; ``w``: workspace)."""
    length = coef.shape[0]
    for i in range(length):
        w[i] = sign * coef[i]
    for m in range(length, 0, -1):
        k = w[m - 1]
        if not abs(k) < 1.0:
            return True
        if m == 1:
            break
        d = 1.0 / (1.0 - k * k)  # a multiply per coefficient, not a divide
        lo, hi = 0, m - 2
        while lo < hi:
            x1, x2 = w[lo], w[hi]
            w[lo] = (x1 - k * x2) * d
            w[hi] = (x2 - k * x1) * d
            lo += 1
            hi -= 1
        if lo == hi:
            w[lo] = (w[lo] - k * w[lo]) * d
    return False


@_jit
def _project_from_hint(
    lags: np.ndarray,
    r0: complex,
    c: np.ndarray,
    q: np.ndarray,
    new: np.ndarray,
    w: np.ndarray,
    out: np.ndarray,
) -> tuple[bool, complex]:
    """The reference's ``_project_from_hint`` for one row (``p >= 3``): Newton from ``r0`` on
    ``A(z) = z^p - sum beta_i z^(p-i)``, deflation by the root (or its conjugate pair), and the
    Schur-Cohn test of the quotient ``Q``. Returns (certified, root); the projected lags
    (``Q(z) (z - r/|r|)``, with the conjugate factor for a pair) are written to ``out``.
    ``c``, ``q``, ``new``, ``w``: workspaces."""
    p = lags.shape[0]
    c[0] = 1.0
    for i in range(p):
        c[i + 1] = -lags[i]
    done = False
    if r0.imag == 0.0:
        x = r0.real
        for _ in range(8):  # Newton, with Horner for A(x) and A'(x)
            P, D = 1.0, 0.0
            for i in range(1, p + 1):
                D = D * x + P
                P = P * x + c[i]
            step = P / D
            x = x - step
            done = abs(step) <= 1e-13 * max(abs(x), 1.0)
            if done:
                break
        ok = np.isfinite(x) and done
        # A(z) = (z - x) Q(z): q_k = c_k + x q_{k-1}; remainder c_p + x q_{p-1}
        q[0] = 1.0
        for i in range(1, p):
            q[i] = c[i] + x * q[i - 1]
        rem = abs(c[p] + x * q[p - 1])
        u = 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)
        for i in range(p + 1):
            new[i] = 0.0
        for i in range(p):  # Q(z) (z - u)
            new[i] += q[i]
            new[i + 1] -= u * q[i]
        r = complex(x, 0.0)
        nq = p
        ax = abs(x)
    else:
        z = r0
        for _ in range(8):
            Pz, Dz = complex(1.0, 0.0), complex(0.0, 0.0)
            for i in range(1, p + 1):
                Dz = Dz * z + Pz
                Pz = Pz * z + c[i]
            stepz = Pz / Dz
            z = z - stepz
            done = abs(stepz) <= 1e-13 * max(abs(z), 1.0)
            if done:
                break
        ok = np.isfinite(z.real) and np.isfinite(z.imag) and done
        if z.imag < 0:
            z = z.conjugate()
        ok = ok and abs(z.imag) > 1e-9 * abs(z)  # a pair, not a real root
        a = z.real
        m2 = abs(z) ** 2
        # A(z) = (z^2 - 2a z + |x|^2) Q(z): q_k = c_k + 2a q_{k-1} - |x|^2 q_{k-2}
        q[0] = 1.0
        q[1] = c[1] + 2 * a
        for i in range(2, p - 1):
            q[i] = c[i] + 2 * a * q[i - 1] - m2 * q[i - 2]
        rem = abs(c[p - 1] + 2 * a * q[p - 2] - m2 * q[p - 3])
        rem += abs(c[p] - m2 * q[p - 2])
        u = a / np.sqrt(m2)
        for i in range(p + 1):
            new[i] = 0.0
        for i in range(p - 1):  # Q(z) (z^2 - 2u z + 1)
            new[i] += q[i]
            new[i + 1] -= 2 * u * q[i]
            new[i + 2] += q[i]
        r = z
        nq = p - 1
        ax = abs(z)
    scale = 0.0
    for i in range(p + 1):
        scale += abs(c[i])
    scale *= max(ax, 1.0) ** p
    ok = ok and rem <= 1e-10 * scale
    ok = ok and not _step_down_unstable(q[1:nq], 1.0, w)
    for i in range(p):
        out[i] = -new[i + 1]
    return ok, r


@_jit
def _eig_project(
    lags: np.ndarray,
    Af: np.ndarray,
    wr: np.ndarray,
    wi: np.ndarray,
    vl: np.ndarray,
    poly: np.ndarray,
    root: np.ndarray,
    known_root: np.ndarray,
    j: int,
) -> tuple[int, bool]:
    """The reference's eigenvalue path for one row: the roots of ``z^p - sum beta_i z^(p-i)``
    (eigenvalues of the companion matrix, LAPACK dgeev), the outside root remembered for the
    next step's hint (``_remember_outside_root``: one real root or one conjugate pair on or
    outside the circle), and, if a root lies outside ``1 + 1e-6``, every root outside
    projected onto the circle (``r <- r / |r|``, the others kept) and the lags rebuilt from
    the roots (written to ``lags``). Returns (LAPACK's info, whether the lags changed).
    ``Af``, ``wr``, ``wi``, ``vl``, ``poly``: workspaces."""
    p = lags.shape[0]
    # the companion matrix in Fortran order: element (u, v) at Af[v, u]
    for u in range(p):
        for v in range(p):
            Af[v, u] = 0.0
    for v in range(p):
        Af[v, 0] = lags[v]
    for u in range(1, p):
        Af[u - 1, u] = 1.0
    info = _rgeev(
        _KIND_D, _JOB_N, _JOB_N, p, Af.ctypes, p, wr.ctypes, wi.ctypes, vl.ctypes, 1,
        vl.ctypes, 1,
    )  # fmt: skip
    if info != 0:
        return info, False
    count = 0
    top = 0
    big = -1.0
    blown = False
    for k in range(p):
        mod = abs(complex(wr[k], wi[k]))
        if mod >= 1.0:
            count += 1
        if mod > big:
            big, top = mod, k
        if mod > 1.0 + 1e-6:
            blown = True
    good = (count == 1 and wi[top] == 0.0) or (count == 2 and abs(wi[top]) > 0.0)
    if good:
        root[j] = complex(wr[top], abs(wi[top]))
    known_root[j] = good
    if not blown:
        return 0, False
    # prod_k (z - r_k), the outside roots moved onto the circle
    poly[0] = 1.0
    for k in range(1, p + 1):
        poly[k] = 0.0
    for k in range(p):
        r = complex(wr[k], wi[k])
        mod = abs(r)
        if mod > 1.0:
            r = r / mod
        for e in range(k + 1, 0, -1):
            poly[e] -= r * poly[e - 1]
    for k in range(p):
        lags[k] = -poly[k + 1].real
    return 0, True


@_jit
def ar_rows(
    lo: int,
    hi: int,
    Y: np.ndarray,
    U: np.ndarray,
    slot: np.ndarray,
    known: np.ndarray,
    weights: np.ndarray,
    a: np.ndarray,
    G: np.ndarray,
    s: np.ndarray,
    T: np.ndarray,
    first: np.ndarray,
    last: np.ndarray,
    total: np.ndarray,
    check: np.ndarray,
    moves: np.ndarray,
    root: np.ndarray,
    known_root: np.ndarray,
    age: np.ndarray,
    p: int,
    refresh: int,
    drift: float,
    ridge: float,
    stateful: bool,
    point: np.ndarray,
    trace_out: np.ndarray,
    rest: np.ndarray,
) -> None:
    """Rows ``lo..hi-1`` of ``Y`` [N, n]: update (or refit) their slots' state, forecast.

    ``U`` is ``Y``'s float64 bits as uint64; ``slot[i]`` row ``i``'s slot in the per-slot state
    arrays (``a`` ... ``age``: the fields of ``_SlidingSums``); ``known[i]`` whether that slot
    held row ``i``'s series at the last call. With
    ``stateful`` false every row is refitted from its window (the full refit; the state arrays
    are scratch). Writes ``point[i, :]`` (the forecasts, offset added), ``trace_out[i]`` (the
    centred lag trace that sets the ridge) and ``rest[i]`` (True: the row is left to the numpy
    reference, module docstring; its ``point`` is not set).
    """
    n = Y.shape[1]
    K = n - p
    p1 = p + 1
    horizon = point.shape[1]
    first_bits = first.view(np.uint64)  # read before first[j] is written, per row
    two = np.uint64(2)
    w_last = np.uint64(2 * n - 1)
    M = np.empty((p1, p1))
    b = np.empty(p1)
    rd = np.empty(p1)
    r_old = np.empty(p1)
    r_new = np.empty(p1)
    z = np.empty(n)
    hist = np.empty(p)
    c = np.empty(p1)
    q = np.empty(p1)
    new = np.empty(p1 + 1)
    w = np.empty(p1)
    lags = np.empty(p)
    Af = np.empty((p, p))
    wr = np.empty(p)
    wi = np.empty(p)
    vl = np.empty(1)
    poly = np.empty(p1, dtype=np.complex128)
    for i in range(lo, hi):
        j = slot[i]
        chk = np.uint64(0)
        for t in range(n):  # the weighted bit sum of the window (wraps modulo 2^64)
            chk += weights[t] * U[i, t]
        ok = False
        b0 = np.uint64(0)
        if stateful and known[i] and age[j] + 1 < refresh and Y[i, n - 2] == last[j]:
            b0 = first_bits[j]
            ok = chk == check[j] - b0 - two * (total[j] - b0) + w_last * U[i, n - 1]
        trace = 0.0
        if ok:
            # drop the old first lag row [y[p], ..., y[1], y[0]] (y[0] cached), add the new last
            # one [y'[n-1], ..., y'[n-1-p]], both relative to the offset a (w = y - a)
            aj = a[j]
            for u in range(p):
                r_old[u] = Y[i, p - 1 - u] - aj
            r_old[p] = first[j] - aj
            for u in range(p1):
                r_new[u] = Y[i, n - 1 - u] - aj
            for u in range(p1):  # G_w += r_new r_new' - r_old r_old';  s_w += r_new - r_old
                for v in range(u, p1):
                    g = G[j, u, v] + (r_new[u] * r_new[v] - r_old[u] * r_old[v])
                    G[j, u, v] = g
                    G[j, v, u] = g
                s[j, u] += r_new[u] - r_old[u]
            T[j] += r_new[0] - r_old[p]
            total[j] += U[i, n - 1] - b0
            moves[j] += np.int64(Y[i, n - 1] != Y[i, n - 2]) - np.int64(Y[i, 0] != first[j])
            age[j] += 1
            # centred lag trace: sum_i G_c[i, i] = sum_i (G_w[i, i] - 2 m s_w[i]) + p K m^2
            m = T[j] / n
            sl = 0.0
            for u in range(1, p1):
                trace += G[j, u, u]
                sl += s[j, u]
            trace += -2 * m * sl + p * K * m * m
            var_K = G[j, 0, 0] - 2 * m * s[j, 0] + K * m * m
            if K * m * m > drift * var_K or moves[j] < 2 * p1:
                ok = False  # offset drifted, or a mostly constant window: refit
        if not ok:
            # the full refit: offset a = the window mean, w = y - a = z
            tot = 0.0
            for t in range(n):
                tot += Y[i, t]
            an = tot / n
            zt = 0.0
            bits = np.uint64(0)
            mv = 0
            for t in range(n):
                z[t] = Y[i, t] - an
                zt += z[t]
                bits += U[i, t]
                if t and Y[i, t] != Y[i, t - 1]:
                    mv += 1
            # G[u, v] = sum_{t=p}^{n-1} z[t-u] z[t-v];  s[u] = sum_{t=p}^{n-1} z[t-u]
            for u in range(p1):
                for v in range(u, p1):
                    acc = 0.0
                    for t in range(p, n):
                        acc += z[t - u] * z[t - v]
                    G[j, u, v] = acc
                    G[j, v, u] = acc
                acc = 0.0
                for t in range(p, n):
                    acc += z[t - u]
                s[j, u] = acc
            a[j], T[j], total[j], moves[j] = an, zt, bits, mv
            # a refreshed row starts its period again; a new row at a phase of it set by its
            # window (the reference's refresh_phase: its checksum modulo the period)
            age[j] = 0 if known[i] else np.int64(chk % np.uint64(refresh))
            known_root[j] = False  # a refitted row takes the full refit's path
            trace = 0.0
            for u in range(1, p1):
                trace += G[j, u, u]
        check[j], first[j], last[j] = chk, Y[i, 0], Y[i, n - 1]
        trace_out[i] = trace
        # ridge normal equations (X'X + lambda D) beta = X'y, X = [1, w[t-1], ..., w[t-p]]
        M[0, 0] = K
        b[0] = s[j, 0]
        for u in range(1, p1):
            M[0, u] = M[u, 0] = s[j, u]
            b[u] = G[j, u, 0]
            for v in range(1, p1):
                M[u, v] = G[j, u, v]
        lam = max(ridge * trace / p, _TINY)
        for u in range(1, p1):
            M[u, u] += lam
        if not trace > 1e-300:
            for u in range(p1):
                b[u] = 0.0  # a constant window: beta = 0, the forecast is the offset
        else:
            # Cholesky M = R'R (R upper triangular, stored in M's upper triangle; the
            # reciprocals of its diagonal in rd), then R' g = X'y and R beta = g
            good = True
            for u in range(p1):
                d = M[u, u]
                for k in range(u):
                    d -= M[k, u] * M[k, u]
                if not d > 0.0:
                    good = False
                    break
                d = 1.0 / np.sqrt(d)
                rd[u] = d
                for v in range(u + 1, p1):
                    e = M[u, v]
                    for k in range(u):
                        e -= M[k, u] * M[k, v]
                    M[u, v] = e * d
            if not good:
                rest[i] = True  # not positive definite to round-off: the numpy reference
                continue
            for u in range(p1):
                e = b[u]
                for k in range(u):
                    e -= M[k, u] * b[k]
                b[u] = e * rd[u]
            for u in range(p, -1, -1):
                e = b[u]
                for k in range(u + 1, p1):
                    e -= M[u, k] * b[k]
                b[u] = e * rd[u]
            # stability: the screen; a flagged fit tries the certified projection from its
            # remembered root, else takes the eigenvalue path
            if _step_down_unstable(b[1:], -1.0, w):
                done = changed = False
                if p >= 3 and known_root[j]:
                    done, r = _project_from_hint(b[1:], root[j], c, q, new, w, lags)
                    if done:
                        root[j] = r
                        changed = abs(r) > 1.0 + 1e-6
                if not done:
                    for u in range(p):
                        lags[u] = b[u + 1]
                    info, changed = _eig_project(lags, Af, wr, wi, vl, poly, root, known_root, j)
                    if info != 0:
                        rest[i] = True  # LAPACK did not converge: the numpy reference
                        continue
                if changed:
                    # new lags need their own intercept: c = mean_t (w[t] - sum beta_i w[t-i])
                    e = s[j, 0]
                    for u in range(p):
                        b[u + 1] = lags[u]
                        e -= lags[u] * s[j, u + 1]
                    b[0] = e / K
        # the forecast recursion from [w[n-1], ..., w[n-p]]
        mu = a[j]
        for u in range(p):
            hist[u] = Y[i, n - 1 - u] - mu
        for h in range(horizon):
            zn = b[0]
            for u in range(p):
                zn += b[u + 1] * hist[u]
            point[i, h] = zn + mu
            for u in range(p - 1, 0, -1):
                hist[u] = hist[u - 1]
            if p:
                hist[0] = zn
