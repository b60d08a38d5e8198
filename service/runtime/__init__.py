"""The service runtime: stream registry, bounded queues, the micro-batching inference worker."""

from .events import EstimateEvent, StepRecord
from .fanout import Fanout, Subscription
from .streams import StreamSpec, StreamState, default_T_c
from .worker import Runtime, Sink, UnknownStream

__all__ = [
    "EstimateEvent",
    "Fanout",
    "Runtime",
    "Sink",
    "StreamSpec",
    "StepRecord",
    "StreamState",
    "Subscription",
    "UnknownStream",
    "default_T_c",
]
