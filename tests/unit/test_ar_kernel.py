"""``ar``'s compiled kernel against its numpy reference, key blocks, slots, the JIT cache.

Tolerances: the two kernels compute the same fit in a different order of operations (a
Cholesky solve against LU, one row at a time against batched sums), so their forecasts agree
to round-off amplified by the conditioning of the normal equations; the bound is the
equivalence bound of ``test_ar_incremental.py``, ``1e-8 std(window) + 8 ulp(max |window|)``
(measured: below 3e-4 of it between the kernels, on the bench's 3,400 IEEE 14-bus rows; below
1e-5 of it here). Except on windows that are mostly constant (fewer than ``2 (p + 1)`` changes
between neighbours): their normal equations are nearly singular and their forecast is defined
only to ~1e-3 of the window's spread (``test_ar_incremental.py``), so two solvers may differ
there by that much (measured: 1.7e-4 std(window)); ``ar`` refits such rows, so within one
kernel the update still equals the full refit, bit for bit.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fmguard.forecasters import ForecasterError, RowBlocks
from fmguard.forecasters import ar as ar_module
from fmguard.forecasters.ar import ARForecaster, numba_kernel
from test_ar_incremental import tolerance, varied_series

pytestmark = pytest.mark.skipif(numba_kernel() is None, reason="numba unavailable")


MOSTLY_CONSTANT = 1e-3  # of std(window)


def kernel_gap(a, b, Y, p=8):
    """``|a - b|`` over the bound: the equivalence bound, or ``1e-3 std(window)`` for windows
    that are mostly constant (module docstring)."""
    moves = (Y[:, 1:] != Y[:, :-1]).sum(axis=1)
    bound = np.where(
        moves < 2 * (p + 1), MOSTLY_CONSTANT * Y.std(axis=1) + tolerance(Y), tolerance(Y)
    )
    return float((np.abs(a - b) / bound).max())


def mixed_rows(N, length, seed):
    """The seven kinds of ``varied_series`` plus near-unit-root AR(1) rows (coefficient
    0.999-1.0: fits with a root on or just outside the circle, the stability projection)."""
    S = varied_series(N, length, seed)
    rng = np.random.default_rng(seed + 1)
    for i in range(3, N, 5):
        phi = rng.uniform(0.999, 1.0)
        x = np.zeros(length)
        for t in range(1, length):
            x[t] = phi * x[t - 1] + rng.normal()
        S[i] = x
    S[N - 1] = 2.5  # a constant row
    return S


def test_numba_and_numpy_kernels_agree_through_refreshes_and_churn():
    """600 steps, refresh every 64 calls; blocks of 7 rows (streams) leave and join."""
    B, m, L, T = 10, 7, 50, 600
    S = mixed_rows(B * m, L + T, seed=3)
    other = mixed_rows(B * m, L + T, seed=4)
    nb = ARForecaster(threads=1, kernel="numba", refresh=64, evict_after=8)
    npk = ARForecaster(threads=1, kernel="numpy", refresh=64, evict_after=8)
    full = ARForecaster(threads=1, kernel="numpy", incremental=False)
    worst_kernels = worst_full = 0.0
    for k in range(T):
        # streams 0-7 always; stream 8 leaves at 200 and comes back at 300; stream 9 is
        # replaced by a new stream (another key, other data) from 400 on
        live = list(range(8)) + ([8] if not 200 <= k < 300 else []) + [9]
        blocks = [(("s", b if (b != 9 or k < 400) else 99), m) for b in live]
        Y = np.concatenate(
            [(S if (b != 9 or k < 400) else other)[b * m : (b + 1) * m, k : k + L] for b in live]
        )
        keys = RowBlocks(blocks)
        a = nb.forecast(Y, keys=keys).point[:, 0]
        b_ = npk.forecast(Y, keys=keys).point[:, 0]
        c = full.forecast(Y).point[:, 0]
        worst_kernels = max(worst_kernels, kernel_gap(a, b_, Y))
        worst_full = max(worst_full, kernel_gap(a, c, Y))
    assert worst_kernels <= 1.0
    assert worst_full <= 1.0
    assert nb.state_size() == npk.state_size() == 10 * m  # stream 8 back, stream 9 replaced
    assert ("s", 9) not in nb._index and ("s", 99) in nb._index  # the old stream evicted


def test_the_kernels_make_the_same_stability_decisions():
    """On fits with roots outside the circle (fed their own forecasts, the protected buffer of
    a stream in a long alarm run) both kernels stay bounded and agree."""
    rng = np.random.default_rng(5)
    N, L = 24, 50
    k = np.arange(L)
    ctx = np.stack([np.cos(0.3 * k + i) + 0.3 * rng.normal(size=L).cumsum() for i in range(N)])
    out = {}
    for kernel in ("numba", "numpy"):
        ar = ARForecaster(threads=1, kernel=kernel)
        c = ctx.copy()
        for _ in range(300):
            nxt = ar.forecast(c, keys=list(range(N))).point[:, 0]
            c = np.concatenate([c[:, 1:], nxt[:, None]], axis=1)
        out[kernel] = c
    scale = np.abs(ctx - ctx.mean(axis=1, keepdims=True)).max(axis=1)
    for c in out.values():
        assert (np.abs(c - c.mean(axis=1, keepdims=True)).max(axis=1) / scale).max() < 3.0
    # a self-fed recursion amplifies round-off over 300 steps; still equal to 1e-6
    np.testing.assert_allclose(out["numba"], out["numpy"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("horizon", [1, 4])
def test_full_refit_kernels_agree(horizon):
    Y = mixed_rows(70, 60, seed=8)
    a = ARForecaster(threads=1, kernel="numba").forecast(Y, horizon=horizon).point
    b = ARForecaster(threads=1, kernel="numpy").forecast(Y, horizon=horizon).point
    for h in range(horizon):  # the recursion carries the one-step difference on: 10x
        assert kernel_gap(a[:, h], b[:, h], Y) <= 10.0


def test_threaded_row_ranges_change_no_number():
    S = mixed_rows(1400, 80, seed=9)
    keys = RowBlocks([(("s", b), 14) for b in range(100)])
    one = ARForecaster(threads=1, kernel="numba")
    two = ARForecaster(threads=2, kernel="numba")
    two.min_rows_per_thread = 300
    for k in range(20):
        Y = S[:, k : k + 60]
        assert np.array_equal(one.forecast(Y, keys=keys).point, two.forecast(Y, keys=keys).point)
    assert two._pool is not None


def test_row_blocks_are_row_keys():
    keys = RowBlocks([(("d", 0), 2), ("x", 1), (("d", 1), 0), (("d", 2), 3)])
    assert len(keys) == 6
    assert list(keys) == [("d", 0, 0), ("d", 0, 1), ("x", 0), ("d", 2, 0), ("d", 2, 1), ("d", 2, 2)]
    assert keys[3] == ("d", 2, 0) and keys[-1] == ("d", 2, 2) and keys[1:3] == list(keys)[1:3]
    assert keys == RowBlocks(list(keys.blocks)) and keys != RowBlocks([("x", 6)])
    with pytest.raises(IndexError):
        keys[6]
    with pytest.raises(ForecasterError, match="count"):
        RowBlocks([("x", -1)])


def test_blocks_and_row_keys_forecast_the_same():
    S = mixed_rows(30, 200, seed=10)
    by_block = ARForecaster(threads=1)
    by_row = ARForecaster(threads=1)
    blocks = RowBlocks([(("s", b), 10) for b in range(3)])
    rows = [("s", b, c) for b in range(3) for c in range(10)]
    for k in range(40):
        Y = S[:, k : k + 40]
        assert np.array_equal(
            by_block.forecast(Y, keys=blocks).point, by_row.forecast(Y, keys=rows).point
        )
    assert by_block.state_size() == by_row.state_size() == 30
    assert len(by_block._index) == 3 and len(by_row._index) == 30  # O(blocks) bookkeeping


def test_blocks_of_mixed_lengths_in_one_call():
    """A list of rows of two lengths (streams in warm-up beside streams online)."""
    rng = np.random.default_rng(11)
    S = rng.standard_normal((6, 300)).cumsum(axis=1)
    ar = ARForecaster(threads=1)
    full = ARForecaster(threads=1, incremental=False)
    keys = RowBlocks([("a", 3), ("b", 3)])
    for k in range(30):
        ctx = [*S[:3, k : k + 40], *S[3:, k : k + 25]]
        np.testing.assert_allclose(
            ar.forecast(ctx, keys=keys).point, full.forecast(ctx).point, rtol=1e-9, atol=1e-9
        )
    assert set(ar._sums) == {40, 25}
    with pytest.raises(ForecasterError, match="one context length"):
        ar.forecast([*S[:2, :40], *S[2:6, :25]], keys=keys)
    with pytest.raises(ForecasterError, match="twice"):
        ar.forecast(S[:, :40], keys=RowBlocks([("a", 3), ("a", 3)]))


def test_removed_streams_free_their_slots_for_new_ones():
    """Streams come and go (new detector ids every 20 calls): evicted blocks' slots are
    reused, so the state's capacity stays bounded."""
    rng = np.random.default_rng(12)
    S = rng.standard_normal((40, 1000)).cumsum(axis=1)
    ar = ARForecaster(threads=1, evict_after=4)
    for k in range(400):
        generation = k // 20
        keys = RowBlocks([((generation, b), 4) for b in range(10)])
        ar.forecast(S[:, k : k + 50], keys=keys)
    st = ar._sums[50]
    assert ar.state_size() == 40
    assert len(st.keys) <= 128  # 40 live rows and up to 40 being evicted: never grew past
    assert len(ar._index) == 10


def test_describe_names_the_kernel_and_falls_back_to_numpy(monkeypatch):
    d = ARForecaster().describe()
    assert d["kernel"] == "numba" and "kernel_reason" in d and isinstance(d["kernel_cache"], bool)
    assert ARForecaster(kernel="numpy").describe()["kernel"] == "numpy"
    monkeypatch.setattr(ar_module, "_numba_module", None)
    monkeypatch.setattr(ar_module, "_numba_error", "ImportError: No module named 'numba'")
    d = ARForecaster().describe()
    assert d["kernel"] == "numpy" and "numba" in d["kernel_reason"]
    with pytest.raises(ForecasterError, match="numba is unavailable"):
        ARForecaster(kernel="numba")
    with pytest.raises(ForecasterError, match="kernel"):
        ARForecaster(kernel="fortran")


KERNEL_FILE = Path(ar_module.__file__).with_name("_ar_numba.py")


def test_the_kernel_compiles_without_a_writable_cache_directory(tmp_path):
    """No cache directory can be made (``__pycache__`` is a file, ``$NUMBA_CACHE_DIR`` and
    the user cache lie under a file: not even root can write there): the kernel module still
    imports, compiles in the process (``CACHED`` false) and runs."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    shutil.copy(KERNEL_FILE, pkg / "_ar_numba.py")
    (pkg / "__pycache__").write_text("not a directory")
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    env = {
        **os.environ,
        "PYTHONPATH": str(pkg),
        "NUMBA_CACHE_DIR": str(blocker / "numba"),
        "HOME": str(blocker),
        "XDG_CACHE_HOME": str(blocker / "cache"),
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    probe = (
        "import numpy as np, _ar_numba as k;"
        "print(k.CACHED, k._step_down_unstable(np.array([0.5, 0.2]), -1.0, np.empty(2)),"
        " k._step_down_unstable(np.array([1.5]), -1.0, np.empty(1)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "True"]


@pytest.mark.slow
def test_the_compiled_kernel_is_loaded_from_the_cache(tmp_path):
    """A cold process compiles and writes the cache; the next one loads it (no compile)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    probe = (
        "from fmguard.forecasters import _ar_numba as k, ar;"
        "ar.numba_kernel();"
        "s = k.ar_rows.stats;"
        "print(sum(s.cache_hits.values()), sum(s.cache_misses.values()))"
    )
    runs = [
        subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
        for _ in range(2)
    ]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr
    assert runs[0].stdout.split() == ["0", "1"] and runs[1].stdout.split() == ["1", "0"]
