"""Zenoh access control: a publisher outside the ACL cannot feed the service (issue 12).

Real parts only: a Zenoh router (the Python package in router mode) on loopback with an
``access_control`` section and user-password authentication (``transport/auth/usrpwd``), the
real service (:class:`fmguard.serve.Service`, in a thread) connected as user ``service``, and
client sessions as ``plant-a`` (may publish ``fmguard/a/measurements`` only), ``intruder``
(authenticated, no publish rule), a wrong password and no credentials. Over plain TCP the
subjects are matched by username; ``deploy/zenoh/router-tls-acl.json5`` matches them by
certificate common name instead (deploy/README.md, "Restricting publishers").
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh
from fmguard.api.config import Settings
from fmguard.payloads import encode_json
from fmguard.serve import Service
from fmguard.simulators.processes.launch import free_port, wait_until
from fmguard.zenoh_flags import make_config

USERS = {"plant-a": "plant-a-password", "service": "service-password", "intruder": "intr-pw"}

ACL = {
    "enabled": True,
    "default_permission": "deny",
    "rules": [
        # plant-a: publish its own stream's measurements, see who subscribes to them
        {"id": "a publishes", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": ["fmguard/a/measurements"]},
        {"id": "publishers see subscribers", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": ["fmguard/*/measurements"]},
        # the service: subscribe to every stream's measurements and have them delivered;
        # publish and serve its own outputs
        {"id": "service subscribes", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": ["fmguard/*/measurements"]},
        {"id": "measurements to the service", "permission": "allow", "flows": ["egress"],
         "messages": ["put"], "key_exprs": ["fmguard/*/measurements"]},
        {"id": "service outputs", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["put", "declare_subscriber", "declare_queryable", "query", "reply"],
         "key_exprs": ["fmguard/*/estimates", "fmguard/*/alarms", "fmguard/*/errors",
                       "fmguard/*/status", "fmguard/*/primary", "fmguard/*/primary_state"]},
    ],
    "subjects": [
        {"id": "plant-a", "usernames": ["plant-a"]},
        {"id": "service", "usernames": ["service"]},
        {"id": "intruder", "usernames": ["intruder"]},
    ],
    "policies": [
        {"rules": ["a publishes", "publishers see subscribers"], "subjects": ["plant-a"]},
        {"rules": ["service subscribes", "measurements to the service", "service outputs"],
         "subjects": ["service"]},
        # authenticated, but no rule lets it publish: it may only see the subscriptions
        {"rules": ["publishers see subscribers"], "subjects": ["intruder"]},
    ],
}  # fmt: skip


def client_config(endpoint: str, user: str | None, password: str | None = None) -> zenoh.Config:
    conf = make_config("client", connect=[endpoint])
    if user is not None:
        creds = {"user": user, "password": password or USERS[user]}
        conf.insert_json5("transport/auth/usrpwd", json.dumps(creds))
    return conf


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    users = tmp_path_factory.mktemp("acl") / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = make_config("router", listen=[endpoint])
    conf.insert_json5("access_control", json.dumps(ACL))
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"dictionary_file": str(users)}))
    with zenoh.open(conf):
        yield endpoint


@pytest.fixture
def acl_service(acl_router, tmp_path):
    s = Settings(db=str(tmp_path / "acl.db"), http=False)
    svc = Service(s, client_config(acl_router, "service"), defaults={"L": 20, "T_c": 20})
    svc.start()
    yield svc
    svc.stop()


def publish(endpoint: str, user: str, stream: str, ks, password: str | None = None) -> bool:
    """Publish samples ``ks`` of ``stream`` as ``user``; whether the publisher matched."""
    with zenoh.open(client_config(endpoint, user, password)) as session:
        pub = session.declare_publisher(
            f"fmguard/{stream}/measurements", congestion_control=zenoh.CongestionControl.BLOCK
        )
        try:
            matched = wait_until(lambda: pub.matching_status.matching, 5)
        except TimeoutError:
            matched = False
        time.sleep(0.2)  # the first message right after matching can be lost (field notes 4)
        for k in ks:
            payload, encoding, attachment = encode_json(k, np.array([np.sin(k), np.cos(k)]), None)
            pub.put(payload, encoding=encoding, attachment=attachment)
        time.sleep(0.5)
        return bool(matched)


def samples(svc: Service, stream: str) -> int:
    st = svc.runtime.streams.get(stream)
    return 0 if st is None else (st.last_seq or 0) + 1


def test_a_publisher_outside_the_acl_cannot_feed_the_service(acl_router, acl_service):
    svc = acl_service
    # the allowed plant: its samples reach the service
    assert publish(acl_router, "plant-a", "a", range(10))
    wait_until(lambda: samples(svc, "a") == 10, 10, what="plant-a's 10 samples")

    # an authenticated intruder: its publishers match (it sees the service's subscription, so
    # it does send), but the router drops its puts, on any stream
    assert publish(acl_router, "intruder", "a", range(10, 20))
    assert publish(acl_router, "intruder", "b", range(10))
    time.sleep(0.5)
    assert samples(svc, "a") == 10 and "b" not in svc.runtime.streams

    # the allowed plant outside its own key: dropped too (rules are per key)
    publish(acl_router, "plant-a", "b", range(10))
    time.sleep(0.5)
    assert "b" not in svc.runtime.streams

    # the plant again: still accepted (the intruder changed nothing)
    publish(acl_router, "plant-a", "a", range(10, 15))
    wait_until(lambda: samples(svc, "a") == 15, 10, what="plant-a's next 5 samples")


@pytest.mark.parametrize(
    ("user", "password"), [("intruder", "wrong"), ("nobody", "x"), (None, None)]
)
def test_unauthenticated_sessions_are_refused(acl_router, user, password):
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(acl_router, user, password))
