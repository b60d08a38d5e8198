"""What one round produces for each stream: a :class:`StepRecord` per step (published, then
handed to in-process listeners as an :class:`EstimateEvent`) or a :class:`Rejection` per
refused sample (answered on the errors key).

The per-sample records (:class:`StepRecord`, :class:`EstimateEvent`) are values that nothing
changes once made, but not ``frozen``: one of each is built per sample per round, and a
frozen dataclass costs several times as much to construct (see :class:`fmguard.engine.Step`).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..engine import Step


@dataclass(slots=True)
class StepRecord:
    """One step of one stream with the sample's identity.

    ``seq`` is the sample's sequence number as published (``k`` of the payload; for a filled
    gap, the missing sample's), ``step.k`` the detector's own count. ``t`` is the sample's
    timestamp (sender's clock; None if it had none or the step is a filled gap), ``recv_t``
    when the service received it (None for a filled gap).
    """

    stream: str
    seq: int
    t: float | None
    recv_t: float | None
    step: Step


@dataclass(frozen=True, slots=True)
class Rejection:
    """A sample the round refused: ``reason`` is one of :data:`fmguard.payloads.REASONS`,
    ``k`` its sequence number when it could be read; ``count`` samples refused alike (a
    stream's samples shed in one round are answered once, as one ``queue_full``)."""

    stream: str
    reason: str
    detail: str
    k: int | None = None
    count: int = 1


@dataclass(slots=True)
class EstimateEvent:
    """One published step: its :class:`StepRecord`, the ``payload`` sent on ``/estimates`` and
    ``pub_t``, when it was published."""

    record: StepRecord
    payload: bytes
    pub_t: float

    @property
    def stream(self) -> str:
        return self.record.stream

    @property
    def seq(self) -> int:
        return self.record.seq

    @property
    def step(self) -> Step:
        return self.record.step

    @property
    def t(self) -> float | None:
        return self.record.t

    @property
    def recv_t(self) -> float | None:
        return self.record.recv_t
