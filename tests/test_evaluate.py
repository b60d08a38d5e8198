"""``fmguard evaluate``: signal attacks, metrics on hand-made alarms, the runner and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fmguard.engine.recent_rate import warned
from fmguard.simulators import evaluate as ev
from fmguard.simulators.attacks.signal import (
    Bias,
    Freeze,
    Missing,
    Ramp,
    Replay,
    Scale,
    Smooth,
)
from fmguard.simulators.plants import PLANT_NAMES

SD = np.array([0.01, 0.02, 0.5])


@pytest.fixture
def Y():
    return np.random.default_rng(0).normal(size=(2, 40, 3))


# ---------------------------------------------------------------------- attacks
def test_bias_shifts_exactly_the_chosen_channels_from_k_a(Y):
    Y_t, ok = Bias(size=3.0, channels=(0, 2)).apply(Y, 10, noise_sd=SD, dt=1.0)
    d = Y_t - Y
    assert np.all(d[:, :10] == 0)
    np.testing.assert_allclose(d[:, 10:, 0], 3.0 * SD[0])
    np.testing.assert_allclose(d[:, 10:, 2], 3.0 * SD[2])
    assert np.all(d[:, :, 1] == 0)
    assert ok.all()
    assert not np.shares_memory(Y_t, Y)


def test_bias_window_end_and_all_channels(Y):
    Y_t, _ = Bias(size=1.0).apply(Y, 5, 8, noise_sd=SD, dt=1.0)
    d = Y_t - Y
    np.testing.assert_allclose(d[:, 5:8], np.broadcast_to(SD, (2, 3, 3)))
    assert np.all(d[:, 8:] == 0) and np.all(d[:, :5] == 0)


def test_ramp_grows_per_second_up_to_its_cap(Y):
    Y_t, _ = Ramp(slope=1.0, cap=2.5, channels=(1,)).apply(Y, 10, noise_sd=SD, dt=0.5)
    off = (Y_t - Y)[0, :, 1] / SD[1]
    np.testing.assert_allclose(off[10:16], [0.5, 1.0, 1.5, 2.0, 2.5, 2.5])
    assert np.all(off[:10] == 0)


def test_freeze_holds_the_last_value(Y):
    Y_t, _ = Freeze().apply(Y, 12, noise_sd=SD, dt=1.0)
    np.testing.assert_array_equal(Y_t[:, 12:], np.broadcast_to(Y[:, 11:12], (2, 28, 3)))
    np.testing.assert_array_equal(Y_t[:, :12], Y[:, :12])


def test_replay_repeats_the_previous_window(Y):
    W, k_a = 7, 20
    Y_t, _ = Replay(W=W).apply(Y, k_a, noise_sd=SD, dt=1.0)
    for k in range(k_a, 40):
        np.testing.assert_array_equal(Y_t[:, k], Y[:, k_a - W + (k - k_a) % W])
    np.testing.assert_array_equal(Y_t[:, k_a : k_a + W], Y[:, k_a - W : k_a])


def test_smooth_is_a_trailing_moving_average(Y):
    Y_t, _ = Smooth(window=4).apply(Y, 10, noise_sd=SD, dt=1.0)
    for k in (10, 17, 39):
        np.testing.assert_allclose(Y_t[:, k], Y[:, k - 3 : k + 1].mean(axis=1))
    np.testing.assert_array_equal(Y_t[:, :10], Y[:, :10])


def test_scale_around_the_operating_point(Y):
    Y_t, _ = Scale(factor=2.0, W=5).apply(Y, 10, noise_sd=SD, dt=1.0)
    y0 = Y[:, 5:10].mean(axis=1, keepdims=True)
    np.testing.assert_allclose(Y_t[:, 10:], y0 + 2.0 * (Y[:, 10:] - y0))


def test_missing_drops_a_fraction_in_the_window_only(Y):
    _, ok = Missing(fraction=0.5).apply(
        np.zeros((4, 400, 1)), 100, noise_sd=[1.0], dt=1.0, rng=np.random.default_rng(1)
    )
    assert ok[:, :100].all()
    assert 0.4 < 1 - ok[:, 100:].mean() < 0.6


def test_missing_samples_go_to_step_batch_as_none(monkeypatch):
    import fmguard.engine as engine

    seen = {"none": 0}
    real = engine.step_batch

    def spy(pairs, forecaster):
        seen["none"] += sum(y is None for _, y in pairs)
        return real(pairs, forecaster)

    monkeypatch.setattr(engine, "step_batch", spy)
    r = ev.run_evaluation("mass-spring", "missing", "paper", 1, 1, seed=0)
    (row,) = r.rows
    window = row.attack_window[1] - row.attack_window[0]
    missing = window - row.per_trial[0].attack_tested
    assert missing > 0 and seen["none"] == missing
    assert row.per_trial[0].attack_alarms == 0  # a missing sample is never tested


# ---------------------------------------------------------------------- metrics
def test_longest_run_and_run_ending():
    from fmguard.engine.detector import longest_run  # the engine's, which evaluate uses

    a = np.array([0, 1, 1, 0, 1, 1, 1, 0, 1], dtype=bool)
    assert longest_run(a) == 3
    assert longest_run(np.zeros(5, dtype=bool)) == 0
    assert longest_run(np.ones(4, dtype=bool)) == 4
    t = np.ones(9, dtype=bool)
    assert ev._run_ending(a, t) == 1
    assert ev._run_ending(a[:7], t[:7]) == 3
    assert ev._run_ending(a[:4], t[:4]) == 0
    assert ev._run_ending(np.ones(3, dtype=bool), np.ones(3, dtype=bool)) == 3


def test_detection_rule_and_delay_on_hand_made_alarms():
    n = 50
    tested = np.ones(n, dtype=bool)
    # one false alarm at p_0 = 1 %: P(X >= 1 | 50, 0.01) = 0.39, not a detection
    one = np.zeros(n, dtype=bool)
    one[3] = True
    assert ev.detection(one, tested, 0.01)[:2] == (False, None)
    # alarms from step 5 on: the tail first falls below 1e-3 at the third alarm (step 7)
    late = np.zeros(n, dtype=bool)
    late[5:] = True
    detected, delay, p = ev.detection(late, tested, 0.01)
    assert detected and delay == 7 and p < 1e-12
    assert ev.binom_tail(3, 8, 0.01) < 1e-3 < ev.binom_tail(2, 7, 0.01)
    # the same alarms under a higher nominal rate need more evidence: 4 alarms at 5 %
    assert ev.detection(late, tested, 0.05)[1] == 8
    assert ev.binom_tail(4, 9, 0.05) < 1e-3 < ev.binom_tail(3, 8, 0.05)
    # untested (missing) steps are not counted as tested steps
    nt = tested.copy()
    nt[5:20] = False
    assert ev.detection(late, nt, 0.01)[1] == 22
    assert ev.detection(late, np.zeros(n, dtype=bool), 0.01) == (False, None, 1.0)
    assert ev.first_alarm(late) == 5 and ev.first_alarm(one & False) is None


def test_expand_lists_and_all():
    assert ev.expand("all", ["a", "b"], "x") == ["a", "b"]
    assert ev.expand("b, a,b", ["a", "b"], "x") == ["b", "a"]
    with pytest.raises(ev.EvaluationError, match="unknown x"):
        ev.expand("a,c", ["a", "b"], "x")


def test_paper_kwargs_and_default():
    from fmguard.engine import DetectorConfig

    kw = ev.detector_kwargs("paper", "ieee14")
    assert (kw["L"], kw["T_w"], kw["T_c"], kw["theta"], kw["alpha_s"]) == (
        100,
        110,
        200,
        1.0,
        0.001,
    )
    assert ev.detector_kwargs("paper", "quadtank")["T_c"] == 200
    assert ev.detector_kwargs("paper", "mass-spring")["T_c"] == 20
    assert ("profile" in kw) == ("profile" in DetectorConfig.model_fields)
    assert ev.detector_kwargs("default", "mass-spring") == {"alpha_s": 0.005}


def test_theorem_attacks_are_na_on_other_plants():
    ctx = ev.Context("ieee14", [object()], np.zeros((1, 10, 34)), 0.02, np.ones(34), 5, 10, 0)
    with pytest.raises(ev.NotApplicable):
        ev.ATTACKS["theorem1"](ctx)
    ctx.plant_name = "mass-spring"
    with pytest.raises(ev.NotApplicable):
        ev.ATTACKS["theorem2"](ctx)
    with pytest.raises(ev.NotApplicable):
        ev.ATTACKS["replay-period"](
            ev.Context("ieee14", [object()], np.zeros((1, 10, 3)), 1.0, np.ones(3), 5, 10, 0)
        )


# ---------------------------------------------------------------------- runner
def test_bias_of_10_sd_is_detected_by_paper_within_2_steps(monkeypatch):
    monkeypatch.setitem(ev.ATTACKS, "bias10", ev._signal(lambda c: Bias(size=10.0), "10 sd"))
    r = ev.run_evaluation("mass-spring", "bias10", "paper", 1, 2, seed=0)
    (row,) = r.rows
    assert row.status == "ok" and row.forecaster == "ar"
    assert row.detection_rate == 1.0
    assert all(t.delay_steps is not None and t.delay_steps <= 2 for t in row.per_trial)
    assert row.delay_p90_steps <= 2 and row.delay_median_s == row.delay_median_steps * row.dt
    # the status would warn of the window's alarm rate, and never on the attack-free runs
    assert row.rate_warning_in_window == 1.0 and row.rate_warning_attack_free == 0.0
    # (an alarm every step: 1 - (1 - 1/W)^k reaches the level, 0.0208 at 0.005, at k = 21)
    assert row.alpha_s == 0.005
    assert all(t.rate_warning_delay_steps == 20 for t in row.per_trial)
    # the attack starts after warmup + calibration, with a margin
    assert row.k_a >= 51 + 20 and row.k_a == row.attack_window[0]


def test_forked_detectors_equal_detectors_run_from_the_start():
    """At k_a the base detector is copied per attack; that must equal stepping the attacked
    stream's own detector from k = 0 (cross-check of the fork)."""
    from fmguard.engine import DetectorConfig, StreamDetector
    from fmguard.forecasters import make_forecaster

    r = ev.run_evaluation("mass-spring", "replay", "paper", 1, 1, seed=3)
    (row,) = r.rows
    plant = ev._plant("mass-spring", 3000)
    Y = plant.simulate(row.steps)[1]
    Y_t, _ = Replay(W=11).apply(Y, row.k_a, noise_sd=plant.noise_sd, dt=plant.dt)
    det = StreamDetector(DetectorConfig(**row.detector_config))
    ar = make_forecaster("ar")
    steps = [det.step(y, ar) for y in Y_t]
    alarms = [s.alarm for s in steps]
    lo, hi = row.attack_window
    assert sum(alarms[lo:hi]) == row.per_trial[0].attack_alarms
    assert sum(alarms[:lo]) == row.per_trial[0].pre_attack_alarms
    # the recent-rate warning, from the stream's own EWMA over its tested steps
    at = np.array([k for k, s in enumerate(steps) if s.g_s is not None])
    shown = at[warned(np.array(alarms)[at], det.config.alpha_s) & (at >= lo) & (at < hi)]
    expected = int(shown[0] - lo) if shown.size else None
    assert row.per_trial[0].rate_warning_delay_steps == expected


def test_cli_writes_json_and_markdown(tmp_path):
    from fmguard.cli import main

    out = tmp_path / "ev"
    rc = main(
        [
            "evaluate",
            "--plant",
            "mass-spring",
            "--attack",
            "bias,freeze,theorem2",
            "--detector",
            "all",
            "--minutes",
            "1",
            "--trials",
            "1",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    doc = json.loads((out / "evaluate.json").read_text())
    assert set(doc) >= {"config", "forecaster", "plants", "rows", "wall_s"}
    assert doc["config"]["forecaster"] == doc["forecaster"] == "ar"
    assert len(doc["rows"]) == 3 * 4  # attacks x (paper, default, parity, one-step)
    ok = [r for r in doc["rows"] if r["status"] == "ok"]
    assert {r["attack"] for r in ok} == {"bias", "freeze"}
    for r in ok:
        for key in (
            "nominal_alarm_rate_pre_attack",
            "nominal_alarm_rate_attack_free",
            "longest_nominal_run",
            "detection_rate",
            "delay_median_steps",
            "delay_p90_steps",
            "delay_median_s",
            "delay_p90_s",
            "attack_alarm_rate",
            "per_trial",
            "forecaster",
        ):
            assert key in r
    assert [r["status"] for r in doc["rows"] if r["attack"] == "theorem2"] == ["n/a"] * 4
    md = (out / "evaluate.md").read_text()
    assert "## mass-spring" in md and "Detection rule" in md and "`ar`" in md
    assert "confounded" in md and "control alarm rate" in md
    assert "| theorem2 | paper | n/a" in md
    assert main(["evaluate", "--plant", "nope", "--out", str(out)]) == 2


@pytest.mark.parametrize("att", [Missing(0.3), Smooth(4), Replay(5), Ramp(1.0, 3.0)])
def test_blocks_equal_one_apply(Y, att):
    full, ok = att.apply(Y, 10, noise_sd=SD, dt=0.5, rng=np.random.default_rng(2))
    rng = np.random.default_rng(2)
    kw = {"noise_sd": SD, "dt": 0.5, "rng": rng}
    parts = [att.block(Y, 10, None, lo, min(lo + 7, 40), **kw) for lo in range(10, 40, 7)]
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts], axis=1), full[:, 10:])
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts], axis=1), ok[:, 10:])


def test_results_do_not_depend_on_the_chunk(monkeypatch):
    args = ("mass-spring", "replay,missing,theorem1", "paper,default", 1, 2)
    ref = ev.run_evaluation(*args, seed=1)
    monkeypatch.setattr(ev, "CHUNK", 7)
    small = ev.run_evaluation(*args, seed=1)
    assert [r.model_dump() for r in ref.rows] == [r.model_dump() for r in small.rows]
    # every detector configuration sees the same missing samples
    miss = [r for r in ref.rows if r.attack == "missing"]
    assert [t.attack_tested for t in miss[0].per_trial] == [
        t.attack_tested for t in miss[1].per_trial
    ]


def test_paired_control_confounds_a_lock_in():
    n = 30
    t = np.ones(n, dtype=bool)
    on = np.ones(n, dtype=bool)
    quiet = np.zeros(n, dtype=bool)
    # the attacked stream alarms throughout; its control is quiet: detected at the 2nd alarm
    assert ev.binom_tail(2, 2, 0.01) < 1e-3 < ev.binom_tail(1, 1, 0.01)
    assert ev.paired_detection(on, t, quiet, t, 0.01) == (True, 1, ev.binom_tail(n, n, 0.01), None)
    # the control alarms throughout too (a lock-in under way at k_a): confounded, not detected
    det, delay, p, ctl = ev.paired_detection(on, t, on, t, 0.01)
    assert (det, delay, ctl) == (False, None, 1) and p < 1e-3
    # a control that only locks in later does not cancel an earlier detection
    late = np.zeros(n, dtype=bool)
    late[20:] = True
    assert ev.paired_detection(on, t, late, t, 0.01)[:2] == (True, 1)
    assert ev.binom_tail(4, 24, 0.01) < 1e-3 < ev.binom_tail(3, 23, 0.01)
    assert ev.first_crossing(late, t, 0.01) == 23 and ev.first_crossing(quiet, t, 0.01) is None


def test_per_test_breakdown_when_steps_name_their_tests(monkeypatch):
    """The new engine's Step will carry ``tests``; counted per test when present."""
    import dataclasses

    import fmguard.engine as engine

    @dataclasses.dataclass(frozen=True)
    class NamedStep:
        alarm: bool
        g_s: float | None
        tests: tuple[str, ...]

    real = engine.step_batch

    def with_tests(pairs, forecaster):
        return [
            NamedStep(s.alarm, s.g_s, ("chi2",) if s.alarm else ()) for s in real(pairs, forecaster)
        ]

    monkeypatch.setattr(engine, "step_batch", with_tests)
    (row,) = ev.run_evaluation("mass-spring", "bias", "paper", 1, 2, seed=0).rows
    alarms = sum(t.attack_alarms for t in row.per_trial)
    free = sum(t.attack_free_alarms for t in row.per_trial)
    assert row.tests == {"attack_free": {"chi2": free} if free else {}, "attack": {"chi2": alarms}}
    assert sum(t.tests_attack["chi2"] for t in row.per_trial) == alarms


def test_theorem1_adds_a_star_on_its_window_and_stays_stealthy_against_g_p():
    plants = [ev._plant("mass-spring", s) for s in (0, 1)]
    Y = np.stack([p.simulate(200)[1] for p in plants])
    ctx = ev.Context("mass-spring", plants, Y, 1.0, plants[0].noise_sd, 100, 200, 0)
    sc = ev.ATTACKS["theorem1"](ctx)
    assert sc.window == (100, 120)
    Y_t, ok = sc.materialise(Y)
    d = Y_t - Y
    assert np.all(d[:, :100] == 0) and np.all(d[:, 120:] == 0) and ok.all()
    np.testing.assert_allclose(d[0, 100:120], d[1, 100:120])  # deterministic a*[k]
    assert np.abs(d[:, 100:120]).max() > 0
    info = sc.info
    assert info["budget"] == pytest.approx(0.385, abs=1e-3)
    assert info["primary_alarm_rate_attack"] <= 0.1  # 2 x 20 steps at a bound of 0.94 %


def test_coupled_channels_of_the_grid():
    plant = ev._plant("ieee14", 0)
    Y = np.zeros((1, 5, 34))
    ctx = ev.Context("ieee14", [plant], Y, 0.02, plant.noise_sd, 2, 5, 0, plant.channel_names)
    idx = ctx.coupled()
    assert [plant.channel_names[i] for i in idx] == ["F_1-2", "F_1-5", "F_2-5"]
    ctx.channel_names = None
    assert ctx.coupled() == idx
    ms = ev.Context("mass-spring", [], np.zeros((1, 5, 3)), 1.0, np.ones(3), 2, 5, 0)
    assert ms.coupled() == (0, 1, 2)


def test_every_plant_of_the_registry_is_evaluated():
    assert ev.plant_names() == PLANT_NAMES
    r = ev.run_evaluation("quadtank", "bias,theorem1", "paper", 1, 1, seed=0)
    bias, thm = r.rows
    assert (bias.plant, bias.status, thm.status) == ("quadtank", "ok", "n/a")
    assert bias.detector_config["T_c"] == 200  # every plant but the mass-spring: ieee14 values


def test_a_run_too_short_for_parity_says_so(tmp_path):
    """``--detector parity`` on a run that ends before its parity test starts: the plant's
    note says when it would start and how long to run, in evaluate.json and evaluate.md."""
    from fmguard.cli import main

    out = tmp_path / "p"
    argv = ["evaluate", "--plant", "quadtank", "--attack", "bias", "--detector", "parity",
            "--minutes", "1", "--trials", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads((out / "evaluate.json").read_text())
    (note,) = doc["plants"][0]["notes"]
    assert "parity test starts testing at step" in note and "run at least" in note
    assert "parity test starts testing" in (out / "evaluate.md").read_text()


def test_the_parity_tests_status_is_reported_per_trial(tmp_path):
    """``--detector parity``: each trial says what the attack-free run's parity test ended
    on (directions tested, what the out-of-sample check dropped), in evaluate.json and
    evaluate.md; the default configuration, which has no parity test, says nothing."""
    from fmguard.cli import main

    out = tmp_path / "p"
    argv = ["evaluate", "--plant", "ieee14-pmu", "--attack", "bias", "--detector",
            "default,parity", "--minutes", "2.5", "--trials", "1", "--out", str(out),
            "--detector-params", '{"parity_learn": 2000, "parity_window": 10}']  # fmt: skip
    assert main(argv) == 0
    doc = json.loads((out / "evaluate.json").read_text())
    by = {r["detector"]: r["per_trial"][0]["attack_free_parity"] for r in doc["rows"]}
    assert by["default"] is None and by["parity"].startswith("testing q=")
    md = (out / "evaluate.md").read_text()
    assert "The parity test at the end of the attack-free runs" in md
    assert f"- parity: {by['parity']}" in md


def _one_minute(plant: str, out, *extra: str) -> list[str]:
    """``fmguard evaluate`` argv: one 1-minute trial of the default detector against a bias."""
    return ["evaluate", "--plant", plant, "--attack", "bias", "--detector", "default",
            "--minutes", "1", "--trials", "1", "--out", str(out), *extra]  # fmt: skip


def test_detector_params_reach_every_configuration(tmp_path):
    """``--detector-params`` sets detector fields on every configuration, is recorded in the
    config and the report, and a bad value is a per-configuration error, not a crash."""
    from fmguard.cli import main

    out = tmp_path / "dp"
    argv = _one_minute("mass-spring", out, "--detector-params", '{"cusum_kappa": 1.0}')
    assert main(argv) == 0
    doc = json.loads((out / "evaluate.json").read_text())
    assert doc["config"]["detector_params"] == {"cusum_kappa": 1.0}
    assert doc["rows"][0]["detector_config"]["cusum_kappa"] == 1.0
    assert '"cusum_kappa": 1.0' in (out / "evaluate.md").read_text()
    bad = argv[:-1] + ['{"cusum_kappa": -1}']
    assert main(bad) == 0
    doc = json.loads((out / "evaluate.json").read_text())
    assert doc["rows"][0]["status"] == "error" and "greater than 0" in doc["rows"][0]["reason"]


def test_plant_params_reach_the_plant_and_a_bad_field_is_a_clear_error(tmp_path, caplog):
    """``--plant-params`` sets plant configuration fields (a variant the detector was not
    built on): the runs use them (the grid's line-flow sensor noise), they are
    recorded in the config and the report, and a field the plant does not take exits 2 with
    the field named, no traceback."""
    from fmguard.cli import main

    quiet = ev._plant("ieee14-realistic", 0).simulate(200)[1]
    loud = ev._plant("ieee14-realistic", 0, {"sigma_f": 0.5}).simulate(200)[1]
    assert np.std(np.diff(loud[:, 14:], axis=0)) > 5 * np.std(np.diff(quiet[:, 14:], axis=0))
    out = tmp_path / "pp"
    argv = _one_minute("quadtank", out, "--plant-params", '{"sigma_h": 0.1}')
    assert main(argv) == 0
    doc = json.loads((out / "evaluate.json").read_text())
    assert doc["config"]["plant_params"] == {"sigma_h": 0.1}
    assert '"sigma_h": 0.1' in (out / "evaluate.md").read_text()
    assert doc["rows"][0]["status"] == "ok"
    with pytest.raises(ev.EvaluationError, match="no_such_field"):
        ev._plant("quadtank", 0, {"no_such_field": 1})
    bad = argv[:-1] + ['{"sigma_h": -1}']
    assert main(bad) == 2
    assert "sigma_h" in caplog.text and "greater than or equal to 0" in caplog.text
