"""Measurement codecs: round trips and one rejection reason per kind of bad payload."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from fmguard.payloads import (
    BINARY_ENCODING,
    JSON_ENCODING,
    REASONS,
    PayloadError,
    decode,
    encode_binary,
    encode_estimate,
    encode_json,
)

Y = np.array([1.5, -2.25, 1e-300, 3e300])


@pytest.mark.parametrize("encoder", [encode_json, encode_binary])
def test_round_trip_is_exact(encoder):
    payload, enc, att = encoder(41, Y, 1234.5)
    m = decode(payload, enc, att, m=4)
    assert m.k == 41 and m.t == 1234.5
    np.testing.assert_array_equal(m.y, Y)
    assert m.y.dtype == np.float64


@pytest.mark.parametrize("encoder", [encode_json, encode_binary])
def test_timestamp_is_optional(encoder):
    payload, enc, att = encoder(0, Y[:2])
    assert decode(payload, enc, att).t is None


def test_encoding_parameters_are_ignored():
    payload, _, _ = encode_json(3, Y)
    assert decode(payload, "application/json;schema=fmguard", None).k == 3


@pytest.mark.parametrize(
    "encoding", ["zenoh/bytes", "zenoh/string", "text/plain", "text/plain;charset=utf-8", ""]
)
def test_json_with_a_zenoh_default_encoding_is_read(encoding):
    payload, _, _ = encode_json(5, Y, 1.5)
    m = decode(payload, encoding, None, m=4)
    assert m.k == 5 and m.t == 1.5
    np.testing.assert_array_equal(m.y, Y)


BAD = [
    (b"", JSON_ENCODING, None, "empty"),
    (b" " * 300_000, JSON_ENCODING, None, "oversized"),
    (b'{"k":1,"y":[1]}', "image/png", None, "unsupported_encoding"),
    (b'{"k":1,"y":[1]}', "application/cbor", None, "unsupported_encoding"),
    (struct.pack("<2d", 1, 2), "zenoh/bytes", struct.pack("<qd", 1, 0.0), "unsupported_encoding"),
    (b"1,2,3", "text/plain", None, "unsupported_encoding"),
    (b'{"k":1,"y":[1,', "zenoh/string", None, "unsupported_encoding"),
    (b'{"k":1,"y":[NaN]}', "zenoh/bytes", None, "non_finite"),  # JSON: the schema's reason
    (b'{"y":[1]}', "text/plain", None, "missing_field"),
    (b'{"k":1,"y":[1,', JSON_ENCODING, None, "invalid_json"),
    (b"\xff\xfe", JSON_ENCODING, None, "invalid_json"),
    (b"[1, 2]", JSON_ENCODING, None, "not_an_object"),
    (b'{"k":1,"y":[1],"z":0}', JSON_ENCODING, None, "unknown_field"),
    (b'{"y":[1]}', JSON_ENCODING, None, "missing_field"),
    (b'{"k":1}', JSON_ENCODING, None, "missing_field"),
    (b'{"k":"1","y":[1]}', JSON_ENCODING, None, "wrong_type"),
    (b'{"k":1.0,"y":[1]}', JSON_ENCODING, None, "wrong_type"),
    (b'{"k":true,"y":[1]}', JSON_ENCODING, None, "wrong_type"),
    (b'{"k":-3,"y":[1]}', JSON_ENCODING, None, "wrong_type"),
    (b'{"k":1,"y":["a"]}', JSON_ENCODING, None, "wrong_type"),
    (b'{"k":1,"y":1.0}', JSON_ENCODING, None, "wrong_type"),
    (b'{"k":1,"y":[NaN]}', JSON_ENCODING, None, "non_finite"),
    (b'{"k":1,"y":[1,Infinity]}', JSON_ENCODING, None, "non_finite"),
    (b'{"k":1,"y":[1e999]}', JSON_ENCODING, None, "non_finite"),
    (b'{"k":1,"t":NaN,"y":[1]}', JSON_ENCODING, None, "non_finite"),
    (b'{"k":1,"y":[]}', JSON_ENCODING, None, "wrong_length"),
    (b"\x00" * 12, BINARY_ENCODING, struct.pack("<qd", 1, 0.0), "truncated_binary"),
    (b"\x00" * 16, BINARY_ENCODING, None, "bad_attachment"),
    (b"\x00" * 16, BINARY_ENCODING, b"\x01\x02", "bad_attachment"),
    (struct.pack("<2d", 1, math.nan), BINARY_ENCODING, struct.pack("<qd", 1, 0.0), "non_finite"),
    (struct.pack("<2d", 1, math.inf), BINARY_ENCODING, struct.pack("<qd", 1, 0.0), "non_finite"),
    (struct.pack("<2d", 1, 2), BINARY_ENCODING, struct.pack("<qd", -1, 0.0), "wrong_type"),
    (struct.pack("<2d", 1, 2), BINARY_ENCODING, struct.pack("<qd", 1, math.inf), "non_finite"),
]


@pytest.mark.parametrize(("payload", "enc", "att", "reason"), BAD)
def test_bad_payloads_are_rejected_with_their_reason(payload, enc, att, reason):
    assert reason in REASONS
    with pytest.raises(PayloadError) as info:
        decode(payload, enc, att)
    assert info.value.reason == reason
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("encoder", [encode_json, encode_binary])
def test_wrong_length_against_the_stream(encoder):
    payload, enc, att = encoder(7, Y)
    with pytest.raises(PayloadError) as info:
        decode(payload, enc, att, m=3)
    assert info.value.reason == "wrong_length" and info.value.k == 7


def _step(k, phase, y_hat, estimate, g_s, tau_s, alarm, missing):
    from fmguard.engine import Phase, Step

    return Step(k, Phase(phase), None, y_hat, None, g_s, tau_s, alarm, estimate, missing)


def test_estimate_message_is_json():
    step = _step(3, "online", Y, Y, 1.5, 12.8, True, False)
    d = json.loads(encode_estimate("s", 9, step, None))
    assert d["k"] == 9 and d["step"] == 3 and d["alarm"] is True
    assert d["y_hat"] == Y.tolist() and d["stream"] == "s"


def test_binary_estimate_round_trip_matches_json():
    from fmguard.payloads import decode_estimate, encode_estimate_binary

    for seq, step, t in [
        (9, _step(3, "online", Y, Y * 2, 1.5, 12.8, True, False), 17.25),
        (1, _step(1, "warmup", None, Y, None, None, False, False), None),
        (4, _step(4, "calibration", Y, None, None, None, False, True), None),
    ]:
        as_json = json.loads(encode_estimate("s", seq, step, t))
        del as_json["stream"]
        assert (
            decode_estimate(encode_estimate_binary("s", seq, step, t), BINARY_ENCODING) == as_json
        )
