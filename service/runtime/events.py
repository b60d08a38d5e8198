"""What the runtime hands to in-process listeners after each published step."""

from __future__ import annotations

from dataclasses import dataclass

from ..engine import Step


@dataclass(frozen=True, slots=True)
class EstimateEvent:
    """One published step of one stream: ``payload`` is the JSON sent on ``/estimates``.

    ``t`` is the sample's own timestamp (sender's clock, None if it had none or the step is a
    filled gap), ``recv_t`` when the service received it, ``pub_t`` when it was published.
    """

    stream: str
    seq: int
    step: Step
    payload: bytes
    t: float | None = None
    recv_t: float | None = None
    pub_t: float | None = None
