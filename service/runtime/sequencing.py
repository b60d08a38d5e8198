"""Sequence numbers: what a sample's ``k`` means given the last ``k`` a stream consumed.

A pure function, :func:`sequence`, decides; the round applies the decision. The rules:

* no sample consumed yet: accept;
* ``k = 0`` after a ``k > 0``: the publisher restarted its sequence: accept (counted as a
  restart; the detector carries on with its buffer and calibration);
* ``k`` equal to the last: ``duplicate``; older: ``out_of_order`` (both rejected);
* ``k`` more than one ahead: a gap of ``G = k - last - 1`` missing samples, of which the last
  ``min(G, max_fill)`` are stepped with forecasts before ``k`` (:meth:`StreamDetector.skip`)
  so the buffer keeps one value per time step.

>>> sequence(None, 7, max_fill=50).verdict.value
'accept'
>>> d = sequence(39, 45, max_fill=50)
>>> d.verdict.value, d.missing, d.fill, d.first_filled
('gap', 5, 5, 40)
>>> sequence(45, 45, max_fill=50).reason
'duplicate'
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Verdict(StrEnum):
    ACCEPT = "accept"
    RESTART = "restart"
    GAP = "gap"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"


@dataclass(frozen=True, slots=True)
class SeqDecision:
    """The verdict on sample ``k`` after ``last`` (``missing``/``fill``: only for a gap)."""

    verdict: Verdict
    k: int
    last: int | None
    missing: int = 0
    fill: int = 0

    @property
    def accepted(self) -> bool:
        return self.verdict not in (Verdict.DUPLICATE, Verdict.OUT_OF_ORDER)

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
        return ""


def sequence(last: int | None, k: int, *, max_fill: int) -> SeqDecision:
    """The decision on sample ``k`` of a stream whose last consumed sample was ``last``."""
    if k == 0 and last:
        return SeqDecision(Verdict.RESTART, k, last)
    if last is None:
        return SeqDecision(Verdict.ACCEPT, k, last)
    if k == last:
        return SeqDecision(Verdict.DUPLICATE, k, last)
    if k < last:
        return SeqDecision(Verdict.OUT_OF_ORDER, k, last)
    G = k - last - 1
    if G > 0:
        return SeqDecision(Verdict.GAP, k, last, missing=G, fill=min(G, max_fill))
    return SeqDecision(Verdict.ACCEPT, k, last)
