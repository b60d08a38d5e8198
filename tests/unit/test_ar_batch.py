"""``ar`` on large batches: the strided Gram and the threaded row blocks change no number."""

import numpy as np
import pytest
from fmguard.forecasters import ForecasterError
from fmguard.forecasters.ar import ENV_KERNEL, ARForecaster, _lag_gram


@pytest.fixture(autouse=True, params=["numba", "numpy"])
def kernel(request, monkeypatch):
    """Every test here runs with both kernels (the compiled one and the numpy reference)."""
    monkeypatch.setenv(ENV_KERNEL, request.param)
    return request.param


def noisy_sinusoids(N, n, seed=0):
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(0.01, 0.2, size=(N, 1))
    return np.sin(freqs * np.arange(200, 200 + n)) + rng.normal(0, 0.02, (N, n))


def reference_forecast(Y, order=8, ridge=1e-10):
    """The documented fit, written out: explicit design matrix X = [1, z[t-1..t-p]]."""
    N, n = Y.shape
    p = min(order, (n - 1) // 2)
    mu = Y.mean(axis=1, keepdims=True)
    Z = Y - mu
    rows = np.arange(p, n)
    X = np.concatenate(
        [np.ones((N, rows.size, 1)), np.stack([Z[:, rows - i] for i in range(1, p + 1)], -1)],
        axis=2,
    )
    XtX = X.transpose(0, 2, 1) @ X
    Xty = np.einsum("nti,nt->ni", X, Z[:, rows])
    lam = ridge * np.trace(XtX[:, 1:, 1:], axis1=1, axis2=2) / p
    XtX[:, np.arange(1, p + 1), np.arange(1, p + 1)] += lam[:, None]
    beta = np.linalg.solve(XtX, Xty[..., None])[..., 0]
    changed = ARForecaster._stabilise(beta)
    # refit the intercept of stabilised fits given their new lags
    resid = Z[:, rows][changed] - np.einsum("nti,ni->nt", X[changed, :, 1:], beta[changed, 1:])
    beta[changed, 0] = resid.mean(axis=1)
    hist = np.concatenate([np.ones((N, 1)), Z[:, ::-1][:, :p]], axis=1)
    return np.einsum("ni,ni->n", beta, hist) + mu[:, 0]


@pytest.mark.parametrize(("n", "p"), [(50, 8), (20, 8), (9, 4), (3, 1)])
def test_strided_gram_matches_the_windows_matmul(n, p):
    Z = noisy_sinusoids(200, n)
    Z -= Z.mean(axis=1, keepdims=True)
    # rows t = p..n-1 of W hold [z[t], z[t-1], ..., z[t-p]]
    W = np.stack([Z[:, p - i : n - i] for i in range(p + 1)], axis=2)
    want = W.transpose(0, 2, 1) @ W
    got = _lag_gram(Z, p)
    assert got.shape == (200, p + 1, p + 1)
    assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()


@pytest.mark.parametrize("n", [50, 20, 9])
def test_forecast_matches_the_explicit_design_matrix(n):
    Y = noisy_sinusoids(300, n)
    got = ARForecaster(threads=1).forecast(Y).point[:, 0]
    want = reference_forecast(Y)
    # the normal equations of short noisy windows are ill-conditioned: round-off in the Gram
    # reaches the forecast amplified (measured up to ~4e-12 at n = 20)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.abs(Y).max())


def test_threaded_blocks_are_identical_to_one_block():
    Y = noisy_sinusoids(1500, 50, seed=3)
    one = ARForecaster(threads=1)
    three = ARForecaster(threads=3)
    three.min_rows_per_thread = 100  # force a 3-way split of 1500 rows
    a = one.forecast(Y, horizon=3).point
    b = three.forecast(Y, horizon=3).point
    c = three.forecast(list(Y), horizon=3).point  # the list path splits the same way
    assert np.array_equal(a, b) and np.array_equal(a, c)
    # the split really happened: the pool exists and has worker threads
    assert three._pool is not None


def test_threads_must_be_positive():
    with pytest.raises(ForecasterError, match="threads"):
        ARForecaster(threads=0)
