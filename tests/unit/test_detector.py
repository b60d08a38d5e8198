"""Algorithm 1: phases, buffer protection, mitigation, batching, persistence."""

import json

import numpy as np
import pytest
from fmguard.engine import DetectorConfig, DetectorError, Phase, StreamDetector, step_batch
from fmguard.forecasters import Forecast, Forecaster, make_forecaster


class ConstantForecaster(Forecaster):
    """Forecasts a fixed value: residuals are then exactly the noise the test injects."""

    name = "constant"

    def __init__(self, value: float = 0.0) -> None:
        self.value = value
        self.calls = 0
        self.batch_sizes: list[int] = []

    def _forecast(self, contexts, horizon):
        self.calls += 1
        self.batch_sizes.append(len(contexts))
        return Forecast(point=np.full((len(contexts), horizon), self.value))


def run(det, ys, forecaster):
    return [det.step(y, forecaster) for y in ys]


def test_phase_transitions_follow_algorithm_1():
    cfg = DetectorConfig(profile="paper", m=2, L=5, T_w=7, T_c=4, alpha_s=0.01, theta=1.0)
    det = StreamDetector(cfg)
    rng = np.random.default_rng(1)
    steps = run(det, rng.normal(size=(15, 2)), ConstantForecaster())
    phases = [s.phase for s in steps]
    assert phases[:7] == [Phase.WARMUP] * 7  # k = 1..T_w
    assert phases[7:11] == [Phase.CALIBRATION] * 4  # k = T_w+1..T_w+T_c
    assert phases[11:] == [Phase.ONLINE] * 4
    assert [s.k for s in steps] == list(range(1, 16))
    assert all(s.g_s is None and s.y_hat is None for s in steps[:7])
    assert all(s.g_s is None and s.y_hat is not None for s in steps[7:11])
    assert all(s.g_s is not None and s.tau_s == cfg.tau_s for s in steps[11:])
    # the context never exceeds L
    assert det.context().shape == (2, 5)


def test_sigma_hat_is_line_7_of_the_residuals():
    cfg = DetectorConfig(profile="paper", m=2, L=5, T_w=3, T_c=6)
    det = StreamDetector(cfg)
    rng = np.random.default_rng(2)
    ys = rng.normal(size=(9, 2))
    run(det, ys, ConstantForecaster(0.5))
    R = ys[3:9] - 0.5
    assert np.allclose(det.sigma_hat, R.T @ R / 5)
    assert det.phase is Phase.ONLINE


def test_g_s_and_alarm_are_the_chi_square_test():
    cfg = DetectorConfig(profile="paper", m=2, L=5, T_w=3, T_c=6, alpha_s=0.01)
    det = StreamDetector(cfg)
    rng = np.random.default_rng(3)
    run(det, rng.normal(size=(9, 2)), ConstantForecaster())
    y = np.array([0.3, -0.2])
    step = det.step(y, ConstantForecaster())
    assert step.g_s == pytest.approx(y @ np.linalg.inv(det.sigma_hat) @ y)
    assert step.alarm is (step.g_s > step.tau_s)


def test_buffer_protection_keeps_a_burst_out_of_the_context():
    """While alarmed, no part of a corrupted sample enters B: the forecast stands in."""
    cfg = DetectorConfig(profile="paper", m=1, L=20, T_w=21, T_c=20, alpha_s=0.005, theta=0.8)
    det = StreamDetector(cfg)
    ar = make_forecaster("ar", order=2)
    rng = np.random.default_rng(4)
    k = np.arange(200)
    y = (np.cos(0.3 * k) + rng.normal(0, 0.01, k.size))[:, None]
    for k_ in range(41):
        det.step(y[k_], ar)
    assert det.phase is Phase.ONLINE
    burst = y[41:71] + 5.0  # a 30-sample burst, far outside the nominal band
    for y_k in burst:
        step = det.step(y_k, ar)
        assert step.alarm
        assert np.array_equal(det.last_buffered, step.y_hat)
        assert np.array_equal(step.estimate, step.y_hat)  # mitigated estimate
        assert np.abs(det.context()).max() < 2.0  # never near the +5 burst
    # the forecasts stayed near the true trajectory, so the stream is clean again within a
    # few steps (a short transient while the 30 self-fed forecasts are replaced)
    after = [det.step(y_k, ar) for y_k in y[71:100]]
    assert not any(s.alarm for s in after[5:])


def test_line_12_blend_on_no_alarm():
    cfg = DetectorConfig(profile="paper", m=1, L=5, T_w=3, T_c=4, alpha_s=0.001, theta=0.8)
    det = StreamDetector(cfg)
    rng = np.random.default_rng(5)
    run(det, rng.normal(size=(7, 1)), ConstantForecaster(0.0))
    step = det.step(np.array([0.1]), ConstantForecaster(0.0))
    assert not step.alarm
    assert det.last_buffered == pytest.approx(0.8 * 0.1 + 0.2 * 0.0)
    assert step.estimate == pytest.approx([0.1])


def test_bad_samples_are_rejected_and_change_nothing():
    det = StreamDetector(DetectorConfig(profile="paper", m=3, L=5, T_w=3, T_c=4))
    run(det, np.zeros((2, 3)), ConstantForecaster())
    before = det.to_state()
    for bad in (np.zeros(2), np.array([0.0, np.nan, 1.0]), np.array([np.inf, 0, 0])):
        with pytest.raises(DetectorError):
            det.update(bad)
    assert det.to_state() == before


def test_forecast_required_after_warmup():
    det = StreamDetector(DetectorConfig(profile="paper", m=1, L=5, T_w=2, T_c=4))
    run(det, np.zeros((2, 1)), ConstantForecaster())
    with pytest.raises(DetectorError, match="forecast is needed"):
        det.update(np.zeros(1), None)


def test_skip_keeps_one_value_per_step():
    det = StreamDetector(DetectorConfig(profile="paper", m=1, L=10, T_w=3, T_c=4))
    run(det, np.ones((3, 1)), ConstantForecaster())
    step = det.skip(np.array([2.0]))
    assert step.missing and step.k == 4 and not step.alarm
    assert det.context()[0].tolist() == [1.0, 1.0, 1.0, 2.0]
    assert det.calibration_progress == 0  # a gap is not a calibration residual


def test_recalibrate_returns_to_calibration_and_keeps_buffer():
    det = StreamDetector(DetectorConfig(profile="paper", m=1, L=10, T_w=3, T_c=4))
    rng = np.random.default_rng(6)
    run(det, rng.normal(size=(8, 1)), ConstantForecaster())
    assert det.phase is Phase.ONLINE
    ctx = det.context()
    det.recalibrate()
    assert det.phase is Phase.CALIBRATION and det.tau_s is None
    assert np.array_equal(det.context(), ctx)
    run(det, rng.normal(size=(4, 1)), ConstantForecaster())
    assert det.phase is Phase.ONLINE


def test_state_round_trips_through_json():
    cfg = DetectorConfig(
        profile="paper", m=2, L=6, T_w=4, T_c=5, alpha_s=0.01, theta=0.9, threshold="chi2"
    )
    rng = np.random.default_rng(7)
    ys = rng.normal(size=(30, 2))
    for cut in (2, 6, 12):  # warmup, calibration, online
        a = StreamDetector(cfg)
        run(a, ys[:cut], ConstantForecaster(0.1))
        b = StreamDetector.from_state(json.loads(json.dumps(a.to_state())))
        assert b.phase is a.phase and b.k == a.k
        for y in ys[cut:]:
            sa, sb = a.step(y, ConstantForecaster(0.1)), b.step(y, ConstantForecaster(0.1))
            assert sa.to_dict() == sb.to_dict()


def test_step_batch_is_one_call_and_equals_single_stream_steps():
    ar = make_forecaster("ar", order=3)
    rng = np.random.default_rng(8)
    cfgs = [
        DetectorConfig(profile="paper", m=3, L=20, T_w=21, T_c=10),
        DetectorConfig(
            profile="paper", m=2, L=30, T_w=15, T_c=10, theta=1.0
        ),  # contexts of other lengths
        DetectorConfig(profile="paper", m=1, L=25, T_w=40, T_c=10),
    ]
    batched = [StreamDetector(c) for c in cfgs]
    single = [StreamDetector(c) for c in cfgs]
    counter = ConstantForecaster()
    calls = 0
    for k in range(60):
        ys = [np.sin(0.2 * k + np.arange(c.m)) + rng.normal(0, 0.01, c.m) for c in cfgs]
        out = step_batch(list(zip(batched, ys, strict=True)), ar)
        calls += 1
        for det, y, s in zip(single, ys, out, strict=True):
            ref = det.step(y, ar).to_dict()
            got = s.to_dict()
            assert got.keys() == ref.keys()
            for key in ref:
                if isinstance(ref[key], str | bool) or ref[key] is None:
                    assert got[key] == ref[key], key
                elif isinstance(ref[key], list):
                    assert np.allclose(got[key], ref[key], rtol=1e-9, atol=1e-12), key
                else:
                    assert got[key] == pytest.approx(ref[key], rel=1e-9), key
    assert calls == 60
    # one forecaster call per step covering every channel that needs a forecast
    dets = [StreamDetector(c) for c in cfgs]
    for k in range(45):
        step_batch([(d, np.zeros(d.m) + k) for d in dets], counter)
    assert counter.calls == 45 - 15  # no call while every stream is warming up (T_w = 15)
    assert counter.batch_sizes[-1] == 3 + 2 + 1


def test_step_batch_isolates_a_bad_sample_and_handles_missing():
    dets = [
        StreamDetector(DetectorConfig(profile="paper", m=2, L=5, T_w=2, T_c=4)) for _ in range(3)
    ]
    f = ConstantForecaster()
    for _ in range(3):
        step_batch([(d, np.ones(2)) for d in dets], f)
    out = step_batch([(dets[0], np.ones(3)), (dets[1], None), (dets[2], np.ones(2))], f)
    assert isinstance(out[0], DetectorError) and dets[0].k == 3
    assert out[1].missing and dets[1].k == 4
    assert out[2].k == 4 and not out[2].missing


def test_noiseless_channel_does_not_calibrate_and_says_why():
    det = StreamDetector(DetectorConfig(profile="paper", m=1, L=10, T_w=3, T_c=4))
    run(det, np.zeros((7, 1)), ConstantForecaster(0.0))
    assert det.phase is Phase.CALIBRATION
    assert "ill-conditioned" in det.calibration_error


def test_nominal_far_through_the_detector():
    """The whole loop (not just the formula) hits alpha_s with the exact threshold."""
    m, T_c, alpha = 3, 20, 0.05
    rng = np.random.default_rng(9)
    alarms = tests = 0
    f = ConstantForecaster(0.0)
    dets = [
        StreamDetector(DetectorConfig(profile="paper", m=m, L=4, T_w=2, T_c=T_c, alpha_s=alpha))
        for _ in range(400)
    ]
    for _ in range(2 + T_c + 100):
        out = step_batch([(d, rng.standard_normal(m)) for d in dets], f)
        online = [s for s in out if s.g_s is not None]
        alarms += sum(s.alarm for s in online)
        tests += len(online)
    assert tests == 400 * 100
    assert abs(alarms / tests - alpha) < 0.3 * alpha


def test_readmit_after_hands_the_buffer_back_after_n_alarms_in_a_row():
    """Off by default (lock-in is the paper's protection); with N set, sample N+1 is written."""
    ys = np.random.default_rng(10).normal(0, 0.01, size=(30, 1))
    for readmit_after, expect_written in ((None, False), (3, True)):
        cfg = DetectorConfig(
            profile="paper", m=1, L=10, T_w=3, T_c=6, alpha_s=0.01, readmit_after=readmit_after
        )
        det = StreamDetector(cfg)
        run(det, ys[:9], ConstantForecaster(0.0))
        steps = run(det, np.full((4, 1), 5.0), ConstantForecaster(0.0))  # a level shift
        assert all(s.alarm for s in steps)
        assert det.consecutive_alarms == 4
        assert bool(det.last_buffered[0] != 0.0) is expect_written  # 4th alarm: readmitted?
        assert all(np.array_equal(s.estimate, s.y_hat) for s in steps)  # still mitigated
    det.step(np.zeros(1), ConstantForecaster(0.0))
    assert det.consecutive_alarms == 0


def test_a_held_calibration_fits_the_same_window_and_seeds_replay_with_the_newest():
    """hold_calibration (the runtime's budget): the samples that arrive while the fit waits
    are calibration samples (untested); the fit, when it runs, uses the window's first T_c
    residuals (the same thresholds), and the replay fingerprint's ring ends at the newest
    sample, so its lags stay those of the stream."""
    cfg = DetectorConfig(m=3, L=10, T_c=60, tests=("step", "replay"))
    rng = np.random.default_rng(4)
    ys = rng.normal(size=(90, 3))
    free, held = StreamDetector(cfg), StreamDetector(cfg)
    fc = ConstantForecaster()
    extra = 5
    for j, y in enumerate(ys):
        if held.phase is Phase.CALIBRATION and held.calibration_due:
            held.hold_calibration = held.calibration_progress < cfg.T_c + extra - 1
        a, b = free.step(y, fc), held.step(y, fc)
        if j == cfg.T_w + cfg.T_c - 1:  # the window's last sample: free fits, held waits
            assert a.phase is b.phase is Phase.CALIBRATION
            assert free.phase is Phase.ONLINE and held.phase is Phase.CALIBRATION
        if j == cfg.T_w + cfg.T_c + extra - 1:
            assert held.phase is Phase.ONLINE and held.calibration_progress == 0
            newest = held._on.replay._hist[(held._on.replay._head - 1) % held._on.replay.H]
            np.testing.assert_allclose(newest, y / held._on.replay.d)
    assert held.tau_s == free.tau_s and np.array_equal(held.sigma_hat, free.sigma_hat)
    assert not held.calibration_due and not free.calibration_due
