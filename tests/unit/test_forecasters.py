"""The embedded forecasters: ``ar`` (exact on noiseless mass-spring output), ``persistence``."""

import numpy as np
import pytest
from fmguard.forecasters import ForecasterError, make_forecaster
from fmguard.forecasters.ar import ARForecaster

OMEGA, DT = 0.3, 1.0
A = np.array(
    [
        [np.cos(OMEGA * DT), np.sin(OMEGA * DT) / OMEGA],
        [-OMEGA * np.sin(OMEGA * DT), np.cos(OMEGA * DT)],
    ]
)
C = np.array([[1.0, 0.0], [0.31, -0.48], [-0.21, 0.43]])  # paper, Sec. IV-A


def mass_spring_outputs(n):
    x = np.array([1.0, 0.0])
    ys = []
    for _ in range(n):
        ys.append(C @ x)
        x = A @ x
    return np.array(ys)  # [n, 3]


@pytest.mark.parametrize("order", [2, 3, 8])
def test_ar_is_exact_on_noiseless_mass_spring(order):
    y = mass_spring_outputs(160)
    ar = ARForecaster(order=order)
    L = 50
    worst = 0.0
    for k in range(L, 160):
        ctx = list(y[k - L : k].T)  # three channels, one context each
        worst = max(worst, np.abs(ar.forecast(ctx).point[:, 0] - y[k]).max())
    assert worst < 1e-7


def test_ar_multi_step_follows_the_recursion():
    y = mass_spring_outputs(80)[:, 0]
    out = ARForecaster(order=2).forecast([y[:60]], horizon=10).point
    assert np.allclose(out[0], y[60:70], atol=1e-6)


def test_ar_batch_of_mixed_lengths_equals_one_by_one():
    rng = np.random.default_rng(0)
    ctxs = [rng.normal(size=n).cumsum() for n in (100, 37, 100, 5, 2, 1)]
    ar = ARForecaster(order=8)
    batched = ar.forecast(ctxs).point[:, 0]
    single = [ar.forecast([c]).point[0, 0] for c in ctxs]
    assert np.allclose(batched, single, rtol=1e-12, atol=1e-12)
    assert batched[-1] == ctxs[-1][-1]  # a single value falls back to persistence


def test_forecasters_do_not_mutate_inputs():
    rng = np.random.default_rng(1)
    ctxs = [rng.normal(size=30) for _ in range(4)]
    copies = [c.copy() for c in ctxs]
    for name in ("ar", "persistence"):
        make_forecaster(name).forecast(ctxs)
        assert all(np.array_equal(a, b) for a, b in zip(ctxs, copies, strict=True))


def test_persistence_is_the_last_value():
    out = make_forecaster("persistence").forecast([np.arange(5.0), np.array([7.0])], horizon=2)
    assert out.point.tolist() == [[4.0, 4.0], [7.0, 7.0]]


@pytest.mark.parametrize(
    "contexts,match",
    [([np.array([1.0, np.nan])], "NaN"), ([np.zeros((2, 2))], "1-D"), ([np.array([])], "needs")],
)
def test_bad_contexts_raise(contexts, match):
    with pytest.raises(ForecasterError, match=match):
        make_forecaster("ar").forecast(contexts)


def test_unknown_forecaster_and_bad_options():
    with pytest.raises(ForecasterError, match="unknown forecaster"):
        make_forecaster("prophet")
    with pytest.raises(ForecasterError):
        ARForecaster(order=0)
    with pytest.raises(ForecasterError):
        make_forecaster("ar").forecast([np.ones(5)], horizon=0)


def test_ar_fed_its_own_forecasts_stays_bounded():
    """A protected buffer in a long alarm run holds only forecasts: no blow-up (module doc)."""
    rng = np.random.default_rng(3)
    worst = 0.0
    for trial in range(20):
        k = np.arange(50)
        ctx = np.cos(0.3 * k + trial) + rng.normal(0, 0.05, 50) + 0.3 * rng.normal(size=50).cumsum()
        scale = np.abs(ctx - ctx.mean()).max()
        ar = ARForecaster(order=8)
        for _ in range(400):
            ctx = np.append(ctx[1:], ar.forecast(ctx[None, :]).point[0, 0])
        worst = max(worst, np.abs(ctx - ctx.mean()).max() / scale)
    assert worst < 3.0


def test_2d_block_equals_list_of_rows():
    rng = np.random.default_rng(4)
    Y = rng.normal(size=(40, 60)).cumsum(axis=1)
    for name in ("ar", "persistence"):
        f = make_forecaster(name)
        assert np.array_equal(f.forecast(Y).point, f.forecast(list(Y)).point)
    with pytest.raises(ForecasterError, match="context 3"):
        Y[3, 5] = np.nan
        make_forecaster("ar").forecast(Y)


def test_schur_cohn_screen_agrees_with_eigenvalues():
    from fmguard.forecasters.ar import _coefficients_from_roots, _maybe_unstable

    rng = np.random.default_rng(5)
    for p in (1, 2, 5, 8):
        beta = rng.normal(size=(3000, p)) * 0.7
        companion = np.zeros((3000, p, p))
        companion[:, 0, :] = beta
        companion[:, np.arange(1, p), np.arange(p - 1)] = 1.0
        roots = np.linalg.eigvals(companion)
        rho = np.abs(roots).max(axis=1)
        clear = np.abs(rho - 1.0) > 1e-9
        assert np.array_equal(_maybe_unstable(beta)[clear], (rho >= 1.0)[clear])
        assert np.allclose(_coefficients_from_roots(roots), beta, atol=1e-8)
