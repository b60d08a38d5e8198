"""Mass-spring plant, Luenberger observer and the primary chi-square test (Sec. IV-A)."""

import numpy as np
import pytest
from fmguard.simulators.base import ShapeError, SimulatorError
from fmguard.simulators.lti import C_SINGLE, C_THREE, MassSpring, mass_spring_A
from fmguard.simulators.observer import (
    LuenbergerObserver,
    chi2_tau,
    luenberger_gain,
    residual_covariance,
)
from scipy.stats import chi2


def test_tau_p_prop1_values():
    assert chi2_tau(3, 0.005) == pytest.approx(12.838, abs=5e-4)
    assert chi2_tau(1, 0.005) == pytest.approx(7.879, abs=5e-4)
    assert chi2_tau(34, 0.001) == pytest.approx(65.247, abs=5e-4)
    with pytest.raises(SimulatorError):
        chi2_tau(3, 1.5)


def test_gains_match_field_notes_and_poles():
    A = mass_spring_A(0.3, 1.0)
    K3 = luenberger_gain(A, C_THREE)
    np.testing.assert_allclose(
        K3, [[1.0773, -1.2179, 1.1639], [0.0733, -0.5238, 0.4742]], atol=1e-4
    )
    K1 = luenberger_gain(A, C_SINGLE)
    np.testing.assert_allclose(K1[:, 0], [0.9107, 0.132], atol=1e-4)
    for C, K in ((C_THREE, K3), (C_SINGLE, K1)):
        ev = np.sort_complex(np.linalg.eigvals(A - K @ C))
        np.testing.assert_allclose(ev, [0.5 - 0.1j, 0.5 + 0.1j], atol=1e-10)


def test_plant_matches_closed_form_without_noise():
    plant = MassSpring(sigma=0.0)
    X, Y = plant.simulate(40)
    k = np.arange(40)
    # x1[k] = cos(omega k), x2[k] = -omega sin(omega k) for x0 = [1, 0], dt = 1
    np.testing.assert_allclose(X[:, 0], np.cos(0.3 * k), atol=1e-12)
    np.testing.assert_allclose(X[:, 1], -0.3 * np.sin(0.3 * k), atol=1e-12)
    np.testing.assert_allclose(Y, X @ C_THREE.T, atol=1e-12)


def test_plant_batch_noise_statistics_and_seed():
    a = MassSpring(trials=400, seed=3).simulate(5)[1]
    b = MassSpring(trials=400, seed=3).simulate(5)[1]
    np.testing.assert_array_equal(a, b)
    X, Y = MassSpring(trials=400, seed=4).simulate(5)
    v = Y - X @ C_THREE.T
    assert v.std() == pytest.approx(0.01, rel=0.05)
    # process-noise option: states of different trials spread out
    Xw, _ = MassSpring(trials=50, sigma_w=0.05, seed=1).simulate(10)
    assert Xw[:, -1, 0].std() > 0.05


def test_bad_inputs_raise():
    with pytest.raises(SimulatorError):
        MassSpring(C="two")
    with pytest.raises(ShapeError):
        MassSpring(C=np.ones((2, 3)))
    with pytest.raises(SimulatorError):
        mass_spring_A(-1.0)
    obs = LuenbergerObserver(mass_spring_A(), C_THREE, Sigma_v=1e-4 * np.eye(3))
    with pytest.raises(SimulatorError):
        obs.update(np.zeros(2))


def test_sigma_p_analytic_matches_monte_carlo_and_far():
    """Sigma_p from the Lyapunov equation equals the empirical residual covariance, and the
    chi-square test with tau_p = 12.838 gives alpha_p = 0.5 % on nominal data."""
    B, N = 400, 120
    plant = MassSpring(trials=B, seed=11)
    obs = LuenbergerObserver(plant.A, plant.C, Sigma_v=plant.Sigma_v, trials=B)
    _, Y = plant.simulate(N)
    Z, G = [], []
    for k in range(N):
        _, z_p, g_p = obs.update(Y[:, k])
        if k >= 40:  # the initial transient 0.51^k is gone
            Z.append(z_p)
            G.append(g_p)
    Z, G = np.concatenate(Z), np.concatenate(G)
    emp = Z.T @ Z / len(Z)
    np.testing.assert_allclose(emp, obs.Sigma_p, rtol=0.05, atol=3e-6)
    # 32000 samples (correlated in time, independent across trials): 0.5 % +- 0.2 %
    far = float(np.mean(G > obs.tau_p))
    assert abs(far - 0.005) < 0.002
    assert np.mean(G) == pytest.approx(3.0, rel=0.03)


def test_residual_covariance_with_process_noise():
    A, C = mass_spring_A(), C_THREE
    K = luenberger_gain(A, C)
    S0 = residual_covariance(A, C, K, 1e-4 * np.eye(3), np.zeros((2, 2)))
    S1 = residual_covariance(A, C, K, 1e-4 * np.eye(3), 1e-4 * np.eye(2))
    assert np.all(np.linalg.eigvalsh(S1 - S0) > 0)
    with pytest.raises(SimulatorError):
        residual_covariance(A, C, np.zeros((2, 3)), 1e-4 * np.eye(3), np.zeros((2, 2)))
    assert chi2.ppf(0.995, 3) == pytest.approx(12.838156, abs=1e-5)
