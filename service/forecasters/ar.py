"""``ar``: the embedded forecaster, needing no weights.

For every context (one channel's last ``n <= L`` values) an autoregressive model of order ``p``

    y[t] = c + sum_{i=1..p} beta_i y[t-i] + e[t]

is fitted by ridge least squares on that window alone, at every step, and used for the
one-step forecast (the intercept ``c`` is not penalised). Like TimesFM it sees only the
series: no model of the plant, its structure or its order (model-structure-free in the
paper's sense).

The fit is vectorised over the whole batch: the normal equations
``(X'X + lambda D) beta = X'y`` are formed with one batched product of lagged windows (a
strided view of the context, no copy) and solved with one batched ``np.linalg.solve`` per
context length; ``lambda = ridge * trace(X'X) / p`` on the lag
coefficients keeps it scale-free. Each window is centred on its mean first (for conditioning;
the intercept absorbs what the centring leaves).

Stability: least squares does not guarantee a stable fit, and a context made mostly of the
detector's own forecasts (a stream in a long run of alarms, whose buffer is protected) then
grows without bound, step after step (measured: 4e4 times its scale after 400 self-fed steps).
So every fit is checked: the Schur-Cohn step-down recursion (``O(p^2)`` per context,
vectorised) flags fits that may have a root on or outside the unit circle, only those get an
eigenvalue computation, and the roots of a fit that lie outside the unit circle are projected
onto it (``r <- r / |r|``; the other roots are kept): an oscillation is kept, an exponential
blow-up is not, and the intercept of such a fit is refitted for its new lags (least squares
given the lags), so that a root moved onto 1 cannot turn the old intercept into a ramp.
Measured on the service bench's workload (34 noisy sinusoids per stream, default stream
config, 5 streams x 1,050 online steps): online alarm rate 0.3 % with this; 14.8 % with no
stabilisation (false alarms lock in: the protected buffer fills with forecasts that drift);
17 % projecting without refitting the intercept; 68 % when the intercept of any fit whose
long-run level lies outside its window is dropped instead; scaling all roots at once damps
the true oscillation and raised false alarms on the mass-spring system.

A noise-free sampled sinusoid satisfies ``y[t] = 2 cos(omega) y[t-1] - y[t-2]`` exactly, so the
mass-spring outputs of the paper are forecast to round-off for any ``p >= 2``.

Cost of the full refit: about ``N (n - p) p^2`` multiply-adds per batch of ``N`` contexts,
plus one ``p x p`` eigenvalue problem per fit the screen flags. Every context is fitted on its
own, so a large batch is split into row blocks fitted in parallel threads (numpy's BLAS/LAPACK
calls release the GIL); the results are the same as one block's, row for row.

**Sliding-window update** (``forecast(..., keys=...)``, as :func:`fmguard.engine.step_batch`
calls it): a detector's context at step ``k + 1`` is its context at ``k`` shifted by one
sample, so the normal equations change by one lag row in and one out. With ``keys`` naming
each row's series, ``ar`` keeps per series the lag Gram ``G_w`` and lag sums ``s_w`` of
``w = y - a`` (``a``: the window mean at the series' last refit, a fixed offset, so that a level
of 1e6 does not cancel digits) and updates them by the rank-two change
``G_w += r_new r_new' - r_old r_old'`` (``O(p^2)`` per row instead of ``O(n p^2)``). The update
is solved in the offset frame: with the intercept free and only the lags penalised, a constant
shift of the data moves only the intercept, so the lags and the forecast are the full refit's;
the ridge ``lambda`` and the flat test use the centred lag trace, computed from ``G_w``'s
diagonal, ``s_w`` and the window mean. A row is refitted from its window instead (bit for bit
the full refit) when its key is new or its length changed (a key gets state the second call in
a row at one length, so warm-up steps cost a full refit), every ``refresh`` calls (staggered
across rows by each one's first window, :func:`refresh_phase`, never by what else shares the
forecaster: a series' forecasts are the same alone or in any batch, bit for bit), when the
new window is not the cached one shifted by one (seam value and a weighted checksum of the
float bits, :class:`_SlidingSums`), when its mean drifted more than
``sqrt(drift)`` window standard deviations from ``a``, and when the window is mostly constant
(fewer than ``2 (p + 1)`` changes between neighbours: near-singular normal equations, whose
forecast would be decided by the update's round-off; so windows of ``n <= 2 p + 2`` values,
18 for p = 8, are always refitted). State of keys unseen for
``evict_after`` calls is dropped. Equivalence (``tests/unit/test_ar_incremental.py``): over
2,000 steps of seven kinds of series (noisy sinusoids, random walks, constant stretches,
1e6 + small signals, noise-free periodic patterns, quantised signals, windows that jump) the
forecasts equal the full refit's within ``1e-8 std(window) + 8 ulp(level)`` (measured: below
0.02 of that bound). Flagged fits on this path first try the root found the last time the
row was flagged: Newton from it, deflation by it (or its conjugate pair), and the Schur-Cohn
test of the quotient certify it is the only root outside the circle, in ``O(p^2)``, with the
eigenvalue path's result (:func:`_project_from_hint`); uncertified rows take the eigenvalue
path. Measured (``fmguard bench ar``, 3,400 contexts of the IEEE 14-bus plant, 2-core CPU,
one thread): 25 ms (full) vs 11 ms (update) per step at L = 100, 73 vs 17 ms at L = 400; the
update's cost is the batched 9 x 9 solve, the screen and the bookkeeping, flat in ``L`` but
for the checksum pass over the window.

**Keys** are one per row (a list) or a :class:`~fmguard.forecasters.RowBlocks`, runs of rows
with one key each: :func:`fmguard.engine.step_batch` passes one block
``(det.series_key, buffer)`` of ``m`` rows per detector buffer, so a round builds and
compares ``O(streams)`` keys, not ``O(streams x channels)`` (measured at 100 streams x 34:
0.04 ms against 1.3 ms for the per-row tuples). A block owns a run of state slots (one per
row, the lowest free first, so blocks created together are one contiguous run); the same
blocks as the last call (the steady state) cost one ``O(blocks)`` comparison. A block not seen
for ``evict_after`` calls (a removed stream) frees its slots for new ones; a block seen at
another length or row count is refitted and gets new slots. Which slots a block gets changes
nothing but where its state lives.

**Kernels.** ``kernel="numba"`` (the default when numba imports) runs all of the above per
row in one compiled pass, :func:`fmguard.forecasters._ar_numba.ar_rows`: the shift check, the
update or refit of the sums, the ridge normal equations solved by Cholesky
(``X'X + lambda D = R'R``: symmetric positive definite), the Schur-Cohn screen, the certified
projection from the remembered root and, for flagged fits it cannot certify, the eigenvalue
path (LAPACK dgeev, as ``np.linalg.eigvals``), the intercept refit and the forecast: the same
decisions as the numpy code, which is kept as the reference (``kernel="numpy"``, and the
fallback when numba does not import). The kernel releases the GIL; large batches run in
``threads`` row blocks. The two kernels' forecasts agree within the equivalence bound above
(measured: 3e-4 of it on the bench's rows), except on windows that are mostly constant, whose
forecast is defined only to ~1e-3 of their spread (``tests/unit/test_ar_kernel.py``); within
one kernel, a refitted row is the full refit bit for bit. Measured (``fmguard bench ar``, 3,400
contexts of the IEEE 14-bus plant, L = 50, 2-core CPU shared with other work, 2 threads):
2.5 ms per step (numba) against 10.3 ms (numpy update) and 13.3 ms (numpy full refit). The
kernel is compiled on first use (7 s) and cached on disk (``__pycache__`` next to its module,
``$NUMBA_CACHE_DIR`` or the user's cache directory: 0.8 s for the next process, numba's import
included); with no writable cache directory it is compiled in each process.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor
from types import ModuleType

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .base import Forecast, Forecaster, ForecasterError, Keys, RowBlocks

#: ``kernel=None`` resolves to this when set (``numpy`` or ``numba``), else to ``numba`` when
#: numba imports
ENV_KERNEL = "FMGUARD_AR_KERNEL"
KERNELS = ("numpy", "numba")

#: a run of rows with one key: ``(key, row count)`` (:class:`~fmguard.forecasters.RowBlocks`)
Block = tuple[Hashable, int]

_numba_module: ModuleType | None = None
_numba_error: str | None = None
_numba_lock = threading.Lock()


def numba_kernel() -> ModuleType | None:
    """The compiled kernel module (:mod:`fmguard.forecasters._ar_numba`), imported and warmed
    up once per process (its first call loads the machine code from the on-disk cache or
    compiles it); ``None`` when numba cannot be imported or the kernel fails to compile
    (:func:`numba_error` says why)."""
    global _numba_module, _numba_error
    with _numba_lock:
        if _numba_module is None and _numba_error is None:
            try:
                from . import _ar_numba

                _warm_up(_ar_numba)
                _numba_module = _ar_numba
            except Exception as exc:  # ImportError, or numba's compile errors
                _numba_error = f"{type(exc).__name__}: {exc}"
    return _numba_module


def numba_error() -> str | None:
    """Why :func:`numba_kernel` is ``None`` (``None`` before it was tried, or when it works)."""
    return _numba_error


def _warm_up(kernel: ModuleType) -> None:
    """One call of the kernel on a small batch, with the argument types of every later call
    (so that a forecast never pays the compilation, and the cache holds one signature)."""
    ar = ARForecaster(threads=1, kernel="numpy")
    Y = np.random.default_rng(0).standard_normal((2, 24)).cumsum(axis=1)
    ar._numba_full(kernel, Y, 8, 1)


def _blocks_of(keys: Keys | tuple[Block, ...]) -> tuple[Block, ...]:
    """The blocks of ``keys``: a :class:`RowBlocks`' own, or one block per row of a list."""
    if isinstance(keys, RowBlocks):
        return keys.blocks
    if isinstance(keys, tuple):
        return keys
    return tuple((key, 1) for key in keys)


class ARForecaster(Forecaster):
    """Per-channel ridge AR(p) refitted on each context window (see module docstring).

    Parameters
    ----------
    order
        AR order ``p``; contexts too short for it use ``min(p, (n - 1) // 2)``.
    ridge
        relative ridge penalty ``lambda / (trace(X'X) / p)``.
    threads
        fit batches of at least ``min_rows_per_thread`` contexts per thread in this many
        threads (``None``: ``min(2, cpu count)``; 1: in the caller's thread only).
    incremental
        update the fits of keyed rows from the previous call's (module docstring); ``False``:
        always the full refit. Calls without ``keys`` always refit in full (and keep no state).
    refresh
        a keyed row is refitted from its window at least every ``refresh`` calls.
    evict_after
        the state of a key not seen for this many calls is dropped.
    drift
        a keyed row is refitted when ``mean(w)^2 > drift var(w)`` for ``w = y - a``.
    kernel
        ``"numba"``: the compiled one-pass kernel (:mod:`fmguard.forecasters._ar_numba`);
        ``"numpy"``: the batched numpy reference; ``None`` (default): ``$FMGUARD_AR_KERNEL``
        if set, else ``numba`` when numba imports, else ``numpy`` (:meth:`describe` says which
        and why). Both compute the same fit with the same stability decisions; their
        forecasts agree to round-off (``tests/unit/test_ar_kernel.py``).
    """

    name = "ar"
    min_context = 1
    #: below this many contexts per thread, splitting costs more than it saves
    min_rows_per_thread = 512

    keyed = True

    def __init__(
        self,
        order: int = 8,
        ridge: float = 1e-10,
        threads: int | None = None,
        incremental: bool = True,
        refresh: int = 256,
        evict_after: int = 64,
        drift: float = 100.0,
        kernel: str | None = None,
    ) -> None:
        if order < 1:
            raise ForecasterError(f"order must be >= 1, got {order}")
        if ridge < 0:
            raise ForecasterError(f"ridge must be >= 0, got {ridge}")
        if threads is not None and threads < 1:
            raise ForecasterError(f"threads must be >= 1, got {threads}")
        self.order = order
        self.ridge = ridge
        self.threads = min(2, os.cpu_count() or 1) if threads is None else threads
        if refresh < 1 or evict_after < 1:
            raise ForecasterError("refresh and evict_after must be >= 1")
        if not drift > 0:
            raise ForecasterError(f"drift must be > 0, got {drift}")
        self.incremental = incremental
        self.refresh = refresh
        self.evict_after = evict_after
        self.drift = drift
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        # sliding-window state: per context length, and block key -> (length, its slots)
        self._state_lock = threading.Lock()
        self._sums: dict[int, _SlidingSums] = {}
        self._index: dict[Hashable, tuple[int, np.ndarray]] = {}
        # block keys seen once at a length, without state yet: key -> (length, rows, call)
        self._pending: dict[Hashable, tuple[int, int, int]] = {}
        self._clock = 0
        self.kernel, self.kernel_reason = self._resolve_kernel(kernel)
        self._kernel = numba_kernel() if self.kernel == "numba" else None

    @staticmethod
    def _resolve_kernel(kernel: str | None) -> tuple[str, str]:
        """The kernel to use and why (``describe()["kernel_reason"]``)."""
        if kernel is None:
            env = os.environ.get(ENV_KERNEL, "").strip()
            if env:
                if env not in KERNELS:
                    raise ForecasterError(f"${ENV_KERNEL}={env!r}: choose numpy or numba")
                kernel, why = env, f"${ENV_KERNEL}"
            elif numba_kernel() is not None:
                return "numba", "default (numba imports)"
            else:
                return "numpy", f"numba unavailable ({numba_error()}): numpy reference"
        else:
            why = "requested"
        if kernel not in KERNELS:
            raise ForecasterError(f"kernel must be numpy or numba, got {kernel!r}")
        if kernel == "numba" and numba_kernel() is None:
            raise ForecasterError(
                f"kernel='numba' ({why}) but numba is unavailable: {numba_error()}"
            )
        return kernel, why

    def describe(self) -> dict:
        d = {"name": self.name, "order": self.order, "ridge": self.ridge}
        out = {
            **d,
            "threads": self.threads,
            "incremental": self.incremental,
            "refresh": self.refresh,
            "kernel": self.kernel,
            "kernel_reason": self.kernel_reason,
        }
        if self._kernel is not None:
            out["kernel_cache"] = bool(self._kernel.CACHED)
        return out

    def _forecast_block(self, Y: np.ndarray, horizon: int, keys: Keys | None = None) -> Forecast:
        if keys is None or not self.incremental:
            return Forecast(point=self._forecast_rows(Y, horizon))
        with self._state_lock:
            self._clock += 1
            point = self._forecast_sliding(Y, keys, horizon)
            self._evict()
        return Forecast(point=point)

    def _forecast_rows(self, Y: np.ndarray, horizon: int) -> np.ndarray:
        """The full refit of every row (:meth:`_forecast_equal`; with the numba kernel, its
        compiled twin), on row blocks in parallel threads when the batch is large."""
        kernel = self._kernel
        if kernel is not None:
            N, n = Y.shape
            p = min(self.order, (n - 1) // 2)
            if p >= 1:
                return self._numba_full(kernel, Y, p, horizon)
        return self._in_row_blocks(lambda B: self._forecast_equal(B, horizon), Y)

    def _in_row_blocks(self, fn, *arrays: np.ndarray):
        """``fn(*arrays)``, on row blocks in parallel threads when the batch is large.

        ``fn`` must treat rows independently; its outputs (an array or a tuple of arrays) are
        concatenated along the rows, so the result is the same as one call's, row for row.
        """
        N = arrays[0].shape[0]
        parts = min(self.threads, N // self.min_rows_per_thread)
        if parts < 2:
            return fn(*arrays)
        pool = self._thread_pool()
        bounds = np.linspace(0, N, parts + 1).astype(int)
        blocks = [[A[a:b] for A in arrays] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        # the caller's thread works on the first block while the pool works on the others
        futures = [pool.submit(fn, *B) for B in blocks[1:]]
        outs = [fn(*blocks[0]), *(f.result() for f in futures)]
        if isinstance(outs[0], tuple):
            return tuple(np.concatenate(part) for part in zip(*outs, strict=True))
        return np.concatenate(outs)

    def _thread_pool(self) -> ThreadPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="fmguard-ar")
            return self._pool

    def _in_row_ranges(self, N: int, fn: Callable[[int, int], None]) -> None:
        """``fn(lo, hi)`` over row ranges covering ``0..N-1``: in parallel threads (the kernel
        releases the GIL) when the batch is large, as :meth:`_in_row_blocks` splits it."""
        parts = min(self.threads, N // self.min_rows_per_thread)
        if parts < 2:
            fn(0, N)
            return
        pool = self._thread_pool()
        bounds = np.linspace(0, N, parts + 1).astype(int).tolist()
        futures = [pool.submit(fn, a, b) for a, b in zip(bounds[1:-1], bounds[2:], strict=True)]
        fn(bounds[0], bounds[1])
        for f in futures:
            f.result()

    def _forecast(
        self, contexts: list[np.ndarray], horizon: int, keys: Keys | None = None
    ) -> Forecast:
        out = np.empty((len(contexts), horizon))
        lengths = np.fromiter((c.size for c in contexts), dtype=np.int64, count=len(contexts))
        groups = [(n, np.flatnonzero(lengths == n)) for n in np.unique(lengths)]
        if keys is None or not self.incremental:
            for _, idx in groups:
                out[idx] = self._forecast_rows(np.stack([contexts[i] for i in idx]), horizon)
            return Forecast(point=out)
        blocks = [b for b in _blocks_of(keys) if b[1] > 0]
        counts = np.fromiter((c for _, c in blocks), dtype=np.int64, count=len(blocks))
        starts = np.cumsum(counts) - counts
        block_n = lengths[starts]
        if not np.array_equal(np.repeat(block_n, counts), lengths):
            raise ForecasterError("the rows of one key block must have one context length")
        block_n_list = block_n.tolist()
        with self._state_lock:
            self._clock += 1
            for n, idx in groups:
                Y = np.stack([contexts[i] for i in idx])  # [N, n]
                group = tuple(b for b, m in zip(blocks, block_n_list, strict=True) if m == n)
                out[idx] = self._forecast_sliding(Y, group, horizon)
            self._evict()
        return Forecast(point=out)

    # ------------------------------------------------------------ sliding-window update
    def _forecast_sliding(
        self, Y: np.ndarray, keys: Keys | tuple[Block, ...], horizon: int
    ) -> np.ndarray:
        """Forecasts of ``Y`` [N, n] with sliding-window state for the key blocks that earn it.

        ``keys``: one key per row (a list), a :class:`RowBlocks`, or a tuple of blocks
        ``(key, rows)`` covering the rows in order. A block gets state at length ``n`` (a run
        of slots, one per row) the second call in a row it comes with that length and row
        count; the first time (a new series, or one whose context is still growing: the
        detector's warm-up) it is refitted without state, so a warm-up step costs what a full
        refit costs. The steady state (the same keys as the last call: one comparison of
        ``O(blocks)`` for a :class:`RowBlocks`) skips this bookkeeping.
        """
        N, n = Y.shape
        if (n - 1) // 2 < 1:
            return self._forecast_rows(Y, horizon)  # too short for a lag: persistence
        st = self._sums.get(n)
        if st is not None and st.cached is not None and st.cached[0] == keys:
            return self._forecast_stateful(Y, (), keys, horizon)
        blocks = _blocks_of(keys)
        take_blocks = self._admit(n, blocks)
        if all(take_blocks):
            return self._forecast_stateful(Y, blocks, keys, horizon)
        counts = np.fromiter((c for _, c in blocks), dtype=np.int64, count=len(blocks))
        take = np.repeat(np.array(take_blocks, dtype=bool), counts)
        out = np.empty((N, horizon))
        rest = np.flatnonzero(~take)
        out[rest] = self._forecast_rows(Y[rest], horizon)
        if rest.size < N:
            idx = np.flatnonzero(take)
            kept = tuple(b for b, ok in zip(blocks, take_blocks, strict=True) if ok)
            out[idx] = self._forecast_stateful(Y[idx], kept, kept, horizon)
        return out

    def _admit(self, n: int, blocks: tuple[Block, ...]) -> list[bool]:
        """Which blocks keep (or now get) state at length ``n``; the others are marked pending
        at ``n`` and their state at another length (or row count), if any, is freed."""
        if len({key for key, _ in blocks}) != len(blocks):
            seen: set[Hashable] = set()
            for key, _ in blocks:
                if key in seen:
                    raise ForecasterError(f"key {key!r} appears twice in one call")
                seen.add(key)
        index, pending, clock = self._index, self._pending, self._clock
        take: list[bool] = []
        for key, rows in blocks:
            where = index.get(key)
            if where is not None and where[0] == n and where[1].size == rows:
                take.append(True)
                continue
            mark = pending.get(key)
            if mark is not None and mark[0] == n and mark[1] == rows:
                take.append(True)  # seen at this length last time: gets slots now
                del pending[key]
                continue
            take.append(False)
            pending[key] = (n, rows, clock)
            if where is not None:  # the series changed length: its old state is useless
                del index[key]
                self._release(where[0], where[1])
        return take

    def _forecast_stateful(
        self,
        Y: np.ndarray,
        blocks: tuple[Block, ...],
        keys: Keys | tuple[Block, ...],
        horizon: int,
    ) -> np.ndarray:
        """Forecasts of ``Y`` [N, n], updating each row's lag sums from the previous call's.

        A row whose key has state for this length ``n``, fewer than ``refresh`` updates since
        its last refit and a context that is the cached one shifted by one sample (checked by
        the seam value and a checksum, see :class:`_SlidingSums`) gets ``O(p^2)`` rank-one
        updates of its sums; every other row (new key, different length, refresh due, jump,
        offset drifted) is refitted from its window as in :meth:`_forecast_equal`, and the
        forecasts of those rows are the full refit's (bit for bit, with the same kernel).
        ``blocks`` are the rows' key blocks (may be empty when ``keys``, the call's keys, are
        the cached ones of the last call).
        """
        N, n = Y.shape
        p = min(self.order, (n - 1) // 2)
        if p < 1:
            return np.repeat(Y[:, -1:], horizon, axis=1)  # too short: persistence, no state
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        st = self._sums.get(n)
        if st is None:
            st = self._sums[n] = _SlidingSums(n, p)
        slot, rows, known = self._assign_slots(st, n, N, blocks, keys)
        if self._kernel is not None:
            return self._numba_sliding(self._kernel, Y, st, slot, known, p, horizon)
        U = Y.view(np.uint64)
        K = n - p
        # -- the shift check: seam value and weighted bit sum (class _SlidingSums)
        check = np.einsum("nt,t->n", U, st.weights)  # wraps modulo 2^64
        ok = known & (st.age[rows] + 1 < self.refresh) & (Y[:, -2] == st.last[rows])
        ok &= check == st.expected_check(rows, U[:, -1])
        # -- the update, computed for every row (rows that fail are refitted below)
        a = st.a[rows][:, None]
        # drop the old window's first lag row [y[p], ..., y[0]], add the new last one
        # [y'[n-1], ..., y'[n-1-p]]; the old y[1..p] are the new y'[0..p-1] (checked), the old
        # y[0] is cached; all relative to the row's offset a (w = y - a)
        r_old = np.concatenate([Y[:, p - 1 :: -1], st.first[rows][:, None]], axis=1) - a
        r_new = Y[:, : -p - 2 : -1] - a
        # G_w <- G_w + r_new r_new' - r_old r_old';  s_w <- s_w + r_new - r_old
        Gw = st.G[rows] + np.stack([r_new, -r_old], axis=2) @ np.stack([r_new, r_old], axis=1)
        sw = st.s[rows] + (r_new - r_old)
        Tw = st.T[rows] + (r_new[:, 0] - r_old[:, -1])  # sum of w over the whole window
        st.G[rows], st.s[rows], st.T[rows] = Gw, sw, Tw
        st.total[rows] += U[:, -1] - st.first[rows].view(np.uint64)
        moves = st.moves[rows] + (Y[:, -1] != Y[:, -2]) - (Y[:, 0] != st.first[rows])
        st.moves[rows] = moves
        st.age[rows] += 1
        # the fit is solved in w = y - a, not centred: with the intercept free and only the
        # lags penalised, shifting the data by a constant changes the intercept alone, so the
        # lags and the forecast are the full refit's. What the centring fixes is the ridge
        # lambda and the flat test, both from the centred lag trace (z = w - m, m = T_w / n):
        # sum_{i=1..p} G_c[i, i] = sum_i (G_w[i, i] - 2 m s_w[i]) + p K m^2
        m = Tw / n
        trace = np.trace(Gw[:, 1:, 1:], axis1=1, axis2=2) - 2 * m * sw[:, 1:].sum(axis=1)
        trace += p * K * m * m
        # the offset must stay near the level for the solve in w to keep its digits (the
        # intercept column and the lags grow collinear as m^2 / var grows): a row whose mean
        # left its offset by more than sqrt(drift) window standard deviations (or whose window
        # became constant) is refitted, which moves its offset to its mean
        var_K = Gw[:, 0, 0] - 2 * m * sw[:, 0] + K * m * m  # sum_t z[t]^2, t = p..n-1
        ok &= ~(K * m * m > self.drift * var_K)
        # a window that is mostly constant (fewer than 2 (p + 1) changes between neighbours,
        # e.g. a frozen sensor) has nearly singular normal equations: its forecast is only
        # determined to their condition number times the round-off, and an updated Gram's
        # round-off (not the data's) would decide it. Such rows are refitted.
        ok &= moves >= 2 * (p + 1)
        G, s, mu = Gw, sw, a
        recent = Y[:, : -p - 1 : -1] - a
        new = np.flatnonzero(~ok)
        if new.size:
            # the full refit; the new offset a is the window mean, so w = y - a is z
            Yn = Y[new]
            an = Yn.mean(axis=1, keepdims=True)
            Zn = Yn - an
            Gn, sn = self._in_row_blocks(lambda Z: _lag_sums(Z, p), Zn)
            G[new], s[new], mu[new] = Gn, sn, an
            recent[new] = Zn[:, : -p - 1 : -1]
            trace[new] = np.trace(Gn[:, 1:, 1:], axis1=1, axis2=2)
            j = slot[new]
            st.a[j], st.G[j], st.s[j], st.T[j] = an[:, 0], Gn, sn, Zn.sum(axis=1)
            st.total[j] = U[new].sum(axis=1)
            st.moves[j] = (Yn[:, 1:] != Yn[:, :-1]).sum(axis=1)
            # a refreshed row starts its period again; a new row at a phase of it set by its
            # window (refresh_phase)
            st.age[j] = np.where(known[new], 0, refresh_phase(check[new], self.refresh))
        st.check[rows], st.first[rows], st.last[rows] = check, Y[:, 0], Y[:, -1]
        # the stability hint: the outside root of each row's last flagged fit (updated in
        # place). One thread: this part is many small numpy calls that hold the GIL between
        # them; split over 2 threads it was slower, not faster (measured at L = 100: 9.4-11.3
        # ms per step against 7.5-7.8 in one thread), unlike the full refit's batched Gram
        root, known = st.root[rows], st.known_root[rows]
        if new.size:
            known[new] = False  # refitted rows take the full refit's path, bit for bit
        out = self._predict(G, s, n, recent, horizon, trace, root, known)
        st.root[rows], st.known_root[rows] = root, known
        return out + mu

    # ------------------------------------------------------------ the compiled kernel
    def _numba_sliding(
        self,
        kernel: ModuleType,
        Y: np.ndarray,
        st: _SlidingSums,
        slot: np.ndarray,
        known: np.ndarray,
        p: int,
        horizon: int,
    ) -> np.ndarray:
        """:meth:`_forecast_stateful`'s numpy body, as one pass of the compiled kernel
        (:func:`fmguard.forecasters._ar_numba.ar_rows`) over the rows, in threads for large
        batches; the rows it leaves (``rest``) are finished by :meth:`_predict`."""
        N, n = Y.shape
        U = Y.view(np.uint64)
        point = np.empty((N, horizon))
        trace = np.empty(N)
        rest = np.zeros(N, dtype=bool)
        refresh, drift, ridge = int(self.refresh), float(self.drift), float(self.ridge)

        def rows(lo: int, hi: int) -> None:
            kernel.ar_rows(
                lo, hi, Y, U, slot, known, st.weights, st.a, st.G, st.s, st.T, st.first,
                st.last, st.total, st.check, st.moves, st.root, st.known_root, st.age, p,
                refresh, drift, ridge, True, point, trace, rest,
            )  # fmt: skip

        self._in_row_ranges(N, rows)
        left = np.flatnonzero(rest)
        if left.size:
            j = slot[left]
            mu = st.a[j][:, None]
            recent = Y[left][:, : -p - 1 : -1] - mu
            root, known_root = st.root[j], st.known_root[j]
            z = self._predict(st.G[j], st.s[j], n, recent, horizon, trace[left], root, known_root)
            point[left] = z + mu
            st.root[j], st.known_root[j] = root, known_root
        return point

    def _numba_full(self, kernel: ModuleType, Y: np.ndarray, p: int, horizon: int) -> np.ndarray:
        """The full refit of every row of ``Y`` [N, n] by the compiled kernel (stateless: its
        state arrays are scratch); the rows it leaves are finished by :meth:`_predict`, as
        :meth:`_forecast_equal` would."""
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        N, n = Y.shape
        p1 = p + 1
        point = np.empty((N, horizon))
        trace = np.empty(N)
        rest = np.zeros(N, dtype=bool)
        a, G, s = np.empty(N), np.empty((N, p1, p1)), np.empty((N, p1))
        f = [np.empty(N) for _ in range(3)]
        u = [np.zeros(N, dtype=np.uint64) for _ in range(2)]
        i64 = [np.zeros(N, dtype=np.int64) for _ in range(2)]
        root, known = np.zeros(N, dtype=np.complex128), np.zeros(N, dtype=bool)
        slot = np.arange(N, dtype=np.intp)
        weights = np.ones(n, dtype=np.uint64)  # unused: no shift check without state
        refresh, drift, ridge = int(self.refresh), float(self.drift), float(self.ridge)
        U = Y.view(np.uint64)

        def rows(lo: int, hi: int) -> None:
            kernel.ar_rows(
                lo, hi, Y, U, slot, known, weights, a, G, s, f[0], f[1], f[2], u[0], u[1],
                i64[0], root, known, i64[1], p, refresh, drift, ridge, False, point, trace, rest,
            )  # fmt: skip

        self._in_row_ranges(N, rows)
        left = np.flatnonzero(rest)
        if left.size:
            mu = a[left][:, None]
            recent = Y[left][:, : -p - 1 : -1] - mu
            point[left] = self._predict(G[left], s[left], n, recent, horizon, trace[left]) + mu
        return point

    def _assign_slots(
        self,
        st: _SlidingSums,
        n: int,
        N: int,
        blocks: tuple[Block, ...],
        keys: Keys | tuple[Block, ...],
    ) -> tuple[np.ndarray, slice | np.ndarray, np.ndarray]:
        """Each row's slot in ``st`` (a run of new slots for each new block), the same as an
        index (a slice when contiguous) and whether each row had state there.

        The keys of the last call are cached: the same keys again (the steady state) cost one
        comparison (``O(blocks)`` for a :class:`RowBlocks`) instead of a dictionary look-up per
        block."""
        clock = self._clock
        if st.cached is not None and st.cached[0] == keys:
            _, slot, rows = st.cached
            st.seen[rows] = clock
            return slot, rows, np.ones(N, dtype=bool)
        index = self._index
        parts: list[np.ndarray] = []
        had: list[bool] = []
        for key, count in blocks:
            where = index.get(key)
            if where is not None and where[0] == n and where[1].size == count:
                js = where[1]
                if count and st.seen[js[0]] == clock:
                    raise ForecasterError(f"key {key!r} appears twice in one call")
                had.append(True)
            else:
                if where is not None:  # the series changed length: its old state is useless
                    if where[0] == n:
                        st.release(where[1])
                    else:
                        self._release(where[0], where[1])
                js = st.allocate(key, count)
                index[key] = (n, js)
                had.append(False)
            parts.append(js)
            st.seen[js] = clock
        slot = np.concatenate(parts) if parts else np.empty(0, dtype=np.intp)
        counts = np.fromiter((c for _, c in blocks), dtype=np.int64, count=len(blocks))
        known = np.repeat(np.array(had, dtype=bool), counts)
        contiguous = N > 0 and slot[-1] - slot[0] == N - 1 and bool(np.all(np.diff(slot) == 1))
        rows = slice(int(slot[0]), int(slot[0]) + N) if contiguous else slot
        st.cached = (keys, slot, rows)
        return slot, rows, known

    def _release(self, n: int, slots: np.ndarray) -> None:
        st = self._sums[n]
        st.release(slots)
        if not st.used:
            del self._sums[n]

    def _evict(self) -> None:
        """Drop the state of keys not seen in the last ``evict_after`` calls (bounded memory):
        a stream that is removed, or a buffer no longer forecast, frees its slots this way."""
        for n, st in list(self._sums.items()):
            stale = st.stale(self._clock - self.evict_after)
            if stale.size:
                for key in dict.fromkeys(st.keys[j] for j in stale.tolist()):
                    _, js = self._index.pop(key)
                    st.release(js)
            if not st.used:
                del self._sums[n]
        if self._clock % self.evict_after == 0 and self._pending:
            before = self._clock - self.evict_after
            for key in [k for k, (_, _, c) in self._pending.items() if c < before]:
                del self._pending[key]

    def state_size(self) -> int:
        """How many rows (series) have sliding-window state (for tests and status)."""
        return sum(st.used for st in self._sums.values())

    def reset(self) -> None:
        """Forget all sliding-window state (the next call refits every row)."""
        with self._state_lock:
            self._sums.clear()
            self._index.clear()
            self._pending.clear()

    def _forecast_equal(self, Y: np.ndarray, horizon: int) -> np.ndarray:
        """The full refit of every row of ``Y`` [N, n] from its whole window."""
        N, n = Y.shape
        p = min(self.order, (n - 1) // 2)
        if p < 1:
            return np.repeat(Y[:, -1:], horizon, axis=1)  # too short: persistence
        mu = Y.mean(axis=1, keepdims=True)
        Z = Y - mu
        G, s = _lag_sums(Z, p)
        return self._predict(G, s, n, Z[:, : -p - 1 : -1], horizon) + mu

    def _predict(
        self,
        G: np.ndarray,
        s: np.ndarray,
        n: int,
        recent: np.ndarray,
        horizon: int,
        trace: np.ndarray | None = None,
        root: np.ndarray | None = None,
        known: np.ndarray | None = None,
    ) -> np.ndarray:
        """Forecasts of the windows from their lag sums (the offset ``mu`` not added).

        ``G`` [N, p+1, p+1] and ``s`` [N, p+1] are :func:`_lag_sums` of the windows
        ``z = y - mu`` of length ``n``; ``recent`` [N, p] holds ``z[n-1], ..., z[n-p]``.
        ``trace`` is the lag trace ``sum_{i=1..p} G[i, i]`` of the windows centred on their
        mean (default: that of ``G``, i.e. ``mu`` is the mean), which sets the ridge and marks
        constant windows. ``root``, ``known``: :meth:`_stabilise`'s hint (updated in place).
        """
        N, p = recent.shape
        # regressors X = [1, z[t-1], ..., z[t-p]], target z[t]: X'X and X'y from G and s
        XtX = np.empty((N, p + 1, p + 1))
        XtX[:, 0, 0] = n - p
        XtX[:, 0, 1:] = XtX[:, 1:, 0] = s[:, 1:]
        XtX[:, 1:, 1:] = G[:, 1:, 1:]
        Xty = np.concatenate([s[:, :1], G[:, 1:, 0]], axis=1)
        # ridge on the lags only: (X'X + lambda D) beta = X'y
        if trace is None:
            trace = np.trace(G[:, 1:, 1:], axis1=1, axis2=2)
        lam = self.ridge * trace / p
        lam = np.maximum(lam, np.finfo(float).tiny)
        lags = np.arange(1, p + 1)
        XtX[:, lags, lags] += lam[:, None]
        # a constant window (G = 0) has nothing to fit: its forecast is its mean (beta = 0)
        flat = ~(trace > 1e-300)
        XtX[flat] = np.eye(p + 1)
        Xty[flat] = 0.0
        beta = np.linalg.solve(XtX, Xty[..., None])[..., 0]  # [N, 1 + p]
        # root and known come together (the incremental path) or not at all
        changed = self._stabilise(beta, None if root is None or known is None else (root, known))
        # new lags need their own intercept: c = mean_t (z[t] - sum_i beta_i z[t-i])
        beta[changed, 0] = (
            s[changed, 0] - np.einsum("ni,ni->n", beta[changed, 1:], s[changed, 1:])
        ) / (n - p)
        # iterate the fitted recursion for multi-step forecasts
        hist = np.concatenate([np.ones((N, 1)), recent], axis=1)  # [1, z[n-1], ...]
        pred = np.empty((N, horizon))
        for h in range(horizon):
            z_next = np.einsum("ni,ni->n", beta, hist)
            pred[:, h] = z_next
            hist = np.concatenate([hist[:, :1], z_next[:, None], hist[:, 1:-1]], axis=1)
        return pred

    @staticmethod
    def _stabilise(
        beta: np.ndarray, hint: tuple[np.ndarray, np.ndarray] | None = None
    ) -> np.ndarray:
        """Keep every fit stable: project roots outside the unit circle onto it (module doc).

        The Schur-Cohn step-down recursion (reflection coefficients, ``O(N p^2)``) finds the
        fits that may be unstable; only those pay for root finding. Returns the rows whose lag
        coefficients were changed (their intercept must be refitted).

        ``hint = (root, known)`` (the incremental path: per row, the outside root found the
        last time the row was flagged) lets a flagged row skip the eigenvalue problem: Newton
        from that root, deflation, and the Schur-Cohn test of the quotient certify that the
        root (or its conjugate pair) is the only one outside, in ``O(p^2)``; see
        :func:`_project_from_hint`. Rows that fail the certificate take the eigenvalue path.
        ``hint`` is updated in place with the roots found.
        """
        p = beta.shape[1] - 1
        maybe = np.flatnonzero(_maybe_unstable(beta[:, 1:]))
        changed: list[np.ndarray] = []
        if maybe.size and hint is not None and p >= 3:
            root, known = hint
            warm = maybe[known[maybe]]
            if warm.size:
                lags, certified, unstable, r = _project_from_hint(beta[warm, 1:], root[warm])
                done = warm[certified]
                root[done] = r[certified]
                moved = done[unstable[certified]]
                beta[moved, 1:] = lags[certified & unstable]
                changed.append(moved)
                maybe = np.setdiff1d(maybe, done, assume_unique=True)
        if maybe.size:
            companion = np.zeros((maybe.size, p, p))
            companion[:, 0, :] = beta[maybe, 1:]
            companion[:, np.arange(1, p), np.arange(p - 1)] = 1.0
            roots = np.linalg.eigvals(companion)  # [M, p]
            modulus = np.abs(roots)
            if hint is not None:
                _remember_outside_root(roots, modulus, maybe, *hint)
            blown = (modulus > 1.0 + 1e-6).any(axis=1)
            if blown.any():
                # project only the roots outside onto the unit circle; the others are kept
                r = roots[blown]
                with np.errstate(invalid="ignore", divide="ignore"):  # roots at 0 stay
                    r = np.where(np.abs(r) > 1.0, r / np.abs(r), r)
                beta[maybe[blown], 1:] = _coefficients_from_roots(r)
                changed.append(maybe[blown])
        return np.concatenate(changed) if changed else np.empty(0, dtype=np.intp)


def _remember_outside_root(
    roots: np.ndarray, modulus: np.ndarray, rows: np.ndarray, root: np.ndarray, known: np.ndarray
) -> None:
    """Cache, for the next step's :func:`_project_from_hint`, the outside root of each row
    whose roots on or outside the unit circle are one real root or one conjugate pair (the
    usual case: a noisy oscillation or drift fitted slightly unstable)."""
    outside = modulus >= 1.0
    count = outside.sum(axis=1)
    top = roots[np.arange(rows.size), np.argmax(modulus, axis=1)]
    single = (count == 1) & (np.abs(top.imag) == 0.0)
    pair = (count == 2) & (np.abs(top.imag) > 0.0)
    good = single | pair
    root[rows[good]] = np.where(top[good].imag < 0, np.conj(top[good]), top[good])
    known[rows] = good


def _project_from_hint(
    beta: np.ndarray, r0: np.ndarray, iterations: int = 8
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Root projection without an eigenvalue problem, from a nearby root ``r0`` (rows).

    For ``A(z) = z^p - sum beta_i z^(p-i)``: Newton from ``r0`` finds a root ``r`` (in real
    arithmetic for a real ``r0``); ``A`` is divided by ``(z - r)`` (``r`` real) or
    ``(z - r)(z - conj r)``; if the remainder vanishes and the quotient ``Q`` passes the
    Schur-Cohn test (all its roots strictly inside the unit circle, an exact criterion), ``r``
    is the only root outside, and the projected polynomial is ``Q(z) (z - r/|r|)`` (with the
    conjugate factor for a pair): the eigenvalue path's result, computed in ``O(p^2)``. Returns
    the projected lags, which rows are certified, which certified rows are unstable
    (``|r| > 1 + 1e-6``, as the eigenvalue path decides), and the roots found. Needs
    ``p >= 3``.
    """
    M, p = beta.shape
    c = np.concatenate([np.ones((M, 1)), -beta], axis=1)  # A's coefficients, highest first
    lags = np.zeros((M, p))
    certified = np.zeros(M, dtype=bool)
    r = r0.astype(complex)
    real = r0.imag == 0
    with np.errstate(all="ignore"):
        for rows, is_real in ((np.flatnonzero(real), True), (np.flatnonzero(~real), False)):
            if not rows.size:
                continue
            cr = c[rows]
            x = r0[rows].real.copy() if is_real else r0[rows].astype(complex)
            # Newton, with Horner for A(x) and A'(x). A row stops at its own convergence, as
            # in the compiled kernel: iterating the converged rows on until the slowest row
            # converged made a row's root, and so its forecast, depend on the other rows of
            # the batch (measured: one stream's forecasts changed by up to 2e-11 with three
            # other streams beside it)
            done = np.zeros(rows.size, dtype=bool)
            for _ in range(iterations):
                P = np.ones(rows.size, dtype=x.dtype)
                D = np.zeros(rows.size, dtype=x.dtype)
                for i in range(1, p + 1):
                    D = D * x + P
                    P = P * x + cr[:, i]
                step = np.where(done, 0.0, P / D)
                x = x - step
                done |= np.abs(step) <= 1e-13 * np.maximum(np.abs(x), 1.0)
                if done.all():
                    break
            ok = np.isfinite(x) & done
            if is_real:
                # A(z) = (z - x) Q(z): q_k = c_k + x q_{k-1}; remainder c_p + x q_{p-1}
                q = np.zeros((rows.size, p))
                q[:, 0] = 1.0
                for i in range(1, p):
                    q[:, i] = cr[:, i] + x * q[:, i - 1]
                rem = np.abs(cr[:, p] + x * q[:, p - 1])
                u = np.sign(x)  # x / |x|
                # projected: Q(z) (z - u)
                new = np.zeros((rows.size, p + 1))
                new[:, :p] += q
                new[:, 1:] -= u[:, None] * q
                r[rows] = x
            else:
                x = np.where(x.imag < 0, np.conj(x), x)
                ok &= np.abs(x.imag) > 1e-9 * np.abs(x)  # a pair, not a real root
                a, m2 = x.real, np.abs(x) ** 2
                # A(z) = (z^2 - 2a z + |x|^2) Q(z): q_k = c_k + 2a q_{k-1} - |x|^2 q_{k-2}
                q = np.zeros((rows.size, p - 1))
                q[:, 0] = 1.0
                q[:, 1] = cr[:, 1] + 2 * a
                for i in range(2, p - 1):
                    q[:, i] = cr[:, i] + 2 * a * q[:, i - 1] - m2 * q[:, i - 2]
                rem = np.abs(cr[:, p - 1] + 2 * a * q[:, p - 2] - m2 * q[:, p - 3])
                rem += np.abs(cr[:, p] - m2 * q[:, p - 2])
                u = a / np.sqrt(m2)  # Re(x / |x|)
                # projected: Q(z) (z^2 - 2u z + 1)
                new = np.zeros((rows.size, p + 1))
                new[:, : p - 1] += q
                new[:, 1:p] -= 2 * u[:, None] * q
                new[:, 2:] += q
                r[rows] = x
            scale = np.abs(cr).sum(axis=1) * np.maximum(np.abs(x), 1.0) ** p
            ok &= rem <= 1e-10 * scale
            ok &= ~_maybe_unstable(-q[:, 1:])
            certified[rows] = ok
            lags[rows] = -new[:, 1:]
    unstable = np.abs(r) > 1.0 + 1e-6
    return lags, certified, unstable, r


_NEVER = np.iinfo(np.int64).max


class _SlidingSums:
    """Per-row sliding-window state of one context length ``n`` (slots grow by doubling).

    For the slot of a series: the offset ``a`` (the window mean at its last refit), the lag
    Gram ``G`` [p+1, p+1] and lag sums ``s`` [p+1] of ``w = y - a`` over ``t = p..n-1``, the
    window sum ``T`` of ``w``, the oldest and newest raw values (``first``, ``last``), and two
    wrapping sums of the window's float64 bit patterns ``b[t]`` (as uint64, modulo 2^64):
    ``total = sum b[t]`` and ``check = sum (2t + 1) b[t]``. A shift by one sample
    (``b'[t] = b[t+1]``, new ``b'[n-1]``) maps them exactly to
    ``total' = total - b[0] + b'[n-1]`` and
    ``check' = check - b[0] - 2 (total - b[0]) + (2n - 1) b'[n-1]``,
    so one pass over the new window (``check`` of it) confirms the shift: any change of one
    value changes ``check`` (odd weights, so even a sign flip, ``2^63`` in the bits, shows),
    so does a swap of two values (different weights); a changed window passes only if its
    weighted bit sum collides modulo 2^64. Measured on 3,400 rows (2-core CPU): the checksum
    costs 0.15 ms at n = 100 and 0.5 ms at n = 400; storing the rows and comparing the overlap
    exactly (``==`` and ``all``, plus writing the row back) costs 0.7 and 2.1 ms.
    """

    # per-slot arrays [capacity, ...], (re)allocated by _grow
    a: np.ndarray  # float64
    G: np.ndarray  # float64 [capacity, p+1, p+1]
    s: np.ndarray  # float64 [capacity, p+1]
    T: np.ndarray  # float64
    first: np.ndarray  # float64
    last: np.ndarray  # float64
    total: np.ndarray  # uint64
    check: np.ndarray  # uint64
    moves: np.ndarray  # int64
    root: np.ndarray  # complex128
    known_root: np.ndarray  # bool
    age: np.ndarray  # int64
    seen: np.ndarray  # int64: the call each slot was last seen (_NEVER when free)

    def __init__(self, n: int, p: int, capacity: int = 64) -> None:
        self.n, self.p = n, p
        self.weights = 2 * np.arange(n, dtype=np.uint64) + np.uint64(1)
        #: the key of the block each slot belongs to (None: free)
        self.keys: list[Hashable | None] = []
        self.free: list[int] = []
        self.used = 0
        #: (keys of the last call, their slots, the same as an index) or None
        self.cached: tuple[object, np.ndarray, slice | np.ndarray] | None = None
        self._grow(capacity)

    def _grow(self, capacity: int) -> None:
        old = len(self.keys)
        p1 = self.p + 1

        def grown(name: str, shape: tuple[int, ...], dtype: type = np.float64) -> None:
            new: np.ndarray = np.zeros((capacity, *shape), dtype=dtype)
            if old:
                new[:old] = getattr(self, name)
            setattr(self, name, new)

        grown("a", ())
        grown("G", (p1, p1))
        grown("s", (p1,))
        grown("T", ())
        grown("first", ())
        grown("last", ())
        grown("total", (), np.uint64)
        grown("check", (), np.uint64)
        grown("moves", (), np.int64)
        grown("root", (), np.complex128)
        grown("known_root", (), np.bool_)
        grown("age", (), np.int64)
        grown("seen", (), np.int64)
        self.seen[old:] = _NEVER  # a free slot is never stale
        self.keys.extend([None] * (capacity - old))
        self.free.extend(range(capacity - 1, old - 1, -1))

    def allocate(self, key: Hashable, count: int = 1) -> np.ndarray:
        """``count`` free slots for the rows of the block ``key`` (the lowest free first, so
        that blocks allocated together get one contiguous run: an index slice)."""
        if len(self.free) < count:
            self._grow(max(2 * len(self.keys), len(self.keys) + count))
        js = self.free[len(self.free) - count :][::-1]
        del self.free[len(self.free) - count :]
        self.cached = None
        for j in js:
            self.keys[j] = key
        self.used += count
        return np.array(js, dtype=np.intp)

    def release(self, slots: np.ndarray) -> None:
        self.cached = None
        for j in slots.tolist():
            self.keys[j] = None
        self.free.extend(slots[::-1].tolist())  # popped lowest first when reused
        self.seen[slots] = _NEVER  # never stale again until reused
        self.used -= slots.size

    def stale(self, before: int) -> np.ndarray:
        """Slots in use whose key was last seen before call ``before``."""
        return np.flatnonzero(self.seen[: len(self.keys)] < before)

    def expected_check(self, slot: slice | np.ndarray, b_new: np.ndarray) -> np.ndarray:
        """``check'`` of the cached window shifted by one with newest bits ``b_new``."""
        b0 = self.first[slot].view(np.uint64)
        total = self.total[slot]
        n = np.uint64(self.n)
        return self.check[slot] - b0 - np.uint64(2) * (total - b0) + (2 * n - 1) * b_new


def refresh_phase(check: np.ndarray, refresh: int) -> np.ndarray:
    """The age a new row starts at: its first window's checksum (:class:`_SlidingSums`)
    modulo the refresh period, so that rows that get state together are refreshed at
    different calls, each at a phase set by its own data alone.

    The phase used to be the row's state slot, which depends on which other series share the
    forecaster (who came first, who left): one stream's refit schedule, and so the round-off
    of its forecasts, then depended on the others. Measured: a stream stepped beside one other
    stream forecast differently (by up to 8e-14) at 541 of 600 steps than the same stream
    alone, and near-singular fits (a moving-averaged context) turn such round-off into
    different alarms. The phase of a block's place in its call would depend on how the caller
    groups rows into blocks; the checksum depends on nothing but the series.
    """
    return (check % np.uint64(refresh)).astype(np.int64)


def _lag_sums(Z: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray]:
    """The lag Gram ``G`` (:func:`_lag_gram`) and lag sums ``s[:, i] = sum_{t=p}^{n-1} z[t-i]``
    (``i = 0..p``, from one cumulative sum) of the rows of ``Z`` [N, n]."""
    N, n = Z.shape
    G = _lag_gram(Z, p)
    c = np.concatenate([np.zeros((N, 1)), np.cumsum(Z, axis=1)], axis=1)
    q = np.arange(p + 1)
    return G, c[:, n - q] - c[:, p - q]


def _lag_gram(Z: np.ndarray, p: int) -> np.ndarray:
    """``G[:, i, j] = sum_{t=p}^{n-1} z[t-i] z[t-j]`` (``i, j = 0..p``) for rows ``z`` of ``Z``.

    ``V[a, v] = z[a + v]`` (``a = 0..p``, ``v = 0..n-p-1``) is a strided view of ``Z`` (no
    copy), and ``G[i, j] = sum_v V[p-i, v] V[p-j, v]``: one batched product.
    """
    V = sliding_window_view(Z, Z.shape[1] - p, axis=1)  # [N, p + 1, n - p]
    return (V @ V.transpose(0, 2, 1))[:, ::-1, ::-1]


def _coefficients_from_roots(roots: np.ndarray) -> np.ndarray:
    """``beta`` [M, p] of ``z^p - sum beta_i z^(p-i) = prod_j (z - r_j)`` (rows of roots)."""
    M, p = roots.shape
    poly = np.zeros((M, p + 1), dtype=complex)
    poly[:, 0] = 1.0
    for j in range(p):  # multiply by (z - r_j)
        poly[:, 1 : j + 2] = poly[:, 1 : j + 2] - roots[:, j : j + 1] * poly[:, : j + 1]
    return -poly[:, 1:].real


def _maybe_unstable(beta: np.ndarray) -> np.ndarray:
    """Rows of AR coefficients whose polynomial ``1 - sum beta_i z^-i`` may have a root on or
    outside the unit circle: some reflection coefficient of the step-down recursion has
    ``|k| >= 1`` (vectorised over rows)."""
    a = -beta.copy()  # a_1..a_p of A(z) = 1 + sum a_i z^-i
    bad = np.zeros(a.shape[0], dtype=bool)
    for m in range(a.shape[1], 0, -1):
        k = a[:, m - 1]
        bad |= ~(np.abs(k) < 1.0)
        if m == 1:
            break
        k = np.where(bad, 0.0, k)  # a row already found unstable stops changing
        a = (a[:, : m - 1] - k[:, None] * a[:, m - 2 :: -1]) / (1.0 - k * k)[:, None]
    return bad
