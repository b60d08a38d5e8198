"""Attacks on the measurement channel: each maps the true y[k] to the corrupted y~[k] (eq. 5).

Every attack has ``apply(k, y) -> y_tilde`` (``k`` the 0-based step, ``y`` of shape [m] or a
batch [B, m]) and leaves ``y`` untouched before its start ``k_a``.
"""

from .bias import BiasAttack
from .replay import ReplayAttack
from .stealthy_ekf import StealthyEKFAttack
from .stealthy_lti import StealthyLTIAttack, attack_budget, budget_alarm_probability

__all__ = [
    "BiasAttack",
    "ReplayAttack",
    "StealthyEKFAttack",
    "StealthyLTIAttack",
    "attack_budget",
    "budget_alarm_probability",
]
