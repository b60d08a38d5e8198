"""The calibration guard (``fmguard.engine.detector``, module doc, 10.): a bad-data spike in
the calibration window neither enters the forecaster's context nor sets ``sigma_hat`` and the
thresholds, and a step of the plant in the window is taken as measured (real ``ar``
forecaster, the engine's batched step)."""

from __future__ import annotations

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.forecasters.ar import ARForecaster


def ar1(n: int, m: int, seed: int) -> np.ndarray:
    """An AR(1) series (coefficient 0.5, unit innovations) per channel, around 10."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, m))
    for k in range(1, n):
        x[k] = 0.5 * x[k - 1] + rng.normal(size=m)
    return 10.0 + x


def run(Y: np.ndarray, **params) -> tuple[StreamDetector, list]:
    det, ar = StreamDetector(DetectorConfig(m=Y.shape[1], **params)), ARForecaster()
    steps = []
    for y in Y:
        st = step_batch([(det, y)], ar)[0]
        assert not isinstance(st, Exception), st
        steps.append(st)
    return det, steps


def step_rate(steps) -> float:
    online = [st for st in steps if st.phase.value == "online"]
    return sum("step" in st.tests for st in online) / len(online)


def test_a_spike_in_the_window_is_set_aside_and_the_stream_keeps_its_rate():
    """One 30-sd spike in a univariate calibration window: without the guard its echo in the
    forecasts and its own residual put ``sigma_hat`` and ``tau_s`` far above the feed's and
    the step test never fires online; with it, the spike is counted, ``sigma_hat`` and
    ``tau_s`` are those of the same window without the spike, and the step test runs at its
    rate over 8,000 online samples of three seeds (its share of alpha_s = 0.005 is 0.0025:
    a Binomial(24,000, 0.0025) count lies in [20, 110] with probability 1 - 3e-9; measured
    65)."""
    alarms = online = 0
    for seed in range(3):
        Y = ar1(8551, 1, seed)
        clean, _ = run(Y[:600])
        Y[300, 0] += 30.0  # calibration runs from sample 52 to 551
        off, off_steps = run(Y[:4000], calibration_guard=False)
        assert off.calibration_spikes == 0
        assert off.sigma_hat[0, 0] > 3 * clean.sigma_hat[0, 0] and off.tau_s > 5 * clean.tau_s
        assert step_rate(off_steps) == 0.0  # the window's echo blinds the step test
        det, steps = run(Y)
        assert det.calibration_spikes == 1
        assert abs(det.sigma_hat[0, 0] / clean.sigma_hat[0, 0] - 1) < 0.05
        assert abs(det.tau_s / clean.tau_s - 1) < 0.1
        on = [st for st in steps if st.phase.value == "online"]
        alarms += sum("step" in st.tests for st in on)
        online += len(on)
    assert online == 24000 and 20 <= alarms <= 110, alarms


def test_the_forecast_stands_in_the_buffer_on_the_spiked_channel_only():
    """A spike on one channel of three: the buffer holds the forecast on that channel and
    the measurements on the others, the raw ring the measurement; a snapshot taken in the
    window carries what the guard set aside; the paper profile (Algorithm 1 as written)
    keeps the window as received."""
    Y = ar1(560, 3, 4)
    Y[300, 1] -= 40.0
    det, steps = run(Y[:301])
    spike = steps[300]
    assert spike.phase.value == "calibration"
    B, raw = det.context_view()[:, -1], det.raw_context_view()[:, -1]
    assert raw.tolist() == Y[300].tolist()
    assert B[1] == spike.y_hat[1] and B[[0, 2]].tolist() == Y[300, [0, 2]].tolist()
    back = StreamDetector.from_state(det.to_state())
    ar = ARForecaster()
    for y in Y[301:]:
        for d in (det, back):
            step_batch([(d, y)], ar)
    assert det.calibration_spikes == back.calibration_spikes == 1
    assert np.array_equal(det.sigma_hat, back.sigma_hat) and det.tau_s == back.tau_s
    paper, _ = run(Y[:301], profile="paper", T_c=400)
    assert np.array_equal(paper.context_view(), paper.raw_context_view())


def test_a_step_of_the_plant_in_the_window_is_taken_as_measured():
    """A level step of 30 sd in the window (the plant moving, not bad data): the onset is
    protected, and as the next sample holds the new level the guard puts the onset back
    into the buffer as measured, keeps the next sample's residual against the raw buffer's
    forecast (what the window would have held without the guard) and sets nothing aside,
    so the forecasts follow the new level and the stream goes online."""
    Y = ar1(700, 1, 5)
    Y[300:, 0] += 30.0
    det, steps = run(Y[:320])
    assert np.array_equal(det.context_view(), det.raw_context_view())
    # the window's residuals start at Y[51]: the next sample's residual in the window is
    # the one against the raw buffer's forecast (the engine's batch forecasts it too), not
    # the one against the forecast of the old level that the step returned
    assert det._cal_spikes == [] and det._cal_void == []
    _, raw = run(Y[:320], calibration_guard=False)
    r_window, r_protected, r_raw = det._r[301 - 51][0], steps[301].residual[0], raw[301].residual[0]
    assert abs(r_window - r_protected) > 5 and abs(r_window - r_raw) < 1e-6 * abs(r_raw)
    det, steps = run(Y)
    assert det.calibration_spikes == 0 and det.phase.value == "online"
    late = [abs(st.residual[0]) for st in steps[320:551]]
    assert max(late) < 6.0  # the forecasts are at the new level


def test_a_spike_before_the_guard_has_a_bound_is_judged_later():
    """A spike among the window's first 64 residuals (sample 70; the window starts at 52)
    came before the guard had a bound, and its echo raised the residuals after it: it is
    judged at the fit, against the residuals more than ``L`` after it, the ``L`` residuals
    made with it in the context are voided, and the thresholds are those of the clean
    window (without the guard the stream is blind: no step alarm in 3,449 online
    samples). A spike at the warmup's last sample is judged by its echo."""
    Y = ar1(4000, 1, 6)
    clean, _ = run(Y[:600])
    Y[70, 0] += 30.0
    off, off_steps = run(Y, calibration_guard=False)
    assert off.tau_s > 5 * clean.tau_s and step_rate(off_steps) == 0.0
    det, steps = run(Y)
    assert det.calibration_spikes == 1
    assert abs(det.tau_s / clean.tau_s - 1) < 0.1
    assert 0.001 < step_rate(steps) < 0.006
    # the warmup's last sample (50): it is no residual, and the forecast of the next got it
    # right by chance; its echo two samples on is the spike, whose measurement hardly
    # moved, so the residuals before it (the same context) are voided too: tau_s 25 and no
    # step alarm in 2,449 online samples before 2026-12-25
    Y = ar1(3000, 1, 2)
    clean, _ = run(Y[:600])
    Y[50, 0] += 30.0
    det, steps = run(Y)
    assert abs(det.tau_s / clean.tau_s - 1) < 0.1
    assert 0.001 < step_rate(steps) < 0.006


def test_a_frame_of_zeros_in_the_window_is_a_spike_of_the_whole_vector():
    """A dropout the historian wrote as zeros on all six channels, for one sample, two and
    eight: each channel only 10 sd out (below what one channel alone needs, 12.4 sd for
    six), the vector far out. Without the guard the window's covariance took the frame's
    common move and the step test ran at 0.04-0.06 % against its share of 0.25 %; with it
    the frame's samples are set aside (a burst of bad data: up to ``resync_after`` spikes,
    or a frame of one repeated value for up to ``L``; eight zeros had been taken as a
    step's onset, 0.02-0.04 %, until 2026-12-25) and the threshold is the clean window's;
    among the window's first 64 residuals too (the look-back had taken two or five zeros
    for a step's onset: 7-9 times the clean threshold, no step alarm). A burst of eight
    samples that move (a feed's own bursts) is still taken as measured."""
    for n0 in (1, 2, 8):
        Y = ar1(6000, 6, 7)
        clean, _ = run(Y[:600])
        Y[400 : 400 + n0] = 0.0
        off, off_steps = run(Y, calibration_guard=False)
        det, steps = run(Y)
        assert off.calibration_spikes == 0 and step_rate(off_steps) < 0.0012
        assert det.calibration_spikes == n0
        assert abs(det.tau_s / clean.tau_s - 1) < 0.1
        assert 0.0015 < step_rate(steps) < 0.006, step_rate(steps)
    for n0 in (2, 5):  # among the window's first 64 residuals: judged by the look-back
        Y = ar1(4000, 6, 7)
        clean, _ = run(Y[:600])
        Y[70 : 70 + n0] = 0.0  # a step's onset to the look-back until 2026-12-25: blind
        det, steps = run(Y)
        assert det.calibration_spikes == 1 and abs(det.tau_s / clean.tau_s - 1) < 0.1
        assert 0.0015 < step_rate(steps) < 0.006, step_rate(steps)
    Y = ar1(600, 6, 7)
    Y[400:408] -= 10.0 + np.random.default_rng(1).normal(size=(8, 6))  # moving, not a frame
    det, _ = run(Y)
    off, _ = run(Y, calibration_guard=False)
    assert det.calibration_spikes == 0 and abs(det.tau_s / off.tau_s - 1) < 1e-9
