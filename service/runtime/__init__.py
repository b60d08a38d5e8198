"""The service runtime: stream registry, bounded queues, the micro-batching inference worker."""

from .events import EstimateEvent
from .fanout import Fanout, Subscription
from .streams import StreamSpec, StreamState
from .worker import Runtime, Sink, UnknownStream

__all__ = [
    "EstimateEvent",
    "Fanout",
    "Runtime",
    "Sink",
    "StreamSpec",
    "StreamState",
    "Subscription",
    "UnknownStream",
]
