"""Zenoh key expressions of fmguard: built and parsed in one place (no zenoh import).

Keys (``prefix`` defaults to ``fmguard``; a stream id is one key chunk)::

    <prefix>/<id>/<kind>          kind: measurements, estimates, alarms, errors, status, ...
    <prefix>/<id>/alive/<role>    liveliness tokens of the simulator processes

The service, the dashboard, the clients and the simulators all use these functions, so the
layout is written down once. ``zenoh`` is not imported: clients can use this module without it.
"""

from __future__ import annotations

import re

DEFAULT_PREFIX = "fmguard"
#: the longest stream id (characters)
MAX_STREAM_ID = 128
_STREAM_ID = re.compile(r"[A-Za-z0-9_.-]+")


def check_stream_id(sid: str) -> str:
    """``sid`` if it is one safe key chunk, else ValueError with the reason.

    Safe: 1 to :data:`MAX_STREAM_ID` ASCII letters, digits, ``_``, ``-`` or ``.``, not ``.``
    or ``..`` alone. Everything Zenoh gives a meaning to is refused: ``/`` (a chunk
    separator), ``*`` and ``**`` (wildcards), ``$*`` (a sub-chunk wildcard), ``#`` and ``?``
    (reserved), ``@`` (a verbatim chunk), and so are control characters, spaces and non-ASCII
    (look-alike ids). The HTTP routes answer 422 with the reason.

    >>> check_stream_id("plant-1")
    'plant-1'
    >>> check_stream_id("a*")
    Traceback (most recent call last):
    ...
    ValueError: stream id 'a*': character '*' not allowed (one key chunk: letters, digits, '_', '-', '.')
    """  # noqa: E501
    if not isinstance(sid, str):
        raise ValueError(f"stream id must be a string, not {type(sid).__name__}")
    if not sid:
        raise ValueError("stream id is empty")
    if len(sid) > MAX_STREAM_ID:
        raise ValueError(f"stream id longer than {MAX_STREAM_ID} characters ({len(sid)})")
    if sid in (".", ".."):
        raise ValueError(f"stream id {sid!r} is a path segment, not a name")
    if not _STREAM_ID.fullmatch(sid):
        bad = next(c for c in sid if not _STREAM_ID.fullmatch(c))
        raise ValueError(
            f"stream id {sid!r}: character {bad!r} not allowed "
            "(one key chunk: letters, digits, '_', '-', '.')"
        )
    return sid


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
