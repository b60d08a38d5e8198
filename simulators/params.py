"""The paper's experiment parameters (Sec. IV), in one place.

Every number the simulators, :mod:`fmguard.simulators.reproduce`, the bus processes
(:mod:`fmguard.simulators.processes`) and ``fmguard demo`` use for the paper's two plants is
defined here once. Values the paper states are stored verbatim under the paper's symbols;
values that follow from them are computed from their definition, never copied as rounded
literals:

- tau_p = F^{-1}_{chi2(m)}(1 - alpha_p), the primary detector's Prop. 1 threshold;
- Delta alpha_p = 1 - F_{chi2(m, Delta tau_p)}(tau_p) - alpha_p, the increase in false-alarm
  rate that the paper's stealthy budget Delta tau_p buys (Theorem 1, eq. of Delta tau_p^*:
  Delta tau_p^* is the largest non-centrality lambda with
  1 - F_{chi2(m, lambda)}(tau_p) <= alpha_p + Delta alpha_p; the paper gives Delta tau_p and the
  attacks in :mod:`fmguard.simulators.attacks` take Delta alpha_p, so the round trip returns
  the paper's Delta tau_p).

>>> round(LTI.tau_p, 3), round(LTI.delta_alpha_p, 4), round(LTI.alarm_probability, 4)
(12.838, 0.0044, 0.0094)
>>> round(IEEE.tau_p, 3), round(IEEE.delta_alpha_p, 4), round(IEEE.alarm_probability, 4)
(65.247, 0.0092, 0.0102)
>>> LTI.detector.config()
{'L': 50, 'T_w': 51, 'T_c': 20, 'theta': 0.8, 'alpha_s': 0.005}

Time is 0-based as in :mod:`fmguard.simulators.reproduce`; the IEEE 14-bus attack times are the
paper's, which :mod:`reproduce` and :mod:`scenarios` shift by ``IEEE.offset`` = T_w + T_c.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

from scipy.stats import chi2, ncx2

__all__ = [
    "IEEE",
    "LTI",
    "BY_MODEL",
    "IEEE14Experiment",
    "LTIExperiment",
    "ReplayWindow",
    "SecondaryDetector",
    "StealthyWindow",
    "delta_alpha",
    "prop1_threshold",
]


def prop1_threshold(alpha: float, m: int) -> float:
    """Prop. 1: the chi-square threshold tau = F^{-1}_{chi2(m)}(1 - alpha) for FAR alpha.

    >>> round(prop1_threshold(0.005, 3), 3), round(prop1_threshold(0.005, 1), 3)
    (12.838, 7.879)
    """
    return float(chi2.ppf(1.0 - alpha, m))


def delta_alpha(delta_tau: float, alpha: float, m: int) -> float:
    """Theorem 1's budget in false-alarm terms: 1 - F_{chi2(m, Delta tau)}(tau) - alpha,
    with tau = :func:`prop1_threshold` (alpha, m).

    >>> round(delta_alpha(0.385, 0.005, 3), 6)
    0.004431
    """
    return float(ncx2.sf(prop1_threshold(alpha, m), m, delta_tau)) - alpha


@dataclass(frozen=True)
class SecondaryDetector:
    """Algorithm 1's parameters (Sec. III): context length L, warmup T_w, calibration T_c,
    buffer weight theta and false-alarm rate alpha_s (names as in
    :class:`fmguard.engine.DetectorConfig`)."""

    L: int
    T_w: int
    T_c: int
    theta: float
    alpha_s: float

    def config(self) -> dict[str, int | float]:
        """The fields as keyword arguments for :class:`fmguard.engine.DetectorConfig`."""
        return asdict(self)

    @property
    def online(self) -> int:
        """First 0-based sample with a statistic g_s: T_w + T_c."""
        return self.T_w + self.T_c


@dataclass(frozen=True)
class ReplayWindow:
    """Replay attack (eq. 6): y[kappa_0..kappa_1] recorded, replayed from k_a on."""

    kappa_0: int
    kappa_1: int
    k_a: int


@dataclass(frozen=True)
class StealthyWindow:
    """Stealthy attack (Theorems 1 and 2) on k_a .. T - 1, objective w' eps_p[T] at T (the
    paper's k_2 is T - 1)."""

    k_a: int
    T: int


@dataclass(frozen=True)
class _Experiment:
    """What both plants' experiments share (Sec. IV): output size m, primary FAR alpha_p,
    stealthy budget Delta tau_p, the secondary detector, the attack windows, run length N and
    number of trials."""

    m: int
    alpha_p: float
    delta_tau_p: float
    detector: SecondaryDetector
    replay: ReplayWindow
    stealthy: StealthyWindow
    N: int
    trials: int

    @cached_property
    def tau_p(self) -> float:
        """The primary detector's threshold (Prop. 1) for m and alpha_p."""
        return prop1_threshold(self.alpha_p, self.m)

    @cached_property
    def delta_alpha_p(self) -> float:
        """Delta alpha_p that Delta tau_p corresponds to (Theorem 1); see :func:`delta_alpha`."""
        return delta_alpha(self.delta_tau_p, self.alpha_p, self.m)

    @property
    def offset(self) -> int:
        """The shift of the paper's attack times at its own windows: none where they start
        after its detector is online (the mass-spring)."""
        return 0

    @property
    def alarm_probability(self) -> float:
        """P(g_p^a > tau_p) under the stealthy attack: alpha_p + Delta alpha_p."""
        return self.alpha_p + self.delta_alpha_p


@dataclass(frozen=True)
class LTIExperiment(_Experiment):
    """Sec. IV-A, mass-spring-damper with three sensors (and one, C = [1 0], for the
    mitigation and adaptive experiments).

    w: the stealthy attack's weighting vector; adaptive_trials and spsa_iterations: the
    adaptive SPSA attacker (Sec. IV-A, N = 10 trials, 20 iterations); mitigation_bias: our
    addition, a constant offset from the stealthy k_a on (10 sigma of the sensor noise)."""

    w: tuple[float, ...]
    adaptive_trials: int
    spsa_iterations: int
    mitigation_bias: float


@dataclass(frozen=True)
class IEEE14Experiment(_Experiment):
    """Sec. IV-B, IEEE 14-bus grid: forward Euler with step dt, y in R^34 (14 bus frequencies
    with noise sigma_omega, 20 line flows with noise sigma_f).

    w_state: the state index of omega_2 (after the 13 relative angles), the stealthy attack's
    target (Fig. 3)."""

    dt: float
    sigma_omega: float
    sigma_f: float
    w_state: int

    @property
    def offset(self) -> int:
        """The shift of the paper's attack times to T_w + T_c: its replay (k_a = 71) and
        stealthy (k_a = 111) attacks start before its own detector could be online, which
        Algorithm 1 does not allow (see :mod:`fmguard.simulators.reproduce`)."""
        return self.detector.online


#: Sec. IV-A: alpha_p = 0.5 %, Delta tau_p = 0.385, L = 50, T_w = 51, T_c = 20, theta = 0.8,
#: replay of [50, 70] from k_a = 71, stealthy attack on k = 81..100, 20 trials.
LTI = LTIExperiment(
    m=3,
    alpha_p=0.005,
    delta_tau_p=0.385,
    detector=SecondaryDetector(L=50, T_w=51, T_c=20, theta=0.8, alpha_s=0.005),
    replay=ReplayWindow(kappa_0=50, kappa_1=70, k_a=71),
    stealthy=StealthyWindow(k_a=81, T=101),
    N=150,
    trials=20,
    w=(1.0, 0.0),
    adaptive_trials=10,
    spsa_iterations=20,
    mitigation_bias=0.1,
)

#: Sec. IV-B: alpha_p = 0.1 %, Delta tau_p = 5.87, L = 100, T_w = 110, T_c = 200, theta = 1,
#: replay of [60, 70] from 71, stealthy attack on k = 111..161, 10 trials, dt = 0.02 s,
#: sigma_omega = 0.035, sigma_f = 0.050.
IEEE = IEEE14Experiment(
    m=34,
    alpha_p=0.001,
    delta_tau_p=5.87,
    detector=SecondaryDetector(L=100, T_w=110, T_c=200, theta=1.0, alpha_s=0.001),
    replay=ReplayWindow(kappa_0=60, kappa_1=70, k_a=71),
    stealthy=StealthyWindow(k_a=111, T=162),
    N=520,
    trials=10,
    dt=0.02,
    sigma_omega=0.035,
    sigma_f=0.050,
    w_state=13 + 1,
)

#: the bus processes' model names (``--model``) to their experiment
BY_MODEL: dict[str, LTIExperiment | IEEE14Experiment] = {"mass-spring": LTI, "ieee14": IEEE}
