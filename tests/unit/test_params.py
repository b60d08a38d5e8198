"""The paper's parameters live in one module, with the values of field notes section 1."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fmguard.engine import DetectorConfig
from fmguard.simulators import params, reproduce, scenarios
from fmguard.simulators.ieee14 import IEEE14
from fmguard.simulators.params import IEEE, LTI, delta_alpha, prop1_threshold
from fmguard.simulators.processes import common, demo
from scipy.stats import chi2, ncx2


def test_field_notes_table():
    # Prop. 1 thresholds
    assert prop1_threshold(0.005, 3) == pytest.approx(12.838, abs=5e-4)
    assert prop1_threshold(0.005, 1) == pytest.approx(7.879, abs=5e-4)
    assert LTI.tau_p == pytest.approx(12.838, abs=5e-4)
    assert IEEE.tau_p == pytest.approx(65.247, abs=5e-4)
    # stealthy budgets: alarm probability and Delta alpha_p
    assert LTI.delta_tau_p == 0.385 and IEEE.delta_tau_p == 5.87
    assert LTI.alarm_probability == pytest.approx(0.0094, abs=5e-5)
    assert IEEE.alarm_probability == pytest.approx(0.0102, abs=5e-5)
    assert LTI.delta_alpha_p == pytest.approx(0.0044, abs=5e-5)
    assert IEEE.delta_alpha_p == pytest.approx(0.0092, abs=5e-5)
    # secondary detectors, windows, trials
    assert dataclasses.astuple(LTI.detector) == (50, 51, 20, 0.8, 0.005)
    assert dataclasses.astuple(IEEE.detector) == (100, 110, 200, 1.0, 0.001)
    assert (LTI.trials, IEEE.trials, LTI.adaptive_trials, LTI.spsa_iterations) == (20, 10, 10, 20)
    assert dataclasses.astuple(LTI.replay) == (50, 70, 71)
    assert dataclasses.astuple(IEEE.replay) == (60, 70, 71)
    assert (LTI.stealthy.k_a, LTI.stealthy.T - 1) == (81, 100)
    assert (IEEE.stealthy.k_a, IEEE.stealthy.T - 1) == (111, 161)
    assert (IEEE.m, IEEE.dt, IEEE.sigma_omega, IEEE.sigma_f, IEEE.alpha_p) == (
        34,
        0.02,
        0.035,
        0.050,
        0.001,
    )
    assert IEEE.offset == IEEE.detector.T_w + IEEE.detector.T_c == 310


def test_derived_values_follow_their_definition():
    """Independent path: the Theorem 1 budget recovered from Delta alpha_p by bisection on the
    non-central chi-square tail gives back the paper's Delta tau_p."""
    for exp in (LTI, IEEE):
        tau = chi2.ppf(1 - exp.alpha_p, exp.m)
        target = exp.alpha_p + exp.delta_alpha_p
        lo, hi = 0.0, 100.0
        for _ in range(200):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if ncx2.sf(tau, exp.m, mid) <= target else (lo, mid)
        assert lo == pytest.approx(exp.delta_tau_p, rel=1e-9)
    assert delta_alpha(0.0, 0.01, 5) == pytest.approx(0.0, abs=1e-12)


def test_values_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        LTI.alpha_p = 0.1  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        IEEE.detector.L = 1  # type: ignore[misc]


def test_detector_config_accepts_the_parameters():
    for exp in (LTI, IEEE):
        cfg = DetectorConfig(m=exp.m, **exp.detector.config())
        assert (cfg.L, cfg.T_w, cfg.T_c) == (exp.detector.L, exp.detector.T_w, exp.detector.T_c)


def test_every_user_reads_the_same_objects():
    # reproduce and scenarios import the very objects
    assert reproduce.LTI is params.LTI and reproduce.IEEE is params.IEEE
    assert scenarios.LTI is params.LTI and scenarios.IEEE is params.IEEE
    # the bus processes and the demo
    assert common.MODEL_DEFAULTS is params.BY_MODEL
    assert common.MODEL_DEFAULTS["mass-spring"] is LTI and common.MODEL_DEFAULTS["ieee14"] is IEEE
    assert demo.IEEE is params.IEEE and demo.DT == IEEE.dt
    # the evaluation harness: the paper's detector and the Theorem attacks' budgets
    from fmguard.simulators import evaluate

    assert evaluate.PAPER_DETECTOR["mass-spring"] == LTI.detector.config()
    assert evaluate.PAPER_DETECTOR["ieee14"] == IEEE.detector.config()
    assert evaluate.THEOREM1["delta_alpha_p"] == LTI.delta_alpha_p
    assert evaluate.THEOREM2["delta_alpha_p"] == IEEE.delta_alpha_p
    # the simulators' own defaults agree (ieee14.py keeps its keyword defaults)
    plant = IEEE14()
    assert (plant.dt, plant.sigma_omega, plant.sigma_f, plant.noutputs) == (
        IEEE.dt,
        IEEE.sigma_omega,
        IEEE.sigma_f,
        IEEE.m,
    )


def test_scenarios_use_the_parameters():
    s = scenarios.build("lti-stealthy", seed=0)
    assert s.detector == dict(LTI.detector.config(), m=3)
    assert s.attack_window == (LTI.stealthy.k_a, LTI.stealthy.T)
    assert s.attack.delta_alpha_p == LTI.delta_alpha_p
    assert s.attack.budget == pytest.approx(LTI.delta_tau_p, rel=1e-6)  # Delta tau_p^* back
    s = scenarios.build("ieee14-replay", seed=0)
    assert s.attack_window[0] == IEEE.replay.k_a + IEEE.offset
    assert np.isclose(s.primary.tau_p, IEEE.tau_p)
