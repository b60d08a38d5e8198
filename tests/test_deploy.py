"""deploy/: every file parses, and every command it runs is one the fmguard CLI accepts.

Zenoh configs are read by Zenoh's own loader (strict: an unknown field or a bad value is an
error, so this is a schema check, not just json5 syntax); compose with PyYAML; units as INI.
The mesh configs are also opened for real (ports moved to free loopback ports).
"""

from __future__ import annotations

import configparser
import json
import shlex
import time
from pathlib import Path

import pytest
from fmguard.cli import build_parser

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
ZENOH_FILES = sorted((DEPLOY / "zenoh").glob("*.json5"))
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
FMGUARD_BIN = "/opt/fmguard/.venv/bin/fmguard"


def accepts(argv: list[str]) -> None:
    """The fmguard parser takes ``argv`` (argparse exits on an unknown flag or bad value)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"fmguard rejects {shlex.join(argv)} (exit {exc.code})")
    assert getattr(args, "_run", None) is not None, argv


def test_the_expected_files_exist():
    names = {p.name for p in ZENOH_FILES}
    assert {"router-a.json5", "router-b.json5", "client.json5", "router-tls-acl.json5"} <= names
    assert {p.name for p in UNITS} == {
        "zenoh-router@.service", "fmguard-serve.service", "fmguard-plant@.service",
        "fmguard-attack@.service", "fmguard-operator@.service",
    }  # fmt: skip
    for f in ("Dockerfile", "compose.yaml", "fmguard.env", "README.md"):
        assert (DEPLOY / f).is_file(), f


@pytest.mark.parametrize("path", ZENOH_FILES, ids=lambda p: p.name)
def test_zenoh_configs_load_with_zenohs_own_parser(path):
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    mode = json.loads(conf.get_json("mode"))
    assert mode in ("router", "client")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_zenoh_parser_is_strict_so_the_check_means_something(tmp_path):
    import zenoh

    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "router", scouting: { multicst: { enabled: false } } }')
    with pytest.raises(Exception, match="unknown field"):
        zenoh.Config.from_file(str(bad))


def test_the_two_routers_form_a_mesh():
    import zenoh

    a = zenoh.Config.from_file(str(DEPLOY / "zenoh/router-a.json5"))
    b = zenoh.Config.from_file(str(DEPLOY / "zenoh/router-b.json5"))
    assert json.loads(a.get_json("connect/endpoints")) == ["tcp/router-b:7447"]
    assert json.loads(b.get_json("connect/endpoints")) == ["tcp/router-a:7447"]
    for c in (a, b):
        assert json.loads(c.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    client = zenoh.Config.from_file(str(DEPLOY / "zenoh/client.json5"))
    assert json.loads(client.get_json("connect/endpoints")) == [
        "tcp/router-a:7447",
        "tcp/router-b:7447",
    ]
    tls = zenoh.Config.from_file(str(DEPLOY / "zenoh/router-tls-acl.json5"))
    assert json.loads(tls.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(tls.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rule_ids = {r["id"] for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"]}
    for pol in acl["policies"]:
        assert set(pol["rules"]) <= rule_ids and set(pol["subjects"]) <= subject_ids
    plants = next(p for p in acl["policies"] if p["id"] == "plants")
    plant_keys = {k for r in acl["rules"] if r["id"] in plants["rules"] for k in r["key_exprs"]}
    assert "fmguard/*/alarms" not in plant_keys  # a plant cannot forge alarms


def test_mesh_configs_route_a_sample_from_router_a_to_router_b(free_port, wait_for):
    """Open both routers from their files (endpoints moved to loopback) and route through."""
    import zenoh
    from fmguard.zenoh_flags import make_config

    pa, pb = free_port(), free_port()
    confs = []
    for name, port, other in (("router-a", pa, pb), ("router-b", pb, pa)):
        c = zenoh.Config.from_file(str(DEPLOY / f"zenoh/{name}.json5"))
        c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{other}"]))
        confs.append(c)
    ra, rb = zenoh.open(confs[0]), zenoh.open(confs[1])
    ca = zenoh.open(make_config("client", connect=[f"tcp/127.0.0.1:{pa}"]))
    cb = zenoh.open(make_config("client", connect=[f"tcp/127.0.0.1:{pb}"]))
    got = []
    try:
        sub = cb.declare_subscriber(
            "fmguard/mesh/alarms", lambda s: got.append(s.payload.to_bytes())
        )
        pub = ca.declare_publisher("fmguard/mesh/alarms")
        wait_for(lambda: pub.matching_status.matching, 10, what="match across the mesh")
        time.sleep(0.2)
        pub.put(b"across")
        wait_for(lambda: got, 5, what="the sample on router b's client")
        assert got == [b"across"]
        sub.undeclare()
        pub.undeclare()
    finally:
        for s in (ca, cb, ra, rb):
            s.close()


def _units() -> list[tuple[Path, configparser.ConfigParser]]:
    out = []
    for path in UNITS:
        cp = configparser.ConfigParser(strict=False, interpolation=None)
        cp.optionxform = str  # systemd keys are case-sensitive
        cp.read(path)
        out.append((path, cp))
    return out


@pytest.mark.parametrize("path,unit", _units(), ids=lambda v: getattr(v, "name", ""))
def test_systemd_units_parse_and_run_commands_fmguard_accepts(path, unit):
    assert {"Unit", "Service"} <= set(unit.sections()), path.name
    argv = shlex.split(unit["Service"]["ExecStart"].replace("%i", "grid14"))
    assert unit["Service"].get("KillSignal", "SIGTERM") == "SIGTERM"
    if path.name.startswith("zenoh-router"):
        assert argv[0].endswith("zenohd") and argv[1] == "-c"
        for inst in ("a", "b"):
            cfg = argv[2].replace("grid14", inst).replace("/etc/fmguard/", "")
            assert (DEPLOY / cfg).is_file(), cfg
        return
    assert argv[0] == FMGUARD_BIN, path.name
    accepts(argv[1:])
    assert argv[1] == path.name.split("@")[0].split(".")[0].removeprefix("fmguard-")


def test_service_unit_keeps_state_in_var_lib_and_reads_the_env_file():
    unit = dict(_units())[DEPLOY / "systemd/fmguard-serve.service"]
    assert unit["Service"]["StateDirectory"] == "fmguard"
    assert unit["Service"]["EnvironmentFile"] == "/etc/fmguard/fmguard.env"
    assert "--db /var/lib/fmguard/fmguard.db" in unit["Service"]["ExecStart"]


def test_env_file_is_a_valid_service_configuration(monkeypatch):
    from fmguard.api.config import Settings

    values = {}
    for line in (DEPLOY / "fmguard.env").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            values[key] = value
    for k in list(__import__("os").environ):
        if k.startswith("FMGUARD_"):
            monkeypatch.delenv(k)
    for k, v in values.items():
        monkeypatch.setenv(k, v)
    s = Settings()
    assert s.http_host == "0.0.0.0" and s.token  # non-loopback only with a token
    assert s.db == "/var/lib/fmguard/fmguard.db"
    monkeypatch.delenv("FMGUARD_TOKEN")
    with pytest.raises(ValueError, match="refusing to bind"):
        Settings()


def test_compose_file_parses_and_its_commands_are_accepted():
    import yaml  # PyYAML, in the test extra

    doc = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = doc["services"]
    assert {"router-a", "router-b", "service", "plant", "attacker", "operator"} <= set(services)
    for name in ("router-a", "router-b"):
        cmd = services[name]["command"]
        assert cmd[0] == "-c" and (DEPLOY / "zenoh" / Path(cmd[1]).name).is_file()
    for name in ("service", "plant", "attacker", "operator"):
        svc = services[name]
        assert svc["build"]["dockerfile"] == "deploy/Dockerfile"
        accepts(svc["command"])
        # every fmguard process is a client of the mesh
        assert svc["command"][svc["command"].index("-m") + 1] == "client"
    assert services["service"]["env_file"] == ["fmguard.env"]
    assert "fmguard-data" in doc["volumes"]


def test_dockerfile_entrypoint_and_default_command_are_accepted():
    text = (DEPLOY / "Dockerfile").read_text()
    lines = {
        ln.split(" ", 1)[0]: ln.split(" ", 1)[1] for ln in text.splitlines() if ln[:1].isupper()
    }
    assert json.loads(lines["ENTRYPOINT"]) == ["fmguard"]
    accepts(json.loads(lines["CMD"]))
    assert lines["FROM"].startswith("python:3.11")
    for pkg in ("service", "simulators", "clients"):
        assert f"COPY {pkg} ./{pkg}" in text
