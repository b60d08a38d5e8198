"""Zenoh key expressions of fmguard: built and parsed in one place (no zenoh import).

Keys (``prefix`` defaults to ``fmguard``; a stream id is one key chunk)::

    <prefix>/<id>/<kind>          kind: measurements, estimates, alarms, errors, status, ...
    <prefix>/<id>/alive/<role>    liveliness tokens of the simulator processes

The service, the dashboard, the clients and the simulators all use these functions, so the
layout is written down once. ``zenoh`` is not imported: clients can use this module without it.
"""

from __future__ import annotations

DEFAULT_PREFIX = "fmguard"


def stream_key(prefix: str, stream: str, kind: str) -> str:
    """``("fmguard", "plant-1", "alarms")`` -> ``fmguard/plant-1/alarms`` (``stream`` may be a
    wildcard such as ``*``; a trailing ``/`` of ``prefix`` is dropped)."""
    return f"{prefix.rstrip('/')}/{stream}/{kind}"


def stream_id(key: str) -> str | None:
    """The stream id of ``<prefix>/<id>/<kind>``: the chunk before the last, or None if empty.

    >>> stream_id("fmguard/plant-1/measurements")
    'plant-1'
    >>> stream_id("measurements") is None, stream_id("fmguard//estimates") is None
    (True, True)
    """
    parts = key.split("/")
    return parts[-2] if len(parts) >= 2 and parts[-2] else None


def last_chunk(key: str) -> str:
    """The last chunk of a key: the ``<role>`` of ``<prefix>/<id>/alive/<role>``.

    >>> last_chunk("fmguard/grid/alive/plant")
    'plant'
    """
    return key.rsplit("/", 1)[-1]
