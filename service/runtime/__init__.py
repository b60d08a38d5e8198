"""The service runtime: stream registry, bounded queues, the micro-batching inference worker."""

from .events import EstimateEvent, StepRecord
from .publishing import NullSink
from .streams import StreamSpec, StreamState
from .worker import Runtime, Sink, UnknownStream

__all__ = [
    "EstimateEvent",
    "NullSink",
    "Runtime",
    "Sink",
    "StreamSpec",
    "StepRecord",
    "StreamState",
    "UnknownStream",
]
