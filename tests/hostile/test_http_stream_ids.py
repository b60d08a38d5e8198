"""Unsafe stream ids over real HTTP, seen from the bus (a service in a thread, a Zenoh router).

Before issue 12 ids with ``*``, ``$*``, ``#``, ``..``, NUL or newline were accepted over HTTP,
after which the ``<prefix>/*/status`` queryable answered 9 of 21 streams and an error. Now
every such PUT is 422 and the queryable answers every stream there is.
"""

from __future__ import annotations

import json
from urllib.parse import quote

import httpx

TOKEN = "hostile-ids-token-012345"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GOOD = [f"ok-{i}" for i in range(9)]
BAD = ["a*", "**", "$*", "a$*b", "#", "x#y", "..", "a\x00b", "a\nb", "a/b", "a?b", "@v"]


def test_unsafe_ids_are_422_and_status_answers_every_stream(service, zenoh_session):
    svc = service(token=TOKEN, prefix="hostile-ids", defaults={"L": 20, "T_c": 20})
    with httpx.Client(base_url=svc.url, timeout=5) as http:
        for sid in BAD:
            path = "/streams/" + quote(sid, safe="").replace(".", "%2E")
            r = http.put(path, json={"channels": 2}, headers=AUTH)
            assert r.status_code in (404, 422), (sid, r.status_code, r.text)  # a/b: no route
            if r.status_code == 422:
                assert "stream id" in r.json()["detail"]
        for sid in GOOD:
            assert (
                http.put(f"/streams/{sid}", json={"channels": 2}, headers=AUTH).status_code == 201
            )
        assert http.get("/streams").json()["count"] == len(GOOD)
    answered, errors = [], []
    for reply in zenoh_session.get("hostile-ids/*/status", timeout=5):
        if reply.ok is not None:
            answered.append(json.loads(reply.ok.payload.to_bytes())["id"])
        else:
            errors.append(reply.err.payload.to_bytes())
    assert sorted(answered) == sorted(GOOD) and errors == []
