"""The pure parts of the bus/runtime hardening: sequence decisions against forged jumps, the
intake's gate and shedding, the limits and admission rule, the alarm log as runs."""

from __future__ import annotations

import doctest
import time

import numpy as np
import pytest
from fmguard import limits as limits_module
from fmguard.limits import LimitError, Limits, admission, memory_bytes
from fmguard.models import AlarmRecord
from fmguard.payloads import REASONS, PayloadError, decode, encode_json
from fmguard.runtime import Runtime, StreamSpec
from fmguard.runtime.intake import Intake, QueuedSample
from fmguard.runtime.sequencing import JumpRun, Verdict, sequence
from fmguard.store import Store


def test_limits_doctests():
    assert doctest.testmod(limits_module).failed == 0


# ------------------------------------------------------------------ sequence numbers
def test_one_forged_jump_does_not_mute_the_genuine_sequence():
    last, run = 100, None
    d = sequence(last, 10**15, max_fill=32, max_jump=1000, resync=20, run=run)
    assert d.verdict is Verdict.SUSPECTED_FORGERY and d.reason == "suspected_forgery"
    assert d.run == JumpRun(10**15, 1) and not d.accepted
    # the genuine k=101 is accepted as the next sample: last was never moved
    d2 = sequence(last, 101, max_fill=32, max_jump=1000, resync=20, run=d.run)
    assert d2.verdict is Verdict.ACCEPT and d2.run is None


def test_a_real_jump_is_followed_after_resync_consistent_samples():
    last, run, verdicts = 100, None, []
    for k in range(5_000_000, 5_000_000 + 5):
        d = sequence(last, k, max_fill=32, max_jump=1000, resync=5, run=run)
        verdicts.append(d.verdict)
        run = d.run
    assert verdicts == [Verdict.SUSPECTED_FORGERY] * 4 + [Verdict.RESYNC]
    assert run is None and d.fill == 0 and d.missing == 0  # nothing filled across the jump


def test_an_inconsistent_run_starts_over():
    run = sequence(100, 9_000, max_fill=1, max_jump=1000, resync=3).run
    run = sequence(100, 9_001, max_fill=1, max_jump=1000, resync=3, run=run).run
    assert run == JumpRun(9_001, 2)
    d = sequence(100, 9_005, max_fill=1, max_jump=1000, resync=3, run=run)  # not one ahead
    assert d.verdict is Verdict.SUSPECTED_FORGERY and d.run == JumpRun(9_005, 1)


def test_jump_at_the_limit_is_a_gap_and_beyond_is_suspected():
    assert sequence(0 + 1, 1 + 1000, max_fill=32, max_jump=1000).verdict is Verdict.GAP
    d = sequence(1, 1002, max_fill=32, max_jump=1000, resync=20)
    assert d.verdict is Verdict.SUSPECTED_FORGERY


def test_restart_by_policy():
    assert sequence(50, 0, max_fill=1).verdict is Verdict.RESTART
    d = sequence(50, 0, max_fill=1, allow_restart=False)
    assert d.verdict is Verdict.RESTART_REFUSED and d.reason == "restart_refused"


def test_shed_samples_are_not_missing():
    d = sequence(10, 21, max_fill=5, shed=7)  # 10 skipped: 7 shed by the queue, 3 never came
    assert (d.verdict, d.missing, d.shed, d.fill) == (Verdict.GAP, 3, 7, 3)  # shed: not filled
    # a flood's own jump (shed samples) is no forgery
    assert sequence(10, 5000, max_fill=5, max_jump=1000, resync=9, shed=4500).verdict is Verdict.GAP


def test_every_verdict_reason_is_a_known_reason():
    for v in Verdict:
        if v.value not in ("accept", "restart", "gap", "resync"):
            assert v.value in REASONS


@pytest.mark.parametrize("k", [2**63, 10**20, -1])
def test_k_outside_int64_is_wrong_type_at_decode(k):
    payload = b'{"k": %d, "y": [1.0]}' % k
    with pytest.raises(PayloadError) as err:
        decode(payload, "application/json")
    assert err.value.reason == "wrong_type"
    assert decode(b'{"k": %d, "y": [1.0]}' % (2**63 - 1), "application/json").k == 2**63 - 1


def test_new_stream_channel_limit_at_decode():
    with pytest.raises(PayloadError) as err:
        decode(*encode_json(0, np.zeros(300)), max_channels=256)
    assert err.value.reason == "too_many_channels"
    assert decode(*encode_json(0, np.zeros(300)), m=300, max_channels=256).y.size == 300


# ------------------------------------------------------------------ intake
def qs(t: float = 0.0) -> QueuedSample:
    return QueuedSample(b"{}", "application/json", None, t)


def test_gate_refuses_before_any_queue_exists():
    seen = []

    def gate(sid, pending_new):
        seen.append((sid, pending_new))
        return None if sid.startswith("ok") else "not_admitted"

    q = Intake(4, gate=gate)
    assert q.submit("ok-1", qs()) and q.submit("ok-1", qs())  # gate asked once per new queue
    assert not q.submit("evil", qs()) and not q.submit("evil", qs())
    assert seen == [("ok-1", 0), ("evil", 1), ("evil", 1)]
    assert q.refused == {"not_admitted": 2} and q.heads()[1] == 1  # no queue for "evil"
    assert q.submitted == 4


@pytest.mark.parametrize("policy", ["drop-newest", "drop-oldest"])
def test_shedding_policies_count_every_sample_once(policy):
    q = Intake(3, shed=policy)
    results = [q.submit("a", qs(float(i))) for i in range(10)]
    taken, shed = q.take()
    assert shed == {"a": 7}
    remaining = [taken[0].sample.recv_t] + [q.take()[0][0].sample.recv_t for _ in range(2)]
    if policy == "drop-newest":
        assert results == [True] * 3 + [False] * 7 and remaining == [0.0, 1.0, 2.0]
    else:
        assert results == [True] * 10 and remaining == [7.0, 8.0, 9.0]


def test_forget_if_empty_only_drops_idle_queues():
    q = Intake(3, gate=lambda sid, n: None)
    q.submit("x", qs())
    assert not q.forget_if_empty("x")
    q.take()
    assert q.forget_if_empty("x") and q.heads() == ([], 0)


# ------------------------------------------------------------------ limits, admission
def test_admission_rule():
    assert admission(Limits(), http=True, loopback=True, token=None) == "any"
    assert admission(Limits(), http=False, loopback=False, token=None) == "any"  # bus only
    assert admission(Limits(), http=True, loopback=False, token="t") == "configured"
    assert admission(Limits(admit="pattern", admit_pattern="p.*"), http=True, loopback=True,
                     token=None) == "pattern"  # fmt: skip
    with pytest.raises(ValueError):
        Limits(admit="pattern")
    with pytest.raises(ValueError):
        Limits(admit_pattern="(")


def test_limits_from_the_environment(monkeypatch):
    monkeypatch.setenv("FMGUARD_MAX_STREAMS", "7")
    monkeypatch.setenv("FMGUARD_MAX_JUMP", "50")
    lim = Limits()
    assert (lim.max_streams, lim.max_jump, lim.estimates_block) == (7, 50, False)


def test_configure_beyond_a_limit_is_refused():
    rt = Runtime(None, None, limits=Limits(max_streams=1, max_channels=8, max_L=64))
    with pytest.raises(LimitError, match="channels=9"):
        rt.configure("a", StreamSpec(channels=9))
    with pytest.raises(LimitError, match="L=100"):
        rt.configure("a", StreamSpec(channels=2, L=100))
    rt.configure("a", StreamSpec(channels=2))
    with pytest.raises(LimitError, match="limit is 1"):
        rt.configure("b", StreamSpec(channels=2))
    st = rt.status("a")
    assert st["memory_bytes"] == memory_bytes(2, 50, 500, queue_size=1024, horizon=16)


def test_memory_grows_with_m_L_and_T_c():
    base = memory_bytes(34, 50, 680)
    assert memory_bytes(68, 50, 680) > base and memory_bytes(34, 500, 680) > base
    assert memory_bytes(34, 50, 6800) > base
    # the measured finding: a 4096-channel stream is megabytes (200 of them: hundreds of MB)
    assert memory_bytes(4096, 50, 81920) > 3e6


# ------------------------------------------------------------------ alarm runs and retention
def rec(k: int, at: float = 0.0) -> AlarmRecord:
    return AlarmRecord(stream="a", k=k, step=k, t=None, g_s=20.0, tau_s=1.0, y_tilde=[1.0],
                       y_hat=[0.0], at=at, test="step")  # fmt: skip


def test_alarm_runs_update_one_row_and_retention_prunes(tmp_path):
    with Store(tmp_path / "a.db") as st:
        (row,) = st.add_alarms([rec(10)])
        st.add_alarms([], [(row, 11, 2, 25.0, "step+cusum", 1.0)])
        st.add_alarms([], [(row, 12, 3, 22.0, "step+cusum", 2.0)])
        (run,), total = st.alarms("a")
        assert total == 1 and (run.k, run.last_k, run.count, run.g_s) == (10, 12, 3, 25.0)
        assert run.test == "step+cusum" and run.last_at == 2.0
        assert st.alarms("a", since=11)[1] == 1  # a run is found by its last k
        assert st.alarm_stats() == {"runs": 1, "alarms": 3, "db_bytes": st.size_bytes()}
        now = time.time()
        st.add_alarms([rec(k, at=now) for k in range(100, 110)])
        assert st.prune_alarms(max_age_s=3600) == 1  # the old run (at=0..2)
        assert st.prune_alarms(max_rows=4) == 6
        assert [r.k for r in st.alarms("a")[0]] == [106, 107, 108, 109]


def test_serve_flags_override_the_environment(monkeypatch):
    from fmguard.cli import build_parser
    from fmguard.serve import limits_from_args

    monkeypatch.setenv("FMGUARD_MAX_STREAMS", "7")
    monkeypatch.setenv("FMGUARD_MAX_CHANNELS", "9")
    args = build_parser().parse_args(
        ["serve", "--max-streams", "3", "--max-L", "64", "--max-T-w", "70", "--max-T-c", "80",
         "--admit", "pattern", "--admit-pattern", "p-.*", "--new-streams-per-s", "2",
         "--idle-timeout", "0", "--max-jump", "50", "--forgery-resync", "4", "--no-allow-restart",
         "--max-fill-per-round", "8", "--shed", "drop-oldest", "--estimates-block",
         "--alarm-retention-days", "7", "--alarm-retention-rows", "10"]
    )  # fmt: skip
    lim = limits_from_args(args)
    assert (lim.max_streams, lim.max_channels, lim.max_L, lim.max_T_w, lim.max_T_c) == (
        3, 9, 64, 70, 80,
    )  # fmt: skip
    assert (lim.admit, lim.admit_pattern, lim.new_streams_per_s, lim.idle_timeout) == (
        "pattern", "p-.*", 2.0, 0.0,
    )  # fmt: skip
    assert (lim.max_jump, lim.forgery_resync, lim.allow_restart, lim.max_fill_per_round) == (
        50, 4, False, 8,
    )  # fmt: skip
    assert (lim.shed, lim.estimates_block, lim.alarm_retention_days) == ("drop-oldest", True, 7)
    assert limits_from_args(build_parser().parse_args(["serve"])).estimates_block is False


def test_the_estimates_burst_is_a_flag_over_the_environment(monkeypatch):
    """``--estimates-burst-kb`` (fmguard.runtime.publishing) over FMGUARD_ESTIMATES_BURST_KB,
    in KiB, down to the runtime's publisher; negative is refused."""
    from fmguard.cli import build_parser
    from fmguard.serve import Service, settings_from_args

    monkeypatch.setenv("FMGUARD_ESTIMATES_BURST_KB", "64")
    parse = build_parser().parse_args
    assert settings_from_args(parse(["serve"])).estimates_burst_kb == 64
    settings = settings_from_args(parse(["serve", "--estimates-burst-kb", "128", "--no-http",
                                         "--db", ":memory:"]))  # fmt: skip
    svc = Service(settings, None)
    assert svc.runtime.publisher.burst_bytes == 128 * 1024
    svc.store.close()
    monkeypatch.setenv("FMGUARD_ESTIMATES_BURST_KB", "-1")
    with pytest.raises(ValueError, match="estimates_burst_kb"):
        settings_from_args(parse(["serve"]))


def test_serve_stream_defaults_take_profile_and_tests():
    """``--tests`` and ``--profile`` set the defaults of streams first seen on the bus (a grid
    feed with the parity test, without a PUT per stream); an unknown test is refused by
    the parser, with the names it accepts."""
    from fmguard.cli import build_parser
    from fmguard.runtime import StreamSpec
    from fmguard.serve import stream_defaults

    args = build_parser().parse_args(
        ["serve", "--tests", "step,cusum,lower,replay,parity", "--alpha-s", "0.001"]
    )
    defaults = stream_defaults(args)
    assert defaults == {"alpha_s": 0.001, "tests": ("step", "cusum", "lower", "replay", "parity")}
    assert StreamSpec(channels=34, **defaults).tests == defaults["tests"]
    assert stream_defaults(build_parser().parse_args(["serve", "--profile", "paper"])) == {
        "profile": "paper"
    }
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--tests", "step,oracle"])
