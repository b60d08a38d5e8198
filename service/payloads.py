"""Wire formats of ``<prefix>/<id>/measurements`` and of the service's outputs.

Two measurement encodings, chosen by the Zenoh sample's encoding (never inferred):

``application/json`` (or ``text/json``)
    ``{"k": <sequence int >= 0>, "t": <seconds since the epoch, optional>, "y": [floats]}``;
    unknown fields are rejected, numbers must be finite (NaN/Infinity literals are refused),
    ``k`` must be an integer (not ``true``, not ``1.0``).
    A sample published with one of Zenoh's default encodings (:data:`DEFAULT_ENCODINGS`: what
    a plain ``session.put(key, json_text)`` sends) is read as this JSON form too; if its
    payload is not JSON at all it is rejected as ``unsupported_encoding`` (a JSON document
    that breaks the schema gets the schema's reason, as with ``application/json``).
``application/octet-stream``
    the payload is ``y`` as little-endian float64 (``8*m`` bytes); the attachment is 16 bytes,
    ``struct.pack("<qd", k, t)`` (int64 sequence number, float64 timestamp, NaN for none).

Estimates are JSON by default (:func:`encode_estimate`); a service started with
``--estimates-encoding binary`` sends :data:`ESTIMATE_HEADER` followed by ``y_hat`` and
``estimate`` as little-endian float64 (NaN where absent), which costs ~2 us per 34-channel
step. The JSON form is written by pydantic-core's serializer (shortest round-trip float
repr, ~5 us per 34-channel step here, against ~35-70 us for the standard library's ``json``;
the same document, parsed). :func:`decode_estimate` reads both. Alarms are always JSON.

Every rejection raises :class:`PayloadError` carrying one of :data:`REASONS`; the service
counts rejections by reason and answers each on ``<prefix>/<id>/errors``. The encoders
(:func:`encode_json`, :func:`encode_binary`) are what simulators and benchmarks publish with.
"""

from __future__ import annotations

import json
import math
import struct
import sys
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_core import to_json

from .engine import Phase, Step

JSON_ENCODING = "application/json"
BINARY_ENCODING = "application/octet-stream"
#: encodings read as JSON measurements
JSON_ENCODINGS = (JSON_ENCODING, "text/json")
#: Zenoh's defaults (``zenoh.Encoding.ZENOH_BYTES``, ``ZENOH_STRING``, ``TEXT_PLAIN``, none):
#: read as JSON measurements when the payload is JSON
DEFAULT_ENCODINGS = ("zenoh/bytes", "zenoh/string", "text/plain", "")
#: binary attachment: int64 sequence number k, float64 timestamp t (NaN = none)
ATTACHMENT = struct.Struct("<qd")
#: binary estimate header: k, step (int64), t, g_s, tau_s (float64, NaN = none),
#: phase (0 warmup, 1 calibration, 2 online), alarm, missing (uint8), the tests that fired
#: (uint16, bit i = :data:`TEST_BITS` [i]), events (uint8, bit i = :data:`EVENT_BITS` [i]),
#: 2 pad bytes (48 bytes in all, as before tests were named: readers of the old layout read
#: the same fields)
ESTIMATE_HEADER = struct.Struct("<qqdddBBBHB2x")
PHASES = ("warmup", "calibration", "online")
#: the header's phase byte of each :class:`fmguard.engine.Phase`
_PHASE_INDEX = {Phase(p): i for i, p in enumerate(PHASES)}
TEST_BITS = (
    "step", "cusum", "lower", "subspace", "subspace_mean", "subspace_cusum", "replay",
    "constant", "parity", "horizon",
)  # fmt: skip
EVENT_BITS = (
    "resync", "recalibrate", "parity_relearn", "level_shift", "repeats_learned", "parity_settle",
)  # fmt: skip


def _bits(names: tuple[str, ...], table: tuple[str, ...]) -> int:
    return sum(1 << table.index(n) for n in names)


#: ``names -> bits`` of the test and event tuples seen so far (a handful of combinations)
_TEST_MASKS: dict[tuple[str, ...], int] = {(): 0}
_EVENT_MASKS: dict[tuple[str, ...], int] = {(): 0}
#: whether a float64 array's own bytes are the little-endian wire form
_LITTLE = sys.byteorder == "little"
#: ``m`` NaNs as little-endian float64 bytes, per ``m`` (an absent vector of an estimate)
_NAN_BYTES: dict[int, bytes] = {}


def _mask(names: tuple[str, ...], table: tuple[str, ...], cache: dict) -> int:
    """:func:`_bits`, memoised per tuple of names."""
    bits = cache.get(names)
    if bits is None:
        bits = cache[names] = _bits(names, table)
    return bits


def _le_bytes(a: np.ndarray) -> bytes:
    """``a`` as little-endian float64 bytes (no intermediate array when it already is one)."""
    if _LITTLE and a.dtype == np.float64 and a.flags.c_contiguous:
        return a.tobytes()
    return np.ascontiguousarray(a, "<f8").tobytes()


def _nan_bytes(m: int) -> bytes:
    b = _NAN_BYTES.get(m)
    if b is None:
        b = _NAN_BYTES[m] = np.full(m, np.nan, "<f8").tobytes()
    return b


def _names(bits: int, table: tuple[str, ...]) -> list[str]:
    return [n for i, n in enumerate(table) if bits >> i & 1]


#: default cap on a measurement payload (a 4096-channel JSON sample is ~100 kB)
MAX_PAYLOAD_BYTES = 256 * 1024
MAX_CHANNELS = 4096
#: largest sequence number: SQLite INTEGER is int64 (fmguard.limits.MAX_SEQ)
MAX_SEQ = 2**63 - 1

#: rejection reasons, as counted in status and metrics and sent on the errors key
REASONS = (
    "empty",  # zero-length payload
    "oversized",  # payload above the size cap
    "unsupported_encoding",  # not JSON nor binary (or a default encoding, not JSON)
    "invalid_json",  # not parseable JSON
    "not_an_object",  # JSON but not an object
    "unknown_field",  # a field other than k, t, y
    "missing_field",  # k or y missing
    "wrong_type",  # k not an int in [0, 2**63-1], y not a list of numbers, t not a number
    "non_finite",  # NaN or inf in y or t
    "wrong_length",  # y does not have the stream's m channels (or no channel at all)
    "truncated_binary",  # binary payload length not a multiple of 8
    "bad_attachment",  # binary sample without the 16-byte (k, t) attachment
    "duplicate",  # k already seen
    "out_of_order",  # k older than the newest seen
    "queue_full",  # the stream's bounded queue is full (the service is behind)
    "bad_key",  # the key does not name a stream
    "forecast_failed",  # the forecaster returned a non-finite forecast for a valid sample
    "step_failed",  # the detector's step raised (a defect, logged; the other streams go on)
    "suspected_forgery",  # k jumps more than max_jump ahead (fmguard.runtime.sequencing)
    "restart_refused",  # k = 0 after k > 0 with sequence restarts refused
    "not_admitted",  # a new stream id the admission policy does not admit (fmguard.limits)
    "stream_limit",  # a new stream id beyond max_streams
    "stream_rate",  # a new stream id beyond new_streams_per_s
    "too_many_channels",  # a new stream whose first sample has more than max_channels
)


class PayloadError(ValueError):
    """A measurement the service rejects; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str, k: int | None = None) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.k = k


@dataclass(slots=True)
class Measurement:
    """One decoded sample ``y~[k]`` of a stream (``t`` is the sender's clock, seconds)."""

    k: int
    y: np.ndarray
    t: float | None = None


_Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]


class MeasurementJSON(BaseModel):
    """The JSON measurement schema (validated by pydantic-core, ~3 us per 34-channel sample)."""

    model_config = ConfigDict(extra="forbid")

    k: Annotated[int, Field(ge=0, le=MAX_SEQ, strict=True)]
    t: _Finite | None = None
    y: list[_Finite]


_PYDANTIC_REASON = {
    "json_invalid": "invalid_json",
    "json_type": "invalid_json",
    "model_type": "not_an_object",
    "model_attributes_type": "not_an_object",
    "extra_forbidden": "unknown_field",
    "missing": "missing_field",
    "finite_number": "non_finite",
}


def _reason_of(exc: ValidationError) -> tuple[str, str]:
    err = exc.errors(include_url=False)[0]
    reason = _PYDANTIC_REASON.get(err["type"], "wrong_type")
    loc = ".".join(str(p) for p in err["loc"]) or "payload"
    return reason, f"{loc}: {err['msg']}"


def base_encoding(encoding: str) -> str:
    """``application/json;schema`` -> ``application/json``."""
    return encoding.split(";", 1)[0].strip().lower()


def decode(
    payload: bytes,
    encoding: str,
    attachment: bytes | None = None,
    *,
    m: int | None = None,
    max_bytes: int = MAX_PAYLOAD_BYTES,
    max_channels: int = MAX_CHANNELS,
) -> Measurement:
    """Decode and validate one measurement; ``m`` (if known) is the stream's channel count,
    ``max_channels`` the most a new stream (``m=None``) may have (``too_many_channels``).

    Raises :class:`PayloadError` with the reason; never returns a non-finite or mis-sized ``y``.
    """
    n = len(payload)
    if n == 0:
        raise PayloadError("empty", "empty payload")
    if n > max_bytes:
        raise PayloadError("oversized", f"{n} bytes > limit {max_bytes}")
    enc = BINARY_ENCODING if encoding == BINARY_ENCODING else base_encoding(encoding)
    if enc == BINARY_ENCODING:  # first: the fast path
        if n % 8:
            raise PayloadError("truncated_binary", f"{n} bytes is not a whole number of float64")
        if attachment is None or len(attachment) != ATTACHMENT.size:
            got = "none" if attachment is None else f"{len(attachment)} bytes"
            raise PayloadError(
                "bad_attachment", f"binary samples need a {ATTACHMENT.size}-byte <qd attachment "
                f"(k, t), got {got}",
            )  # fmt: skip
        k, t = ATTACHMENT.unpack(attachment)
        if k < 0:
            raise PayloadError("wrong_type", f"k must be >= 0, got {k}")
        if math.isnan(t):
            t = None
        elif math.isinf(t):
            raise PayloadError("non_finite", "t is infinite", k)
        # a read-only view of the payload (no copy) in native float64
        y = np.frombuffer(payload, dtype=np.float64 if _LITTLE else "<f8")
        if not _LITTLE:
            y = y.astype(np.float64)
        if not np.isfinite(y).all():
            raise PayloadError("non_finite", "y contains NaN or inf", k)
    elif enc in JSON_ENCODINGS or enc in DEFAULT_ENCODINGS:
        try:
            msg = MeasurementJSON.model_validate_json(payload)
        except ValidationError as exc:
            reason, detail = _reason_of(exc)
            if reason == "invalid_json" and enc in DEFAULT_ENCODINGS:
                raise PayloadError(
                    "unsupported_encoding",
                    f"encoding {encoding!r} (a Zenoh default) is read as JSON, and this payload "
                    f"is not JSON ({detail}); publish binary samples with {BINARY_ENCODING}",
                ) from None
            raise PayloadError(reason, detail) from None
        y = np.asarray(msg.y, dtype=np.float64)
        k, t = msg.k, msg.t
    else:
        raise PayloadError(
            "unsupported_encoding",
            f"encoding {encoding!r}; publish with encoding {JSON_ENCODING} or {BINARY_ENCODING}"
            " (or JSON with a Zenoh default encoding)",
        )
    if y.size == 0 or y.size > MAX_CHANNELS:
        raise PayloadError("wrong_length", f"y has {y.size} channels (1..{MAX_CHANNELS})", k)
    if m is None and y.size > max_channels:
        raise PayloadError(
            "too_many_channels", f"y has {y.size} channels, a new stream at most {max_channels}", k
        )
    if m is not None and y.size != m:
        raise PayloadError("wrong_length", f"y has {y.size} channels, the stream has {m}", k)
    return Measurement(k, y, t)


# --------------------------------------------------------------------------- encoders
def encode_json(k: int, y: Any, t: float | None = None) -> tuple[bytes, str, None]:
    """``(payload, encoding, attachment)`` of a JSON measurement."""
    d: dict[str, Any] = {"k": int(k), "y": np.asarray(y, dtype=np.float64).tolist()}
    if t is not None:
        d["t"] = float(t)
    return json.dumps(d, separators=(",", ":")).encode(), JSON_ENCODING, None


def encode_binary(k: int, y: Any, t: float | None = None) -> tuple[bytes, str, bytes]:
    """``(payload, encoding, attachment)`` of a binary measurement."""
    payload = np.ascontiguousarray(y, dtype="<f8").tobytes()
    att = ATTACHMENT.pack(int(k), math.nan if t is None else float(t))
    return payload, BINARY_ENCODING, att


def encode_error(stream: str, reason: str, detail: str, k: int | None = None) -> bytes:
    """The JSON answer on ``<prefix>/<id>/errors`` for one rejected sample."""
    return json.dumps({"stream": stream, "k": k, "reason": reason, "detail": detail}).encode()


def encode_estimate(stream: str, seq: int, step: Step, t: float | None) -> bytes:
    """The JSON message on ``<prefix>/<id>/estimates`` (and ``/alarms``) for one step.

    The document is :class:`fmguard.models.EstimateMessage`, written from a dict with exactly
    its fields (a model instance per step would cost more than the encoding itself).
    ``k`` is the sample's sequence number as published; ``step`` the detector's own count
    (they differ by the samples seen before the stream's first, and by dropped gaps).
    """
    return to_json(
        {
            "stream": stream,
            "k": seq,
            "step": step.k,
            "phase": step.phase.value,
            "t": t,
            "y_hat": None if step.y_hat is None else step.y_hat.tolist(),
            "estimate": None if step.estimate is None else step.estimate.tolist(),
            "g_s": step.g_s,
            "tau_s": step.tau_s,
            "alarm": step.alarm,
            "missing": step.missing,
            "test": step.test,
            "events": step.events,
        },
        fallback=_plain,
    )


def _plain(x: Any) -> Any:
    """numpy scalars (``np.float64`` is a float already) as Python numbers for :func:`to_json`."""
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"cannot encode {type(x).__name__} in an estimate")


def _nan(x: float | None) -> float:
    return math.nan if x is None else x


def encode_estimate_binary(stream: str, seq: int, step: Step, t: float | None) -> bytes:
    """The binary form of :func:`encode_estimate` (``stream`` is in the key, not the payload):
    :data:`ESTIMATE_HEADER`, then ``y_hat`` and ``estimate`` as little-endian float64 (``m``
    NaNs for an absent one)."""
    y_hat, estimate = step.y_hat, step.estimate
    either = y_hat if y_hat is not None else estimate
    assert either is not None  # every step has a forecast or an estimate (warmup: y itself)
    g_s, tau_s = step.g_s, step.tau_s
    head = ESTIMATE_HEADER.pack(
        seq,
        step.k,
        math.nan if t is None else t,
        math.nan if g_s is None else g_s,
        math.nan if tau_s is None else tau_s,
        _PHASE_INDEX[step.phase],
        step.alarm,
        step.missing,
        _mask(step.tests, TEST_BITS, _TEST_MASKS),
        _mask(step.events, EVENT_BITS, _EVENT_MASKS),
    )
    m = either.size
    a = _nan_bytes(m) if y_hat is None else _le_bytes(y_hat)
    b = _nan_bytes(m) if estimate is None else _le_bytes(estimate)
    return b"".join((head, a, b))


def decode_estimate(payload: bytes, encoding: str = JSON_ENCODING) -> dict[str, Any]:
    """An estimate message (JSON or binary) as the JSON form's dict (binary: no ``stream``)."""
    if base_encoding(encoding) != BINARY_ENCODING:
        return json.loads(payload)
    k, step, t, g_s, tau_s, phase, alarm, missing, tests, events = ESTIMATE_HEADER.unpack_from(
        payload
    )
    vec = np.frombuffer(payload, "<f8", offset=ESTIMATE_HEADER.size).reshape(2, -1)

    def opt(x: float) -> float | None:
        return None if math.isnan(x) else x

    def arr(a: np.ndarray) -> list[float] | None:
        return None if np.isnan(a).all() else a.tolist()

    return {
        "k": k,
        "step": step,
        "phase": PHASES[phase],
        "t": opt(t),
        "y_hat": arr(vec[0]),
        "estimate": arr(vec[1]),
        "g_s": opt(g_s),
        "tau_s": opt(tau_s),
        "alarm": bool(alarm),
        "missing": bool(missing),
        "test": "+".join(_names(tests, TEST_BITS)) or None,
        "events": _names(events, EVENT_BITS),
    }
