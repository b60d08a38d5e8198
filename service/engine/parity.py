"""Cross-channel parity: constraints between channels, learned online over minutes.

TimesFM and ``ar`` forecast each channel alone (the paper names this as TimesFM's limit),
and a per-channel forecaster absorbs a bias on a few channels within a few steps: the
onset is one large residual, then the forecast follows the new level. What a bias breaks
that a level change of the plant does not is a *constraint between channels*. On a power
grid the 20 line flows are functions of 13 angle differences, ``F_l = B_l sin(p_i - p_j)``,
so Kirchhoff's voltage law ties them around each of the ``20 - 13 = 7`` loops of the IEEE
14-bus network, whatever the loads do. This module learns such constraints from the
measurements alone and tests the measurement against them (the parity space of
model-based fault detection, Chow and Willsky 1984, without the model).

**Learning** (``learn`` non-alarmed samples after calibration, :class:`ParityLearner`). A
direction ``v`` is a constraint when the measurement moves along it no more than sensor
noise explains, *at the time scale of the test*: the variance of ``W``-sample block means
along ``v``, times ``W``, against half the variance of one-step differences (the white
noise level) along ``v``. The directions are the generalised eigenvectors of

    C_W v = w D v,    C_W = W cov(block means),    D = cov(y[k] - y[k-1]) / 2,

with ``w < ratio`` (1.5): a white direction has ``w = 1``; one the plant drives has ``w >> 1``.
Why over minutes and at the test's time scale (measured on the plant outputs alone, no
forecaster): over a 680-sample calibration window 30 of 34 directions of the realistic grid
look white and then drift by 1-2.6 noise sd within minutes (the reason the calibration-window
:mod:`.subspace` tests are not in the default set), and the one-step ratio (``cov(y)`` against
``D``) keeps slowly moving directions that a window average then shows (on
``ieee14-realistic``: 23 directions, a 50-sample windowed chi-square on them had mean 74 where
23 is due, and exceeded its 1e-4 quantile on 60 % of the hour); learned over ``learn`` = 15,000
samples (5 minutes at 50 Hz) at ``W`` = 50, ``ieee14-pmu`` keeps exactly its 7 loops (``w``
0.7-1.1, the next 1.6 and 4.2) and ``ieee14-realistic`` (the paper's sensor noise) 15-16
directions, and the test below holds its share over the following hour. Shorter is not enough:
a windowed statistic on directions learned from 6,000 samples ran at 5-98x its rate in the same
hours. Sufficient statistics only (three ``m x m`` sums), so learning costs no sample storage.

**Check** (the next ``check`` = ``learn / 4`` non-alarmed samples, since 2026-12-25). The
directions with the smallest ratios of a sample pencil are biased low: for ``m`` channels and
``nb`` blocks, white directions alone spread over about ``(1 +- sqrt(m / nb))^2``
(Marchenko-Pastur: 0.33-2.0 for 54 channels and 300 blocks), so the ``w < ratio`` cut also
takes directions the plant moves that the learning window happened to show quiet, or did not
excite. The learned subspace is therefore checked on samples it was not chosen on: the
check's own pencil within it (``C_W v = w D v`` of ``P' y``) and, step-down, its largest
ratio dropped while that exceeds the larger of ``ratio`` and the 0.99 quantile of the
largest ratio of as many white directions (:func:`largest_white_ratio`, Tracy-Widom); a
white subspace loses a direction with probability ``CHECK_P`` = 1 %. The check's
eigenvectors are the directions then tested, ``mu`` starts at their check mean, and status
says how many were dropped (``testing q=29 (1 dropped by the check)``). Measured on
``ieee14-machines`` (the AC network with machine, exciter and governor dynamics, 54
channels; attack-free, 20 minutes, seed 13500, in the detector with ``ar``): without the
check, learning kept 29 directions with ``w`` 0.49-1.48 whose ratios on the samples after
were 1.0-10 in the learned basis; their mean drifted with the operating point (the AC
network's constraints are linear only near one) by up to 3.8 noise sd, and the test alarmed
on 1,669 steps in runs of hundreds, from minute 8. With it, it tested 27 directions, their
mean stayed within 1.2 noise sd while the mean load went from 0.76 to 1.19 of case14's, and
in its 7.4 minutes of testing (until a low-rate recalibration, which then still restarted its
learning) there was no parity alarm. At the hour, what is left on that plant is its load
steps (``experiments/parity-check-2026-12-25.md``).

**Test.** ``Q = ||P' (y - mu)||^2`` on the ``q`` directions (``P' D P = I``), ``mu`` their
mean, tracked on samples no test alarmed on (half-life ``halflife``, default 3,000 steps).
``Q`` is memoryless, so the buffer policy cannot absorb what it sees, but a single ``Q`` is
dominated by the bad-data spikes of a real feed; so the test is an upper CUSUM on the normal
scores of ``Q`` (:mod:`.sequential`) against the ``validate`` = ``learn / 2`` scores that
follow learning (out-of-sample: the directions are fixed before they are scored), with the
long-run variance correction for their serial correlation and the online correction of
:mod:`.adaptive` on its threshold. ``mu`` is frozen while any test alarms, so a bias stays
visible for as long as it lasts; the CUSUM's sum is held at twice its threshold, so once a
violation ends the test is back within about ``2 h c / kappa`` steps (``h`` = 8.2 at 1.5e-4:
33 steps at ``c = 1``).

**Settle** (``settle`` = 100 steps, since 2026-12-25). The constraints are quasi-static: on
an AC grid with machine dynamics a load step moves the operating point at once and the
machines swing for a second or two after it, and over that transient the learned directions
carry a sustained moderate excess (traced on ``ieee14-machines`` over an hour at seed 31501:
868 parity alarms in 22 clusters, every large one 5-20 steps after a ``level_shift`` event,
818 of them within 100 steps of one; 4.2x ``alpha_s`` over two hours). Nothing at the onset
tells a load step from a bias: both break the constraints at once (20 minutes at seed 13500:
at 9 of the 15 level shifts while testing, the normal scores of the alarm run and the resync
sample summed above their 0.99 quantile under noise; at all 7 one-sample runs, 4.2-7.1 where
it is 3.6). What does is what remains once the plant has settled. So when a forecast test's
alarm run begins (``step``, ``cusum`` or ``horizon`` fires after a step without alarm: a
jump or a sustained shift in the forecast residuals) the test is frozen for ``settle`` steps
from that sample on: no score enters its CUSUM, its threshold correction or its mean, and it
raises no alarm (event ``parity_settle``). The freeze is provisional: where the run ends on
no level change (a false alarm, a spike) it ends with it; where it ends on a ``level_shift``
it runs ``settle`` steps from there (event ``parity_settle`` again). After it, a bias is
flagged as before, and a settled load step is not. What an attacker can make of it is
bounded twice. No settle begins while this test has alarmed on half or more of its recent
scored steps (``SETTLE_BUSY``, an EWMA over about ``settle`` of them: a violation it is
flagging is no transient to wait out, so a sustained attack it has flagged is not frozen
again). And a token bucket: a testing step earns one step of credit, a frozen step costs
``SETTLE_COST`` = 10, and the bucket holds ``SETTLE_BURST`` = 3 settles' worth, so onsets
chained to keep the test frozen get at most 3 settles' worth at once and ``1 / SETTLE_COST``
of the steps in the long run (status counts the settles, and those refused for want of
credit). Freezing a test only removes alarms, so its rate guarantee below is unchanged.
Leakage, stated: an attack whose onset a forecast test reports (that alarm is the detection)
is flagged by this test up to ``settle`` steps later than without; one that trips no
forecast test, as the evaluation's bias on three coupled flows, is flagged at once;
``settle`` is a plant constant (a grid's electromechanical modes settle in 1-3 s; 100 steps
is 2 s at 50 Hz).

The learned state (the sums while learning; the directions, scores and CUSUM after) is in the
detector's snapshots, so a restart keeps it; a recalibration (``POST .../recalibrate``, or a
set-aside channel that moves) starts the learning over, on the new calibration's active
channels; the detector's automatic recalibration of a window louder than what followed
(:mod:`.detector`, module doc 9.) carries the test over when the active channels stay the
same (its constraints are between the measurements, not in the residual covariance).

Guarantee, stated: at most the test's share of ``alpha_s`` per step for scores exchangeable
with the validation scores (the CUSUM's exact law), and on any sequence the rate bound of
:mod:`.adaptive` while its correction is below its cap.

Leakage and cost, stated (measured on one hour per plant, ``alpha_s`` 0.001 and 0.005):

* An attacker slower than the tracking of ``mu`` (a bias grown over many half-lives, i.e.
  minutes) is absorbed; a bias or a ramp of the evaluation's sizes (``fmguard evaluate``,
  forecaster ``ar``, the grids) is flagged on 99.7-100 % of its steps, 4-17 steps after its
  onset (the ramp, 0.5 noise sd/s: 287-318 steps, about 6 s). Over the hours its own alarms
  ran at 0.4-1.7x its share.
* A direction that is quiet only because the learning window did not excite it is no
  constraint: on the thermal and tank plants (setpoint changes, no algebraic coupling) the
  first excitation puts the test in alarm for as long as it lasts, and because its alarms
  protect the buffer, the forecast-based tests follow (without the guard below, one hour:
  70 % of the thermal plant's steps in alarm, 45 % of the tank's). The test is therefore
  **opt-in** (``tests=(..., "parity")``): for plants with algebraic constraints between
  channels (grids and other networks with conservation laws), not for every feed.
* The run guard, for a plant whose constraints are uncertain (``max_run``; 0, the default,
  keeps a constraint for good: a grid's loops are physics): an alarm run of ``max_run``
  steps is taken as a change of the plant, not an attack. The test goes back to learning for
  ``learn`` more samples *on top of the sums learned so far* (event ``parity_relearn``), so
  the directions are chosen again from data that span both regimes: a direction the change
  moved has block means that differ across it and leaves the set, a true constraint stays;
  with none left the test is off and says why. Leakage, stated: a bias that lasts longer than
  ``max_run`` is flagged for ``max_run`` steps and is then learned as part of the plant (the
  event says so). Measured over an hour (``fmguard evaluate --detector parity``): at
  ``max_run = 3000`` the tank, thermal and water plants ran at 17.9x, 35.6x and 20.8x
  ``alpha_s`` (one or two runs of 3,000, quiet after), at 250 at 2.6x, 5.0x and 6.2x; the
  water network (mass balance at its junctions, and a pump whose switches break the
  directions that held only in one pump state) ran at 49.7 % over 20 minutes without the
  guard. It bounds a misapplied test; it does not make one harmless.
"""

from __future__ import annotations

from array import array
from typing import Any

import numpy as np
import scipy.linalg

from .adaptive import AdaptiveThreshold, factor
from .sequential import Cusum, NormalScores, long_run_factor

#: samples averaged per block in learning (1 s at 50 Hz)
WINDOW = 50
#: non-alarmed samples learned from (5 minutes at 50 Hz)
LEARN = 15000
#: largest block-to-noise variance ratio of a constraint direction
RATIO = 1.5
#: half-life (steps) of the tracking of the directions' mean
HALFLIFE = 3000.0
#: a constraint is quiet *while the plant moves*: some direction must move at least this much
MOVING = 4.0
#: the run guard: an alarm run this long sends the test back to learning (0: never, the
#: default: a grid's loops are physics, and a bias must stay visible for as long as it lasts)
MAX_RUN = 0
#: steps a level change's transient may take to settle, the test frozen over them (0: off)
SETTLE = 100
#: a frozen step costs this many testing steps of credit (token bucket): settles cover at
#: most ``1 / SETTLE_COST`` of the testing steps in the long run, besides the bucket's size
SETTLE_COST = 10
#: and at most this many settles in a burst (the bucket's size, in settles)
SETTLE_BURST = 3
#: no settle while the test alarmed on this share of its recent scored steps or more
SETTLE_BUSY = 0.5
#: a white subspace loses a direction to the out-of-sample check with this probability
CHECK_P = 0.01
#: the Tracy-Widom (beta = 1) distribution's 1 - CHECK_P quantile
TW1_99 = 2.0234
#: fewest blocks per channel for a usable block covariance
MIN_BLOCKS_PER_CHANNEL = 4


def phase_lengths(learn: int) -> tuple[int, int]:
    """The check's and the validation's lengths for ``learn`` learning samples: ``learn / 4``
    and ``learn / 2`` (at least one each). The test starts testing ``learn`` plus both
    non-alarmed samples after calibration, at the earliest."""
    return max(learn // 4, 1), max(learn // 2, 1)


def largest_white_ratio(r: int, dof: int) -> float:
    """The ``1 - CHECK_P`` (0.99) quantile of the largest block-to-noise ratio of ``r``
    white directions estimated from ``dof + 1`` blocks: the largest eigenvalue of a white
    Wishart ``W_r(dof, I) / dof``, by Johnstone's Tracy-Widom approximation (Ann. Statist.
    29, 2001, with his ``- 1/2`` corrections): centre ``(sqrt(n) + sqrt(p))^2`` and scale
    ``sqrt(centre) (1 / sqrt(n) + 1 / sqrt(p))^(1/3)`` for ``n = dof - 1/2``, ``p = r - 1/2``,
    and the TW1 0.99 quantile 2.0234. Checked by Monte Carlo (4,000 draws for ``r`` of 1-54
    and 29-74 degrees of freedom): exceeded with probability 0.65-1.15 % where 1 % is
    stated; ``test_largest_white_ratio_is_the_stated_quantile`` keeps four of them."""
    n, p = dof - 0.5, max(r - 0.5, 0.5)
    centre = (np.sqrt(n) + np.sqrt(p)) ** 2
    scale = np.sqrt(centre) * (1.0 / np.sqrt(n) + 1.0 / np.sqrt(p)) ** (1.0 / 3.0)
    return float((centre + TW1_99 * scale) / dof)


class ParityLearner:
    """Sufficient statistics of the measurements for the constraint directions (module doc).

    ``add`` a sample no test alarmed on; ``gap`` where one did (it breaks the differences and
    the current block, so an alarmed sample never enters either).

    >>> rng = np.random.default_rng(0)
    >>> walk = np.cumsum(rng.normal(size=(4000, 2)), axis=0)       # two moving channels
    >>> y = np.c_[walk, walk.sum(axis=1)] + 0.1 * rng.normal(size=(4000, 3))  # y3 = y1 + y2
    >>> learner = ParityLearner(3, window=50)
    >>> for row in y:
    ...     learner.add(row)
    >>> P, w, mu, w_max = learner.directions(1.5)
    >>> P.shape, bool(w[0] < 1.5)
    ((3, 1), True)
    >>> np.round(P[:, 0] / P[2, 0], 2)                              # the constraint y1 + y2 - y3
    array([-1., -1.,  1.])
    """

    def __init__(self, m: int, window: int = WINDOW) -> None:
        self.m = int(m)
        self.W = int(window)
        self.n = 0
        self.nd = 0
        self.sd = np.zeros(m)  # sum of first differences
        self.sdd = np.zeros((m, m))  # sum of their outer products
        self.nb = 0
        self.sb = np.zeros(m)  # sum of block means
        self.sbb = np.zeros((m, m))
        self.block = np.zeros(m)
        self.block_n = 0
        self.last: np.ndarray | None = None

    def add(self, y: np.ndarray) -> None:
        if self.last is not None:
            d = y - self.last
            self.sd += d
            self.sdd += np.outer(d, d)
            self.nd += 1
        self.last = y.copy()
        self.n += 1
        self.block += y
        self.block_n += 1
        if self.block_n == self.W:
            b = self.block / self.W
            self.sb += b
            self.sbb += np.outer(b, b)
            self.nb += 1
            self.block[:] = 0.0
            self.block_n = 0

    def gap(self) -> None:
        self.last = None
        self.block[:] = 0.0
        self.block_n = 0

    def state(self, arr) -> dict[str, Any]:
        """JSON-able sums (``arr`` encodes an array)."""
        return {
            "n": self.n, "nd": self.nd, "nb": self.nb, "block_n": self.block_n,
            "sd": arr(self.sd), "sdd": arr(self.sdd), "sb": arr(self.sb), "sbb": arr(self.sbb),
            "block": arr(self.block), "last": arr(self.last),
        }  # fmt: skip

    @classmethod
    def from_state(cls, m: int, window: int, d: dict[str, Any], load) -> ParityLearner:
        """The learner of :meth:`state` (``load`` decodes an array)."""
        ln = cls(m, window)
        ln.n, ln.nd, ln.nb, ln.block_n = (int(d[k]) for k in ("n", "nd", "nb", "block_n"))
        ln.sd, ln.sdd, ln.sb, ln.sbb = (load(d[k]) for k in ("sd", "sdd", "sb", "sbb"))
        ln.block = load(d["block"])
        ln.last = None if d["last"] is None else load(d["last"])
        return ln

    def pencil(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(C_W, D, mean)`` of the module docstring from the sums (``nd, nb >= 2``): the
        block-mean covariance times ``W``, half the difference covariance, the mean."""
        mean_d = self.sd / self.nd
        D = (self.sdd / self.nd - np.outer(mean_d, mean_d)) / 2.0
        mean_b = self.sb / self.nb
        C = self.W * (self.sbb - self.nb * np.outer(mean_b, mean_b)) / (self.nb - 1)
        # a channel that never moves (or moves in lockstep with another) makes D singular:
        # a small ridge keeps the pencil definite and such a direction's ratio finite
        D = D + (1e-9 * np.trace(D) / self.m + 1e-300) * np.eye(self.m)
        return C, D, mean_b

    def directions(self, ratio: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(P [m, q], w [q], mu [q], w_max)``: the constraint directions scaled so that
        ``P' D P = I``, their ratios ``w``, the mean of ``P' y``, and the largest ratio of
        any direction (how far the plant moved beyond noise); ``q`` may be 0."""
        if self.nd < 2 or self.nb < 2:
            return np.zeros((self.m, 0)), np.zeros(0), np.zeros(0), 0.0
        C, D, mean_b = self.pencil()
        w, V = scipy.linalg.eigh(C, D)
        keep = w < ratio
        P = np.ascontiguousarray(V[:, keep])
        return P, w[keep], mean_b @ P, float(w[-1])


class Parity:
    """The parity test of the module docstring, for one stream; :meth:`update` per step.

    Phases: ``learning`` (``learn`` non-alarmed samples), ``checking`` (``check``
    non-alarmed samples: the learned subspace re-fitted and pruned out of sample),
    ``validating`` (``validate``
    samples scored, out of sample), ``testing``; or ``off`` with :attr:`why`.
    """

    def __init__(
        self,
        m: int,
        alpha: float,
        kappa: float = 0.5,
        *,
        learn: int = LEARN,
        window: int = WINDOW,
        ratio: float = RATIO,
        halflife: float = HALFLIFE,
        adapt_rate: float = 0.0,
        adapt_max: float = 4.0,
        adapt_run: int = 5,
        max_run: int = MAX_RUN,
        settle: int = SETTLE,
    ) -> None:
        self.m = int(m)
        self.alpha = float(alpha)
        self.kappa = float(kappa)
        self.learn = int(learn)
        self.check, self.validate = phase_lengths(self.learn)
        self.window = int(window)
        self.ratio = float(ratio)
        self.lam = 1.0 - 2.0 ** (-1.0 / halflife) if halflife > 0 else 0.0
        self.adapt = (float(adapt_rate), float(adapt_max), int(adapt_run))
        self.max_run = int(max_run)
        self.settle = int(settle)
        self.hold = 0  # steps of a settle left: the test is frozen (:meth:`settle_now`)
        self.committed = False  # the freeze follows a level change (:meth:`settle_commit`)
        #: the share of its recent scored steps this test alarmed on (an EWMA over about
        #: ``settle`` of them): no settle at ``SETTLE_BUSY`` or more (a violation it is
        #: flagging is no transient to wait out)
        self.busy = 0.0
        self._busy_lam = 1.0 / max(self.settle, 1)
        #: the settles' token bucket: a testing step earns one, a frozen step costs
        #: ``SETTLE_COST``, at most ``SETTLE_BURST`` settles' worth; full at first
        self.cost = SETTLE_COST * self.settle
        self.credit = SETTLE_BURST * self.cost
        self.settles = 0  # settles granted while testing
        self.refused = 0  # settles asked for while testing that found the bucket short
        self.run = 0  # the current alarm run while testing
        self.relearns = 0  # times the run guard sent the test back to learning
        self.dropped = 0  # learned directions the out-of-sample check dropped
        self.phase = "learning"
        self.why: str | None = None
        #: the learning sums, kept after learning: a relearn adds to them (run guard)
        self.learner = ParityLearner(m, window)
        self.learn_until = self.learn  # learner.n at which learning ends
        self.P = np.zeros((m, 0))
        self.w = np.zeros(0)
        self.mu = np.zeros(0)
        #: the learned directions' sums over the check samples (out of sample)
        self.checker: ParityLearner | None = None
        self._val = array("d")  # validation scores, packed
        self.scores: NormalScores | None = None
        self.cusum: Cusum | None = None
        self.adaptive: AdaptiveThreshold | None = None

    @property
    def q(self) -> int:
        return int(self.P.shape[1])

    @property
    def progress(self) -> str:
        """What the test is doing, for status: learning/validating progress, q, or why off."""
        if self.phase == "learning":
            done = self.learner.n - (self.learn_until - self.learn)
            again = f" (relearn {self.relearns})" if self.relearns else ""
            return f"learning {done} of {self.learn} samples{again}"
        if self.phase == "checking":
            n = 0 if self.checker is None else self.checker.n
            return f"checking {n} of {self.check} samples (q={self.q})"
        if self.phase == "validating":
            return f"validating {len(self._val)} of {self.validate} samples (q={self.q})"
        if self.phase == "off":
            return f"off: {self.why}"
        dropped = f" ({self.dropped} dropped by the check)" if self.dropped else ""
        again = f" (relearn {self.relearns})" if self.relearns else ""
        settled = ""
        if self.settles or self.refused:
            refused = f", {self.refused} refused" if self.refused else ""
            settled = f" ({self.settles} settles{refused})"
        return f"testing q={self.q}{dropped}{again}{settled}"

    @property
    def c(self) -> float:
        return factor(self.adaptive)

    def settle_now(self) -> bool:
        """A forecast test's alarm run begins (the detector's ``step``, ``cusum`` or
        ``horizon`` test fired after a step without alarm): freeze the test for ``settle``
        steps from this one, provisionally (module docstring, *Settle*), where it is not
        frozen already, it has alarmed on less than ``SETTLE_BUSY`` of its recent scored
        steps, and the token bucket holds a whole settle's cost. Only while testing.
        Returns whether it was granted."""
        return not self.hold and self._freeze(committed=False)

    def settle_commit(self) -> bool:
        """The run ended on a level change of the plant (the detector's ``level_shift``):
        its transient follows, so the freeze runs ``settle`` steps from here and is no
        longer provisional, where the bucket holds the steps it adds (and, where no freeze
        is under way, as :meth:`settle_now` allows one). Returns whether a settle was
        started or extended."""
        return self._freeze(committed=True)

    def _freeze(self, committed: bool) -> bool:
        """Freeze for ``settle`` steps from here, where :meth:`settle_now` and
        :meth:`settle_commit` allow it: while testing, not busy unless a freeze is under
        way (extending it), and with the credit for the steps it adds."""
        fresh = not self.hold
        if self.settle <= 0 or self.phase != "testing" or (fresh and self.busy >= SETTLE_BUSY):
            return False
        if self.credit < SETTLE_COST * (self.settle - self.hold):
            self.refused += 1
            return False
        self.settles += fresh
        self.hold, self.committed = self.settle, committed
        return True

    def settle_cancel(self) -> None:
        """The run ended on no level change (a false alarm, a spike, a trajectory the
        forecaster caught up with): no transient follows, so a provisional freeze ends
        here; one after a level change runs on."""
        if not self.committed:
            self.hold = 0

    def gap(self) -> None:
        """A missing sample: while learning, no difference or block spans it."""
        if self.phase == "learning":
            self.learner.gap()

    def update(self, y: np.ndarray, alarmed: bool) -> tuple[bool, bool]:
        """Fold in measurement ``y``; ``alarmed``: another test alarmed on it. Returns
        ``(alarm, relearn)``: the parity alarm (only while testing), and whether this step's
        alarm run reached ``max_run`` and sent the test back to learning (run guard)."""
        if self.phase == "learning":
            if alarmed:
                self.learner.gap()
            else:
                self.learner.add(y)
            if self.learner.n >= self.learn_until:
                self._learned()
            return False, False
        if self.phase == "off":
            return False, False
        if self.phase == "checking":
            assert self.checker is not None  # set while checking
            if alarmed:
                self.checker.gap()
            else:  # about the learned mean: no round-off from a channel's large level
                self.checker.add(y @ self.P - self.mu)
            if self.checker.n >= self.check:
                self._checked()
            return False, False
        e = y @ self.P - self.mu
        Q = float(e @ e)
        if self.phase == "validating":
            self._val.append(Q)
            if not alarmed:
                self.mu += self.lam * e
            if len(self._val) >= self.validate:
                self._validated()
            return False, False
        assert self.scores is not None and self.cusum is not None  # set while testing
        self.credit = min(self.credit + 1, SETTLE_BURST * self.cost)
        if self.hold:  # settling (module docstring): nothing counted, mu frozen, no alarm
            self.hold -= 1
            self.credit -= SETTLE_COST
            self.committed = self.committed and self.hold > 0
            return False, False
        up, _ = self.cusum.update(self.scores(Q), None, self.c)
        # held at twice its threshold: the sum of a long attack would otherwise take as
        # many steps to drain as the attack lasted (about 3 / kappa per attacked step)
        self.cusum.up = min(self.cusum.up, 2.0 * self.cusum.h_up * self.c)
        if self.adaptive is not None:
            self.adaptive.update(up)
        self.busy += self._busy_lam * (float(up) - self.busy)
        if up:
            self.run += 1
            if 0 < self.max_run <= self.run:
                self._relearn()
                return True, True
        else:
            self.run = 0
            if not alarmed:
                self.mu += self.lam * e
        return up, False

    def _relearn(self) -> None:
        """The run guard (module docstring): back to learning for ``learn`` more samples, on
        top of the sums learned so far, so that the directions are chosen again from data
        that include what the run saw."""
        self.relearns += 1
        self.run = self.hold = 0
        self.committed = False
        self.scores = self.cusum = self.adaptive = None
        self.checker = None
        self._val = array("d")
        self.P, self.w, self.mu = np.zeros((self.m, 0)), np.zeros(0), np.zeros(0)
        self.learner.gap()
        self.learn_until = self.learner.n + self.learn
        self.phase = "learning"

    def _learned(self) -> None:
        learner = self.learner
        need = MIN_BLOCKS_PER_CHANNEL * self.m
        if learner.nb < need:
            self._off(f"{learner.nb} blocks of {self.window} samples < {need} (4 m): too few")
            return
        try:
            P, w, mu, w_max = learner.directions(self.ratio)
        except (np.linalg.LinAlgError, ValueError) as exc:  # a degenerate pencil: no test
            self._off(f"the learned covariances are degenerate ({exc})")
            return
        if P.shape[1] == 0:
            self._off(f"no direction within {self.ratio}x of the noise level: no constraint")
            return
        if w_max < MOVING:
            # nothing moved beyond noise: the channels are noise about fixed levels, so a
            # quiet direction says nothing about the plant, and its first level change would
            # read as a violated constraint
            self._off(f"no direction moved beyond {MOVING:g}x the noise level: no structure")
            return
        self.P, self.w, self.mu = P, w, mu
        self.checker = ParityLearner(self.q, self.window)
        self.phase = "checking"

    def _checked(self) -> None:
        """Keep the largest subspace of the learned one that is white on the check samples
        (module docstring, *Check*): the check's own pencil within the learned directions,
        its largest ratio dropped while it exceeds the larger of ``ratio`` and the
        ``1 - CHECK_P`` quantile of the largest ratio of that many white directions
        (:func:`largest_white_ratio`), one direction at a time (step-down)."""
        checker, self.checker = self.checker, None
        assert checker is not None  # set while checking
        if checker.nb < 2 or checker.nd < 2:
            self._off(f"{checker.nb} blocks of {self.window} samples to check on: too few")
            return
        C, D, mean = checker.pencil()
        w, V = scipy.linalg.eigh(C, D)  # ascending; V' D V = I
        dof = checker.nb - 1
        r = self.q
        while r > 0 and w[r - 1] > max(self.ratio, largest_white_ratio(r, dof)):
            r -= 1
        if r == 0:
            self._off(
                f"none of the {self.q} learned directions stayed at the noise level on the"
                " check samples: no constraint"
            )
            return
        self.dropped = self.q - r
        # C order, as a snapshot restores it: y @ P rounds alike in both layouts
        self.P, self.w = np.ascontiguousarray(self.P @ V[:, :r]), w[:r]
        self.mu = (self.mu + mean) @ V[:, :r]
        self.phase = "validating"

    def _validated(self) -> None:
        val = np.asarray(self._val)
        self._val = array("d")
        scores = NormalScores(val)
        self._start_testing(scores, long_run_factor(scores.many(val)))

    def _start_testing(
        self, scores: NormalScores, v: float, adaptive: dict[str, Any] | None = None
    ) -> None:
        """Test against the validation ``scores`` (their long-run factor ``v``), with the
        threshold correction from a snapshot's ``adaptive`` state where there is one."""
        self.scores = scores
        self.cusum = Cusum(scores.n, self.kappa, self.alpha, None, v=v)
        eta, c_max, run = self.adapt
        if eta > 0:
            a = adaptive or {}
            self.adaptive = AdaptiveThreshold(self.alpha, eta, c_max, run,
                                              float(a.get("x", 0.0)),
                                              int(a.get("streak", 0)))  # fmt: skip
        self.phase = "testing"

    def _off(self, why: str) -> None:
        self.phase = "off"
        self.why = why

    # ------------------------------------------------------------------ persistence
    def state(self, arr) -> dict[str, Any]:
        """JSON-able state; ``arr`` encodes an array (the detector's snapshot encoder)."""
        s: dict[str, Any] = {"phase": self.phase, "why": self.why, "relearns": self.relearns,
                             "run": self.run, "learn_until": self.learn_until,
                             "dropped": self.dropped, "hold": self.hold,
                             "committed": self.committed, "busy": self.busy,
                             "credit": self.credit, "settles": self.settles,
                             "refused": self.refused}  # fmt: skip
        ln = self.learner  # kept after learning: a relearn adds to its sums
        s["learner"] = ln.state(arr)
        if self.phase == "checking":
            assert self.checker is not None  # set while checking
            s["checker"] = self.checker.state(arr)
        if self.phase in ("checking", "validating", "testing"):
            s["P"], s["w"], s["mu"] = arr(self.P), arr(self.w), arr(self.mu)
        if self.phase == "validating":
            s["val"] = arr(np.asarray(self._val))
        if self.phase == "testing":
            assert self.scores is not None and self.cusum is not None  # set while testing
            s["scores"] = arr(self.scores.sorted)
            s["v"] = self.cusum.v
            s["up"] = self.cusum.up
            if self.adaptive is not None:
                s["adaptive"] = self.adaptive.state()
        return s

    def load(self, s: dict[str, Any], load) -> None:
        """Restore :meth:`state` (``load`` decodes an array)."""
        self.phase = str(s["phase"])
        self.why = s.get("why")
        self.relearns = int(s.get("relearns", 0))
        self.run = int(s.get("run", 0))
        self.dropped = int(s.get("dropped", 0))
        self.hold = int(s.get("hold", 0))
        self.committed = bool(s.get("committed", False))
        self.busy = float(s.get("busy", 0.0))
        self.credit = int(s.get("credit", self.credit))
        self.settles = int(s.get("settles", 0))
        self.refused = int(s.get("refused", 0))
        self.learn_until = int(s.get("learn_until", self.learn))
        if "learner" in s:
            self.learner = ParityLearner.from_state(self.m, self.window, s["learner"], load)
        if "P" in s:
            self.P = load(s["P"]).reshape(self.m, -1)
            self.w, self.mu = load(s["w"]), load(s["mu"])
        if "checker" in s:
            self.checker = ParityLearner.from_state(self.q, self.window, s["checker"], load)
        if "val" in s:
            self._val = array("d", load(s["val"]).tobytes())
        if self.phase == "testing":
            self._start_testing(NormalScores(load(s["scores"])), float(s["v"]), s.get("adaptive"))
            assert self.cusum is not None  # set by _start_testing
            self.cusum.up = float(s["up"])
