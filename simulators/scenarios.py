"""One trial of a paper scenario as streaming parts, for processes that step it live.

>>> s = build("lti-stealthy", seed=0)
>>> for k in range(s.N):
...     y = s.plant.step()                      # true y[k]
...     y_tilde = s.attack.apply(k, y)          # corrupted y~[k]
...     x_hat, z_p, g_p = s.primary.update(y_tilde)
>>> s.detector["T_w"], s.attack_window
(51, (81, 101))

Same parameters as :mod:`fmguard.simulators.reproduce`: :mod:`fmguard.simulators.params`
(paper, Sec. IV). Names: the reproduce
scenarios except ``lti-adaptive`` (its attacker plans offline with query access), plus
``lti-nominal``, ``lti-bias``, ``ieee14-nominal`` and ``ieee14-bias`` (a constant offset of
``bias`` on every channel from k_a on, for demos). ``lti-mitigation`` is the single-sensor
Theorem 1 attack (the operator's process chooses whether to feed the observer the estimate).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .attacks import BiasAttack, ReplayAttack, StealthyEKFAttack, StealthyLTIAttack
from .base import SimulatorError
from .ekf import ekf_for
from .ieee14 import IEEE14
from .lti import MassSpring
from .observer import LuenbergerObserver
from .params import IEEE, LTI

NAMES = (
    "lti-nominal",
    "lti-replay",
    "lti-stealthy",
    "lti-mitigation",
    "lti-bias",
    "ieee14-nominal",
    "ieee14-replay",
    "ieee14-stealthy",
    "ieee14-bias",
)


class NoAttack:
    """y~[k] = y[k]."""

    k_a = None

    def active(self, k: int) -> bool:
        return False

    def apply(self, k: int, y) -> np.ndarray:
        return np.asarray(y, dtype=np.float64)


@dataclass
class Scenario:
    """Streaming parts of one trial: ``plant.step()``, ``attack.apply(k, y)``,
    ``primary.update(y_tilde)`` and the secondary detector's configuration (for
    :class:`fmguard.engine.DetectorConfig`, ``m`` included)."""

    name: str
    plant: Any
    primary: Any
    attack: Any
    detector: dict
    N: int
    attack_window: tuple[int, int] | None
    signal_channel: int


def build(name: str, seed: int = 0, bias: float | None = None) -> Scenario:
    """Build scenario ``name`` for one trial with noise seed ``seed``."""
    if name not in NAMES:
        raise SimulatorError(f"unknown scenario {name!r}; choose one of {', '.join(NAMES)}")
    if name.startswith("lti"):
        plant = MassSpring(C="single" if name == "lti-mitigation" else "three", seed=seed)
        primary = LuenbergerObserver(plant.A, plant.C, Sigma_v=plant.Sigma_v, alpha_p=LTI.alpha_p)
        N, det, channel = LTI.N, dict(LTI.detector.config(), m=plant.noutputs), 0
        if name == "lti-replay":
            r = LTI.replay
            attack = ReplayAttack(r.kappa_0, r.kappa_1, r.k_a)
            window = (attack.k_a, N)
        elif name in ("lti-stealthy", "lti-mitigation"):
            st = LTI.stealthy
            attack = StealthyLTIAttack.from_observer(
                primary,
                delta_alpha_p=LTI.delta_alpha_p,
                w=LTI.w,
                k_a=st.k_a,
                T=st.T,
            )
            window = (attack.k_a, attack.T)
        elif name == "lti-bias":
            attack = BiasAttack(0.1 if bias is None else bias, k_a=LTI.stealthy.k_a)
            window = (attack.k_a, N)
        else:
            attack, window = NoAttack(), None
    else:
        plant = IEEE14(seed=seed)
        primary = ekf_for(plant, alpha_p=IEEE.alpha_p)
        N, det, o = IEEE.N, dict(IEEE.detector.config(), m=plant.noutputs), IEEE.offset
        channel = IEEE.w_state - 13
        if name == "ieee14-replay":
            r = IEEE.replay
            attack = ReplayAttack(r.kappa_0 + o, r.kappa_1 + o, r.k_a + o)
            window = (attack.k_a, N)
        elif name == "ieee14-stealthy":
            st = IEEE.stealthy
            w = np.zeros(plant.nstates)
            w[IEEE.w_state] = 1.0
            # the attacker's EKF copies start as the operator's filter does
            attack = StealthyEKFAttack(
                ekf_for(IEEE14(), alpha_p=IEEE.alpha_p),
                delta_alpha_p=IEEE.delta_alpha_p,
                w=w,
                k_a=st.k_a + o,
                T=st.T + o,
            )
            window = (attack.k_a, attack.T)
        elif name == "ieee14-bias":
            attack = BiasAttack(0.2 if bias is None else bias, k_a=IEEE.stealthy.k_a + o)
            window = (attack.k_a, N)
        else:
            attack, window = NoAttack(), None
    return Scenario(name, plant, primary, attack, det, N, window, channel)
