"""``fmguard bench service --sweep``: the service's scale curve over the number of streams.

For each ``S`` (default 10, 50, 100, 200, 400) at ``R`` Hz with the default detector
configuration (``L = 50``, ``T_w = L + 1``, ``T_c = max(500, 20 m)``: 731 samples before a
34-channel stream is online), one :func:`fmguard.bench.service.bench_service` run in a fresh
process (so resident memory and CPU are that point's alone):

1. every stream online before the window opens, by one of two routes (``warm_start``):
   ``"restore"`` (default): the service starts from a store holding ``S`` online streams, as
   after a restart (:func:`fmguard.bench.service.seed_online_store`: 10 template streams are
   stepped in-process through warm-up and calibration, each stream restored from a copy of
   template ``s % 10``'s detector state; the load gives stream ``s`` that template's signal
   shape with its own noise); ``"replay"``: ticks ``0 .. T_w + T_c - 1`` are sent as fast as
   the service answers them (two ticks in flight): the real calibration, but at S = 200 it
   alone takes about two minutes on two shared cores;
2. the measured window: ``duration`` seconds at ``R`` Hz (ticks from ``T_w + T_c`` on, all
   online steps); every figure but memory is taken over it;
3. up to ``drain_s`` for the service to catch up; what is still queued then is reported as
   ``unprocessed_at_stop`` (the backlog of a service slower than the offered load).

Memory per stream is ``(RSS when the window opens - RSS of the service before start) / S``
(online streams, no backlog yet), and the slope of that growth over the sweep's S.
Writes ``scale.json`` and ``scale.png`` (throughput and p99 against S, the offered load as a
line), prints a markdown table and the highest S whose p99 is under ``p99_target_ms``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

SWEEP_STREAMS = (10, 50, 100, 200, 400)
QUICK_STREAMS = (2, 4)
P99_TARGET_MS = 20.0


def warmup_ticks(channels: int, L: int = 50) -> int:
    """Samples before a stream with the default detector configuration is online."""
    from ..runtime.streams import StreamSpec

    cfg = StreamSpec(channels=channels, L=L).detector_config()
    return cfg.T_w + cfg.T_c


TEMPLATES = 10
WARM_STARTS = ("restore", "replay")


def point(
    streams: int, rate: float, duration: float, channels: int = 34, L: int = 50,
    drain_s: float = 5.0, warm_start: str = "restore",
) -> dict[str, Any]:  # fmt: skip
    """One point of the curve, in this process (see the module docstring)."""
    from .service import bench_service

    if warm_start not in WARM_STARTS:
        raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
    replay = warm_start == "replay"
    r = bench_service(
        streams, rate, duration, channels, "ar", L=L,
        warmup_ticks=warmup_ticks(channels, L) if replay else 0,
        restore_online=None if replay else TEMPLATES, drain_s=drain_s,
    )  # fmt: skip
    r["warm_start"] = warm_start
    return r


def _point_subprocess(
    streams: int, rate: float, duration: float, channels: int, L: int, drain_s: float,
    warm_start: str, timeout: float | None = None,
) -> dict[str, Any]:  # fmt: skip
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("FMGUARD_LOG", "WARNING")
    with tempfile.TemporaryDirectory(prefix="fmguard-sweep-") as tmp:
        out = Path(tmp) / "point.json"
        cmd = [
            sys.executable, "-m", "fmguard.bench.sweep", "--streams", str(streams),
            "--rate", str(rate), "--duration", str(duration), "--channels", str(channels),
            "--L", str(L), "--drain-s", str(drain_s), "--warm-start", warm_start,
            "--out", str(out),
        ]  # fmt: skip
        proc = subprocess.run(
            cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=timeout
        )
        if proc.returncode != 0:
            raise RuntimeError(f"sweep point S={streams} failed:\n{proc.stderr[-4000:]}")
        return json.loads(out.read_text())


def _row(r: dict[str, Any]) -> dict[str, Any]:
    """The figures of one point that the table, the plot and scale.json's summary show."""
    cpu, mem = r["cpu"], r["memory"]
    return {
        "streams": r["streams"],
        "rate_hz": r["rate_hz"],
        "channels": r["channels"],
        "offered_channel_samples_per_s": r["offered_channel_samples_per_s"],
        "channel_samples_per_s": r["channel_samples_per_s"],
        "p50_latency_ms": r["p50_latency_ms"],
        "p99_latency_ms": r["p99_latency_ms"],
        "max_lag_s": r["max_lag_s"],
        "lost": r["lost"],
        "estimates_missing": r.get("estimates_missing"),
        "unprocessed_at_stop": r["unprocessed_at_stop"],
        "service_cpu_s": cpu.get("window_service_cpu_s"),
        "worker_cpu_share": cpu.get("window_worker_cpu_share"),
        "loadgen_cpu_s": cpu.get("window_loadgen_cpu_s"),
        "rss_per_stream_kib": mem["rss_per_stream_bytes"] / 1024,
        "forecast_ms_per_round": r["forecast_ms_per_round"],
        "round_ms_mean": r["round_ms_mean"],
        "mean_batch_streams": r["mean_batch_streams"],
        "warmup_s": r["warmup_s"],
        "window_s": cpu.get("window_wall_s"),
        "all_online": r["measured_online_steps"] == r["measured_samples"] > 0,
        "real_time": r["real_time"],
    }


def table(rows: list[dict[str, Any]]) -> str:
    """The sweep as a markdown table."""

    def f(x, fmt):
        return "n/a" if x is None else fmt.format(x)

    head = (
        "| S | offered ch-samples/s | throughput ch-samples/s | p50 / p99 ms | max lag s "
        "| lost / estimates missing | unprocessed at stop | service CPU s (worker share) "
        "| loadgen CPU s | RSS/stream KiB "
        "| forecast / round ms | real time |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['streams']} | {r['offered_channel_samples_per_s']:,.0f} "
            f"| {f(r['channel_samples_per_s'], '{:,.0f}')} "
            f"| {f(r['p50_latency_ms'], '{:.1f}')} / {f(r['p99_latency_ms'], '{:.1f}')} "
            f"| {r['max_lag_s']:.2f} | {r['lost']} / {f(r.get('estimates_missing'), '{:,}')} "
            f"| {r['unprocessed_at_stop']:,} "
            f"| {f(r['service_cpu_s'], '{:.1f}')} ({f(r['worker_cpu_share'], '{:.0%}')}) "
            f"| {f(r['loadgen_cpu_s'], '{:.1f}')} | {r['rss_per_stream_kib']:.0f} "
            f"| {f(r['forecast_ms_per_round'], '{:.1f}')} / {f(r['round_ms_mean'], '{:.1f}')} "
            f"| {'yes' if r['real_time'] else 'no'} |"
        )
    return "\n".join(lines)


def highest_holding(rows: list[dict[str, Any]], p99_ms: float = P99_TARGET_MS) -> int | None:
    """The highest S of the sweep whose p99 is under ``p99_ms`` with nothing lost or left."""
    ok = [
        r["streams"]
        for r in rows
        if r["p99_latency_ms"] is not None
        and r["p99_latency_ms"] < p99_ms
        and r["lost"] == 0
        and r["unprocessed_at_stop"] == 0
    ]
    return max(ok) if ok else None


def plot(rows: list[dict[str, Any]], path: Path, p99_ms: float = P99_TARGET_MS) -> None:
    """Throughput and p99 against S, the offered load as a line (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    S = [r["streams"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ax1.plot(S, [r["offered_channel_samples_per_s"] for r in rows], "k--", label="offered")
    ax1.plot(S, [r["channel_samples_per_s"] or 0 for r in rows], "o-", label="processed")
    ax1.set_xlabel("streams S")
    ax1.set_ylabel("channel-samples/s")
    ax1.set_title(f"throughput ({rows[0]['channels']} ch, {rows[0]['rate_hz']:g} Hz)")
    ax1.legend()
    ax1.grid(alpha=0.3)
    ax2.plot(S, [r["p99_latency_ms"] or float("nan") for r in rows], "o-", label="p99")
    ax2.plot(S, [r["p50_latency_ms"] or float("nan") for r in rows], "s:", label="p50")
    ax2.axhline(p99_ms, color="r", lw=0.8, label=f"{p99_ms:g} ms")
    ax2.set_yscale("log")
    ax2.set_xlabel("streams S")
    ax2.set_ylabel("sample-to-publish latency, ms")
    ax2.set_title("latency (measured window)")
    ax2.legend()
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep(
    streams: list[int],
    rate: float = 50.0,
    duration: float = 20.0,
    channels: int = 34,
    L: int = 50,
    out_dir: str | Path = "bench-out",
    drain_s: float = 5.0,
    warm_start: str = "restore",
    point_timeout: float | None = 150.0,
) -> dict[str, Any]:
    """Run every point (each in its own process); write scale.json (after each point, so a
    cut-off sweep keeps what it measured) and scale.png; print the table."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    points = []
    for S in streams:
        r = _point_subprocess(
            S, rate, duration, channels, L, drain_s, warm_start, timeout=point_timeout
        )
        row = _row(r)
        print(
            f"sweep S={S}: warm-up {row['warmup_s']:.1f} s, window {duration:g} s: "
            f"{row['channel_samples_per_s'] or 0:,.0f} of "
            f"{row['offered_channel_samples_per_s']:,.0f} channel-samples/s, "
            f"p99 {row['p99_latency_ms'] or float('nan'):.1f} ms, "
            f"lost {row['lost']}, unprocessed {row['unprocessed_at_stop']}",
            flush=True,
        )
        points.append((row, r))
        (out_dir / "scale.json").write_text(
            json.dumps({"partial": True, "points": [p for _, p in points]}, indent=2)
        )
    rows = [row for row, _ in points]
    best = highest_holding(rows)
    # memory per stream without the fixed part: the slope of the RSS growth over S
    slope = None
    if len(points) >= 2:
        import numpy as np

        x = [r["streams"] for _, r in points]
        y = [r["memory"]["rss_per_stream_bytes"] * r["streams"] for _, r in points]
        slope = float(np.polyfit(x, y, 1)[0]) / 1024
    result = {
        "benchmark": "service-sweep",
        "forecaster": points[0][1]["forecaster"] if points else None,
        "rate_hz": rate,
        "channels": channels,
        "L": L,
        "warmup_ticks": warmup_ticks(channels, L),
        "warm_start": warm_start,
        "window_s": duration,
        "drain_s": drain_s,
        "p99_target_ms": P99_TARGET_MS,
        "highest_streams_p99_under_target": best,
        "rss_slope_kib_per_stream": slope,
        "machine": points[0][1]["machine"] if points else None,
        "rows": rows,
        "points": [r for _, r in points],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "scale.json").write_text(json.dumps(result, indent=2))
    plot(rows, out_dir / "scale.png")
    print(table(rows))
    print(
        f"highest S holding p99 < {P99_TARGET_MS:g} ms at {rate:g} Hz x {channels} channels: "
        f"{best if best is not None else 'none of ' + ','.join(map(str, streams))}"
    )
    if slope is not None:
        print(f"resident memory: {slope:.0f} KiB per stream (slope of the RSS growth over S)")
    print(f"wrote {out_dir / 'scale.json'} and {out_dir / 'scale.png'}")
    return result


def _main(argv: list[str]) -> int:
    """One point, in a fresh process: ``python -m fmguard.bench.sweep --streams S ... --out P``."""
    import argparse
    import logging

    logging.basicConfig(level=os.environ.get("FMGUARD_LOG", "WARNING"))
    p = argparse.ArgumentParser(prog="fmguard.bench.sweep")
    p.add_argument("--streams", type=int, required=True)
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--channels", type=int, default=34)
    p.add_argument("--L", type=int, default=50, dest="L")
    p.add_argument("--drain-s", type=float, default=5.0)
    p.add_argument("--warm-start", choices=WARM_STARTS, default="restore")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    r = point(a.streams, a.rate, a.duration, a.channels, a.L, a.drain_s, a.warm_start)
    Path(a.out).write_text(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
