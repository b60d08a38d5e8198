"""The common Zenoh flags (fmguard.zenoh_flags): loopback defaults, multicast off, overrides."""

from __future__ import annotations

import argparse
import json

import pytest
from fmguard.zenoh_flags import ZenohConfigError, add_zenoh_args, make_config, zenoh_config


def parse(*argv: str, default_listen: bool = True):
    p = argparse.ArgumentParser()
    add_zenoh_args(p, default_listen=default_listen)
    return zenoh_config(p.parse_args(list(argv)))


def get(conf, key):
    return json.loads(conf.get_json(key))


def test_defaults_are_loopback_peer_without_multicast():
    conf = parse()
    assert get(conf, "mode") == "peer"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(conf, "scouting/multicast/enabled") is False


def test_clients_connect_to_the_default_endpoint():
    conf = parse("-m", "client", default_listen=False)
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]


def test_peer_with_connect_listens_on_ephemeral_loopback_only():
    conf = parse("-e", "tcp/127.0.0.1:9000", "-e", "tcp/127.0.0.1:9001")
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]


def test_flags_config_file_and_cfg(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "router", scouting: { multicast: { enabled: true } } }')
    conf = parse("-c", str(f), "-m", "router", "-l", "tcp/127.0.0.1:7999",
                 "--multicast-scouting", "--cfg", "timestamping/enabled:true")  # fmt: skip
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert get(conf, "scouting/multicast/enabled") is True
    assert get(conf, "timestamping/enabled") is True
    assert get(parse("--no-multicast-scouting"), "scouting/multicast/enabled") is False


def test_config_file_mode_and_endpoints_stand_unless_flags_override(tmp_path):
    f = tmp_path / "client.json5"
    f.write_text(
        '{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7501", "tcp/127.0.0.1:7502"] },'
        " scouting: { multicast: { enabled: true } } }"
    )
    conf = parse("-c", str(f), default_listen=False)
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7501", "tcp/127.0.0.1:7502"]
    assert get(conf, "scouting/multicast/enabled") is False  # off unless asked for
    conf = parse("-c", str(f), "-m", "peer", "-e", "tcp/127.0.0.1:7600")
    assert get(conf, "mode") == "peer"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7600"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "satellite"}, "mode"),
        ({"config_file": "/nonexistent.json5"}, "not found"),
        ({"cfg": ["novalue"]}, "KEY:VALUE"),
    ],
)
def test_bad_flags_raise_value_errors(kwargs, match):
    with pytest.raises(ZenohConfigError, match=match):
        make_config(**kwargs)


def test_two_sessions_talk_over_loopback(free_port, wait_for):
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    got = []
    with zenoh.open(make_config("peer", listen=[ep])) as a:
        with zenoh.open(make_config("client", connect=[ep])) as b:
            a.declare_subscriber("t/x", lambda s: got.append(s.payload.to_bytes()))
            pub = b.declare_publisher("t/x")
            wait_for(lambda: pub.matching_status, 10)
            wait_for(lambda: pub.put(b"hi") or got, 10)
    assert got[0] == b"hi"


def test_the_service_sizes_its_estimates_queue_unless_told_otherwise(tmp_path):
    from fmguard.zenoh_flags import SERVICE_TRANSPORT, service_transport

    key = "transport/link/tx/queue/size/data_low"
    conf = make_config()
    assert get(conf, key) == 2  # Zenoh's own default
    assert service_transport(conf) == SERVICE_TRANSPORT
    assert get(conf, key) == 16
    # a value the operator chose stands, from --cfg or from a config file
    conf = make_config(cfg=[f"{key}:8"])
    assert service_transport(conf) == {}
    assert get(conf, key) == 8
    f = tmp_path / "z.json5"
    f.write_text('{mode: "peer", transport: {link: {tx: {queue: {size: {data_low: 4}}}}}}')
    conf = make_config(config_file=str(f))
    assert service_transport(conf) == {} and get(conf, key) == 4
