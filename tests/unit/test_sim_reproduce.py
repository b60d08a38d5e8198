"""``fmguard reproduce``: a real run of the CLI on small scenarios, and the metrics."""

import json

import numpy as np
import pytest
from fmguard.cli import main
from fmguard.simulators.base import SimulatorError
from fmguard.simulators.metrics import alarm_metrics

KEYS = {
    "scenario",
    "forecaster",
    "detector",
    "trials",
    "nominal_far",
    "attack_alarm_rate",
    "detection_rate",
    "median_delay",
}


def test_alarm_metrics_definitions():
    nom = np.zeros((2, 10), dtype=bool)
    nom[0, 3] = True
    att = np.zeros((2, 10), dtype=bool)
    att[1, [6, 8]] = True
    m = alarm_metrics(nom, att, eval_window=(2, 10), attack_window=(5, 10))
    assert m == {
        "nominal_far": 1 / 16,
        "attack_alarm_rate": 2 / 10,
        "detection_rate": 0.5,
        "median_delay": 1.0,
    }
    assert alarm_metrics(nom, nom, (0, 10), (5, 10))["median_delay"] is None
    with pytest.raises(SimulatorError):
        alarm_metrics(nom, att, (0, 11), (5, 10))


@pytest.mark.slow
def test_reproduce_cli_writes_results_and_figures(tmp_path):
    out = tmp_path / "res"
    rc = main(["reproduce", "lti-stealthy", "--trials", "5", "--out", str(out)])
    assert rc == 0
    rows = json.loads((out / "results.json").read_text())
    assert [r["detector"] for r in rows] == ["g_s", "g_p"]
    for r in rows:
        assert KEYS <= set(r)
        assert r["scenario"] == "lti-stealthy" and r["forecaster"] == "ar" and r["trials"] == 5
        assert 0 <= r["nominal_far"] <= 1 and 0 <= r["detection_rate"] <= 1
    g_p = rows[1]
    # Theorem 1 in the real pipeline: closed-form and measured deviations agree, budget 0.385
    assert g_p["budget"] == pytest.approx(0.385, abs=2e-3)
    assert g_p["deviation_measured"] == pytest.approx(g_p["deviation_closed_form"], rel=1e-6)
    # the embedded AR forecaster detects the Theorem 1 attack in most trials (seed 0)
    assert rows[0]["detection_rate"] >= 0.6
    assert g_p["attack_alarm_rate"] < 0.05
    assert (out / "lti-stealthy.png").stat().st_size > 10_000
    assert "| lti-stealthy | g_s (ar) |" in (out / "results.md").read_text()


def test_reproduce_mitigation_and_adaptive_fields(tmp_path):
    out = tmp_path / "res"
    rc = main(["reproduce", "lti-adaptive", "--trials", "2", "--out", str(out), "--no-figures"])
    assert rc == 0
    rows = json.loads((out / "results.json").read_text())
    r = rows[0]
    assert r["spsa_iterations"] == 20 and r["spsa_queries"] == 2 * 20 + 10
    assert {"deviation_oblivious", "deviation_adaptive"} <= set(r)
    # the reported deviation is the one of the attack actually injected
    assert r["deviation_adaptive"] == pytest.approx(r["deviation_adaptive_predicted"], rel=1e-6)
    assert not list(out.glob("*.png"))


def test_windows_put_every_attack_as_far_after_calibration_as_the_paper_does(tmp_path):
    """``windows="paper"``: the paper's T_c (20; 200), the mass-spring attacks at the paper's
    times and the IEEE-14 ones shifted by its T_w + T_c = 310; ``"profile"`` (the default
    profile's own T_c = max(500, 20 m)): every attack starts as long after the detector is
    online as in the paper, and the runs grow by as much."""
    from fmguard.forecasters import make_forecaster
    from fmguard.simulators.params import IEEE, LTI
    from fmguard.simulators.reproduce import Reproduction

    ar = make_forecaster("ar")
    paper = Reproduction(ar, 1, 0, "exact", tmp_path, figures=False, windows="paper")
    own = Reproduction(ar, 1, 0, "exact", tmp_path, figures=False)
    assert own.windows == "profile" and paper.windows == "paper"
    assert Reproduction(ar, 1, 0, "exact", tmp_path, profile="paper").windows == "paper"
    assert paper._windows(LTI, 3)[:2] == (LTI.N, 0) and paper._windows(IEEE, 34)[:2] == (520, 310)
    N, shift, det = own._windows(LTI, 3)
    assert det["T_c"] == 500 and (N, shift) == (150 + 480, 480)  # online at 551, not 71
    N, shift, det = own._windows(IEEE, 34)
    assert det["T_c"] == 680 and (N, shift) == (520 + 480, 790)  # online at 790, not 310
    rows = own.run("lti-stealthy")
    g_s = next(r for r in rows if r["detector"] == "g_s")
    assert g_s["attack_window"] == [81 + 480, 101 + 480] and g_s["eval_window"] == [551, 630]
    with pytest.raises(SimulatorError):
        Reproduction(ar, 1, 0, "exact", tmp_path, windows="mine")


def test_detector_params_reach_the_secondary_detector_and_an_unknown_one_exits_2(tmp_path, caplog):
    """``--detector-params``: fields of :class:`fmguard.engine.DetectorParams` set on the
    secondary detector (here the horizon test's own local scale half-life and the step
    test's, both visible in the resolved configuration and in results.md); a name that is no
    detector parameter, or a value out of its bounds, exits 2 and names it, before anything
    runs."""
    from fmguard.forecasters import make_forecaster
    from fmguard.simulators.params import IEEE
    from fmguard.simulators.reproduce import Reproduction

    params = {"horizon_halflife": 272.0, "scale_halflife": 90.0}
    rep = Reproduction(make_forecaster("ar"), 1, 0, "exact", tmp_path, detector_params=params)
    _, _, det = rep._windows(IEEE, 34)
    assert det["horizon_halflife"] == 272.0 and det["scale_halflife"] == 90.0
    out = tmp_path / "r"
    rc = main(["reproduce", "lti-stealthy", "--trials", "1", "--out", str(out), "--no-figures",
               "--detector-params", json.dumps(params)])  # fmt: skip
    assert rc == 0
    assert json.dumps(params) in (out / "results.md").read_text()
    bad = tmp_path / "bad"
    rc = main(["reproduce", "lti-stealthy", "--out", str(bad), "--detector-params", '{"nope": 1}'])
    assert rc == 2 and not bad.exists()
    assert "nope" in caplog.text
    rc = main(["reproduce", "lti-stealthy", "--out", str(bad), "--detector-params",
               '{"resync_jump": -1}'])  # fmt: skip
    assert rc == 2 and not bad.exists()
    assert "resync_jump: Input should be greater than or equal to 0" in caplog.text
