"""The service runtime: stream registry, bounded queues, the micro-batching inference worker."""

from .events import EstimateEvent, StepRecord
from .streams import StreamSpec, StreamState
from .worker import Runtime, Sink, UnknownStream

__all__ = [
    "EstimateEvent",
    "Runtime",
    "Sink",
    "StreamSpec",
    "StepRecord",
    "StreamState",
    "UnknownStream",
]
