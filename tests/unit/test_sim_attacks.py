"""Replay (eq. 6), Theorem 1 budget and attack, bias."""

import numpy as np
import pytest
from fmguard.simulators.attacks import (
    BiasAttack,
    ReplayAttack,
    StealthyLTIAttack,
    attack_budget,
    budget_alarm_probability,
)
from fmguard.simulators.attacks.stealthy_lti import optimal_delta
from fmguard.simulators.base import SimulatorError
from fmguard.simulators.lti import MassSpring
from fmguard.simulators.observer import LuenbergerObserver
from scipy.stats import chi2, ncx2


def test_replay_records_and_loops_modulo_T():
    att = ReplayAttack(kappa_0=50, kappa_1=70, k_a=71)
    assert att.T == 21
    out = [float(att.apply(k, np.array([k, -k], dtype=float))[0]) for k in range(140)]
    assert out[:71] == list(range(71))
    # y~[k] = y[kappa_0 + (k - k_a) mod T]
    assert out[71:] == [50 + (k - 71) % 21 for k in range(71, 140)]
    assert att.source_index(92) == 50 and att.source_index(91) == 70
    batch = ReplayAttack(1, 2, 3, k_end=6)
    ys = [batch.apply(k, np.full((2, 3), float(k))) for k in range(8)]
    assert [y[0, 0] for y in ys] == [0, 1, 2, 1, 2, 1, 6, 7]
    with pytest.raises(SimulatorError):
        ReplayAttack(50, 70, 60)
    with pytest.raises(SimulatorError):
        ReplayAttack(5, 4, 10).apply(10, np.zeros(1))


def test_bias_attack():
    att = BiasAttack([1.0, -2.0], k_a=3, k_end=5)
    assert att.apply(2, np.zeros(2)).tolist() == [0, 0]
    assert att.apply(3, np.zeros(2)).tolist() == [1, -2]
    assert att.apply(5, np.zeros(2)).tolist() == [0, 0]
    with pytest.raises(SimulatorError):
        BiasAttack(1.0, k_a=5, k_end=5)


def test_budget_matches_ncx2_definition():
    tau3, tau34 = chi2.ppf(0.995, 3), chi2.ppf(0.999, 34)
    # the paper's budgets and their alarm probabilities (field notes, section 1)
    assert 1 - ncx2.cdf(tau3, 3, 0.385) == pytest.approx(0.0094, abs=5e-5)
    assert 1 - ncx2.cdf(tau34, 34, 5.87) == pytest.approx(0.0102, abs=5e-5)
    b3 = attack_budget(3, tau3, 0.005, 0.004431)
    b34 = attack_budget(34, tau34, 0.001, 0.009238)
    assert b3 == pytest.approx(0.385, abs=2e-3)
    assert b34 == pytest.approx(5.87, abs=1e-2)
    for m, tau, a, da, b in ((3, tau3, 0.005, 0.004431, b3), (34, tau34, 0.001, 0.009238, b34)):
        # sup{lambda: 1 - F(tau; m, lambda) <= alpha + d_alpha}: on the boundary ...
        assert budget_alarm_probability(m, tau, b) == pytest.approx(a + da, rel=1e-8)
        # ... and infeasible just above it
        assert budget_alarm_probability(m, tau, b * 1.001) > a + da
    # not a fraction of tau: the authors' 0.03 tau (0.385) only coincides for m = 3
    assert attack_budget(1, chi2.ppf(0.995, 1), 0.005, 0.004431) == pytest.approx(0.1889, 1e-3)
    assert attack_budget(3, tau3, 0.005, 0.0) == 0.0
    with pytest.raises(SimulatorError):
        attack_budget(3, tau3, 0.005, -0.1)


def _theorem1(trials=None, seed=0, k_a=81, T=101):
    plant = MassSpring(trials=trials, seed=seed)
    obs = LuenbergerObserver(plant.A, plant.C, Sigma_v=plant.Sigma_v, trials=trials)
    att = StealthyLTIAttack.from_observer(
        obs,
        alpha_p=0.005,
        delta_alpha_p=0.004431,
        w=[1.0, 0.0],
        k_a=k_a,
        T=T,
    )
    return plant, obs, att


def test_theorem1_alarm_rate_within_budget_and_deviation_as_predicted():
    """Over 300 trials x 20 attack steps (6000 tests) the g_p alarm rate stays within
    alpha_p + Delta alpha_p = 0.94 % (tolerance: 4 binomial standard deviations, 0.5 %), and
    the realised deviation w' eps_p[T] equals the closed form of Theorem 1."""
    B = 300
    plant, obs_a, att = _theorem1(trials=B, seed=5)
    obs_n = LuenbergerObserver(plant.A, plant.C, Sigma_v=plant.Sigma_v, trials=B)
    _, Y = plant.simulate(101)
    G = []
    for k in range(101):
        obs_n.update(Y[:, k])
        _, _, g_p = obs_a.update(att.apply(k, Y[:, k]))
        if att.active(k):
            G.append(g_p)
    G = np.concatenate(G)
    target = 0.005 + 0.004431
    rate = float(np.mean(G > obs_a.tau_p))
    assert rate <= target + 4 * np.sqrt(target * (1 - target) / G.size)
    # the non-centrality is the budget: E[g_p^a] = m + Delta tau*
    assert np.mean(G) == pytest.approx(3 + att.budget, rel=0.03)
    # E[w' eps_p[T]] (deterministic for the LTI observer): closed form vs realised
    dev = (obs_a.x_hat - obs_n.x_hat) @ att.w
    closed = np.sqrt(att.budget) * np.sum(
        np.sqrt(np.einsum("ki,ij,kj->k", att.c, att.Sigma_p, att.c))
    )
    np.testing.assert_allclose(dev, closed, rtol=1e-9)
    assert att.expected_deviation == pytest.approx(closed, rel=1e-12)
    assert closed > 0.01


def test_theorem1_without_attack_gives_no_deviation_and_c_formula():
    _, _, att = _theorem1()
    # c[k] = K' (A^(T-1-k))' w
    for k in (81, 90, 100):
        expect = att.K.T @ np.linalg.matrix_power(att.A, att.T - 1 - k).T @ att.w
        np.testing.assert_allclose(att.c[k - att.k_a], expect, atol=1e-12)
    assert att.apply(80, np.zeros(3)).tolist() == [0, 0, 0]
    assert att.apply(101, np.zeros(3)).tolist() == [0, 0, 0]


def test_delta_star_beats_random_feasible_deltas():
    _, _, att = _theorem1()
    rng = np.random.default_rng(0)
    Sigma, b = att.Sigma_p, att.budget
    L = np.linalg.cholesky(Sigma)
    for c in att.c:
        best = c @ optimal_delta(c, Sigma, b)
        assert optimal_delta(c, Sigma, b) @ np.linalg.solve(Sigma, optimal_delta(c, Sigma, b)) == (
            pytest.approx(b, rel=1e-9)
        )
        # random feasible deltas: delta = sqrt(b) * r * L u / |u|, r <= 1
        u = rng.standard_normal((500, 3))
        r = rng.uniform(0, 1, (500, 1))
        deltas = np.sqrt(b) * r * (u / np.linalg.norm(u, axis=1, keepdims=True)) @ L.T
        assert np.all(deltas @ c <= best + 1e-12)
        assert np.max(deltas @ c) > 0.5 * best  # the sample does explore
