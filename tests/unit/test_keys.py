"""Key layout: one function builds, one parses (service, dashboard, clients, simulators)."""

from __future__ import annotations

import doctest

import fmguard.keys
from fmguard.keys import last_chunk, stream_id, stream_key


def test_doctests():
    assert doctest.testmod(fmguard.keys).failed == 0


def test_build_and_parse_round_trip():
    for kind in ("measurements", "estimates", "alarms", "errors", "status", "primary"):
        key = stream_key("fmguard/", "plant-1", kind)
        assert key == f"fmguard/plant-1/{kind}"
        assert stream_id(key) == "plant-1"
    assert stream_id("a/b/c/grid/measurements") == "grid"  # nested prefixes
    assert stream_key("fmguard", "*", "alarms") == "fmguard/*/alarms"


def test_keys_without_a_stream():
    assert stream_id("") is None
    assert stream_id("measurements") is None
    assert stream_id("/measurements") is None
    assert last_chunk("fmguard/grid/alive/attack") == "attack"
