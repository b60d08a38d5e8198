"""Realistic plants: determinism, disturbance statistics against their configured values (with
tolerances from the sampling error), quantisation, spikes, stability, tank physics."""

import numpy as np
import pytest
from fmguard.simulators.base import SimulatorError
from fmguard.simulators.disturbances import (
    ou_block,
    quantise,
    sensor_noise,
    spikes,
)
from fmguard.simulators.ieee14 import IEEE14, N_BUS
from fmguard.simulators.plants import PLANT_NAMES, make_plant
from fmguard.simulators.quadtank import QuadTank, QuadTankConfig, linearised, steady_state
from fmguard.simulators.realistic import RealisticIEEE14
from fmguard.simulators.thermal import ThermalConfig, ThermalZones, zoh
from pydantic import ValidationError
from scipy.linalg import expm
from scipy.stats import kurtosis

#: every random feature off, Gaussian noise only (tests switch single features back on)
QUIET_GRID = dict(
    load_ou=False, load_steps=False, drift=False, heavy_tails=False, quantise=False,
    spikes=False, sigma_w=0.0, burn_in_s=0.0,
)  # fmt: skip


def _excess(x, y):
    """Fraction of the larger of two positive numbers by which they differ."""
    return abs(x - y) / max(x, y)


# ---------------------------------------------------------------------------- registry
@pytest.mark.parametrize(
    "name",
    [n if n in ("mass-spring", "metric") else pytest.param(n, marks=pytest.mark.slow)
     for n in PLANT_NAMES],
)  # fmt: skip
def test_registry_interface_and_determinism(name):
    kw = {"burn_in_s": 10.0} if name == "thermal" else {}
    a = make_plant(name, seed=3, **kw)
    xa, ya = a.simulate(300)
    xb, yb = make_plant(name, seed=3, **kw).simulate(300)
    _, yc = make_plant(name, seed=4, **kw).simulate(300)
    np.testing.assert_array_equal(ya, yb)
    np.testing.assert_array_equal(xa, xb)
    assert not np.array_equal(ya, yc)
    assert ya.shape == (300, a.noutputs) and xa.shape == (300, a.nstates)
    assert a.noise_sd.shape == (a.noutputs,) and np.all(a.noise_sd > 0)
    assert len(a.channel_names) == a.noutputs == len(set(a.channel_names))
    assert a.dt > 0 and np.all(np.isfinite(ya))


def test_registry_names_and_overrides():
    assert {"mass-spring", "ieee14", "ieee14-realistic", "quadtank", "thermal"} <= set(PLANT_NAMES)
    with pytest.raises(SimulatorError, match="unknown plant"):
        make_plant("tokamak", seed=0)
    plant = make_plant("ieee14-realistic", seed=0, spikes=False, burn_in_s=0.0)
    assert plant.config.spikes is False and plant.dt == 0.02 and plant.noutputs == 34
    assert plant.channel_names[0] == "omega_1" and plant.channel_names[14] == "F_1-2"
    with pytest.raises(ValidationError):
        make_plant("quadtank", seed=0, no_such_field=1)
    with pytest.raises(ValidationError):
        make_plant("ieee14-realistic", seed=0, noise_dof=2.0)  # sd undefined for dof <= 2
    ms = make_plant("mass-spring", seed=0, C="single")
    assert ms.channel_names == ("y1",) and ms.noise_sd.tolist() == [0.01]


@pytest.mark.parametrize(
    "make",
    [
        lambda: RealisticIEEE14(seed=7, burn_in_s=1.0),
        lambda: QuadTank(seed=7, burn_in_s=1.0, measure_flows=True),
        lambda: ThermalZones(seed=7, burn_in_s=1.0),
    ],
)
def test_step_by_step_equals_simulate_across_blocks(make):
    # 4096-sample blocks: reads of 1, 4000 and 500 samples cross a block boundary
    whole = make().simulate(4501)[1]
    p = make()
    parts = [p.step()[None], p.simulate(4000)[1], p.simulate(500)[1]]
    np.testing.assert_array_equal(whole, np.vstack(parts))


@pytest.mark.parametrize("name", ["ieee14-realistic", "quadtank"])
def test_a_slower_poll_reads_every_nth_step_of_the_same_plant(name):
    fast = make_plant(name, seed=7, burn_in_s=1.0)
    slow = make_plant(name, seed=7, burn_in_s=1.0, poll_every=50)
    assert slow.dt == pytest.approx(50 * fast.dt)  # the feed's period; the integration step kept
    X, Y = slow.simulate(90)  # 4,500 internal steps: across a block boundary
    Xf, Yf = fast.simulate(4500)
    np.testing.assert_array_equal(Y, Yf[::50])
    np.testing.assert_array_equal(X, Xf[::50])
    again = make_plant(name, seed=7, burn_in_s=1.0, poll_every=50)
    np.testing.assert_array_equal(np.array([again.step() for _ in range(90)]), Y)
    with pytest.raises(ValidationError):
        make_plant(name, seed=0, poll_every=0)


def test_features_have_independent_streams():
    a = RealisticIEEE14(seed=5, burn_in_s=0.0)
    b = RealisticIEEE14(seed=5, burn_in_s=0.0, spikes=False, heavy_tails=False)
    a.simulate(3000)
    b.simulate(3000)
    np.testing.assert_array_equal(a.P_trace, b.P_trace)


# ---------------------------------------------------------------------------- OU process
def test_ou_stationary_variance_and_correlation_time():
    sigma, tau, dt, n, d = 0.3, 5.0, 0.02, 500_000, 8
    u = ou_block(np.random.default_rng(0), n, np.full(d, sigma), tau, dt)
    a = np.exp(-dt / tau)
    # sample variance of an AR(1): Var(s^2) ~ 2 sigma^4 / n (1 + a^2)/(1 - a^2) per channel
    rel_sd_var = np.sqrt(2.0 / (n * d) * (1 + a * a) / (1 - a * a))
    assert abs(u.var() / sigma**2 - 1.0) < 5 * rel_sd_var  # ~ 5 x 0.8 %
    # autocorrelation at lag tau is exp(-1); Bartlett's formula for its sd
    h = int(round(tau / dt))
    r = np.mean(np.sum(u[h:] * u[:-h], axis=0) / np.sum(u * u, axis=0))
    ah = a**h
    var_r = ((1 + a * a) * (1 - ah * ah) / (1 - a * a) - 2 * h * ah * ah) / n
    assert abs(r - np.exp(-1.0)) < 5 * np.sqrt(var_r / d)  # ~ 5 x 0.4 %
    # first sample already stationary: across many processes, sd of u[0] is sigma
    u0 = ou_block(np.random.default_rng(1), 1, np.full(20_000, sigma), tau, dt)[0]
    assert abs(u0.std() / sigma - 1.0) < 5 / np.sqrt(2 * 20_000)


def test_grid_loads_carry_the_configured_ou_fluctuation():
    plant = RealisticIEEE14(seed=2, **{**QUIET_GRID, "load_ou": True})
    plant.simulate(20_000)  # 400 s = 80 correlation times
    dload = plant.P0[plant.load_mask] - plant.P_trace[:, plant.load_mask]
    ratio = np.mean(dload.var(axis=0) / plant.load_sd**2)
    # 11 buses x ~80 independent stretches: rel sd of the pooled variance ~ sqrt(2/880) = 5 %
    assert abs(ratio - 1.0) < 0.25
    np.testing.assert_array_equal(plant.P_trace[:, ~plant.load_mask], np.tile(
        plant.P0[~plant.load_mask], (20_000, 1)))  # fmt: skip


def test_load_steps_toggle_at_the_configured_rate():
    rate, size = 0.5, 0.2
    plant = RealisticIEEE14(seed=4, **{**QUIET_GRID, "load_steps": True}, step_rate=rate,
                            step_size=size)  # fmt: skip
    n = 20_000
    plant.simulate(n)
    d = np.diff(plant.P_trace, axis=0)
    jumps = np.abs(d[np.abs(d) > 1e-12])
    np.testing.assert_allclose(jumps, size)
    expect = rate * (n - 1) * plant.dt  # Poisson: sd sqrt(expect) = 14
    assert abs(len(jumps) - expect) < 5 * np.sqrt(expect)


# ---------------------------------------------------------------------------- sensors
def test_student_t_noise_has_the_sd_and_heavier_tails():
    n, sd, dof = 800_000, np.array([0.05]), 5.0
    v = sensor_noise(np.random.default_rng(0), n, sd, dof)[:, 0]
    g = sensor_noise(np.random.default_rng(0), n, sd, None)[:, 0]
    # Var(s^2)/sigma^4 = (kurtosis - 1)/n = 8/n for t_5 (kurtosis 9): rel sd 0.3 %
    assert abs(v.std() / sd[0] - 1.0) < 0.02
    assert abs(g.std() / sd[0] - 1.0) < 5 / np.sqrt(2 * n)
    # excess kurtosis: 6/(dof-4) = 6 for t_5 (sample value biased low by the tail), 0 +- 0.005
    assert kurtosis(v) > 2.0 and abs(kurtosis(g)) < 5 * np.sqrt(24 / n)
    # beyond 4 sd: t_5 ~0.36 %, Gaussian 0.006 %
    assert np.mean(np.abs(v) > 4 * sd[0]) > 20 * np.mean(np.abs(g) > 4 * sd[0])
    with pytest.raises(SimulatorError):
        sensor_noise(np.random.default_rng(0), 10, sd, 2.0)


def test_grid_sensor_noise_is_student_t_at_the_paper_sd():
    plant = RealisticIEEE14(seed=1, **{**QUIET_GRID, "heavy_tails": True})
    x, y = plant.simulate(5000)
    v = y - plant.base.h_out(x)
    # 70,000 (omega) and 100,000 (flow) draws: rel sd of s ~ sqrt(8/n)/2 < 0.6 %
    assert _excess(v[:, :N_BUS].std(), 0.035) < 0.05
    assert _excess(v[:, N_BUS:].std(), 0.05) < 0.05
    assert kurtosis(v[:, N_BUS:].ravel()) > 2.0
    np.testing.assert_array_equal(plant.noise_sd, np.r_[[0.035] * 14, [0.05] * 20])


def test_quantisation_step_respected_on_every_plant():
    grid = RealisticIEEE14(seed=0, burn_in_s=0.0, quant_omega=0.005, quant_flow=0.01)
    y = grid.simulate(2000)[1]
    for block, q in ((y[:, :N_BUS], 0.005), (y[:, N_BUS:], 0.01)):
        np.testing.assert_allclose(block / q, np.round(block / q), atol=1e-6)
    tank = QuadTank(seed=0, burn_in_s=0.0, measure_flows=True)
    y = tank.simulate(2000)[1]
    np.testing.assert_allclose(y[:, :4] / 0.02, np.round(y[:, :4] / 0.02), atol=1e-6)
    np.testing.assert_allclose(y[:, 4:] / 0.05, np.round(y[:, 4:] / 0.05), atol=1e-6)
    thermal = ThermalZones(seed=0, burn_in_s=0.0)
    y = thermal.simulate(2000)[1]
    np.testing.assert_allclose(y[:, :3] / 0.0625, np.round(y[:, :3] / 0.0625), atol=1e-6)
    # the grid is used, not just the values: more than a few distinct levels per channel
    assert len(np.unique(y[:, 0])) > 3
    np.testing.assert_array_equal(quantise(np.array([[0.26, 0.26]]), [0.5, 0.0]), [[0.5, 0.26]])


def test_spikes_at_their_configured_rate():
    n, m, p = 100_000, 34, 1e-4
    s = spikes(np.random.default_rng(0), n, m, p, 7.0)
    count = np.count_nonzero(s)
    assert abs(count - n * m * p) < 5 * np.sqrt(n * m * p)  # 340 +- 5 x 18
    assert set(np.unique(s)) == {-7.0, 0.0, 7.0}
    # in the plant: 100-sd spikes stand out of Gaussian noise; expected 170 +- 13
    plant = RealisticIEEE14(seed=3, **{**QUIET_GRID, "spikes": True}, spike_prob=1e-3,
                            spike_size=100.0)  # fmt: skip
    x, y = plant.simulate(5000)
    big = np.abs(y - plant.base.h_out(x)) > 20 * plant.noise_sd
    assert abs(big.sum() - 170) < 5 * np.sqrt(170)


# ---------------------------------------------------------------------------- grid dynamics
def test_grid_recursion_is_ieee14_f_with_the_injection():
    plant = RealisticIEEE14(seed=0, sigma_w=0.0, burn_in_s=2.0)
    x, _ = plant.simulate(200)
    for k in (0, 57, 198):
        f = IEEE14(P=plant.P_trace[k]).f(x[k])
        np.testing.assert_allclose(x[k + 1], f, rtol=0, atol=1e-12)


def test_grid_starts_at_the_power_flow_equilibrium():
    plant = RealisticIEEE14(seed=0, **QUIET_GRID)
    x, _ = plant.simulate(500)
    np.testing.assert_allclose(x, np.tile(x[0], (500, 1)), atol=1e-10)
    # lossless, tap-free case14 dispatch: angles within 2 degrees of case14's AC solution
    # (measured: 1.4 degrees at bus 14, where the ignored 4-9, 5-6 taps accumulate)
    np.testing.assert_allclose(x[0, : N_BUS - 1], plant.base.x0[: N_BUS - 1], atol=np.deg2rad(2.0))


def test_grid_stays_bounded_over_ten_minutes():
    plant = RealisticIEEE14(seed=11)
    x, y = plant.simulate(30_000)
    assert np.all(np.isfinite(y))
    p = np.hstack([np.zeros((len(x), 1)), x[:, : N_BUS - 1]])
    assert np.abs(p @ plant.base.E.T).max() < np.deg2rad(45)  # far from the sin peak
    omega = x[:, N_BUS - 1 :]
    assert np.abs(omega).max() < 0.5
    # no growth: frequency spread of the last third within 2x that of the first
    assert 0.5 < omega[-10_000:].std() / omega[:10_000].std() < 2.0


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, lo, hi",
    [
        # states: angles [rad] and frequencies; levels [cm]; air and envelope temperatures
        ("ieee14-realistic", -0.5, 0.5),  # angles stay near case14's (-0.3..0), |omega| small
        ("quadtank", 0.0, 30.0),
        ("thermal", 10.0, 30.0),
    ],
)
def test_an_hour_stays_bounded(name, lo, hi):
    plant = make_plant(name, seed=0)
    x, y = plant.simulate(180_000)
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(x))
    assert lo <= x.min() and x.max() <= hi
    if name == "ieee14-realistic":
        assert np.abs(x[:, N_BUS - 1 :]).max() < 0.5


# ---------------------------------------------------------------------------- quadruple tank
QUIET_TANK = dict(
    control=False, pump_ou=False, setpoint_steps=False, sigma_h=0.0, quantise=False,
    spikes=False, burn_in_s=0.0, dt=1.0,
)  # fmt: skip


def test_quadtank_johansson_operating_point():
    c = QuadTankConfig()
    h0 = steady_state(c, c.v0)
    # Johansson's Table II measured (12.4, 12.7, 1.8, 1.4) cm; the model's own balance
    np.testing.assert_allclose(h0, [12.4, 12.7, 1.8, 1.4], atol=0.2)
    A, _ = linearised(c, h0)
    np.testing.assert_allclose(-1 / np.diag(A), [62, 90, 23, 30], atol=1.0)


def test_quadtank_converges_to_the_steady_state_for_constant_pumps():
    c = QuadTankConfig(**QUIET_TANK)
    h0 = steady_state(c, c.v0)
    plant = QuadTank(c, seed=0, x0=h0 + np.array([3.0, -3.0, 1.0, -0.5]))
    x, y = plant.simulate(2000)  # 2000 s, > 20 of the slowest time constant
    np.testing.assert_allclose(x[-1], h0, atol=1e-4)
    np.testing.assert_array_equal(x, y)  # noise off: y = x


def test_quadtank_small_step_matches_the_linearisation():
    c = QuadTankConfig(**QUIET_TANK)
    h0 = steady_state(c, c.v0)
    dv = np.array([0.05, -0.03])
    plant = QuadTank(c, seed=0, x0=h0, v0=tuple(np.array(c.v0) + dv))
    x, _ = plant.simulate(1500)
    A, B = linearised(c, h0)
    Ad, Bd = zoh(A, B, c.dt)
    z = np.zeros(4)
    lin = []
    for _ in range(1500):
        lin.append(z)
        z = Ad @ z + Bd @ dv
    dev = x - h0
    scale = np.abs(dev).max(axis=0)
    # second-order error: a few % of the response for a ~1.5 % voltage step
    assert np.all(np.abs(dev - np.array(lin)).max(axis=0) < 0.05 * scale)
    np.testing.assert_allclose(-np.linalg.solve(A, B @ dv), dev[-1], rtol=0.05)


def test_quadtank_levels_stay_physical():
    x, y = QuadTank(seed=0, burn_in_s=10.0).simulate(5000)
    assert np.all(x >= 0) and np.all(y[:, :4] > 0)
    # pumps off from full tanks: the tanks drain to empty and stay at 0, never below
    c = QuadTankConfig(**{**QUIET_TANK, "v0": (0.0, 0.0), "dt": 2.0})
    x, _ = QuadTank(c, seed=0, x0=steady_state(c, (3.0, 3.0))).simulate(3000)
    assert np.all(x >= 0) and np.all(x[-1] < 1e-6) and np.all(np.diff(x, axis=0) <= 1e-12)


def test_quadtank_pi_holds_the_reference():
    c = QuadTankConfig(**{**QUIET_TANK, "control": True})
    plant = QuadTank(c, seed=0, x0=steady_state(c, c.v0) + np.array([1.0, -1.0, 0.0, 0.0]))
    x, _ = plant.simulate(1500)
    np.testing.assert_allclose(x[-1, :2], plant.h0[:2], atol=1e-3)
    np.testing.assert_allclose(plant.u_trace[-1], c.v0, atol=1e-3)


# ---------------------------------------------------------------------------- thermal
def test_thermal_zoh_composes_and_matches_expm():
    c = ThermalConfig()
    plant = ThermalZones(c, seed=0, burn_in_s=0.0)
    A1, B1 = zoh(plant.A, plant.B, 30.0)
    A2, B2 = zoh(plant.A, plant.B, 60.0)
    np.testing.assert_allclose(A1 @ A1, A2, atol=1e-12)
    np.testing.assert_allclose(A1 @ B1 + B1, B2, atol=1e-12)
    np.testing.assert_allclose(A1, expm(plant.A * 30.0), atol=1e-12)


def test_thermal_pi_reaches_the_setpoint():
    quiet = dict(
        setpoint_steps=False, tout_daily=0.0, tout_ou=False, gains_ou=False, occupancy=False,
        sigma_T=0.0, sigma_u=0.0, quantise=False, spikes=False, burn_in_s=0.0, dt=10.0,
    )  # fmt: skip
    plant = ThermalZones(seed=0, **quiet)
    plant.x = plant.x - 2.0  # start 2 degC cold
    x, y = plant.simulate(4000)  # 11 h
    np.testing.assert_allclose(x[-1, :3], 21.0, atol=0.01)
    assert np.all(plant.u_trace >= 0) and np.all(plant.u_trace <= 5.0)


def test_metric_feed_has_its_field_features():
    """The univariate metric: deterministic, integer counts, flat stretches, level shifts,
    and a quiet start (the slow cycle's amplitude doubles after ``quiet`` samples)."""
    from fmguard.simulators.metrics_feed import MetricFeed
    from fmguard.simulators.plants import make_plant

    a, b = (
        make_plant("metric", seed=3).simulate(20_000),
        make_plant("metric", seed=3).simulate(20_000),
    )
    assert np.array_equal(a[1], b[1])
    y = a[1][:, 0]
    assert np.array_equal(y, np.round(y))  # integer counts
    held = np.diff(y) == 0
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, held.astype(int), 0])))[::2]
    assert runs.max() >= MetricFeed().config.flat_len - 1  # at least one flat stretch
    level = a[0][:, 0]
    assert np.count_nonzero(np.diff(level)) >= 3  # level shifts


def test_water_network_balances_its_flows_and_switches_its_pump():
    """Mass balance at every junction (inflow - outflow = metered demand, to sensor noise),
    the pump cycling on the tank level, and the tank within its band (module docstring)."""
    from fmguard.simulators.water import N_J, PIPES, WaterNetwork

    plant = WaterNetwork(seed=2, spikes=False, quantise=False, heavy_tails=False)
    X, Y = plant.simulate(45_000)  # 15 minutes
    Q, d = Y[:, : len(PIPES)], Y[:, len(PIPES) : len(PIPES) + N_J]
    imbalance = Q @ plant._A.T - d  # [N, 6]
    # each junction sums 3-4 meters of sd 0.05: the imbalance is that noise, nothing more
    sd = np.sqrt(np.abs(plant._A).sum(axis=1) + 1) * plant.config.sigma_q
    assert np.all(np.abs(imbalance.mean(axis=0)) < 0.01)
    assert np.all(np.abs(imbalance.std(axis=0) / sd - 1) < 0.05)
    assert np.sum(np.abs(np.diff(X[:, 1]))) >= 1  # the pump switched
    c = plant.config
    assert c.level_on - 0.05 < X[:, 0].min() and X[:, 0].max() < c.level_off + 0.05


# ---------------------------------------------------------------------------- CSTR
#: every disturbance, the stiction and the sensor extras off, the noise negligible
QUIET_CSTR = dict(
    stiction=False, feed_T_ou=False, feed_C_ou=False, feed_steps=False, coolant_drift=False,
    heavy_tails=False, spikes=False, quantise=False, sigma_T=1e-9, sigma_level=1e-9,
    burn_in_s=0.0,
)  # fmt: skip


def _cstr_stocks_and_flows(plant, X):
    """Volume, moles of A and enthalpy (reactor + jacket) at the start and end of a run, and
    their net inflows integrated over it (trapezoid over each sample, with that sample's held
    valves and disturbances): the balances of the module docstring written in conservation
    form, apart from the plant's code."""
    c = plant.config
    qf, Caf, Tf, Tcin = plant.w_trace.T
    xc, xo = plant.valve_trace.T

    def inflow(Z):
        Ca, T, Tj, h = Z.T
        qo = c.cv_out * xo / 100 * np.sqrt(h)
        reacted = c.k0 * np.exp(-c.E_R / T) * Ca * c.area * h  # mol/s
        coolant = c.rho_cp_j * c.qc_max * xc / 100 * (Tcin - Tj)  # W, the jacket's net inflow
        return np.c_[qf - qo, qf * Caf - qo * Ca - reacted,
                     c.rho_cp * (qf * Tf - qo * T) - c.dH * reacted + coolant]  # fmt: skip

    def stock(Z):
        Ca, T, Tj, h = Z.T
        V = c.area * h
        return np.c_[V, V * Ca, c.rho_cp * V * T + c.rho_cp_j * c.V_j * Tj]

    terms = 0.5 * c.dt * (inflow(X) + inflow(np.vstack([X[1:], plant.x])))
    change = stock(plant.x[None])[0] - stock(X[:1])[0]
    return change, terms.sum(axis=0), np.abs(terms).sum(axis=0)


def test_cstr_conserves_mass_and_energy_and_its_pi_holds_the_setpoint():
    """Seborg's operating point solves the steady balances (written out here); the plant rests
    there when nothing disturbs it and returns there from 2 K off; under every disturbance
    (feed steps every minute) volume, moles of A and energy are conserved to the integrator's
    accuracy, and the PI loop on the sticky coolant valve holds T within a few tenths of a K."""
    from fmguard.simulators.cstr import CSTR, CSTRConfig, steady_state

    c = CSTRConfig()
    x0, xc, xo = steady_state(c)
    Ca, T, Tj, h = x0
    V, k = c.area * h, c.k0 * np.exp(-c.E_R / T)
    assert abs(60 * k - 1.0) < 1e-3 and abs(Ca - 0.5) < 1e-3  # k = 1/min, C_A = 0.5 mol/L
    heat = -c.dH * k * V * Ca + c.rho_cp * c.q_f * (c.T_f - T)  # W to remove
    np.testing.assert_allclose(c.q_f * (c.C_Af - Ca), k * V * Ca, rtol=1e-12)
    np.testing.assert_allclose(c.UA * (T - Tj), heat, rtol=1e-12)  # through the wall
    np.testing.assert_allclose(c.rho_cp_j * c.qc_max * xc / 100 * (Tj - c.T_cin), heat, rtol=1e-12)
    np.testing.assert_allclose(c.cv_out * xo / 100 * np.sqrt(h), c.q_f, rtol=1e-12)

    plant = CSTR(seed=0, **QUIET_CSTR)
    x, _ = plant.simulate(3000)  # 1 minute at rest
    np.testing.assert_allclose(x, np.tile(x0, (3000, 1)), rtol=0, atol=1e-8)
    plant = CSTR(seed=0, **QUIET_CSTR)
    plant.x = x0 + np.array([0.0, 2.0, 0.0, 0.0])
    x, _ = plant.simulate(15_000)  # 5 minutes: the PI brings T back
    assert np.abs(x[-3000:, 1] - c.T_sp).max() < 0.05
    assert x[:, 1].min() > c.T_sp - 1.0  # undershoot under half the offset

    plant = CSTR(seed=3, burn_in_s=60.0, feed_step_rate=1 / 60)
    x, y = plant.simulate(15_000)
    change, net, scale = _cstr_stocks_and_flows(plant, x)
    assert np.all(np.abs(change - net) < 1e-6 * scale)  # measured: ~1e-8
    assert np.count_nonzero(np.diff(plant.w_trace[:, 0])) >= 2  # the feed did step
    assert np.abs(x[:, 1] - c.T_sp).max() < 2.5 and abs(y[:, 0].mean() - c.T_sp) < 0.5
    assert np.abs(x[:, 3] - c.level_sp).max() < 0.1
    assert np.all((plant.valve_trace > 0) & (plant.valve_trace < 100))


def test_cstr_analyser_holds_for_100_samples_and_valves_move_in_steps():
    """The analyser reads every 2 s of the internal clock and repeats the reading exactly in
    between; each valve report changes only when its stem moves, and the stems stick, slipping
    by at least f_s - f_d."""
    from fmguard.simulators.cstr import CSTR

    plant = CSTR(seed=5, burn_in_s=1.0, feed_step_rate=1 / 30)  # clock starts at sample 50
    x, y = plant.simulate(6000)
    ca = y[:, plant.channel_names.index("CA")]
    frames = ca[50:5950].reshape(-1, 100)
    assert np.all(frames == frames[:, :1]) and np.all(ca[:50] == ca[0])
    changes = np.flatnonzero(np.diff(ca)) + 1
    assert np.all(changes % 100 == 50) and len(changes) >= 55  # 60 readings, fresh values
    assert np.abs(ca - x[:, 0]).max() < 0.05  # it follows C_A (lag and noise apart)
    c = plant.config
    for col, name, band in ((0, "xc", c.cool_fs - c.cool_fd), (1, "xo", c.out_fs - c.out_fd)):
        stem, report = plant.valve_trace[:, col], y[:, plant.channel_names.index(name)]
        moved = np.flatnonzero(np.diff(stem)) + 1
        assert 1 <= len(moved) < 0.01 * len(stem)  # piecewise constant, a few jumps
        assert set(np.flatnonzero(np.diff(report)) + 1) <= set(moved)
        assert np.all(np.abs(np.diff(stem))[moved - 1] >= band - 1e-9)
        assert np.abs(report - stem).max() < 5 * c.sigma_valve + c.quant_valve


def test_cstr_is_deterministic_given_its_seed():
    """Same seed, same run (and step by step across a 4096-sample block, the same samples);
    another seed, another run; the flow meters' noise has its own streams, so switching the
    heavy tails and spikes off leaves the process and the other channels unchanged."""
    from fmguard.simulators.cstr import CSTR
    from fmguard.simulators.plants import make_plant

    xa, ya = make_plant("cstr", seed=3, burn_in_s=2.0).simulate(4500)
    xb, yb = CSTR(seed=3, burn_in_s=2.0).simulate(4500)
    np.testing.assert_array_equal(xa, xb)
    np.testing.assert_array_equal(ya, yb)
    _, yc = CSTR(seed=4, burn_in_s=2.0).simulate(4500)
    assert np.all(np.any(ya != yc, axis=0))
    p = CSTR(seed=3, burn_in_s=2.0)
    parts = [p.step()[None], p.simulate(4000)[1], p.simulate(499)[1]]
    np.testing.assert_array_equal(ya, np.vstack(parts))
    q = CSTR(seed=3, burn_in_s=2.0, heavy_tails=False, spikes=False)
    xq, yq = q.simulate(4500)
    np.testing.assert_array_equal(xa, xq)
    flows = [q.channel_names.index("Fc"), q.channel_names.index("Ff")]
    others = [i for i in range(q.noutputs) if i not in flows]
    np.testing.assert_array_equal(ya[:, others], yq[:, others])
    assert np.all(np.any(ya[:, flows] != yq[:, flows], axis=0))
