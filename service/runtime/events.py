"""What the runtime hands to in-process listeners after each published step."""

from __future__ import annotations

from dataclasses import dataclass

from ..engine import Step


@dataclass(frozen=True, slots=True)
class EstimateEvent:
    """One published step of one stream: ``payload`` is the JSON sent on ``/estimates``."""

    stream: str
    seq: int
    step: Step
    payload: bytes
