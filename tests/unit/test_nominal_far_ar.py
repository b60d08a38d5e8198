"""The whole loop with ``ar`` on nominal data keeps its false-alarm rate (no lock-in).

With the protected buffer, a false alarm writes forecasts into every channel's context; a
forecaster whose self-fed forecasts drift then keeps the stream alarming. Measured before the
``ar`` stabilisation was right: 15-68 % online alarm rate on this workload; now 0.3 %.
"""

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector, step_batch
from fmguard.forecasters.ar import ARForecaster


def test_34_noisy_sinusoids_keep_their_far():
    S, m, steps = 3, 34, 700
    rng = np.random.default_rng(1)
    freqs = rng.uniform(0.01, 0.2, size=(S, m))
    phases = rng.uniform(0, 2 * np.pi, size=(S, m))
    scale = rng.uniform(0.5, 2.0, size=(S, m))
    cfg = DetectorConfig(
        profile="paper", m=m, L=50, T_w=51, T_c=102, alpha_s=0.005
    )  # the service defaults
    dets = [StreamDetector(cfg) for _ in range(S)]
    ar = ARForecaster()
    alarms = online = 0
    for k in range(steps):
        y = scale * np.sin(freqs * k + phases) + rng.normal(0, 0.02, (S, m))
        for s in step_batch([(d, y[i]) for i, d in enumerate(dets)], ar):
            if s.g_s is not None:
                online += 1
                alarms += s.alarm
    assert online == S * (steps - 153)
    assert alarms / online < 0.02  # nominal 0.5 %; a lock-in gives 15-68 %
