"""End to end over loopback, real subprocesses only: router + service + plants + attackers +
operators, all talking through Zenoh; the test reads the bus and the HTTP API.

Mass-spring in lockstep (deterministic for a seed, and light): stream ``ms-replay`` gets a
replay attack, stream ``ms-stealthy`` the Theorem 1 attack of the paper (k_a = 81 .. 100,
Delta tau* = 0.385). The detection rule is the demo's (binomial tail of the alarm count under
the detector's nominal rate < 1e-3), so one false alarm is never a detection.

Seeds: the plants use seed 0. The Theorem 1 window is detected by the service (ar forecaster)
for 7 of 8 seeds in an in-process scan; the test uses a fixed seed so it is reproducible, and
the lockstep pipeline makes the bus run equal the in-process one (checked below).
"""

from __future__ import annotations

import numpy as np
import pytest
from fmguard.simulators.processes.common import MODEL_DEFAULTS, Keys, wait_alive
from fmguard.simulators.processes.demo import phase_metrics
from fmguard.simulators.processes.launch import Proc, wait_until

pytestmark = pytest.mark.slow

ALPHA_S = MODEL_DEFAULTS["mass-spring"].detector.alpha_s
ALPHA_P = MODEL_DEFAULTS["mass-spring"].alpha_p
REPLAY = (100, 140)
STEALTHY = (81, 101)
STEPS = 150
SIDS = ("ms-replay", "ms-stealthy", "ms-adaptive")


def _alarms(items, key="alarm", phase_online=True):
    out = {}
    for d in items:
        if phase_online and (d.get("phase") != "online" or d.get("missing")):
            continue
        out[d["k"]] = bool(d[key])
    return out


@pytest.fixture(scope="module")
def pipeline(zenoh_router, tmp_path_factory):
    """Run both scenarios once; yield what was collected, processes already stopped."""
    import zenoh
    from fmguard.clients.client import Client
    from fmguard.simulators.processes.launch import JsonCollector as Collector
    from fmguard.simulators.processes.launch import free_port, wait_http
    from fmguard.zenoh_flags import make_config

    tmp = tmp_path_factory.mktemp("e2e")
    z = ["-m", "client", "-e", zenoh_router]
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    svc = Proc("service", ["serve", *z, "--db", str(tmp / "svc.db"), "--http-port", str(port)], tmp)
    wait_http(url, svc, timeout=60)
    session = zenoh.open(make_config("client", connect=[zenoh_router]))
    procs: dict[str, Proc] = {}
    cols: dict[str, Collector] = {}
    try:
        client = Client(url)
        for sid in SIDS:
            # Algorithm 1 as written (the paper's scenario): these tests are about the bus
            # processes and the attackers against it; the default profile is evaluated in
            # tests/unit/test_detection.py and by fmguard evaluate
            client.configure(
                sid, channels=3, profile="paper", **MODEL_DEFAULTS["mass-spring"].detector.config()
            )
            kinds = ["estimates", "alarms", "primary", "injected", "truth", "primary_state"]
            for kind in kinds + ["primary_state_mitigated"] * (sid == "ms-replay"):
                cols[f"{sid}/{kind}"] = Collector(session, f"fmguard/{sid}/{kind}")
        attacks = {
            "ms-replay": ["--kind", "replay", "--start", str(REPLAY[0]), "--stop", str(REPLAY[1])],
            "ms-stealthy": [
                "--kind", "stealthy", "--model", "mass-spring",
                "--start", str(STEALTHY[0]), "--stop", str(STEALTHY[1]),
            ],
            "ms-adaptive": [
                "--kind", "adaptive", "--model", "mass-spring",
                "--start", str(STEALTHY[0]), "--stop", str(STEALTHY[1]),
            ],
        }  # fmt: skip
        for sid, extra in attacks.items():
            procs[f"operator-{sid}"] = Proc(
                f"operator-{sid}", ["operator", *z, "--stream", sid, "--model", "mass-spring"], tmp
            )
            procs[f"attack-{sid}"] = Proc(
                f"attack-{sid}", ["attack", *z, "--stream", sid, *extra], tmp
            )
        # the paper's mitigation: a second operator on the service's mitigated estimates
        procs["operator-mitigated"] = Proc(
            "operator-mitigated",
            ["operator", *z, "--stream", "ms-replay", "--model", "mass-spring", "--mitigated"],
            tmp,
        )
        roles = {"ms-replay": ["operator-mitigated"], "ms-stealthy": [], "ms-adaptive": []}
        for sid in attacks:
            wait_alive(
                session, Keys("fmguard", sid), ["operator", "attack", *roles[sid]], timeout=60
            )
        for sid in attacks:
            procs[f"plant-{sid}"] = Proc(
                f"plant-{sid}",
                ["plant", *z, "--stream", sid, "--model", "mass-spring", "--lockstep",
                 "--seed", "0", "--steps", str(STEPS)],
                tmp,
            )  # fmt: skip
        plant_rc = {}
        for sid in attacks:
            p = procs[f"plant-{sid}"]
            plant_rc[sid] = p.wait(120)
            assert plant_rc[sid] == 0, p.log()
        # every step's g_p and estimate, and the mitigated operator's state, are on the bus
        wait_until(
            lambda: (
                all(
                    len(cols[f"{sid}/primary"]) >= STEPS and len(cols[f"{sid}/estimates"]) >= STEPS
                    for sid in attacks
                )
                and len(cols["ms-replay/primary_state_mitigated"]) >= STEPS
            ),
            60,
            what="every step's messages",
        )
        statuses = {sid: client.status(sid) for sid in attacks}
        alarm_log = {sid: client.alarms(sid) for sid in attacks}
        client.close()
        # every process exits cleanly on SIGTERM
        codes = {n: p.stop(timeout=15) for n, p in procs.items() if n.startswith(("att", "op"))}
        killed = [n for n, p in procs.items() if p.killed]
        svc_rc = svc.stop(timeout=30)
        yield {
            "cols": {k: c.snapshot() for k, c in cols.items()},
            "status": statuses,
            "alarm_log": alarm_log,
            "codes": codes,
            "killed": killed,
            "service_rc": svc_rc,
            "service_log": svc.log_path.read_text(errors="replace"),
            "service_killed": svc.killed,
            "plant_rc": plant_rc,
        }
    finally:
        for c in cols.values():
            c.close()
        for p in procs.values():
            p.stop(timeout=5)
        svc.stop(timeout=5)
        session.close()


def test_every_process_exits_cleanly_on_sigterm(pipeline):
    assert pipeline["killed"] == [] and not pipeline["service_killed"]
    assert pipeline["plant_rc"] == dict.fromkeys(SIDS, 0)
    assert set(pipeline["codes"].values()) == {0}, pipeline["codes"]
    assert pipeline["service_rc"] == 0, pipeline["service_log"][-2000:]


def test_lockstep_delivers_every_step_once(pipeline):
    for sid in SIDS:
        ks = [d["k"] for d in pipeline["cols"][f"{sid}/estimates"]]
        assert ks == list(range(STEPS)), sid
        pk = [d["k"] for d in pipeline["cols"][f"{sid}/primary"]]
        assert pk == list(range(STEPS)), sid
        st = pipeline["status"][sid]
        assert st.samples == STEPS and st.rejected_total == 0 and st.gaps == 0
        assert st.phase == "online"


def test_replay_detected_by_service_through_the_bus(pipeline):
    est = pipeline["cols"]["ms-replay/estimates"]
    r = phase_metrics(_alarms(est), REPLAY, ALPHA_S, attack=True)
    assert r["detected"], r
    assert r["alarm_rate"] > 0.5 and r["delay"] is not None and r["delay"] <= 5
    nominal = phase_metrics(_alarms(est), (71, REPLAY[0]), ALPHA_S, attack=False)
    assert not nominal["detected"], nominal
    # injected only inside the window, and it is the replay (non-zero) there
    inj = {d["k"]: np.linalg.norm(d["a"]) for d in pipeline["cols"]["ms-replay/injected"]}
    assert all(v == 0 for k, v in inj.items() if not REPLAY[0] <= k < REPLAY[1])
    assert all(v > 0 for k, v in inj.items() if REPLAY[0] <= k < REPLAY[1])


def test_stealthy_detected_by_service_not_by_primary(pipeline):
    est = pipeline["cols"]["ms-stealthy/estimates"]
    prim = pipeline["cols"]["ms-stealthy/primary"]
    g_s = phase_metrics(_alarms(est), STEALTHY, ALPHA_S, attack=True)
    g_p = phase_metrics(_alarms(prim, phase_online=False), STEALTHY, ALPHA_P, attack=True)
    assert g_s["detected"], g_s
    assert not g_p["detected"], g_p
    assert g_p["alarm_rate"] <= 0.1
    # the primary's format is exactly what the dashboard reads
    assert set(prim[0]) == {"k", "g_p", "tau_p", "alarm"}
    assert prim[0]["tau_p"] == pytest.approx(12.838, abs=1e-3)


def test_client_reads_the_bus_counts_from_status(pipeline):
    for sid in SIDS:
        alarms_on_bus = pipeline["cols"][f"{sid}/alarms"]
        st = pipeline["status"][sid]
        assert st.alarms == len(alarms_on_bus) > 0
        online_alarms = sum(
            1 for d in pipeline["cols"][f"{sid}/estimates"] if d["alarm"] and d["phase"] == "online"
        )
        assert st.alarms == online_alarms
        log = pipeline["alarm_log"][sid]
        # the log holds runs of consecutive alarms: together they hold every alarm on the bus
        assert sum(a.count for a in log.data) == st.alarms
        in_runs = [k for a in log.data for k in range(a.k, a.last_k + 1)]
        assert set(d["k"] for d in alarms_on_bus) <= set(in_runs)


def test_bus_run_equals_in_process_run(pipeline):
    """The lockstep bus pipeline computes exactly what the in-process simulators compute."""
    from fmguard.engine import DetectorConfig, StreamDetector
    from fmguard.forecasters import make_forecaster
    from fmguard.simulators.attacks import StealthyLTIAttack
    from fmguard.simulators.processes.common import make_plant, primary_detector

    plant = make_plant("mass-spring", 0)
    op = primary_detector("mass-spring")
    att = StealthyLTIAttack.from_observer(
        op, delta_alpha_p=MODEL_DEFAULTS["mass-spring"].delta_alpha_p, w=[1.0, 0.0],
        k_a=STEALTHY[0], T=STEALTHY[1],
    )  # fmt: skip
    cfg = DetectorConfig(m=3, profile="paper", **MODEL_DEFAULTS["mass-spring"].detector.config())
    det, fc = StreamDetector(cfg), make_forecaster("ar")
    g_s, g_p = [], []
    for k in range(STEPS):
        y = att.apply(k, plant.step())
        g_s.append(det.step(y, fc).g_s)
        g_p.append(op.update(y).g_p)
    bus_s = [d["g_s"] for d in pipeline["cols"]["ms-stealthy/estimates"]]
    bus_p = [d["g_p"] for d in pipeline["cols"]["ms-stealthy/primary"]]
    np.testing.assert_allclose(bus_p, g_p, rtol=1e-9)
    on = [i for i, v in enumerate(g_s) if v is not None]
    np.testing.assert_allclose([bus_s[i] for i in on], [g_s[i] for i in on], rtol=1e-6)


def test_operator_on_mitigated_estimates_tracks_the_true_state_under_replay(pipeline):
    """Sec. IV mitigation: fed the service's estimates (the forecast on an alarm), the
    operator's observer keeps tracking x[k] while the replay misleads the raw operator."""
    cols = pipeline["cols"]
    truth = {d["k"]: np.asarray(d["x"]) for d in cols["ms-replay/truth"]}
    raw = {d["k"]: np.asarray(d["x_hat"]) for d in cols["ms-replay/primary_state"]}
    mit = {d["k"]: np.asarray(d["x_hat"]) for d in cols["ms-replay/primary_state_mitigated"]}
    assert sorted(mit) == list(range(STEPS))

    def err(est, window):
        return float(np.mean([np.linalg.norm(est[k] - truth[k]) for k in range(*window)]))

    before = (60, REPLAY[0])
    # identical before the attack (no alarm: the estimate is the measurement itself)
    assert err(mit, before) == pytest.approx(err(raw, before), rel=1e-6)
    during = (REPLAY[0] + 5, REPLAY[1])
    assert err(raw, during) > 0.3  # the replay drags the raw observer off the state
    assert err(mit, during) < 0.25 * err(raw, during)


def test_adaptive_attacker_backs_off_under_g_s_and_stays_stealthy(pipeline):
    """The streaming adaptive attacker (query access to g_s) scales its Theorem 1 injection
    down when g_s rises: fewer g_s alarms and a smaller injection than the plain attack,
    still stealthy against g_p."""
    cols = pipeline["cols"]
    inj = {d["k"]: d for d in cols["ms-adaptive/injected"]}
    scales = [inj[k]["scale"] for k in range(*STEALTHY)]
    assert scales[0] == 1.0 and min(scales) < 0.5
    size = {
        sid: sum(np.linalg.norm(d["a"]) for d in cols[f"{sid}/injected"])
        for sid in ("ms-stealthy", "ms-adaptive")
    }
    assert size["ms-adaptive"] < 0.8 * size["ms-stealthy"]
    alarms = {
        sid: phase_metrics(_alarms(cols[f"{sid}/estimates"]), STEALTHY, ALPHA_S, True)["alarms"]
        for sid in ("ms-stealthy", "ms-adaptive")
    }
    assert alarms["ms-adaptive"] < alarms["ms-stealthy"]
    g_p = phase_metrics(
        _alarms(cols["ms-adaptive/primary"], phase_online=False), STEALTHY, ALPHA_P, True
    )
    assert not g_p["detected"]
