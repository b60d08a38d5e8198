"""``fmguard bench soak``: the service under steady load for minutes (or an hour), one stream
locked in alarm.

``S`` streams of ``m`` channels at ``R`` Hz are published from a separate process (the load
generator) over Zenoh into the service, built as ``fmguard serve`` builds it (runtime, bus,
SQLite store; no HTTP). Stream ``s0`` is attacked from ``--attack-after`` seconds on (a bias of
``--bias`` on every channel) and runs the paper's profile, whose per-step test alarms on every
biased sample, so it stays locked in alarm (the default profile's resynchronisation would in
time accept a sustained bias). Every ``--sample-every`` seconds the service's RSS, database
size (file and WAL) and counters are sampled. Reported (and written to ``--out``,
``bench-out/soak.json``):

``lost``                    samples published but neither processed nor rejected (must be 0)
``rejected``                samples rejected, by reason
``rss_slope_mb_per_min``    least-squares slope of the RSS over the second half of the run
``db_growth_mb_per_min``    slope of the database size (file + WAL) while ``s0`` is in alarm
``alarm_rows``/``alarms``   rows of the alarm log (runs) and the alarms they hold
``p50/p99/max_latency_ms``  sample-to-publish (publisher's timestamp to the estimate's
                            publication), over the whole run; ``*_steady_ms`` from 5 s after
                            the last calibration ended (the default profile's calibration end
                            costs the engine ~0.5 s per 34-channel stream, all in one round
                            when the streams started together)
``samples``                 the RSS/DB/counter samples themselves

Examples::

    fmguard bench soak --streams 20 --channels 34 --rate 50 --minutes 10
    fmguard bench soak --streams 20 --channels 34 --rate 50 --minutes 60   # the one-hour run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--streams", type=int, default=20, help="S (20)")
    parser.add_argument("--channels", type=int, default=34, help="m per stream (34)")
    parser.add_argument("--rate", type=float, default=50.0, help="R, samples/s per stream (50)")
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the load (10)")
    parser.add_argument("--attack-after", type=float, default=30.0, help="s before s0's attack")
    parser.add_argument("--bias", type=float, default=5.0, help="the attack's bias (5.0)")
    parser.add_argument("--sample-every", type=float, default=5.0, help="s between samples")
    parser.add_argument("--out", default="bench-out/soak.json", help="the results file")
    parser.add_argument("--loadgen", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _slope_per_min(t: list[float], v: list[float]) -> float | None:
    if len(t) < 3:
        return None
    return float(np.polyfit(np.asarray(t) / 60.0, np.asarray(v), 1)[0])


def loadgen(args: argparse.Namespace) -> dict[str, Any]:
    """Publish for ``--minutes``; ``s0`` biased after ``--attack-after`` s (own process)."""
    import zenoh

    from ..payloads import encode_binary
    from ..zenoh_flags import make_config

    S, m, R = args.streams, args.channels, args.rate
    rng = np.random.default_rng(1)
    freqs = rng.uniform(0.01, 0.2, size=(S, m))
    phases = rng.uniform(0, 2 * np.pi, size=(S, m))
    sent = 0
    with zenoh.open(make_config("client", connect=[args.endpoint])) as session:
        pubs = [
            session.declare_publisher(
                f"soak/s{s}/measurements", congestion_control=zenoh.CongestionControl.BLOCK
            )
            for s in range(S)
        ]
        deadline = time.time() + 30
        while not all(p.matching_status.matching for p in pubs):
            if time.time() > deadline:
                raise RuntimeError("the service's subscriber never matched")
            time.sleep(0.01)
        time.sleep(0.5)
        n_ticks = int(args.minutes * 60 * R)
        t0 = time.perf_counter()
        for k in range(n_ticks):
            delay = t0 + k / R - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            y = np.sin(freqs * k + phases) + rng.normal(0, 0.02, (S, m))
            if k / R >= args.attack_after:
                y[0] += args.bias
            for s, pub in enumerate(pubs):
                payload, e, att = encode_binary(k, y[s], time.time())
                pub.put(payload, encoding=e, attachment=att)
            sent += S
    return {"sent": sent, "send_s": time.perf_counter() - t0}


class _Latency:
    """Runtime listener: sample-to-publish latency of every received sample, into arrays
    allocated up front (``n`` samples: growing lists would add their own slope to the RSS)."""

    def __init__(self, n: int) -> None:
        self._lat = np.zeros(n)
        self._pub_t = np.zeros(n)
        self.n = 0

    def __call__(self, ev) -> None:
        if ev.t is not None and not ev.step.missing and self.n < self._lat.size:
            self._lat[self.n] = ev.pub_t - ev.t
            self._pub_t[self.n] = ev.pub_t
            self.n += 1

    @property
    def lat(self) -> np.ndarray:
        return self._lat[: self.n]

    @property
    def pub_t(self) -> np.ndarray:
        return self._pub_t[: self.n]


def soak(args: argparse.Namespace) -> dict[str, Any]:
    from ..api.config import Settings
    from ..runtime import StreamSpec
    from ..serve import Service
    from ..zenoh_flags import make_config
    from .service import _free_port, bench_limits

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    tmp = tempfile.mkdtemp(prefix="fmguard-soak-")
    db = Path(tmp) / "soak.db"
    settings = Settings(db=str(db), prefix="soak", http=False)
    service = Service(
        settings, make_config("peer", listen=[endpoint]), limits=bench_limits(args.streams)
    )
    rt = service.runtime
    # s0 runs the paper's profile: every biased sample alarms (locked in alarm)
    rt.configure("s0", StreamSpec(channels=args.channels, profile="paper"))
    lat = _Latency(int(args.streams * args.rate * args.minutes * 60) + 1000)
    rt.add_listener(lat)
    service.start()
    samples: list[dict[str, Any]] = []
    stop = threading.Event()
    t_start = time.monotonic()

    def sample() -> None:
        while not stop.wait(args.sample_every):
            with rt.lock:
                states = list(rt.streams.values())
                accepted = sum(s.counters["accepted"] for s in states)
                alarms = sum(s.counters["alarms"] for s in states)
            samples.append({
                "t_s": time.monotonic() - t_start, "rss_mb": _rss_mb(),
                "db_bytes": service.store.size_bytes(), "accepted": accepted, "alarms": alarms,
                "pending": rt.pending(),
            })  # fmt: skip

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out_gen = Path(tmp) / "loadgen.json"
    cmd = [
        sys.executable, "-m", "fmguard.bench.soak", "--loadgen", "--endpoint", endpoint,
        "--streams", str(args.streams), "--channels", str(args.channels), "--rate",
        str(args.rate), "--minutes", str(args.minutes), "--attack-after",
        str(args.attack_after), "--bias", str(args.bias), "--out", str(out_gen),
    ]  # fmt: skip
    try:
        proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"load generator failed:\n{proc.stderr[-4000:]}")
        gen = json.loads(out_gen.read_text())
        rt.drain(60)
        time.sleep(0.5)
    finally:
        stop.set()
        sampler.join(10)
        status = rt.service_status()
        pub = service.bus.publish_status() if service.bus is not None else {}
        with rt.lock:
            states = list(rt.streams.values())
            accepted = sum(s.counters["accepted"] for s in states)
            rejected: dict[str, int] = {}
            for s in states:
                for r, n in s.rejected.items():
                    rejected[r] = rejected.get(r, 0) + n
            s0 = rt.streams.get("s0")
            s0_alarms = 0 if s0 is None else s0.counters["alarms"]
            online_at = [(s.calibrated_at or {}).get("t") for s in states]
        service.stop()
    alarm_stats, s0_stats = _alarm_stats(db), _alarm_stats(db, "s0")
    # steady state: from 5 s after the last stream finished its calibration (the default
    # profile's calibration end costs ~0.5 s per 34-channel stream in the engine, and streams
    # started together finish it in the same round)
    steady_from = max((t for t in online_at if t is not None), default=None)
    pub_t = np.asarray(lat.pub_t)
    steady = np.asarray(lat.lat)[pub_t > steady_from + 5.0] if steady_from else np.zeros(0)
    half = [x for x in samples if x["t_s"] >= samples[-1]["t_s"] / 2] if samples else []
    # from 10 s after the attack began (calibration over by then at 50 Hz, m=34)
    attacked = [x for x in samples if x["t_s"] >= args.attack_after + 10]
    a = np.asarray(lat.lat)
    result = {
        "benchmark": "soak",
        "streams": args.streams,
        "channels": args.channels,
        "rate_hz": args.rate,
        "minutes": args.minutes,
        "attack_after_s": args.attack_after,
        "samples_sent": gen["sent"],
        "samples_processed": accepted,
        "rejected": rejected,
        "lost": gen["sent"] - accepted - sum(rejected.values()),
        "refused": status["refused"],
        "rss_mb_start": samples[0]["rss_mb"] if samples else None,
        "rss_mb_end": samples[-1]["rss_mb"] if samples else None,
        "rss_slope_mb_per_min": _slope_per_min(
            [x["t_s"] for x in half], [x["rss_mb"] for x in half]
        ),
        "db_growth_mb_per_min": _slope_per_min(
            [x["t_s"] for x in attacked], [x["db_bytes"] / 1e6 for x in attacked]
        ),
        "db_bytes_end": samples[-1]["db_bytes"] if samples else None,
        "s0_alarms": s0_alarms,
        "alarm_rows": alarm_stats["runs"],
        "alarms_in_log": alarm_stats["alarms"],
        "s0_alarm_rows": s0_stats["runs"],
        "s0_alarms_in_log": s0_stats["alarms"],
        "p50_latency_ms": 1e3 * float(np.percentile(a, 50)) if a.size else None,
        "p99_latency_ms": 1e3 * float(np.percentile(a, 99)) if a.size else None,
        "max_latency_ms": 1e3 * float(a.max()) if a.size else None,
        "p50_latency_steady_ms": 1e3 * float(np.percentile(steady, 50)) if steady.size else None,
        "p99_latency_steady_ms": 1e3 * float(np.percentile(steady, 99)) if steady.size else None,
        "max_latency_steady_ms": 1e3 * float(steady.max()) if steady.size else None,
        "steady_samples": int(steady.size),
        "memory_bytes_estimated": status["memory_bytes"],
        "publishing": pub,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg_1m_after": os.getloadavg()[0],
        },  # fmt: skip
        "samples": samples,
    }
    return result


def _alarm_stats(db: Path, stream: str | None = None) -> dict[str, int]:
    from ..store import Store

    with Store(db) as st:
        return st.alarm_stats(stream)


def _summary(r: dict[str, Any]) -> str:
    r = {k: (float("nan") if v is None else v) for k, v in r.items()}
    return (
        f"soak: {r['streams']} streams x {r['channels']} ch at {r['rate_hz']:g} Hz for "
        f"{r['minutes']:g} min: sent {r['samples_sent']}, processed {r['samples_processed']}, "
        f"rejected {r['rejected']}, lost {r['lost']}; RSS {r['rss_mb_start']:.0f} -> "
        f"{r['rss_mb_end']:.0f} MB (slope {r['rss_slope_mb_per_min']:.2f} MB/min over the second "
        f"half); database {r['db_bytes_end'] / 1e6:.2f} MB, growth "
        f"{r['db_growth_mb_per_min']:.3f} MB/min with s0 locked in alarm ({r['s0_alarms']} "
        f"alarms in {r['s0_alarm_rows']} row(s); {r['alarm_rows']} rows in all); latency "
        f"p50/p99/max {r['p50_latency_ms']:.1f}/{r['p99_latency_ms']:.1f}/"
        f"{r['max_latency_ms']:.1f} ms over the run, {r['p50_latency_steady_ms']:.1f}/"
        f"{r['p99_latency_steady_ms']:.1f}/{r['max_latency_steady_ms']:.1f} ms in steady state"
    )


def run(args: argparse.Namespace) -> int:
    if args.loadgen:
        out = loadgen(args)
        Path(args.out).write_text(json.dumps(out))
        return 0
    r = soak(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(r, indent=1))
    print(_summary(r))
    print(f"written to {args.out}")
    return 0 if r["lost"] == 0 else 1


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    configure_parser(p)
    sys.exit(run(p.parse_args()))
