"""``fmguard demo``: the whole system in one command, on loopback.

Starts a Zenoh router (this process's own session in router mode), then as subprocesses the
service (``fmguard serve``), the operator's EKF primary detector (``fmguard operator``), an
attacker relay (``fmguard attack``) and an IEEE 14-bus plant (``fmguard plant --lockstep``).
The stream is configured with the paper's parameters (L=100, T_w=110, T_c=200, theta=1,
alpha_s=0.001) by ``PUT /streams/{id}`` before the plant starts. Timeline (plant steps k):

    0 .. 309     warmup (110) and calibration (200) of the service's detector
    310 .. 509   nominal
    510 .. 569   replay attack (eq. 6): y[499..509] replayed in a loop
    575          re-arm: the stream is deleted and configured again (new warmup and
                 calibration). The detector writes its forecasts to the buffer on an alarm,
                 so after an attack ends it keeps alarming until it is re-armed.
    950 .. 1000  Theorem 2 stealthy attack against the EKF (Delta tau* = 5.87)
    1001 .. 1020 tail (the attack has stopped)

The plant runs in lockstep on the demo's own acknowledgements (``--ack-key demo_ack``): the
demo forwards each of the service's estimates to the plant, so the re-arm happens at exactly
k = 575 and the whole run is deterministic for a seed.

For each phase and detector (g_s: the service, g_p: the operator's EKF) it reports the alarm
rate, whether the attack was *detected* and the delay. Detected means the number of alarms in
the window is implausible under the detector's nominal false-alarm rate alpha (one-sided
binomial tail P(X >= alarms | n, alpha) < 1e-3); a single false alarm is not a detection. The
delay is the first alarm's step minus the attack start (steps; x 0.02 s for seconds).

Writes ``DIR/demo.json`` and ``DIR/demo.png`` (g_s and g_p against tau_s and tau_p) and logs of
every process in ``DIR/logs``. Every process gets SIGTERM at the end; one that does not exit
within 15 s is killed and the demo says so (exit status 1).

Forecaster: the service runs ``--forecaster auto`` unless told otherwise, which is TimesFM 2.5
when ``$FMGUARD_TIMESFM_CHECKPOINT`` names a checkpoint that loads, else the embedded ``ar``;
the demo prints the forecaster that actually ran (from the stream's status).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import shutil
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..params import IEEE

log = logging.getLogger("fmguard.demo")

STREAM = "grid14"
DT = IEEE.dt  # seconds per ieee14 step
DETECTION_P = 1e-3


@dataclass(frozen=True)
class Timeline:
    """Phase windows [start, stop) in plant steps (module docstring)."""

    nominal: tuple[int, int] = (310, 510)
    replay: tuple[int, int] = (510, 570)
    rearm_at: int = 575
    stealthy: tuple[int, int] = (950, 1001)
    steps: int = 1021
    record_len: int = 11


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo-out", help="output folder (demo-out)")
    parser.add_argument("--seed", type=int, default=0, help="plant noise seed (0)")
    parser.add_argument(
        "--forecaster", default="auto",
        help="service forecaster: auto (TimesFM if a checkpoint is configured, else ar), ar, "
        "persistence, timesfm",
    )  # fmt: skip
    parser.add_argument(
        "--forecaster-options", default=None, metavar="JSON",
        help='passed to fmguard serve, e.g. \'{"auto": {"checkpoint": "/models/timesfm-2.5"}}\'',
    )  # fmt: skip
    parser.add_argument("--no-plot", action="store_true", help="skip demo.png")


# ---------------------------------------------------------------------------- metrics (pure)
def binom_tail(x: int, n: int, p: float) -> float:
    """P(X >= x) for X ~ Binomial(n, p)."""
    from scipy.stats import binom

    return 1.0 if x <= 0 else float(binom.sf(x - 1, n, p))


def phase_metrics(
    alarms: dict[int, bool], window: tuple[int, int], alpha: float, attack: bool
) -> dict[str, Any]:
    """alarm_rate, detected and delay of one detector over ``window`` (module docstring).

    ``alarms`` maps step k to the alarm flag, for the steps where the detector tested.
    """
    ks = [k for k in range(*window) if k in alarms]
    n = len(ks)
    hits = [k for k in ks if alarms[k]]
    rate = len(hits) / n if n else None
    p_value = binom_tail(len(hits), n, alpha) if n else None
    detected = bool(p_value is not None and p_value < DETECTION_P)
    delay = (hits[0] - window[0]) if (attack and detected and hits) else None
    return {
        "steps": n,
        "alarms": len(hits),
        "alarm_rate": rate,
        "p_value": p_value,
        "detected": detected,
        "delay": delay,
        "delay_s": None if delay is None else round(delay * DT, 4),
    }


def format_table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    lines = [
        f"{'phase':<10} {'detector':<9} {'steps':>5} {'alarms':>6} {'alarm rate':>10} "
        f"{'detected':>8} {'delay':>13} {'mean g/tau':>10}",
    ]
    names = {"g_s": "g_s", "g_p": "g_p"}
    for phase, dets in results.items():
        for det, r in dets.items():
            rate = "-" if r["alarm_rate"] is None else f"{100 * r['alarm_rate']:.1f} %"
            delay = "-" if r["delay"] is None else f"{r['delay']} ({r['delay_s']:.2f} s)"
            ratio = r.get("mean_g_over_tau")
            ratio_s = "-" if ratio is None else f"{ratio:.2f}"
            lines.append(
                f"{phase:<10} {names[det]:<9} {r['steps']:>5} {r['alarms']:>6} {rate:>10} "
                f"{'yes' if r['detected'] else 'no':>8} {delay:>13} {ratio_s:>10}"
            )
    return "\n".join(lines)


# ---------------------------------------------------------------------------- the run
class Recorder:
    """Zenoh callbacks that keep g_s (estimates) and g_p (primary) per k; append-only."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.est: list[dict] = []
        self.primary: list[dict] = []
        self.injected: list[dict] = []
        self.max_est_k = -1
        self.max_primary_k = -1
        self.new_k: queue.Queue[int] = queue.Queue()

    def on_est(self, sample) -> None:
        d = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.est.append(d)
            self.max_est_k = max(self.max_est_k, d.get("k", -1))
        self.new_k.put(d.get("k", -1))

    def on_primary(self, sample) -> None:
        d = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.primary.append(d)
            self.max_primary_k = max(self.max_primary_k, d.get("k", -1))

    def on_injected(self, sample) -> None:
        d = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.injected.append({"k": d["k"], "norm": math.sqrt(sum(a * a for a in d["a"]))})


def main(
    out: Path,
    seed: int = 0,
    forecaster: str = "auto",
    plot: bool = True,
    forecaster_options: str | None = None,
) -> int:
    import zenoh
    from fmguard.clients.client import Client
    from fmguard.zenoh_flags import make_config

    from .common import MODEL_DEFAULTS, Keys, json_publisher, put_json, wait_alive
    from .launch import Proc, free_port, wait_http

    logging.getLogger("httpx").setLevel(logging.WARNING)
    tl = Timeline()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    shutil.rmtree(logs, ignore_errors=True)
    logs.mkdir()
    db = out / "demo.db"
    for p in out.glob("demo.db*"):
        p.unlink()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    url = f"http://127.0.0.1:{http_port}"
    z = ["-m", "client", "-e", endpoint]
    params = MODEL_DEFAULTS["ieee14"].detector.config()
    keys = Keys("fmguard", STREAM)
    t0 = time.monotonic()
    rec = Recorder()
    procs: dict[str, Proc] = {}
    session = zenoh.open(make_config("router", listen=[endpoint]))
    rc = 0
    rearmed_at: int | None = None
    try:
        subs = [
            session.declare_subscriber(keys("estimates"), rec.on_est),
            session.declare_subscriber(keys("primary"), rec.on_primary),
            session.declare_subscriber(keys("injected"), rec.on_injected),
        ]
        defaults = [
            "--L", str(params["L"]), "--T-w", str(params["T_w"]), "--T-c", str(params["T_c"]),
            "--theta", str(params["theta"]), "--alpha-s", str(params["alpha_s"]),
        ]  # fmt: skip
        procs["service"] = Proc(
            "service",
            ["serve", *z, "--db", str(db), "--http-port", str(http_port),
             "--forecaster", forecaster, *defaults,
             *(["--forecaster-options", forecaster_options] if forecaster_options else [])],
            logs,
        )  # fmt: skip
        print(f"[demo] router {endpoint}; service {url} (forecaster {forecaster!r})")
        wait_http(url, procs["service"], timeout=120)
        client = Client(url)
        st = client.configure(STREAM, channels=34, **params)
        fc = st.forecaster
        print(
            f"[demo] stream {STREAM!r}: L={params['L']} T_w={params['T_w']} T_c={params['T_c']} "
            f"theta={params['theta']} alpha_s={params['alpha_s']}; "
            f"forecaster that runs: {fc.get('name')}"
            + (f" ({fc['selection'].get('reason')})" if fc.get("selection") else "")
        )
        procs["operator"] = Proc(
            "operator", ["operator", *z, "--stream", STREAM, "--model", "ieee14"], logs
        )
        procs["attack"] = Proc(
            "attack",
            ["attack", *z, "--stream", STREAM, "--model", "ieee14",
             "--kind", "replay", "--start", str(tl.replay[0]), "--stop", str(tl.replay[1]),
             "--record-len", str(tl.record_len),
             "--kind", "stealthy", "--start", str(tl.stealthy[0]),
             "--stop", str(tl.stealthy[1])],
            logs,
        )  # fmt: skip
        wait_alive(session, keys, ["operator", "attack"], timeout=60)
        procs["plant"] = Proc(
            "plant",
            ["plant", *z, "--stream", STREAM, "--model", "ieee14", "--lockstep",
             "--ack-key", "demo_ack", "--seed", str(seed), "--steps", str(tl.steps)],
            logs,
        )  # fmt: skip
        print(f"[demo] plant: ieee14, seed {seed}, {tl.steps} steps in lockstep")
        last_report = -1
        deadline = time.monotonic() + 150
        # the plant waits for the demo's ack of step k (not the service's estimate), so the
        # re-arm happens at exactly k = rearm_at: the run is deterministic for a seed
        ack = json_publisher(session, keys("demo_ack"))
        while procs["plant"].poll() is None:
            try:
                k = rec.new_k.get(timeout=0.05)
            except queue.Empty:
                k = None
            if k is not None:
                if rearmed_at is None and k >= tl.rearm_at:
                    client.delete(STREAM)
                    client.configure(STREAM, channels=34, **params)
                    rearmed_at = k
                    print(f"[demo] k={k}: replay over; stream re-armed (new warmup + calibration)")
                put_json(ack, {"k": k})
                if k // 200 > last_report:
                    last_report = k // 200
                    print(f"[demo] k={k} ({time.monotonic() - t0:.0f} s)")
            if time.monotonic() > deadline:
                print("[demo] plant did not finish in 150 s; stopping", file=sys.stderr)
                rc = 1
                break
        ack.undeclare()
        end = time.monotonic() + 10
        while (
            rec.max_est_k < tl.steps - 1 or rec.max_primary_k < tl.steps - 1
        ) and time.monotonic() < end:
            time.sleep(0.05)
        status = client.status(STREAM)
        client.close()
    finally:
        codes = {}
        for name in ("plant", "attack", "operator", "service"):
            if name in procs:
                codes[name] = procs[name].stop(timeout=15)
        for s in locals().get("subs", []):
            s.undeclare()
        session.close()
    hung = [n for n, p in procs.items() if p.killed]
    bad = {n: c for n, c in codes.items() if c != 0}
    print(
        "[demo] processes stopped with SIGTERM: "
        + ", ".join(f"{n} exit {c}" for n, c in codes.items())
        + (f"; KILLED (hung): {hung}" if hung else "")
    )
    if hung or bad:
        rc = 1
    results, series = _evaluate(rec, tl)
    forecaster_ran = status.forecaster
    doc = {
        "forecaster": forecaster_ran,
        "forecaster_requested": forecaster,
        "seed": seed,
        "stream": STREAM,
        "detector": params,
        "alpha_p": MODEL_DEFAULTS["ieee14"].alpha_p,
        "timeline": {
            "nominal": tl.nominal,
            "replay": tl.replay,
            "rearmed_at": rearmed_at,
            "stealthy": tl.stealthy,
            "steps": tl.steps,
        },  # fmt: skip
        "detection_rule": f"binomial tail P(X >= alarms | n, alpha) < {DETECTION_P}",
        "phases": results,
        "series": {
            name: {
                "k": sorted(series[name]),
                name: [series[name][k][0] for k in sorted(series[name])],
                "tau": [series[name][k][1] for k in sorted(series[name])],
            }
            for name in ("g_s", "g_p")
        },
        "exit_codes": codes,
        "killed": hung,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    (out / "demo.json").write_text(json.dumps(doc, indent=2))
    print()
    print(f"forecaster that ran: {forecaster_ran.get('name')}  (requested {forecaster!r})")
    print(format_table(results))
    print(
        "detected: alarm count implausible under the detector's nominal rate (binomial tail "
        f"< {DETECTION_P}); delay in steps from the attack start; mean g/tau over the window"
    )
    if not results["stealthy"]["g_s"]["detected"]:
        print(
            f"note: the service ({forecaster_ran.get('name')}) did not detect the Theorem 2 "
            "attack in this run; its injection is smooth and a forecaster refitted on each "
            "window can track it (the paper's TimesFM result cannot be checked without weights)"
        )
    print()
    if plot:
        _plot(series, tl, rearmed_at, out / "demo.png", forecaster_ran.get("name", "?"))
        print(f"[demo] wrote {out / 'demo.json'} and {out / 'demo.png'}")
    else:
        print(f"[demo] wrote {out / 'demo.json'}")
    print(f"[demo] done in {time.monotonic() - t0:.1f} s")
    return rc


def _evaluate(rec: Recorder, tl: Timeline):
    with rec.lock:
        est = list(rec.est)
        prim = list(rec.primary)
    g_s: dict[int, tuple[float, float]] = {}
    a_s: dict[int, bool] = {}
    for d in est:
        if d.get("phase") == "online" and d.get("g_s") is not None and not d.get("missing"):
            g_s[d["k"]] = (d["g_s"], d["tau_s"])
            a_s[d["k"]] = bool(d["alarm"])
    g_p = {d["k"]: (d["g_p"], d["tau_p"]) for d in prim}
    a_p = {d["k"]: bool(d["alarm"]) for d in prim}
    from .common import MODEL_DEFAULTS

    alpha_s = MODEL_DEFAULTS["ieee14"].detector.alpha_s
    alpha_p = MODEL_DEFAULTS["ieee14"].alpha_p
    results = {}
    for phase, window, attack in (
        ("nominal", tl.nominal, False),
        ("replay", tl.replay, True),
        ("stealthy", tl.stealthy, True),
    ):
        results[phase] = {
            "g_s": phase_metrics(a_s, window, alpha_s, attack),
            "g_p": phase_metrics(a_p, window, alpha_p, attack),
        }
        for name, g in (("g_s", g_s), ("g_p", g_p)):
            ratios = [g[k][0] / g[k][1] for k in range(*window) if k in g]
            results[phase][name]["mean_g_over_tau"] = (
                round(float(sum(ratios) / len(ratios)), 4) if ratios else None
            )
    return results, {"g_s": g_s, "g_p": g_p}


def _plot(series, tl: Timeline, rearmed_at, path: Path, forecaster: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    for ax, name, label, color in (
        (axes[0], "g_s", f"g_s (service, {forecaster})", "tab:blue"),
        (axes[1], "g_p", "g_p (operator EKF)", "tab:green"),
    ):
        s = series[name]
        ks = sorted(s)
        if ks:
            ax.semilogy(ks, [max(s[k][0], 1e-3) for k in ks], ".", ms=2.5, color=color, label=label)
            thr = "tau_s" if name == "g_s" else "tau_p"
            # the threshold only where the detector tests (a gap: warmup/calibration after re-arm)
            xs, ys = [], []
            for i, k in enumerate(ks):
                if i and k != ks[i - 1] + 1:
                    xs.append(k - 0.5)
                    ys.append(float("nan"))
                xs.append(k)
                ys.append(s[k][1])
            ax.semilogy(xs, ys, "-", color="tab:red", lw=1.2, label=thr)
        ax.axvspan(*tl.replay, color="tab:orange", alpha=0.15, label="replay")
        ax.axvspan(*tl.stealthy, color="tab:purple", alpha=0.15, label="stealthy (Thm 2)")
        if rearmed_at is not None:
            ax.axvline(rearmed_at, color="gray", ls="--", lw=1, label="re-armed")
        ax.set_ylabel(name)
        ax.legend(loc="upper left", fontsize=8, ncol=5)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("k (plant step, dt = 0.02 s)")
    axes[0].set_title("fmguard demo: IEEE 14-bus, nominal -> replay -> Theorem 2 stealthy")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    if args.forecaster_options:
        try:
            json.loads(args.forecaster_options)
        except ValueError as exc:
            print(f"fmguard demo: --forecaster-options is not JSON: {exc}", file=sys.stderr)
            return 2
    return main(
        Path(args.out), seed=args.seed, forecaster=args.forecaster, plot=not args.no_plot,
        forecaster_options=args.forecaster_options,
    )  # fmt: skip
