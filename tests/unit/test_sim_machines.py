"""The IEEE 14-bus grid with machines, exciters and governors (``fmguard.simulators.machines``):
its operating point is case14's AC power flow, it rests there, a load step dips the frequency
and the governors and the AGC bring it back, the swing modes are lightly damped, the sensors
are sized from a noise-free pilot run, and it is deterministic."""

import numpy as np
import pytest
from fmguard.simulators.disturbances import BLOCK, BlockStream
from fmguard.simulators.machines import NS, MachineGrid
from fmguard.simulators.plants import make_plant

QUIET = dict(load_ou=False, load_steps=False, drift=False, pilot_s=20.0, burn_in_s=0.0)


def _quiet(**kw) -> MachineGrid:
    return MachineGrid(seed=0, _quiet=True, **{**QUIET, **kw})


def _col(plant, name):
    return plant.channel_names.index(name)


def test_it_rests_at_the_case14_power_flow():
    p = _quiet()
    x, y = p.simulate(2000)  # 40 s
    assert np.abs(x[-1] - x[0]).max() < 1e-7
    # case14's generator set points and dispatch (pypower): VG and PG of buses 1 and 2
    vt = [y[0, _col(p, f"Vt_{b}")] for b in (1, 2, 3, 6, 8)]
    np.testing.assert_allclose(vt, [1.06, 1.045, 1.01, 1.07, 1.09], atol=1e-9)
    assert y[0, _col(p, "Pe_2")] == pytest.approx(0.40, abs=1e-9)
    # the slack machine carries the rest of 259 MW of load plus the network's 13.4 MW losses
    assert y[0, _col(p, "Pe_1")] == pytest.approx(2.3239, abs=1e-4)
    assert np.abs(y[:, :5]).max() < 1e-9  # speed deviations
    assert p.noutputs == 54 == len(set(p.channel_names)) and p.nstates == 5 * NS


def test_a_load_step_dips_the_frequency_and_the_agc_restores_it():
    """Every load 5 % up at once: the speeds fall, the governors (5 % droop) arrest the fall,
    the AGC (time constant ~40 s) brings the frequency back and the two generators pick up
    the load in their AGC shares."""
    p = _quiet()
    nl, m = p._load_buses.size, p.noutputs
    _, y0 = p.simulate(1)
    p._streams = BlockStream(lambda blk: (np.full((BLOCK, nl), 1.05), np.zeros((BLOCK, m))))
    _, y = p.simulate(int(240 / p.dt))
    dw = y[:, 0]
    low = dw.min()
    assert -5e-3 < low < -2e-4  # a dip of 0.01-0.3 Hz at 60 Hz
    assert np.argmin(dw) < int(10 / p.dt)  # within the first 10 s
    assert abs(dw[-1]) < 0.05 * abs(low)  # restored
    dP = y[-1, [_col(p, "Pe_1"), _col(p, "Pe_2")]] - y0[0, [_col(p, "Pe_1"), _col(p, "Pe_2")]]
    assert dP.sum() == pytest.approx(0.05 * 2.59, rel=0.15)  # the load added, plus losses
    assert dP[0] / dP.sum() == pytest.approx(0.7, abs=0.05)
    # the exciters held the terminal voltages
    assert np.abs(y[-1, 5:10] - y0[0, 5:10]).max() < 0.01


def test_the_swing_modes_are_stable_and_lightly_damped():
    p = _quiet()
    x0 = p.x.reshape(-1, NS)
    Y_red, _ = p._reduce(np.ones(p._load_buses.size))
    f0 = p._rates(x0, Y_red)[0].ravel()
    J = np.empty((x0.size, x0.size))
    for i in range(x0.size):
        dx = np.zeros(x0.size)
        dx[i] = 1e-6
        J[:, i] = (p._rates((p.x + dx).reshape(-1, NS), Y_red)[0].ravel() - f0) / 1e-6
    ev = np.linalg.eigvals(J)
    assert ev.real.max() < 1e-6  # no unstable mode (zeros: the angle reference, condensers)
    swing = ev[(np.abs(ev.imag) > 2 * np.pi * 1.0) & (np.abs(ev.imag) < 2 * np.pi * 4.0)]
    assert swing.size >= 6
    zeta = -swing.real / np.abs(swing)
    assert 0.02 < zeta.min() and zeta.max() < 0.08


def test_sensors_are_sized_from_a_noise_free_pilot_and_the_feed_is_deterministic():
    kw = dict(pilot_s=20.0, burn_in_s=0.0)
    a = MachineGrid(seed=3, **kw)
    pilot = MachineGrid(seed=3, _quiet=True, **kw).simulate(1000)[1].std(axis=0)
    np.testing.assert_allclose(a.noise_sd, 0.1 * pilot, rtol=1e-12)
    _, ya = a.simulate(300)
    b = make_plant("ieee14-machines", seed=3, **kw)
    y1 = np.array([b.step() for _ in range(150)])
    _, y2 = b.simulate(150)
    np.testing.assert_array_equal(ya, np.vstack([y1, y2]))
    _, yc = MachineGrid(seed=4, **kw).simulate(300)
    assert not np.array_equal(ya, yc)
    assert np.all(np.isfinite(ya))
