"""The cross-channel parity test (fmguard.engine.parity): the constraints it learns, its
false-alarm rate against its stated share (Monte Carlo), a bias on coupled flows of the
realistic grid flagged for as long as it lasts, and its wiring in the detector."""

import json

import numpy as np
import pytest
from fmguard.engine import BUDGET, TESTS, DetectorConfig, StreamDetector
from fmguard.engine.detector import longest_run
from fmguard.engine.parity import (
    CHECK_P,
    SETTLE_BURST,
    SETTLE_BUSY,
    SETTLE_COST,
    Parity,
    ParityLearner,
    largest_white_ratio,
)
from fmguard.forecasters import make_forecaster
from fmguard.simulators.plants import make_plant


def constrained(n, rng, m=6, k=3, noise=0.3):
    """``m`` channels driven by ``k`` random walks, white noise: ``m - k`` constraints."""
    A = rng.normal(size=(k, m))
    return np.cumsum(rng.normal(size=(n, k)), axis=0) @ A + noise * rng.normal(size=(n, m))


def coupled_flows(plant) -> list[int]:
    names = list(plant.channel_names)
    return [
        next(i for i, n in enumerate(names) if n.endswith(line)) for line in ("1-2", "1-5", "2-5")
    ]


@pytest.fixture(scope="module")
def pmu():
    """40,000 steps (13 minutes) of the PMU-grade realistic grid, and the plant."""
    plant = make_plant("ieee14-pmu", seed=0)
    _, Y = plant.simulate(40_000)
    return plant, Y


def test_learner_finds_the_seven_loops_of_the_ieee14_grid(pmu):
    """20 lines, 14 buses: 20 - 13 = 7 independent loops (Kirchhoff's voltage law), and 7
    directions whose block means move no more than sensor noise explains."""
    _, Y = pmu
    learner = ParityLearner(34, window=50)
    for y in Y[680:15_680]:
        learner.add(y)
    P, w, _, w_max = learner.directions(1.5)
    assert P.shape == (34, 7)
    assert np.all(w < 1.5) and w_max > 100
    # the constraints are among the flows: the 14 frequencies carry little of them
    weight_freq = np.linalg.norm(P[:14], axis=0) / np.linalg.norm(P, axis=0)
    assert np.all(weight_freq < 0.5)


def test_parity_rate_is_its_share_on_constrained_white_noise():
    """Monte Carlo: 40 streams of 6 channels driven by 3 random walks, the correction off,
    so the calibrated CUSUM law alone sets the rate: within [0.5, 2] x alpha."""
    rng = np.random.default_rng(3)
    alpha, n_test = 0.01, 4000
    rates, dropped = [], 0
    for _ in range(40):
        p = Parity(6, alpha, learn=3000, window=25)
        Y = constrained(3000 + 750 + 1500 + n_test, rng)
        flags = [p.update(y, False)[0] for y in Y]
        assert p.phase == "testing" and 1 <= p.q <= 3  # never a moving direction
        rates.append(np.mean(flags[-n_test:]))
        dropped += p.dropped
    assert 0.5 * alpha <= np.mean(rates) <= 2 * alpha
    # a white subspace loses a direction to the out-of-sample check with probability
    # CHECK_P (1 %): about 0.4 of these 40 streams' is due
    assert dropped <= 2


def test_parity_off_where_there_is_no_structure():
    rng = np.random.default_rng(4)
    walk = Parity(1, 0.01, learn=2000, window=25)
    for y in np.cumsum(rng.normal(size=(2100, 1)), axis=0):
        walk.update(y, False)
    assert walk.phase == "off" and "no constraint" in walk.why
    white = Parity(4, 0.01, learn=2000, window=25)
    for y in rng.normal(size=(2100, 4)):
        white.update(y, False)
    assert white.phase == "off" and "moved beyond" in white.why


def test_bias_on_three_coupled_flows_is_flagged_for_its_duration(pmu):
    """The attack the per-channel forecaster absorbs (+5 noise sd on lines 1-2, 1-5, 2-5,
    evaluate's ``bias``): flagged on >= 90 % of its 5,000 steps within 20 steps of its onset,
    and after it ends the test comes back to nominal (no lock-in)."""
    plant, Y = pmu
    Y = Y.copy()
    ka, ke = 30_000, 35_000
    Y[ka:ke, coupled_flows(plant)] += 5 * plant.noise_sd[coupled_flows(plant)]
    p = Parity(34, 0.15 * 0.001, learn=15_000, window=50, adapt_rate=0.05)
    flags = np.array([p.update(y, False)[0] for y in Y[680:]])
    on = np.r_[np.zeros(680, bool), flags]
    nominal = on[26_930:ka]  # testing from 680 + 15,000 + 3,750 checked + 7,500
    attack = on[ka:ke]
    assert p.phase == "testing"
    assert nominal.mean() < 0.01 and longest_run(nominal) <= 50
    assert attack.mean() >= 0.9 and int(np.argmax(attack)) <= 20
    assert on[ke + 500 :].mean() < 0.01  # back to nominal once the bias is gone


def test_detector_runs_parity_reports_it_and_snapshots_it():
    """The detector with ``tests=(..., "parity")``: learning progress in ``tests_off``, then a
    bias on one constrained channel named ``parity`` in the step's tests, a snapshot taken
    while it tests continues identically, and the opt-in share is stated."""
    assert "parity" not in TESTS and BUDGET["parity"] == 0.15
    rng = np.random.default_rng(5)
    n = 4200
    Y = constrained(n, rng, m=4, k=2, noise=0.3)
    cfg = DetectorConfig(m=4, L=20, T_c=200, alpha_s=0.02, tests=(*TESTS, "parity"),
                         parity_learn=1500, parity_window=25)  # fmt: skip
    ar = make_forecaster("ar")
    det = StreamDetector(cfg)
    for y in Y[:600]:
        det.step(y, ar)
    assert det.tests_off["parity"].startswith("learning")
    for y in Y[600:3200]:
        det.step(y, ar)
    assert "parity" not in det.tests_off  # testing
    back = StreamDetector.from_state(json.loads(json.dumps(det.to_state())))
    Y[3400:, 0] += 3.0  # 10 noise sd on one channel: it leaves the constraints
    out_a = []
    for y in Y[3200:]:
        sa, sb = det.step(y, ar), back.step(y, ar)
        assert sa.to_dict() == sb.to_dict()
        out_a.append(sa)
    fired = np.array(["parity" in s.tests for s in out_a])
    assert fired[200:].mean() >= 0.9  # the bias, for as long as it lasts
    assert det.alarms_by_test.get("parity", 0) >= 0.9 * 800


def test_a_low_rate_recalibration_keeps_the_learned_constraints():
    """The detector's automatic recalibration (module doc 9.: a calibration window louder
    than what followed) refits the residual covariance, not the constraints between the
    measurements: the parity test comes back testing on the same directions, also from a
    snapshot taken mid-recalibration; a recalibration the operator asks for starts it over."""
    rng = np.random.default_rng(10)
    Y = constrained(4400, rng, m=4, k=2, noise=0.3)
    cfg = DetectorConfig(m=4, L=20, T_c=200, alpha_s=0.02, tests=(*TESTS, "parity"),
                         parity_learn=1500, parity_window=25)  # fmt: skip
    ar = make_forecaster("ar")
    det = StreamDetector(cfg)
    for y in Y[:3400]:
        last = det.step(y, ar)
    assert det.parity_status is not None and det.parity_status.startswith("testing")
    P = det._on.parity.P.copy()
    det._recalibrated_low(last)
    assert det.parity_status is None  # calibrating
    back = StreamDetector.from_state(json.loads(json.dumps(det.to_state())))
    for y in Y[3400:3800]:
        assert det.step(y, ar).to_dict() == back.step(y, ar).to_dict()
    for d in (det, back):
        assert d.parity_status.startswith("testing") and np.array_equal(d._on.parity.P, P)
    det.recalibrate()
    for y in Y[3800:]:
        det.step(y, ar)
    assert det.parity_status.startswith("learning")


def test_run_guard_relearns_and_keeps_only_the_true_constraint():
    """A misapplied test: two latent directions the learning window never excited start to
    move. The run is flagged for at most ``max_run`` steps, the test relearns on top of its
    sums (``parity_relearn``), and what it keeps is the one true constraint of the plant
    (5 channels, 4 latent factors): it tests again, quietly, and still sees a bias on it."""
    rng = np.random.default_rng(6)
    m, n = 5, 20_000
    A = rng.normal(size=(4, m))
    latent = np.cumsum(rng.normal(size=(n, 4)), axis=0)
    latent[:6000, 2:] = 0.0  # two directions quiet through learning and validation
    Y = latent @ A + 0.3 * rng.normal(size=(n, m))
    null = np.linalg.svd(A)[2][-1]  # the true constraint: null' y = noise only
    Y[18_000:] += 3.0 * null  # a bias along it, 10 noise sd
    p = Parity(m, 0.01, learn=3000, window=25, max_run=200)
    out = [p.update(y, False) for y in Y[:18_000]]
    assert p.phase == "testing" and p.q == 1  # before the bias
    direction = p.P[:, 0] / np.linalg.norm(p.P[:, 0])
    assert abs(direction @ null) > 0.95  # the true constraint
    out += [p.update(y, False) for y in Y[18_000:]]
    alarms = np.array([a for a, _ in out])
    relearns = [k for k, (_, r) in enumerate(out) if r]
    assert relearns and all(k >= 6000 for k in relearns)
    assert longest_run(alarms[:18_000]) <= 200  # the guard bounds every nominal run
    assert alarms[16_000:18_000].mean() < 0.05 and alarms[18_050:18_200].mean() > 0.9


@pytest.mark.parametrize("r,dof", [(1, 74), (3, 29), (7, 74), (29, 74)])
def test_largest_white_ratio_is_the_stated_quantile(r, dof):
    """Monte Carlo: the largest block-to-noise ratio of ``r`` white directions from
    ``dof + 1`` blocks exceeds the check's cut with probability CHECK_P (1 %): 3,000 draws,
    inside [0.4, 1.8] %."""
    rng = np.random.default_rng(r * 1000 + dof)
    top = np.array([np.linalg.eigvalsh(x.T @ x)[-1] / dof for x in rng.normal(size=(3000, dof, r))])
    rate = np.mean(top > largest_white_ratio(r, dof))
    assert 0.4 * CHECK_P <= rate <= 1.8 * CHECK_P


def test_check_drops_what_the_learning_window_did_not_excite():
    """Two latent directions quiet while the test learns start to move in its check samples
    (the selection bias the check exists for: the learning window alone calls them
    constraints). The check drops both and keeps the one true constraint, so there is no
    alarm run while the plant moves, and a bias along the constraint is still flagged."""
    rng = np.random.default_rng(8)
    m, n = 5, 14_000
    A = rng.normal(size=(4, m))
    latent = np.zeros((n, 4))
    latent[:, :2] = np.cumsum(rng.normal(size=(n, 2)), axis=0)
    for k in range(3000, n):  # quiet through learning only, then a slow AR(1) of sd 3
        latent[k, 2:] = 0.999 * latent[k - 1, 2:] + 0.134 * rng.normal(size=2)
    Y = latent @ A + 0.3 * rng.normal(size=(n, m))
    null = np.linalg.svd(A)[2][-1]
    Y[12_000:] += 3.0 * null  # a bias along the true constraint, 10 noise sd
    p = Parity(m, 0.01, learn=3000, window=25)
    flags = []
    for k, y in enumerate(Y):
        flags.append(p.update(y, False)[0])
        if k == 3000:
            assert p.phase == "checking" and p.q == 3  # learning took all three
    assert p.phase == "testing" and p.q == 1 and p.dropped == 2
    assert "2 dropped by the check" in p.progress
    assert abs(p.P[:, 0] @ null) / np.linalg.norm(p.P[:, 0]) > 0.95
    nominal = np.array(flags[5250:12_000])  # testing from 3,000 + 750 + 1,500
    assert nominal.mean() < 0.03 and longest_run(nominal) <= 50
    assert np.mean(flags[12_050:]) > 0.9


def test_a_snapshot_taken_while_checking_continues_identically():
    """The check's sums are in the snapshot: a test restored mid-check ends it with the same
    directions and then flags the same steps."""
    rng = np.random.default_rng(9)
    Y = constrained(6000, rng, m=4, k=2)
    a = Parity(4, 0.01, learn=2000, window=25)
    for y in Y[:2200]:
        a.update(y, False)
    assert a.phase == "checking"
    state = json.loads(json.dumps(a.state(lambda x: None if x is None else x.tolist())))
    b = Parity(4, 0.01, learn=2000, window=25)
    b.load(state, lambda x: np.asarray(x, dtype=float))
    fa = [a.update(y, False)[0] for y in Y[2200:]]
    fb = [b.update(y, False)[0] for y in Y[2200:]]
    assert b.phase == "testing" and np.array_equal(a.P, b.P) and fa == fb


def test_a_missing_sample_breaks_the_learning_differences():
    """A gap (missing sample) while learning: no first difference spans it, and no block."""
    p = Parity(2, 0.01, learn=1000, window=10)
    p.update(np.array([0.0, 0.0]), False)
    p.update(np.array([1.0, 1.0]), False)
    p.gap()
    p.update(np.array([50.0, 50.0]), False)  # a jump across the gap: not a difference
    assert p.learner.nd == 1 and np.allclose(p.learner.sdd, np.ones((2, 2)))
    assert p.learner.block_n == 1


def test_a_channel_constant_through_learning_does_not_break_it():
    """One channel never moves while the test learns (D singular along it): learning ends
    with a finite test, and a later move of that channel is a violation."""
    rng = np.random.default_rng(7)
    Y = constrained(7000, rng, m=4, k=2)
    Y[:, 3] = 1.0
    Y[6000:, 3] = 2.0  # testing from 3,000 + 750 checked + 1,500 validated
    p = Parity(4, 0.01, learn=3000, window=25)
    flags = [p.update(y, False)[0] for y in Y]
    assert p.phase == "testing" and np.all(np.isfinite(p.P))
    assert np.mean(flags[6000:]) > 0.9


def _testing_parity(rng, settle, n_test=6000):
    """A parity test on 6 channels with 3 constraints, testing after 5,250 samples, the
    samples it will test, and a unit vector that breaks the constraints (10 noise sd)."""
    A = rng.normal(size=(3, 6))
    n = 5250 + n_test
    Y = np.cumsum(rng.normal(size=(n, 3)), axis=0) @ A + 0.3 * rng.normal(size=(n, 6))
    p = Parity(6, 0.01, learn=3000, window=25, settle=settle)
    for y in Y[:5250]:
        p.update(y, False)
    assert p.phase == "testing" and p.q == 3
    return p, Y[5250:], 3.0 * np.linalg.svd(A)[2][-1]


def _frozen_at_onset(seed, n_test=1500):
    """:func:`_testing_parity` 500 clean steps into testing, frozen at an onset there."""
    p, Y, v = _testing_parity(np.random.default_rng(seed), 100, n_test=n_test)
    for y in Y[:500]:
        p.update(y, False)
    assert p.settle_now()
    return p, Y, v


def test_a_transient_waits_out_its_settle_and_a_bias_is_flagged_after_it():
    """A load step (module docstring, *Settle*): the forecast tests alarm at its onset, and
    its swing breaks the constraints for a while after. With a settle from the onset the
    swing is no parity alarm and the test goes on as before after it; a bias whose onset a
    forecast test reported is flagged once the settle is over, for as long as it lasts; and
    the token bucket lets at most ``SETTLE_BURST`` settles' worth through at once and ``1 /
    SETTLE_COST`` of the steps in the long run, and none comes while the test is busy
    flagging a violation, so an attacker cannot chain onsets to keep it frozen."""
    swing = np.sin(np.arange(60) / 3.0)[:, None] * np.exp(-np.arange(60) / 30.0)[:, None]
    alarms = {}
    for settle in (0, 100):
        p, Y, v = _testing_parity(np.random.default_rng(11), settle)
        Y = Y.copy()
        Y[1005:1065] += 2.0 * swing * v  # the swing, 5-65 steps after the level shift
        flags = []
        for k, y in enumerate(Y[:2000]):
            if k == 1000:  # the forecast tests' alarm run begins
                assert p.settle_now() == (settle > 0)
            flags.append(p.update(y, 1000 <= k < 1003)[0])
        alarms[settle] = np.array(flags)
    assert alarms[0][1000:1100].sum() >= 30  # without a settle the swing is a run
    assert not alarms[100][1000:1100].any()
    assert alarms[100][1100:].mean() < 0.05
    assert np.array_equal(alarms[0][:1000], alarms[100][:1000])
    assert p.settles == 1 and p.credit >= (SETTLE_BURST - 0.01) * p.cost  # refilled
    # a bias whose onset a forecast test reported: frozen for the settle, then flagged
    assert p.settle_now()
    for y in Y[2000:2001] + v:
        p.update(y, True)
    flags = np.array([p.update(y + v, False)[0] for y in Y[2001:3000]])
    assert not flags[:100].any() and flags[110:].mean() > 0.95
    # onsets chained every 10 steps on clean data: frozen at most as the bucket allows
    p, Y, v = _testing_parity(np.random.default_rng(12), 100)
    frozen = []
    for k, y in enumerate(Y[:6000]):
        frozen.append(p.hold > 0)
        p.update(y, True)
        if k % 10 == 0:
            p.settle_now()
    assert p.refused > 100  # the bucket ran dry
    assert np.mean(frozen) <= (SETTLE_BURST * 100 + 6000 / SETTLE_COST) / 6000
    # and with a bias in them: once the test has flagged it on half of its recent steps,
    # no onset freezes it again (two more settles in its first 70 flagged steps, then none)
    p, Y, v = _testing_parity(np.random.default_rng(12), 100)
    flags = []
    for k, y in enumerate(Y[:6000]):
        flags.append(p.update(y + v, True)[0])
        if k % 10 == 0:
            p.settle_now()
    assert p.settles <= SETTLE_BURST and p.busy > SETTLE_BUSY
    assert np.mean(flags) >= 0.94 and np.mean(flags[500:]) == 1.0


def test_a_snapshot_taken_while_settling_continues_identically():
    """The settle's countdown and its token bucket are in the snapshot."""
    p, Y, _ = _frozen_at_onset(13)
    for y in Y[500:540]:
        p.update(y, False)
    state = json.loads(json.dumps(p.state(lambda x: None if x is None else x.tolist())))
    q = Parity(6, 0.01, learn=3000, window=25, settle=100)
    q.load(state, lambda x: np.asarray(x, dtype=float))
    assert (q.hold, q.settles, q.credit) == (60, 1, p.credit) and p.credit < 3 * p.cost
    fa = [p.update(y, False)[0] for y in Y[540:]]
    fb = [q.update(y, False)[0] for y in Y[540:]]
    assert fa == fb and q.credit == p.credit


def test_the_detector_settles_parity_at_a_forecast_alarms_onset_and_says_so():
    """Through the detector: an abrupt move of the plant along its own directions (a load
    step) is alarmed at its onset by the forecast tests and re-admitted as a level shift;
    the swing after it breaks the constraints for 60 steps. With ``parity_settle`` the
    onset's step carries the ``parity_settle`` event and the swing raises no parity alarm;
    with 0 it is a parity run."""
    found = {}
    for settle in (0, 100):
        rng = np.random.default_rng(5)
        n = 4200
        A = rng.normal(size=(2, 4))
        Y = np.cumsum(rng.normal(size=(n, 2)), axis=0) @ A + 0.3 * rng.normal(size=(n, 4))
        Y[3400:] += 4.0 * A[0]  # the load step: the constraints kept
        t = np.arange(60)
        swing = 1.5 * np.sin(t / 3.0) * np.exp(-t / 30.0)
        Y[3405:3465] += swing[:, None] * np.linalg.svd(A)[2][-1]  # off them, 5 sd at most
        cfg = DetectorConfig(m=4, L=20, T_c=200, alpha_s=0.02, tests=(*TESTS, "parity"),
                             parity_learn=1500, parity_window=25, parity_settle=settle)  # fmt: skip
        ar = make_forecaster("ar")
        det = StreamDetector(cfg)
        steps = [det.step(y, ar) for y in Y]
        onset = next(k for k in range(3400, 3420) if steps[k].alarm)
        assert "step" in steps[onset].tests and not steps[onset - 1].alarm
        assert any("level_shift" in s.events for s in steps[onset : onset + 10])
        parity = sum("parity" in s.tests for s in steps[3400:3500])
        found[settle] = ("parity_settle" in steps[onset].events, parity, det.parity_status)
    assert found[0][0] is False and found[0][1] >= 20
    assert found[100][0] is True and found[100][1] == 0
    assert "settles" in found[100][2]


def test_a_freeze_ends_with_a_run_that_moved_no_level_and_runs_on_after_one_that_did():
    """The onset's freeze is provisional: a run that ends without a level change (a false
    alarm, a spike) ends it there, so a violation right after is flagged at once; a level
    change at the run's end commits it for ``settle`` steps from there, and a later run's
    end does not cut it short."""
    p, Y, v = _frozen_at_onset(14)
    for y in Y[500:503]:
        p.update(y, True)
    p.settle_cancel()  # the run ended on no level change
    assert p.hold == 0
    flags = [p.update(y + v, False)[0] for y in Y[503:520]]
    assert any(flags[:10])  # the violation after it: flagged within 10 steps
    p, Y, v = _frozen_at_onset(14)
    for y in Y[500:503]:
        p.update(y, True)
    assert p.settle_commit() and p.hold == 100  # a level change: 100 steps from here
    for y in Y[503:520]:
        p.update(y + v, False)
    p.settle_cancel()  # a later run of the transient ends: the freeze runs on
    assert p.hold == 83
    assert not any(p.update(y + v, False)[0] for y in Y[520:603])
    assert p.update(Y[603] + v, False)[0] is False and p.hold == 0
    assert any(p.update(y + v, False)[0] for y in Y[604:615])
