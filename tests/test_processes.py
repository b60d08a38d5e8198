"""The bus processes' own logic: flags, attack chains, the adaptive attacker, the demo's
detection rule, bad input, and the operator over the bus against the in-process detector."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np
import pytest
from fmguard.cli import build_parser
from fmguard.simulators.processes import attack as attack_mod
from fmguard.simulators.processes.attack import AttackSpec, Relay, build_attack, specs_from_args
from fmguard.simulators.processes.common import (
    Keys,
    ProcessError,
    check_stream_id,
    primary_detector,
    wait_alive,
)
from fmguard.simulators.processes.demo import binom_tail, format_table, phase_metrics
from fmguard.simulators.processes.launch import REPO, Proc


def parse(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def test_cli_registers_the_process_commands():
    a = parse("plant", "--model", "ieee14", "--stream", "g", "--lockstep", "--steps", "5")
    assert a.model == "ieee14" and a.lockstep and a.steps == 5 and a.mode is None
    assert a.connect == [] and a._zenoh_default_listen is False  # clients of the service
    a = parse("attack", "--stream", "g", "--kind", "replay", "--start", "5", "--kind", "bias",
              "--start", "9", "--stop", "12")  # fmt: skip
    assert [(s.kind, s.start, s.stop) for s in specs_from_args(a)] == [
        ("replay", 5, 12),
        ("bias", 9, None),
    ]
    a = parse("operator", "--stream", "g", "--model", "mass-spring", "--mitigated")
    assert a.mitigated
    assert parse("demo", "--out", "x").out == "x"
    with pytest.raises(SystemExit):
        parse("plant", "--model", "ieee14", "--stream", "g", "--lockstep", "--rate", "3")


def test_attack_flags_are_checked():
    a = parse("attack", "--stream", "g", "--kind", "replay", "--kind", "bias", "--start", "3")
    with pytest.raises(ProcessError, match="one --start per --kind"):
        specs_from_args(a)
    with pytest.raises(ProcessError, match="needs --model"):
        build_attack(AttackSpec("stealthy", 10, 20), model=None, options={})
    with pytest.raises(ProcessError, match="needs a --stop"):
        build_attack(AttackSpec("stealthy", 10), model="mass-spring", options={})
    with pytest.raises(ProcessError, match="record-len"):
        build_attack(AttackSpec("replay", 5), model=None, options={"record_len": 11})
    with pytest.raises(ProcessError, match="mass-spring"):
        build_attack(AttackSpec("adaptive", 10, 20), model="ieee14", options={})
    for bad in ("", "a/b", "a*", "x$y"):
        with pytest.raises(ProcessError):
            check_stream_id(bad)


def test_bad_flags_exit_2_with_a_message_not_a_traceback():
    r = subprocess.run(
        [sys.executable, "-m", "fmguard.cli", "attack", "--stream", "a/b", "--kind", "bias",
         "--start", "0", "-m", "client", "-e", "tcp/127.0.0.1:1"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert r.returncode == 2
    assert "fmguard attack: stream id must be one key chunk" in r.stderr
    assert "Traceback" not in r.stderr


def test_chained_relay_replays_then_attacks_and_survives_a_gap():
    specs = [AttackSpec("replay", 5, 8), AttackSpec("bias", 10, 12)]
    attacks = [build_attack(s, model=None, options={"record_len": 2, "bias": 1.0}) for s in specs]
    relay = Relay(specs, attacks)
    out = {}
    for k in range(14):
        y, active = relay.apply(k, np.array([float(k)]))
        out[k] = (float(y[0]), active)
    # eq. (6): y[3], y[4] replayed from k_a = 5 until 8; then a bias of 1 on [10, 12)
    assert [out[k][0] for k in range(14)] == [0, 1, 2, 3, 4, 3, 4, 3, 8, 9, 11, 12, 12, 13]
    assert out[6][1] == ["replay"] and out[10][1] == ["bias"] and out[9][1] == []
    # a replay that missed its recording (a gap) is disabled, the relay goes on untouched
    specs = [AttackSpec("replay", 5, None)]
    relay = Relay(specs, [build_attack(specs[0], model=None, options={"record_len": 2})])
    y, active = relay.apply(6, np.array([6.0]))  # k = 3, 4 never seen
    assert float(y[0]) == 6.0 and active == [] and relay.errors == 1


def test_adaptive_attacker_shrinks_under_g_s_pressure_and_stays_stealthy():
    spec = AttackSpec("adaptive", 10, 30)
    adv = build_attack(spec, model="mass-spring", options={"adapt_rho": 0.5, "adapt_eta": 0.5})
    assert isinstance(adv, attack_mod.Adaptive)
    full = adv.inner.a[0]
    y = np.zeros(3)
    np.testing.assert_allclose(adv.apply(10, y), full)
    adv.observe(10, g_s=20.0, tau_s=10.0)  # g_s above rho tau_s: scale halves
    assert adv.scale == pytest.approx(0.5)
    np.testing.assert_allclose(adv.apply(11, y), 0.5 * adv.inner.a[1])
    adv.observe(10, g_s=0.0, tau_s=10.0)  # the same step again is ignored
    assert adv.scale == pytest.approx(0.5)
    adv.observe(11, g_s=1.0, tau_s=10.0)  # quiet: grows back by eta/2
    assert adv.scale == pytest.approx(0.625)
    # a scaled Theorem 1 attack has non-centrality scale^2 Delta tau* <= the budget
    det = primary_detector("mass-spring")
    d = adv.inner.delta[0] * adv.scale
    assert d @ np.linalg.solve(det.Sigma_p, d) <= adv.inner.budget + 1e-12


def test_detection_rule_needs_more_than_a_false_alarm():
    # one alarm in 51 steps at alpha = 0.001: p = 0.05, not a detection
    alarms = {k: k == 960 for k in range(950, 1001)}
    r = phase_metrics(alarms, (950, 1001), 0.001, attack=True)
    assert r["alarms"] == 1 and not r["detected"] and r["delay"] is None
    assert r["p_value"] == pytest.approx(1 - 0.999**51, rel=1e-9)
    alarms.update({961: True, 963: True})
    r = phase_metrics(alarms, (950, 1001), 0.001, attack=True)
    assert r["detected"] and r["delay"] == 10 and r["delay_s"] == pytest.approx(0.2)
    assert r["alarm_rate"] == pytest.approx(3 / 51)
    assert binom_tail(0, 10, 0.5) == 1.0
    assert binom_tail(10, 10, 0.5) == pytest.approx(0.5**10)
    # steps without a test (warmup, calibration) are not counted
    r = phase_metrics({5: False}, (0, 100), 0.01, attack=False)
    assert r["steps"] == 1 and r["alarm_rate"] == 0.0
    table = format_table({"nominal": {"g_s": r, "g_p": r}})
    assert table.splitlines()[1].split()[:3] == ["nominal", "g_s", "1"]


def test_operator_over_the_bus_equals_the_in_process_observer(
    zenoh_router, zenoh_session, collector, tmp_path, wait_for
):
    """plant --direct at a fixed rate -> operator: every g_p equals the in-process value."""
    from fmguard.simulators.processes.common import make_plant

    z = ["-m", "client", "-e", zenoh_router]
    sid = "ms-op"
    prim = collector(zenoh_session, f"fmguard/{sid}/primary")
    state = collector(zenoh_session, f"fmguard/{sid}/primary_state")
    truth = collector(zenoh_session, f"fmguard/{sid}/truth")
    op = Proc("operator", ["operator", *z, "--stream", sid, "--model", "mass-spring"], tmp_path)
    wait_alive(zenoh_session, Keys("fmguard", sid), ["operator"], timeout=60)
    plant = Proc(
        "plant",
        ["plant", *z, "--stream", sid, "--model", "mass-spring", "--direct", "--rate", "200",
         "--seed", "7", "--steps", "80"],
        tmp_path,
    )  # fmt: skip
    try:
        assert plant.wait(60) == 0, plant.log()
        wait_for(lambda: len(prim) >= 80 and len(state) >= 80, 10, what="80 g_p")
    finally:
        plant.stop(5)
        assert op.stop(10) == 0 and not op.killed
    ref_plant, ref_op = make_plant("mass-spring", 7), primary_detector("mass-spring")
    ref = [ref_op.update(ref_plant.step()) for _ in range(80)]
    got = prim.snapshot()
    assert [d["k"] for d in got] == list(range(80))
    np.testing.assert_allclose([d["g_p"] for d in got], [r.g_p for r in ref], rtol=1e-9)
    assert all(d["alarm"] == (d["g_p"] > d["tau_p"]) for d in got)
    assert got[0]["tau_p"] == pytest.approx(12.838, abs=1e-3)
    np.testing.assert_allclose(state.snapshot()[5]["x_hat"], ref[5].x_hat, rtol=1e-9)
    # truth: x[k] before step k, y[k] = C x[k] + v[k] (the noise-free part matches C x)
    t = truth.snapshot()
    C = ref_op.C
    assert np.abs(np.asarray(t[3]["y"]) - C @ np.asarray(t[3]["x"])).max() < 0.05
    assert t[0]["k"] == 0 and t[0]["x"] == [1.0, 0.0]


def test_bad_samples_are_counted_and_never_crash_attacker_or_operator(
    zenoh_router, zenoh_session, collector, matched_publisher, tmp_path, wait_for
):
    from fmguard.payloads import encode_json

    z = ["-m", "client", "-e", zenoh_router]
    sid = "ms-bad"
    prim = collector(zenoh_session, f"fmguard/{sid}/primary")
    op = Proc("operator", ["operator", *z, "--stream", sid, "--model", "mass-spring"], tmp_path)
    wait_alive(zenoh_session, Keys("fmguard", sid), ["operator"], timeout=60)
    att = Proc(
        "attack", ["attack", *z, "--stream", sid, "--kind", "bias", "--start", "1",
                   "--bias", "0.5"], tmp_path,
    )  # fmt: skip
    wait_alive(zenoh_session, Keys("fmguard", sid), ["attack"], timeout=60)
    raw = matched_publisher(zenoh_session, f"fmguard/{sid}/raw")
    try:
        for junk in (b"", b"{not json", b'{"k": 0, "y": [1, "x", 3]}', b'{"k": 0, "y": [NaN]}'):
            raw.put(junk, encoding="application/json")
        raw.put(b"\x00" * 24, encoding="application/octet-stream")  # no attachment
        for k in range(3):
            payload, enc, _ = encode_json(k, [1.0, 0.31, -0.21])
            raw.put(payload, encoding=enc)
        raw.put(encode_json(5, [1.0, 2.0])[0], encoding="application/json")  # 2 channels
        wait_for(lambda: len(prim) >= 3, 10, what="3 relayed samples reach the operator")
        time.sleep(0.3)
        assert op.poll() is None and att.poll() is None
    finally:
        rc_att, rc_op = att.stop(10), op.stop(10)
    assert rc_att == 0 and rc_op == 0
    got = prim.snapshot()
    assert [d["k"] for d in got] == [0, 1, 2]  # the 2-channel sample was not usable
    assert not got[0]["alarm"] and got[1]["g_p"] > got[0]["tau_p"]  # the 0.5 bias from k=1
    assert "relayed 4 samples (5 unreadable, 0 attack errors)" in att.log()
    assert "3 steps" in op.log() and "1 unusable" in op.log()
