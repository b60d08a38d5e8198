"""Held channels (``fmguard.engine.detector``, module doc 7.): a channel that repeats its
previous value on most of calibration's samples (a sample-and-hold analyser, a sticky valve's
position) is written to the protected buffer as measured and, where another channel remains,
left out of the per-step statistic; the step test keeps its rate and its power on the rest."""

import json

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector
from fmguard.forecasters import make_forecaster
from scipy import stats

T_W, T_C, HOLD = 21, 500, 20


def feed(n: int, seed: int, valve_at: int | None = T_W + 250) -> np.ndarray:
    """``[n, 4]``: two noisy channels (a slow sinusoid plus unit noise), an analyser that
    updates every ``HOLD`` samples (a random walk, held in between) and a valve that holds
    0 until ``valve_at`` and 1 from there (one move, inside calibration by default)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    y = np.empty((n, 4))
    y[:, 0] = 3 * np.sin(2 * np.pi * k / 400) + rng.normal(size=n)
    y[:, 1] = 2 * np.cos(2 * np.pi * k / 250) + rng.normal(size=n)
    walk = np.cumsum(rng.normal(size=n // HOLD + 1))
    y[:, 2] = walk[k // HOLD]
    y[:, 3] = 0.0 if valve_at is None else (k >= valve_at).astype(float)
    return y


def detector(alpha_s: float = 0.01) -> StreamDetector:
    return StreamDetector(DetectorConfig(m=4, L=20, T_w=T_W, T_c=T_C, alpha_s=alpha_s))


def calibrated(y: np.ndarray, det: StreamDetector, ar) -> None:
    for k in range(T_W + T_C + 1):
        det.step(y[k], ar)
    assert det.phase.value == "online"


def test_held_channels_leave_the_statistic_and_its_threshold_stays_near_chi_square():
    """The analyser and the valve (one move in calibration) are held; the step threshold is
    that of the two noisy channels, near the chi-square quantile of its share (with them in
    the statistic, the valve's one move had no variance in the other folds: ``tau_s`` of
    1e15 on the reactor), and isolated 7-sd spikes on a noisy channel (bad data) are
    flagged."""
    y, ar = feed(2100, 0), make_forecaster("ar")
    det = detector()
    calibrated(y, det, ar)
    assert det.held_channels == [2, 3] and det.degenerate_channels == []
    chi2 = stats.chi2.ppf(1 - det.config.alpha("step"), 2)
    assert 0.5 * chi2 < det.tau_s < 3 * chi2
    flagged = 0
    for k in range(T_W + T_C + 1, 2100):
        spike = k >= 1100 and k % 100 == 0  # ten of them
        step = det.step(y[k] + np.array([7.0 if spike else 0.0, 0, 0, 0]), ar)
        assert "constant" not in step.tests  # a held channel's update is no alarm
        flagged += spike and "step" in step.tests
    assert flagged >= 8


def test_a_held_channel_is_written_to_the_buffer_as_measured():
    """Line 12 blends measurement and forecast (``theta = 0.8``) on the noisy channels; a held
    channel's update enters the buffer as measured, so the forecaster sees its staircase and
    not a transient of blended values calibration never saw."""
    y, ar = feed(1200, 1), make_forecaster("ar")
    det = detector()
    calibrated(y, det, ar)
    theta, start = det.config.theta, T_W + T_C + 1
    steps, held_window = {}, {}
    for k in range(start, 1200):
        step = steps[k] = det.step(y[k], ar)
        held_window[k] = det.context_view()[2:].copy()
        if step.alarm or step.events:  # a resync writes the raw window back
            continue
        B = det.context_view()[:, -1]
        assert np.allclose(B[:2], theta * y[k, :2] + (1 - theta) * step.y_hat[:2])
        assert np.array_equal(B[2:], y[k, 2:])
    # where no alarm put a forecast into it, the window the forecaster sees holds the held
    # channels' staircase exactly as measured, every update included
    quiet = [
        k
        for k in range(start + 20, 1200)
        if not any(steps[j].alarm or steps[j].events for j in range(k - 19, k + 1))
    ]
    assert len(quiet) > 300
    for k in quiet:
        assert np.array_equal(held_window[k], y[k - 19 : k + 1, 2:].T)


def test_the_step_test_keeps_its_rate_on_a_feed_with_held_channels():
    """Monte Carlo over three seeds of the feed: the ``step`` alarms of 4,000 online steps
    each, against its share of ``alpha_s = 0.02`` (0.01: 120 expected), within
    [0.5, 2] x; every alarm run short."""
    alpha_s, n_online, alarms, steps, runs = 0.02, 4000, 0, 0, []
    for seed in (2, 3, 4):
        y, ar = feed(T_W + T_C + 1 + n_online, seed), make_forecaster("ar")
        det = detector(alpha_s)
        calibrated(y, det, ar)
        run = 0
        for k in range(T_W + T_C + 1, len(y)):
            step = det.step(y[k], ar)
            steps += 1
            alarms += "step" in step.tests
            run = run + 1 if step.alarm else 0
            runs.append(run)
    share = det.config.alpha("step")
    assert 0.5 * share <= alarms / steps <= 2 * share
    assert max(runs) <= 5


def test_held_channels_survive_a_snapshot():
    """The held channels and line 12's weights come back with the detector: status lists the
    same channels and the restored stream writes a held channel as measured."""
    y, ar = feed(800, 5), make_forecaster("ar")
    det = detector()
    calibrated(y, det, ar)
    back = StreamDetector.from_state(json.loads(json.dumps(det.to_state())))
    assert back.held_channels == det.held_channels == [2, 3]
    for k in range(T_W + T_C + 1, 800):
        a, b = det.step(y[k], ar), back.step(y[k], make_forecaster("ar"))
        assert a.alarm == b.alarm
        assert np.allclose(det.context_view(), back.context_view())


def test_a_feed_whose_every_channel_holds_keeps_them_in_the_statistic():
    """With no other channel to test, held channels stay in ``g_s`` (a univariate counter, a
    report-by-exception point): the stream is still tested, and line 12 still writes them as
    measured."""
    rng = np.random.default_rng(6)
    n = T_W + T_C + 400
    walk = np.cumsum(rng.normal(size=n // 5 + 1))
    y = walk[np.arange(n) // 5][:, None]  # updates every 5 samples: 80 % repeats
    det = StreamDetector(DetectorConfig(m=1, L=20, T_w=T_W, T_c=T_C, alpha_s=0.01))
    ar = make_forecaster("ar")
    for k in range(T_W + T_C + 1):
        det.step(y[k], ar)
    assert det.held_channels == [] and det.degenerate_channels == []
    assert np.isfinite(det.tau_s)
    for k in range(T_W + T_C + 1, n):
        step = det.step(y[k], ar)
        if not step.alarm:
            assert det.context_view()[0, -1] == y[k, 0]
