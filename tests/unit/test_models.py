"""One model per document: the encoders write exactly what the models describe."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fmguard.clients.listener import AlarmEvent
from fmguard.engine import Phase, Step
from fmguard.models import AlarmRecord, EstimateMessage, StreamStatus
from fmguard.payloads import encode_estimate
from fmguard.runtime import StreamSpec, StreamState

Y = np.array([1.0, -2.5, 3.25])
STEPS = [
    Step(3, Phase.WARMUP, Y, None, None, None, None, False, Y),
    Step(60, Phase.ONLINE, Y, Y - 1, np.ones(3), 20.5, 12.8, True, Y - 1),
    Step(61, Phase.ONLINE, None, Y, None, None, 12.8, False, Y, missing=True),
]


@pytest.mark.parametrize("step", STEPS)
@pytest.mark.parametrize("t", [None, 1.7e9])
def test_encode_estimate_writes_exactly_the_estimate_message(step, t):
    payload = encode_estimate("grid", 41, step, t)
    d = json.loads(payload)
    assert list(d) == list(EstimateMessage.model_fields)  # same fields, same order
    msg = EstimateMessage.model_validate_json(payload)
    assert msg.model_dump() == d and not msg.model_extra
    assert msg.k == 41 and msg.step == step.k and msg.t == t


def test_the_listener_reads_the_shared_model():
    assert AlarmEvent is EstimateMessage
    newer = EstimateMessage.model_validate({**json.loads(encode_estimate("g", 1, STEPS[1], None)),
                                            "added_later": 1})  # fmt: skip
    assert newer.model_extra == {"added_later": 1}


def test_status_document_is_the_stream_status_model():
    st = StreamState("s", StreamSpec(channels=3), "ar")
    doc = st.status({"name": "ar"})
    assert isinstance(doc, StreamStatus)
    d = doc.model_dump()
    assert d["id"] == "s" and d["phase"] == "warmup" and d["calibration"]["T_c"] == 500
    assert list(d) == list(StreamStatus.model_fields)
    assert StreamStatus.model_validate_json(doc.model_dump_json()) == doc


def test_alarm_record_is_frozen_and_the_api_requires_its_id():
    from fmguard.api.schemas import AlarmPublic

    rec = AlarmRecord(
        stream="s", k=5, step=6, t=None, g_s=2.0, tau_s=1.0, y_tilde=[1.0], y_hat=[0.0], at=0.0
    )
    with pytest.raises(ValueError):
        rec.k = 6
    with pytest.raises(ValueError):
        AlarmPublic.model_validate(rec, from_attributes=True)  # no id yet
    stored = AlarmPublic.model_validate(rec.model_copy(update={"id": 1}), from_attributes=True)
    assert stored.id == 1 and stored.model_dump(exclude={"id"}) == rec.model_dump(exclude={"id"})
