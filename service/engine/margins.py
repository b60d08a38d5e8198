"""How near each test of a stream is to its alarm: its newest statistic over its threshold.

After an online step, :func:`margins` gives each running test's statistic divided by the
threshold the test applies (with its local scale and online correction), so a margin above
1 is where that test fires::

    step     g_s / (tau_s s c)            (Step.g_s / Step.tau_s; Algorithm 1's line 11)
    cusum    S_up / (h_up c_up)           (fmguard.engine.sequential)
    lower    S_low / (h_low c_low)
    horizon  g_h / (tau_h s_h c_h)        (fmguard.engine.horizon)
    replay   longest near-match run / W   (fmguard.engine.replay)

The corrections' factors are read after the step has folded its outcome in, so a margin may
differ from the decision by one step's move of a correction (``eta alpha``, about 1e-5
relative, or the jump when a run of alarms ends), and the horizon test reports its statistic
also while it is quiet after a one-step alarm. :func:`overall_margin` reconciles the largest
margin with the step's decision (``> 1`` exactly when the step alarmed), which is what the
adaptive attacker of :mod:`fmguard.simulators.attacks.adaptive` queries when it adapts to
every test (``fmguard reproduce lti-adaptive``) instead of ``g_s`` alone.

Tests without a margin here (``subspace``, ``parity``, ``constant``: opt-in or set-aside
channels) still count in :func:`overall_margin` through the decision.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .adaptive import factor

if TYPE_CHECKING:
    from .detector import Step, StreamDetector

#: just above 1: the margin reported for a step that alarmed with every known margin <= 1
ABOVE = 1.0 + 1e-9


def margins(det: StreamDetector, g_s: float | None, threshold: float | None) -> dict[str, float]:
    """Each running test's newest statistic over its threshold (module docstring), from the
    newest step's ``g_s`` and the threshold it was tested against (``Step.g_s``,
    ``Step.tau_s``); empty before the detector is online or without a statistic."""
    if g_s is None or threshold is None or not threshold > 0 or det.phase != "online":
        return {}
    out = {"step": g_s / threshold}
    on = det._on
    if on is None:  # Algorithm 1 as written: the per-step test only
        return out
    if "step" not in det.config.test_names:  # g_s feeds the CUSUMs, but does not alarm
        del out["step"]
    if on.cusum is not None:
        cu = on.cusum
        if cu.h_up < float("inf"):
            out["cusum"] = cu.up / (cu.h_up * factor(on.adaptive_cusum))
        if cu.h_low < float("inf"):
            out["lower"] = cu.low / (cu.h_low * factor(on.adaptive_lower))
    hz = on.horizon
    if hz is not None and hz.g is not None:
        s = 1.0 if hz.scale is None else hz.scale.s
        out["horizon"] = hz.g / (hz.tau * s * factor(hz.adaptive))
    if on.replay is not None:
        out["replay"] = on.replay.run / on.replay.W
    return out


def overall_margin(det: StreamDetector, step: Step) -> float:
    """The largest of :func:`margins`, made to agree with the step's decision: above 1
    (at least :data:`ABOVE`) where the step alarmed, at most 1 where it did not; 0 for a
    step without a statistic that did not alarm."""
    m = max(margins(det, step.g_s, step.tau_s).values(), default=0.0)
    return max(m, ABOVE) if step.alarm else min(m, 1.0)
