"""Streaming use of the simulators (one step at a time), and the module doctests."""

import doctest

import fmguard.simulators.attacks.replay
import fmguard.simulators.lti
import fmguard.simulators.observer
import fmguard.simulators.scenarios
import numpy as np
import pytest
from fmguard.simulators.base import SimulatorError
from fmguard.simulators.scenarios import NAMES, build


@pytest.mark.parametrize(
    "module",
    [
        fmguard.simulators.lti,
        fmguard.simulators.observer,
        fmguard.simulators.attacks.replay,
        fmguard.simulators.scenarios,
    ],
)
def test_doctests(module):
    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0


def test_streaming_lti_stealthy_matches_closed_form():
    s = build("lti-stealthy", seed=3)
    nominal = build("lti-nominal", seed=3)
    for k in range(s.N):
        y = s.plant.step()
        y_n = nominal.plant.step()
        np.testing.assert_array_equal(y, y_n)  # same seed, same noise
        s.primary.update(s.attack.apply(k, y))
        nominal.primary.update(nominal.attack.apply(k, y_n))
        if k == s.attack.T - 1:
            dev = (s.primary.x_hat - nominal.primary.x_hat) @ s.attack.w
    assert dev == pytest.approx(s.attack.expected_deviation, rel=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_every_scenario_streams(name):
    """The attack changes y exactly inside its window, and the primary detector runs."""
    s = build(name, seed=1)
    changed = []
    for k in range(s.N):
        y = s.plant.step()
        y_tilde = s.attack.apply(k, y)
        assert y_tilde.shape == (s.detector["m"],)
        changed.append(not np.array_equal(y, y_tilde))
        assert np.isfinite(s.primary.update(y_tilde)[2])
    inside = np.zeros(s.N, dtype=bool)
    if s.attack_window is not None:
        inside[slice(*s.attack_window)] = True
    assert changed == inside.tolist()


def test_unknown_scenario():
    with pytest.raises(SimulatorError):
        build("lti-adaptive")
