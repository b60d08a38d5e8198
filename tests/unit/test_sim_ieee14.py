"""IEEE 14-bus network, swing dynamics, Jacobians, EKF consistency and the Theorem 2 attack."""

import numpy as np
import pytest
from fmguard.simulators.attacks import StealthyEKFAttack
from fmguard.simulators.base import SimulatorError
from fmguard.simulators.ekf import ekf_for
from fmguard.simulators.ieee14 import IEEE14, N_OUT, N_STATE, case14_network
from scipy.stats import chi2


def test_network_equals_pypower_case14():
    from pypower.case14 import case14

    case = case14()
    net = case14_network()
    expect = [(int(r[0]), int(r[1])) for r in case["branch"]]
    assert net["lines"] == expect and len(expect) == 20
    assert net["lines"][:3] == [(1, 2), (1, 5), (2, 3)] and net["lines"][-1] == (13, 14)
    np.testing.assert_array_equal(net["B"], 1.0 / case["branch"][:, 3])
    # branch 6-11 is 0.19890, not the authors' repeated 0.25202
    assert net["x"][net["lines"].index((6, 11))] == pytest.approx(0.1989)
    plant = IEEE14()
    assert plant.E.shape == (20, 14) and np.all(plant.E.sum(axis=1) == 0)


def test_jacobians_match_finite_differences():
    plant = IEEE14()
    rng = np.random.default_rng(0)
    x = plant.x0 + 0.1 * rng.standard_normal(N_STATE)
    eps = 1e-6
    Fd = np.empty((N_STATE, N_STATE))
    Hd = np.empty((N_OUT, N_STATE))
    for i in range(N_STATE):
        e = np.zeros(N_STATE)
        e[i] = eps
        Fd[:, i] = (plant.f(x + e) - plant.f(x - e)) / (2 * eps)
        Hd[:, i] = (plant.h_out(x + e) - plant.h_out(x - e)) / (2 * eps)
    np.testing.assert_allclose(plant.F_jac(x), Fd, atol=1e-8)
    np.testing.assert_allclose(plant.H_jac(x), Hd, atol=1e-8)


def test_dynamics_stable_flows_and_batch():
    plant = IEEE14(sigma_w=0.0, sigma_omega=0.0, sigma_f=0.0)
    assert np.max(np.abs(np.linalg.eigvals(plant.F_jac(np.zeros(N_STATE))))) < 1
    X, Y = plant.simulate(3000)
    assert np.all(np.isfinite(X))
    assert np.abs(Y[-1]).max() < 0.2 * np.abs(Y[0]).max()  # decays towards synchrony
    i, j = plant.lines[0]
    np.testing.assert_allclose(Y[0, 14], plant.B[0] * np.sin(0.0 - plant.x0[j - 2]))
    batch = IEEE14(trials=4, seed=1)
    assert batch.step().shape == (4, 34)
    with pytest.raises(SimulatorError):
        IEEE14(m=np.zeros(14))


def test_ekf_consistent_on_nominal_run():
    """NIS: sum_k g_p[k] over N steps ~ chi2(34 N) for a consistent filter; checked at 99.9 %."""
    plant = IEEE14(seed=7)
    ekf = ekf_for(plant)
    assert ekf.tau_p == pytest.approx(65.247, abs=1e-3)
    _, Y = plant.simulate(600)
    g = np.array([ekf.update(Y[k]).g_p for k in range(600)])[100:]
    n = g.size
    lo, hi = chi2.ppf([0.0005, 0.9995], 34 * n) / n
    assert lo < g.mean() < hi
    # per-step rate of g_p > tau_p close to alpha_p = 0.1 %
    assert np.mean(g > ekf.tau_p) < 0.01


def test_theorem2_attack_stealthy_against_ekf_and_deviates_as_linearised():
    rates, devs = [], []
    for seed in range(2):
        plant = IEEE14(seed=seed)
        op = ekf_for(plant)
        w = np.zeros(N_STATE)
        w[13 + 1] = 1.0  # omega_2
        att = StealthyEKFAttack(op, delta_alpha_p=0.009238, w=w, k_a=421, T=472)
        _, Y = plant.simulate(472)
        g = []
        for k in range(472):
            step = op.update(att.apply(k, Y[k]))
            if att.active(k):
                g.append(step.g_p)
        g = np.array(g)
        assert att.budget == pytest.approx(5.87, abs=0.01)
        # the operator's filter and the attacker's attacked copy coincide
        np.testing.assert_allclose(att.attacked.x_hat, op.x_hat)
        rates.append(np.mean(g > op.tau_p))
        # non-centrality Delta tau*: E[g_p^a] = 34 + 5.87 (51 steps: +- 3 sd ~ 3.5)
        assert abs(g.mean() - 34 - att.budget) < 3.5
        devs.append((att.deviation(), att.predicted_deviation))
    # alarm rate within alpha_p + Delta alpha_p ~ 1 % (102 tests: at most 3 alarms)
    assert np.mean(rates) <= 0.03
    for real, pred in devs:
        assert pred > 0.1
        assert real == pytest.approx(pred, rel=0.05)


def test_ekf_step_api_and_joseph_form_equals_standard_form():
    """update() unpacks like the observer's; with the optimal gain the Joseph form equals
    P = (I - K H) P_prior (an independent path), and S_k, K_k follow eq. (11)."""
    plant = IEEE14(seed=2)
    ekf = ekf_for(plant)
    _, Y = plant.simulate(30)
    for k in range(30):
        x_prior, P_prior, _ = ekf.predict()
        x_hat, z_p, g_p = ekf.update(Y[k])
        last = ekf.last
        np.testing.assert_array_equal(x_hat, x_prior)
        H = plant.H_jac(x_prior)
        S = H @ P_prior @ H.T + plant.Sigma_v
        np.testing.assert_allclose(last.S_k, S, rtol=1e-12, atol=1e-14)
        K = P_prior @ H.T @ np.linalg.inv(S)
        np.testing.assert_allclose(last.K_k, K, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(ekf.P, (np.eye(N_STATE) - K @ H) @ P_prior, atol=1e-10)
        assert g_p == pytest.approx(z_p @ np.linalg.solve(S, z_p), rel=1e-10)
    with pytest.raises(SimulatorError):
        ekf.update(np.zeros(3))
