"""Sequence numbers: what a sample's ``k`` means given the last ``k`` a stream consumed.

A pure function, :func:`sequence`, decides; the round applies the decision. The rules:

* no sample consumed yet: accept;
* ``k = 0`` after a ``k > 0``: the publisher restarted its sequence: accept (counted as a
  restart; the detector carries on with its buffer and calibration), unless restarts are
  refused (``allow_restart=False``: rejected as ``restart_refused``);
* ``k`` equal to the last: ``duplicate``; older: ``out_of_order`` (both rejected);
* ``k`` more than ``max_jump`` ahead (not counting the ``shed`` samples the stream's full
  queue dropped since ``last``: a flood's own jump is no forgery): ``suspected_forgery``,
  rejected with the stream's last ``k`` unchanged, so one forged sample (``k = 10**15``)
  cannot mute the genuine publisher.
  A publisher that really jumped is followed once ``resync`` consecutive samples beyond the
  jump (each exactly one ahead of the previous, with no accepted sample between them) have
  arrived: the ``resync``-th is accepted as a ``resync`` (counted; nothing filled), the ones
  before it stay rejected. The run in progress is the :class:`JumpRun` handed back in the
  decision (the caller keeps it; any accepted sample ends it);
* ``k`` more than one ahead (within ``max_jump``): a gap of ``G = k - last - 1`` samples;
  ``shed`` of them were received but shed by a full queue (counted there as ``queue_full``,
  so not again as ``missing``, nor filled: under overload a forecast per shed sample would
  double the work); the last ``min(G - shed, max_fill)`` are stepped with forecasts before
  ``k`` (:meth:`StreamDetector.skip`), so the buffer keeps one value per missing time step.

>>> sequence(None, 7, max_fill=50).verdict.value
'accept'
>>> d = sequence(39, 45, max_fill=50)
>>> d.verdict.value, d.missing, d.fill, d.first_filled
('gap', 5, 5, 40)
>>> sequence(45, 45, max_fill=50).reason
'duplicate'
>>> d = sequence(45, 10**15, max_fill=50, max_jump=1000, resync=2)
>>> d.reason, d.run
('suspected_forgery', JumpRun(k=1000000000000000, count=1))
>>> sequence(45, 10**15 + 1, max_fill=50, max_jump=1000, resync=2, run=d.run).verdict.value
'resync'
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Verdict(StrEnum):
    ACCEPT = "accept"
    RESTART = "restart"
    GAP = "gap"
    RESYNC = "resync"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    SUSPECTED_FORGERY = "suspected_forgery"
    RESTART_REFUSED = "restart_refused"


_REJECTED = (
    Verdict.DUPLICATE, Verdict.OUT_OF_ORDER, Verdict.SUSPECTED_FORGERY, Verdict.RESTART_REFUSED,
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class JumpRun:
    """Consecutive samples beyond a suspected jump: the last one's ``k`` and how many."""

    k: int
    count: int


@dataclass(slots=True)
class SeqDecision:
    """The verdict on sample ``k`` after ``last`` (``missing``/``fill``: only for a gap;
    ``run``: the jump run to keep, None when there is none). A value, not frozen: one per
    sample per round (see :class:`fmguard.engine.Step`)."""

    verdict: Verdict
    k: int
    last: int | None
    missing: int = 0
    fill: int = 0
    shed: int = 0
    run: JumpRun | None = None

    @property
    def accepted(self) -> bool:
        return self.verdict not in _REJECTED

    @property
    def first_filled(self) -> int:
        """Sequence number of the first missing sample stepped with a forecast."""
        return self.k - self.fill

    @property
    def reason(self) -> str | None:
        """The rejection reason (one of :data:`fmguard.payloads.REASONS`), None if accepted."""
        return None if self.accepted else self.verdict.value

    @property
    def detail(self) -> str:
        if self.verdict is Verdict.DUPLICATE:
            return f"k={self.k} already processed"
        if self.verdict is Verdict.OUT_OF_ORDER:
            return f"k={self.k} after k={self.last}"
        if self.verdict is Verdict.SUSPECTED_FORGERY:
            n = 0 if self.run is None else self.run.count
            return (
                f"k={self.k} jumps {self.k - (self.last or 0)} ahead of k={self.last}: ignored "
                f"({n} consistent sample(s) beyond the jump so far)"
            )
        if self.verdict is Verdict.RESTART_REFUSED:
            return f"k=0 after k={self.last}: sequence restarts are refused"
        return ""


def sequence(
    last: int | None,
    k: int,
    *,
    max_fill: int,
    max_jump: int | None = None,
    resync: int = 1,
    run: JumpRun | None = None,
    allow_restart: bool = True,
    shed: int = 0,
) -> SeqDecision:
    """The decision on sample ``k`` of a stream whose last consumed sample was ``last``
    (``run``: the jump run in progress; ``shed``: samples shed since ``last``)."""
    if k == 0 and last:
        if not allow_restart:
            return SeqDecision(Verdict.RESTART_REFUSED, k, last, run=run)
        return SeqDecision(Verdict.RESTART, k, last)
    if last is None:
        return SeqDecision(Verdict.ACCEPT, k, last)
    if k == last:
        return SeqDecision(Verdict.DUPLICATE, k, last, run=run)
    if k < last:
        return SeqDecision(Verdict.OUT_OF_ORDER, k, last, run=run)
    if max_jump is not None and k - last - shed > max_jump:
        count = run.count + 1 if run is not None and k == run.k + 1 else 1
        if count >= resync:
            return SeqDecision(Verdict.RESYNC, k, last)
        return SeqDecision(Verdict.SUSPECTED_FORGERY, k, last, run=JumpRun(k, count))
    G = k - last - 1
    if G > 0:
        s = min(G, shed)
        return SeqDecision(Verdict.GAP, k, last, missing=G - s, fill=min(G - s, max_fill), shed=s)
    return SeqDecision(Verdict.ACCEPT, k, last)
