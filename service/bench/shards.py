"""``fmguard bench service --shards N``: S streams over N service processes, split by key.

One service is one worker thread under one GIL: at S = 100 x 34 channels its per-stream
Python is most of a 20 ms period on a noisy 2-core machine. The service scales out the way it
is deployed (README, "Deployment"): several ``fmguard serve`` instances, each subscribed to its
own key expression (``--keys 'bench/a$*/measurements'``), split one feed. Here shard ``j`` of
``N`` owns the streams ``s`` with ``j = s N // S`` (a contiguous block), named
``<letter j><s>`` (``a0 .. a49``, ``b50 .. b99``); each shard is a separate process running
:func:`fmguard.bench.service.bench_service` on its share (its store seeded with its streams
online, as after a restart), and the parent runs the one load generator, connected to every
shard, and merges the figures: throughput and counts summed, latency percentiles over every
shard's samples, the worst lag, CPU per process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: how long a shard waits for the parent's load generator to finish (beyond the load itself)
LOADGEN_GRACE_S = 300.0


def shard_of(s: int, streams: int, shards: int) -> int:
    """The shard of stream ``s``: contiguous blocks of ``streams / shards``."""
    return s * shards // streams


def stream_name(s: int, streams: int, shards: int) -> str:
    """Stream ``s``'s id: ``s<s>`` unsharded, ``<letter of its shard><s>`` sharded (so the
    id's tail is still ``s``: ``int(id[1:])``).

    >>> stream_name(7, 100, 1), stream_name(7, 100, 2), stream_name(70, 100, 2)
    ('s7', 'a7', 'b70')
    """
    return f"s{s}" if shards == 1 else f"{chr(ord('a') + shard_of(s, streams, shards))}{s}"


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` of ``count``, in its own process; files shared with the parent in
    ``work``."""

    index: int
    count: int
    work: Path
    duration: float
    drain_s: float

    @property
    def letter(self) -> str:
        return chr(ord("a") + self.index)

    def ids(self, streams: int) -> list[tuple[str, int]]:
        """``(stream id, s)`` of this shard's streams."""
        return [
            (stream_name(s, streams, self.count), s)
            for s in range(streams)
            if shard_of(s, streams, self.count) == self.index
        ]

    def keys(self, prefix: str) -> str:
        return f"{prefix}/{self.letter}$*/measurements"

    def serve_until_loaded(self, endpoint: str, k0: int) -> dict[str, Any]:
        """Say the service is up (its endpoint and first sequence number), wait for the
        parent's load generator to finish, and return its figures for this shard's share."""
        ready = self.work / f"ready-{self.index}.json"
        ready.write_text(json.dumps({"endpoint": endpoint, "k0": k0}))
        out = self.work / "loadgen.json"
        deadline = time.time() + self.duration + self.drain_s + LOADGEN_GRACE_S
        while not out.exists():
            if time.time() > deadline:
                raise RuntimeError("the load generator never finished")
            time.sleep(0.1)
        time.sleep(0.2)  # written whole by the parent (rename), but let the drain settle
        gen = json.loads(out.read_text())
        received = gen["received_per_stream"]
        streams = len(received)
        mine = [s for _, s in self.ids(streams)]
        gen["sent"] = gen["sent_per_stream"] * len(mine)
        gen["estimates_received"] = int(sum(received[s] for s in mine))
        return gen

    def save_latency(self, lat: np.ndarray) -> None:
        np.save(self.work / f"latency-{self.index}.npy", np.asarray(lat, dtype=np.float64))


def bench_sharded(
    streams: int, rate: float, duration: float, channels: int, shards: int, *,
    L: int = 50, estimates_encoding: str = "binary", drain_s: float = 5.0,
    prefetch: bool = True, snapshot_interval: float | None = None, templates: int = 10,
) -> dict[str, Any]:  # fmt: skip
    """``streams`` online streams over ``shards`` service processes (module docstring)."""
    if not 2 <= shards <= 26 or shards > streams:
        raise ValueError(f"shards must be in 2..min(26, streams), not {shards}")
    work = Path(tempfile.mkdtemp(prefix="fmguard-shards-"))
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = []
    for j in range(shards):
        cmd = [
            sys.executable, "-m", "fmguard.bench.service", "--shard-serve", str(j),
            "--shards", str(shards), "--work", str(work), "--streams", str(streams),
            "--rate", str(rate), "--duration", str(duration), "--channels", str(channels),
            "--L", str(L), "--estimates-encoding", estimates_encoding, "--drain-s", str(drain_s),
            "--templates", str(templates),
        ]  # fmt: skip
        if not prefetch:
            cmd.append("--no-prefetch")
        if snapshot_interval is not None:
            cmd += ["--snapshot-interval", str(snapshot_interval)]
        log = open(work / f"shard-{j}.log", "w")  # noqa: SIM115 (closed below)
        procs.append((subprocess.Popen(cmd, cwd=repo, env=env, stdout=log, stderr=log), log))
    try:
        ready = _wait_ready(work, procs)
        k0s = {r["k0"] for r in ready}
        if len(k0s) != 1:
            raise RuntimeError(f"the shards' stores start at different sequence numbers: {k0s}")
        out = work / "loadgen-tmp.json"
        cmd = [
            sys.executable, "-m", "fmguard.bench.service", "--loadgen",
            "--endpoint", ",".join(r["endpoint"] for r in ready), "--streams", str(streams),
            "--rate", str(rate), "--duration", str(duration), "--channels", str(channels),
            "--out", str(out), "--drain-s", str(drain_s), "--k0", str(k0s.pop()),
            "--templates", str(min(templates, streams)), "--shards", str(shards),
        ]  # fmt: skip
        t0 = time.perf_counter()
        gen = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
        if gen.returncode != 0:
            raise RuntimeError(f"load generator failed:\n{gen.stderr[-4000:]}")
        loadgen_cpu = _children_cpu_s()
        out.rename(work / "loadgen.json")  # the shards wait for this name
        rows = []
        for j, (p, _) in enumerate(procs):
            if p.wait(timeout=duration + drain_s + LOADGEN_GRACE_S) != 0:
                raise RuntimeError(f"shard {j} failed:\n{_tail(work / f'shard-{j}.log')}")
            rows.append(json.loads((work / f"shard-{j}.json").read_text()))
        wall = time.perf_counter() - t0
    finally:
        for p, log in procs:
            if p.poll() is None:
                p.kill()
            log.close()
    lat = np.concatenate([np.load(work / f"latency-{j}.npy") for j in range(shards)])
    g = json.loads((work / "loadgen.json").read_text())
    return merge(rows, lat, g, loadgen_cpu, wall, rate, channels)


def merge(
    rows: list[dict[str, Any]], lat: np.ndarray, gen: dict[str, Any], loadgen_cpu_s: float,
    wall_s: float, rate: float, channels: int,
) -> dict[str, Any]:  # fmt: skip
    """One result from the shards' results (module docstring)."""
    from .service import real_time

    streams = sum(r["streams"] for r in rows)
    tput = [r["channel_samples_per_s"] for r in rows]
    total = lambda key: sum(r[key] for r in rows)  # noqa: E731
    result: dict[str, Any] = {
        "benchmark": "service",
        "shards": len(rows),
        "forecaster": rows[0]["forecaster"],
        "streams": streams,
        "rate_hz": rate,
        "channels": channels,
        "duration_s": rows[0]["duration_s"],
        "estimates_encoding": rows[0]["estimates_encoding"],
        "prefetch": rows[0].get("prefetch"),
        "samples_sent": total("samples_sent"),
        "samples_processed": total("samples_processed"),
        "rejected": total("rejected"),
        "lost": total("lost"),
        "unprocessed_at_stop": total("unprocessed_at_stop"),
        "missing_in_sequence": total("missing_in_sequence"),
        "streams_short_at_end": total("streams_short_at_end"),
        "estimates_received": gen["estimates_received"],
        "estimates_missing": total("samples_sent") - gen["estimates_received"],
        "channel_samples_per_s": None if None in tput else float(sum(tput)),
        "offered_channel_samples_per_s": streams * rate * channels,
        "p50_latency_ms": 1e3 * float(np.percentile(lat, 50)) if lat.size else None,
        "p99_latency_ms": 1e3 * float(np.percentile(lat, 99)) if lat.size else None,
        "max_latency_ms": 1e3 * float(lat.max()) if lat.size else None,
        "p50_e2e_ms": gen["p50_e2e_ms"],
        "p99_e2e_ms": gen["p99_e2e_ms"],
        "alarms": total("alarms"),
        "online_steps": total("online_steps"),
        "max_lag_s": max(r["max_lag_s"] for r in rows),
        "max_queued": max(r["max_queued"] for r in rows),
        "rounds": total("rounds"),
        "mean_batch_streams": float(np.mean([r["mean_batch_streams"] or 0 for r in rows])),
        "forecast_ms_per_round": float(np.mean([r["forecast_ms_per_round"] or 0 for r in rows])),
        "forecast_ms_full_batch": float(np.mean([r["forecast_ms_full_batch"] for r in rows])),
        "cpu": {
            "wall_s": wall_s,
            "service_cpu_s": float(sum(r["cpu"]["service_cpu_s"] for r in rows)),
            "loadgen_cpu_s": loadgen_cpu_s,
            "window_service_cpu_share_per_shard": [
                r["cpu"].get("window_service_cpu_share") for r in rows
            ],
            "window_worker_cpu_share_per_shard": [
                r["cpu"].get("window_worker_cpu_share") for r in rows
            ],
        },
        "memory": {
            "rss_per_stream_bytes": float(
                np.mean([r["memory"]["rss_per_stream_bytes"] for r in rows])
            ),
        },
        "per_shard": [
            {
                k: r[k]
                for k in (
                    "streams",
                    "channel_samples_per_s",
                    "p50_latency_ms",
                    "p99_latency_ms",
                    "max_lag_s",
                    "lost",
                    "streams_short_at_end",
                )
            }  # fmt: skip
            for r in rows
        ],
        "machine": rows[0]["machine"],
    }
    result["alarm_rate_online"] = (
        result["alarms"] / result["online_steps"] if result["online_steps"] else None
    )
    result["real_time"] = real_time(result)
    return result


def _wait_ready(work: Path, procs: list, timeout: float = 600.0) -> list[dict[str, Any]]:
    deadline = time.time() + timeout
    paths = [work / f"ready-{j}.json" for j in range(len(procs))]
    while not all(p.exists() for p in paths):
        for j, (p, _) in enumerate(procs):
            if p.poll() is not None:
                raise RuntimeError(f"shard {j} exited early:\n{_tail(work / f'shard-{j}.log')}")
        if time.time() > deadline:
            raise RuntimeError("the shards did not come up")
        time.sleep(0.1)
    time.sleep(0.5)  # each shard's subscriber declared with its session (bench_service)
    return [json.loads(p.read_text()) for p in paths]


def _children_cpu_s() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _tail(path: Path, n: int = 4000) -> str:
    try:
        return path.read_text()[-n:]
    except OSError:
        return ""


def shard_main(argv: list[str]) -> int:
    """``python -m fmguard.bench.service --shard-serve J --shards N ...``: one shard."""
    import argparse

    from .service import bench_service

    p = argparse.ArgumentParser(prog="fmguard.bench.service --shard-serve")
    p.add_argument("--shard-serve", type=int, required=True, dest="index")
    p.add_argument("--shards", type=int, required=True)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--streams", type=int, required=True)
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--channels", type=int, required=True)
    p.add_argument("--L", type=int, default=50, dest="L")
    p.add_argument("--estimates-encoding", default="binary")
    p.add_argument("--drain-s", type=float, default=5.0)
    p.add_argument("--templates", type=int, default=10)
    p.add_argument("--no-prefetch", dest="prefetch", action="store_false")
    p.add_argument("--snapshot-interval", type=float, default=None)
    a = p.parse_args(argv)
    shard = Shard(a.index, a.shards, a.work, a.duration, a.drain_s)
    r = bench_service(
        a.streams, a.rate, a.duration, a.channels, "ar", L=a.L,
        estimates_encoding=a.estimates_encoding, drain_s=a.drain_s,
        restore_online=a.templates, snapshot_interval=a.snapshot_interval,
        prefetch=a.prefetch, shard=shard,
    )  # fmt: skip
    (a.work / f"shard-{a.index}.json").write_text(json.dumps(r))
    return 0
