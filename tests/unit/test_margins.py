"""Test margins (:mod:`fmguard.engine.margins`): each test's statistic over its threshold,
above 1 where that test fires; and the adaptive attacker that queries them all."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector
from fmguard.engine.margins import ABOVE, margins, overall_margin
from fmguard.forecasters import make_forecaster
from fmguard.simulators.reproduce import Reproduction
from test_detection import ou_channels  # m noisy slow OU channels


def _run(y: np.ndarray, **config):
    ar = make_forecaster("ar")
    config = {"L": 50, "T_c": 500, "alpha_s": 0.01, **config}
    det = StreamDetector(DetectorConfig(m=y.shape[1], **config))
    out = []
    for v in y:
        s = det.step(v, ar)
        out.append((s, margins(det, s.g_s, s.tau_s), overall_margin(det, s)))
    return det, out


def test_each_margin_is_above_one_where_its_test_fires():
    """Nominal OU channels, then a sustained shift of 0.5 noise sd on every channel (the
    CUSUM's case) and a 6 sd spike (the step test's): on every online step the step margin
    is g_s over the applied threshold, and each test's margin is above 1 on the steps it
    fired (below where it stayed quiet, but for the one step a correction moves)."""
    m, n = 3, 2200
    y = ou_channels(n, m, np.random.default_rng(5))
    y[1500:] += 0.025  # 0.5 sd of the 0.05 sensor noise, sustained
    y[1300, 0] += 0.3  # one 6 sd spike
    det, out = _run(y)
    online = [(s, mg, o) for s, mg, o in out if s.phase == "online" and s.g_s is not None]
    assert len(online) > 1000
    fired = {t: 0 for t in ("step", "cusum", "lower", "horizon", "replay")}
    disagree = {t: 0 for t in fired}
    for s, mg, _ in online:
        assert np.isclose(mg["step"], s.g_s / s.tau_s)
        assert set(fired) <= set(mg), mg.keys()  # every default test reports a margin
        for t in fired:
            if t in s.tests:
                fired[t] += 1
                disagree[t] += mg[t] <= 1.0
            elif t not in ("horizon",):  # the horizon test is quiet after a one-step alarm
                disagree[t] += mg[t] > 1.0 + 1e-3
    assert fired["step"] >= 1 and fired["cusum"] >= 1, fired  # both had their case
    assert disagree["step"] == disagree["cusum"] == 0, disagree
    assert sum(disagree.values()) <= 2, disagree


def test_the_overall_margin_agrees_with_every_decision():
    """Above 1 exactly where the step alarmed, whatever test fired (the query an attacker
    who sees every test makes)."""
    m, n = 2, 1500
    y = ou_channels(n, m, np.random.default_rng(6))
    y[1200:1260] = y[1199]  # a frozen sensor vector: `lower` and `replay`
    y[1100] += 0.4
    _, out = _run(y)
    alarms = 0
    for s, _, o in out:
        assert (o > 1.0) == s.alarm, (s.k, s.tests, o)
        if s.alarm:
            alarms += 1
            assert o >= ABOVE
    assert alarms >= 3


def test_only_the_configured_tests_have_margins():
    y = ou_channels(900, 2, np.random.default_rng(8))
    _, out = _run(y, tests=("cusum", "lower"))
    got = [mg for s, mg, _ in out if s.g_s is not None and s.phase == "online"]
    assert got and all(set(mg) == {"cusum", "lower"} for mg in got)


def test_the_paper_profile_has_the_one_margin():
    y = ou_channels(400, 2, np.random.default_rng(7))
    _, out = _run(y, profile="paper", T_c=100)
    got = [mg for s, mg, _ in out if s.g_s is not None and s.phase == "online"]
    assert got and all(set(mg) == {"step"} for mg in got)


def test_an_attacker_who_sees_every_test_keeps_less_deviation(tmp_path: Path):
    """``lti-adaptive`` at seed 0 (measured, forecaster ``ar``: the attacker that queries
    ``g_s`` keeps 0.068 of the oblivious 0.076 and is still seen in 9 of 10 trials; the one
    that queries every margin scales to 0.68 and keeps 0.049). Its attack raises no more
    alarms in the window than the detector raises there with no attack (it may match those:
    trial 3 has one, so 0.1 of the trials are "detected")."""
    rep = Reproduction(make_forecaster("ar"), 10, 0, "exact", tmp_path, figures=False)
    row = next(r for r in rep.run("lti-adaptive") if r["detector"] == "g_s")
    assert row["all_tests_deviation"] < row["deviation_adaptive"] < row["deviation_oblivious"]
    assert row["all_tests_deviation"] > 0.3 * row["deviation_oblivious"]  # not scaled to 0
    assert row["all_tests_detection_rate"] <= 0.3 < row["detection_rate"]
