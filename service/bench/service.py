"""``fmguard bench service``: end-to-end throughput and latency of the service over Zenoh.

``S`` streams of ``m`` (34) channels at ``R`` Hz are published from a separate process (the load
generator, :func:`loadgen`) over Zenoh into the service, which runs here as ``fmguard serve``
runs it (:class:`fmguard.serve.Service`: runtime, bus, SQLite store; no HTTP). Reported (and
saved with ``--json``):

``channel_samples_per_s``   channel-samples processed per second (sustained)
``offered_channel_samples_per_s``  ``S * R * m``
``p50_latency_ms``/``p99_latency_ms``  sample-to-publish: from the sample's timestamp, taken by
                            the publisher right before ``put``, to the service's publication of
                            its estimate (same host, same clock)
``p50_e2e_ms``/``p99_e2e_ms``  publisher's timestamp to the estimate's arrival back at the load
                            generator (adds the return hop)
``max_lag_s``/``max_queued`` worst age of a sample when processed / deepest queue
``lost``                    samples published but never processed (must be 0)
``alarms``/``alarm_rate_online``  alarms raised / their share of online steps (an alarm costs
                            more than a plain step: alarm-log commit, a second publication)
``forecast_ms_per_round``   mean in-service forecaster call; ``forecast_ms_full_batch`` the same
                            forecaster on one batch of ``S*m`` contexts of length ``L`` (offline)
``unprocessed_at_stop``     samples still queued when the run stopped (a service slower than
                            the offered load; ``lost`` excludes them)
``cpu``                     CPU seconds: service and load generator over the run, and with a
                            measured window (``--warm-up``, ``--restore-online``, ``--sweep``)
                            over it, with the worker thread's share of one core
``memory``                  resident set size: before start, when the window opens, at the
                            end; ``rss_per_stream_bytes`` = (window opening - before) / S

``--warm-up`` sends the T_w + T_c warm-up and calibration samples as fast as the service answers
first, ``--restore-online`` starts the service from a store holding every stream online
(:func:`seed_online_store`); either way every figure but memory is taken over the ``--duration``
s at ``--rate`` that follow, all online steps. ``--sweep`` runs S = 10..400 that way
(:mod:`fmguard.bench.sweep`); ``--round-cost-compare`` times in-process rounds of ``ar`` with and
without the incremental fit, alternately (:func:`round_cost_compare`).

``--forecaster timesfm --random-weights`` runs TimesFM 2.5 at full size on random weights
(timings only: never forecasting results) in closed loop: the generator sends the next sample
of all ``S`` streams when every estimate of the previous one is back. ``overhead_vs_forward``
is the median over ticks of (tick time / that tick's batched forward pass) - 1, the forward
timed inside the service around the forecaster call; pairing each tick with its own forward
keeps the ratio meaningful on a machine shared with other work. ``tick_vs_offline_forward``
compares with the same forward timed on its own after the run.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import sweep

if TYPE_CHECKING:
    from ..limits import Limits
    from ..runtime import Runtime
    from .shards import Shard

log = logging.getLogger("fmguard.bench.service")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--streams", default="100", help="S, or a list '1,2,5,10' (timesfm)")
    parser.add_argument("--rate", type=float, default=50.0, help="R, samples/s per stream")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of load")
    parser.add_argument("--channels", type=int, default=34, help="m per stream (34)")
    parser.add_argument("--json", default=None, metavar="PATH", help="write results here")
    parser.add_argument("--forecaster", default="ar", choices=("ar", "persistence", "timesfm"))
    parser.add_argument(
        "--random-weights", action="store_true",
        help="timesfm: full-size TimesFM 2.5 with random weights (timings only)",
    )  # fmt: skip
    parser.add_argument("--L", type=int, default=50, dest="L", help="context length (50)")
    parser.add_argument("--T-c", type=int, default=None, dest="T_c", help="max(20, 3m)")
    parser.add_argument("--encoding", choices=("binary", "json"), default="binary")
    parser.add_argument("--ticks", type=int, default=12, help="timesfm: timed ticks per S")
    parser.add_argument(
        "--batch-wait-ms", type=float, default=None,
        help="service batch window (default 0 for ar, 50 for timesfm)",
    )  # fmt: skip
    parser.add_argument("--device", default="auto", help="timesfm device (auto|cpu|cuda)")
    parser.add_argument(
        "--round-cost", action="store_true",
        help="also time the worker's rounds in-process (forecast vs the rest) at each S",
    )  # fmt: skip
    parser.add_argument(
        "--small", action="store_true",
        help="timesfm: the small 2-layer configuration instead of full size (CI checks)",
    )  # fmt: skip
    parser.add_argument(
        "--ar-threads", type=int, default=None,
        help="ar: threads for large batches (default: the forecaster's, min(2, cpus))",
    )  # fmt: skip
    parser.add_argument(
        "--estimates-encoding", choices=("json", "binary"), default="json",
        help="how the service publishes estimates (json is the service default)",
    )  # fmt: skip
    parser.add_argument(
        "--warm-up", action="store_true",
        help="send the first T_w + T_c ticks as fast as the service answers, then measure "
        "--duration s at --rate with every stream online (default windows only)",
    )  # fmt: skip
    parser.add_argument(
        "--drain-s", type=float, default=None,
        help="seconds the service gets to catch up after the load (30; 5 with --sweep)",
    )  # fmt: skip
    parser.add_argument(
        "--sweep", action="store_true",
        help="the scale curve: each S of --sweep-streams warmed up, then --duration s at "
        "--rate; writes OUT_DIR/scale.json and scale.png",
    )  # fmt: skip
    parser.add_argument(
        "--sweep-streams", default=",".join(map(str, sweep.SWEEP_STREAMS)),
        help="S values of the sweep (10,50,100,200,400)",
    )  # fmt: skip
    parser.add_argument(
        "--quick", action="store_true", help="sweep S in 2,4 for 2 s each (a smoke test)"
    )
    parser.add_argument("--out-dir", default="bench-out", help="where the sweep writes")
    parser.add_argument(
        "--shards", type=int, default=1,
        help="with --restore-online: the streams over this many service processes, split "
        "by key expression (fmguard.bench.shards; 1: one service in this process)",
    )  # fmt: skip
    parser.add_argument(
        "--no-prefetch", dest="prefetch", action="store_false",
        help="the service forecasts each step when its sample arrives (default: ahead, "
        "right after the previous step is published; timesfm's closed loop: always when)",
    )  # fmt: skip
    parser.add_argument(
        "--snapshot-interval", type=float, default=None,
        help="the service's snapshot interval, s (its default 5; large: no snapshots)",
    )  # fmt: skip
    parser.add_argument(
        "--warm-start", choices=sweep.WARM_STARTS, default="restore",
        help="sweep: streams online from a seeded store (restore) or by sending warm-up and "
        "calibration first (replay, slow at large S)",
    )  # fmt: skip
    parser.add_argument(
        "--restore-online", action="store_true",
        help="start the service from a store holding every stream online (10 template "
        "shapes; see seed_online_store), then measure --duration s at --rate",
    )  # fmt: skip
    parser.add_argument(
        "--round-cost-compare", action="store_true",
        help="in-process rounds at each S with ar's full refit, its incremental fit in "
        "numpy and the default (compiled) in rotating order: median forecast and rest ms "
        "per round of each",
    )  # fmt: skip
    parser.add_argument(
        "--profile", action="store_true",
        help="with --round-cost-compare: after the timed rounds, as many more rounds of the "
        "default variant under cProfile; prints the 30 functions of most own time",
    )  # fmt: skip


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(a: list[float] | np.ndarray, q: float) -> float | None:
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, q)) if a.size else None


def forecast_cost(forecaster, n_contexts: int, L: int, reps: int = 10) -> float:
    """Median seconds of one batched call on ``n_contexts`` random-walk contexts of length L."""
    rng = np.random.default_rng(0)
    contexts = list(np.cumsum(rng.normal(size=(n_contexts, L)), axis=1))
    forecaster.forecast(contexts)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        forecaster.forecast(contexts)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _ticker(streams: int, channels: int, runtimes: list) -> Callable[[int], None]:
    """``tick(k)``: sample k of S noisy sinusoids of ``channels`` each, binary-encoded and
    submitted to every runtime (the same samples for all)."""
    from ..payloads import encode_binary

    rng = np.random.default_rng(0)
    freqs = rng.uniform(0.01, 0.2, size=(streams, channels))

    def tick(k: int) -> None:
        y = np.sin(freqs * k) + rng.normal(0, 0.02, (streams, channels))
        for rt in runtimes:
            for s in range(streams):
                p, e, a = encode_binary(k, y[s], time.time())
                rt.submit(f"s{s}", p, e, a)

    return tick


def bench_limits(streams: int) -> Limits:
    """The service's :class:`fmguard.limits.Limits` with room for a bench's ``streams``.

    The defaults admit ``new_streams_burst`` (20) stream creations at once and
    ``new_streams_per_s`` (10) after that (hostile-input admission), and ``max_streams`` (256)
    in all: a bench that creates its ``S`` streams in one tick would get only the first ones
    created, and the rest later, in calibration while the others are online. Here the burst
    and the rate are at least ``S`` and ``max_streams`` at least ``S``; every other limit is
    the service's (defaults, or ``FMGUARD_*``).
    """
    from ..limits import Limits

    base = Limits()
    return base.model_copy(
        update={
            "max_streams": max(base.max_streams, streams),
            "new_streams_per_s": max(base.new_streams_per_s, float(streams)),
            "new_streams_burst": max(base.new_streams_burst, streams),
        }
    )


def _bench_runtime(streams: int, **kwargs: Any) -> Runtime:
    """An in-process :class:`fmguard.runtime.Runtime` (no store, :class:`NullSink`) whose
    limits admit ``streams`` streams at once (:func:`bench_limits`), with no calibration
    budget (unless ``calibration_budget_ms`` is given): it only sets up online streams for
    timing, all in the round where their windows complete (:func:`_bring_online`)."""
    from ..runtime import NullSink, Runtime

    kwargs.setdefault("calibration_budget_ms", 0.0)
    return Runtime(None, NullSink(), limits=bench_limits(streams), **kwargs)


def _require_online(runtimes: list, streams: int, what: str) -> None:
    """Raise unless each runtime holds ``streams`` streams, all online (a round cost timed on
    streams still in warmup or calibration is not the online cost)."""
    for rt in runtimes:
        phases = _phase_counts(rt.streams.values())
        if len(rt.streams) != streams or phases.get("online", 0) != streams:
            raise RuntimeError(
                f"{what}: {streams} streams expected online before timing, the runtime holds "
                f"{len(rt.streams)}: phases {phases}, refused {dict(rt.refused)}, "
                f"intake refused {dict(rt.intake.refused)}"
            )


def _bring_online(runtimes: list, tick: Callable[[int], None], channels: int) -> int:
    """Step every runtime through warmup and calibration; returns the next k."""
    spec = runtimes[0]._default_spec(channels)
    k = 0
    while k < spec.T_w + spec.T_c + 1:
        tick(k)
        for rt in runtimes:
            rt.run_round()
        k += 1
    return k


def round_cost(
    streams: int,
    channels: int,
    L: int,
    forecaster: str = "ar",
    T_c: int | None = None,
    rounds: int = 40,
    estimates_encoding: str = "binary",
    forecaster_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The worker's cost per round with every stream online, in-process (no Zenoh, no store).

    Splits a round into the forecaster call and the rest (decode, engine update, encode,
    metrics), so the service's ceiling at rate R is where ``round_ms`` reaches ``1000 / R``.
    """
    rt = _bench_runtime(
        streams, forecaster=forecaster, defaults={"L": L, "T_c": T_c},
        estimates_encoding=estimates_encoding,
        forecaster_options={forecaster: dict(forecaster_options or {})},
    )  # fmt: skip
    tick = _ticker(streams, channels, [rt])
    k = _bring_online([rt], tick, channels)
    _require_online([rt], streams, "round_cost")
    fc = rt.forecaster(forecaster)
    n0 = len(fc.recent)
    total = []
    for _ in range(rounds):
        tick(k)
        k += 1
        t0 = time.perf_counter()
        rt.run_round()
        total.append(time.perf_counter() - t0)
    fcast = list(fc.recent)[n0:]
    r_ms, f_ms = 1e3 * float(np.median(total)), 1e3 * float(np.median(fcast))
    return {
        "streams": streams,
        "round_ms": r_ms,
        "forecast_ms": f_ms,
        "rest_ms": r_ms - f_ms,
        "rest_us_per_stream": 1e3 * (r_ms - f_ms) / streams,
        "forecast_us_per_context": 1e3 * f_ms / (streams * channels),
        "max_rate_hz": 1e3 / r_ms,
        "phases": _phase_counts(rt.streams.values()),
    }


def round_cost_compare(
    streams: int,
    channels: int,
    L: int,
    rounds: int = 40,
    T_c: int | None = None,
    profile: bool = False,
) -> dict[str, Any]:
    """The round split (forecast vs the rest) of ``ar``: the full refit, the incremental fit
    in numpy, and the default (incremental, compiled kernel when numba imports).

    Three in-process runtimes (as :func:`round_cost`) get the same samples: ``full_refit``
    (``ARForecaster(incremental=False, kernel="numpy")``, the refit every step),
    ``incremental_numpy`` (``kernel="numpy"``: the incremental fit before the compiled
    kernel) and ``incremental`` (the default); once every stream is online, ``rounds`` rounds
    are timed in rotating order, so all see the same machine load. Medians in ms per round;
    ``rest_us_per_stream`` is the median rest (round minus forecaster call) per stream.
    ``profile``: then ``rounds`` more rounds of the incremental runtime under cProfile (after
    the timing, which it would inflate); ``out["profile"]`` the top 30 by own time.
    """
    variants: dict[str, dict[str, Any]] = {
        "full_refit": {"incremental": False, "kernel": "numpy"},
        "incremental_numpy": {"incremental": True, "kernel": "numpy"},
        "incremental": {"incremental": True},
    }
    rts = {}
    for name, opts in variants.items():
        rts[name] = _bench_runtime(
            streams, forecaster="ar", defaults={"L": L, "T_c": T_c},
            estimates_encoding="binary", forecaster_options={"ar": opts},
        )  # fmt: skip
    tick = _ticker(streams, channels, list(rts.values()))
    k = _bring_online(list(rts.values()), tick, channels)
    _require_online(list(rts.values()), streams, "round_cost_compare")
    spec = rts["incremental"]._default_spec(channels)
    fcs = {name: rt.forecaster("ar") for name, rt in rts.items()}
    total: dict[str, list[float]] = {name: [] for name in rts}
    fcast: dict[str, list[float]] = {name: [] for name in rts}
    names = list(rts)
    for i in range(rounds):
        tick(k)
        k += 1
        for name in names[i % len(names) :] + names[: i % len(names)]:  # rotating order
            n0 = len(fcs[name].recent)
            t0 = time.perf_counter()
            rts[name].run_round()
            total[name].append(time.perf_counter() - t0)
            fcast[name].append(sum(list(fcs[name].recent)[n0:]))
    out: dict[str, Any] = {
        "streams": streams, "channels": channels, "L": L, "rounds": rounds,
        "T_w": spec.T_w, "T_c": spec.T_c,
    }  # fmt: skip
    for name in names:
        r_ms = 1e3 * float(np.median(total[name]))
        f_ms = 1e3 * float(np.median(fcast[name]))
        rest = 1e3 * float(np.median(np.subtract(total[name], fcast[name])))
        out[name] = {
            "forecaster": fcs[name].describe(),
            "round_ms": r_ms,
            "forecast_ms": f_ms,
            "rest_ms": rest,
            "rest_us_per_stream": 1e3 * rest / streams,
            "max_rate_hz": 1e3 / r_ms,
            "phases": _phase_counts(rts[name].streams.values()),
        }
    if profile:
        out["profile"] = _profile_rounds(rts["incremental"], tick, k, rounds)
    out["forecast_speedup"] = out["full_refit"]["forecast_ms"] / out["incremental"]["forecast_ms"]
    out["round_speedup"] = out["full_refit"]["round_ms"] / out["incremental"]["round_ms"]
    inc, num = out["incremental"], out["incremental_numpy"]
    out["forecast_speedup_vs_numpy"] = num["forecast_ms"] / inc["forecast_ms"]
    out["round_speedup_vs_numpy"] = num["round_ms"] / inc["round_ms"]
    return out


def _profile_rounds(rt: Runtime, tick: Callable[[int], None], k: int, rounds: int) -> str:
    """``rounds`` rounds of ``rt`` (samples ``k``, ``k + 1``, ...) under cProfile: the 30
    functions of most own time, as :mod:`pstats` prints them."""
    import cProfile
    import io
    import pstats

    prof = cProfile.Profile()
    for i in range(rounds):
        tick(k + i)
        prof.enable()
        rt.run_round()
        prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(30)
    return buf.getvalue()


def _compare_summary(rc: dict[str, Any]) -> str:
    lines = [
        f"round cost at S={rc['streams']} x m={rc['channels']} (all online, median of "
        f"{rc['rounds']} alternate rounds, ms per round):"
    ]
    for name, label in (
        ("full_refit", "ar incremental=False"),
        ("incremental_numpy", "ar kernel=numpy"),
        ("incremental", "ar (default)"),
    ):
        r = rc[name]
        lines.append(
            f"  {label:22s} round {r['round_ms']:6.1f} = forecast {r['forecast_ms']:6.1f} "
            f"+ rest {r['rest_ms']:6.1f} ({r['rest_us_per_stream']:.0f} us/stream); "
            f"ceiling {r['max_rate_hz']:.0f} Hz"
        )
    lines.append(
        f"  default vs full refit: forecast {rc['forecast_speedup']:.2f}x faster, round "
        f"{rc['round_speedup']:.2f}x; vs kernel=numpy: forecast "
        f"{rc['forecast_speedup_vs_numpy']:.2f}x, round {rc['round_speedup_vs_numpy']:.2f}x"
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------- load generator
def _signal(streams: int, channels: int, templates: int | None = None):
    """The load's signal: ``values(k, rng)`` -> (streams, channels), a sinusoid per channel
    plus noise. With ``templates = W``, stream ``s`` has the shape (frequencies, phases,
    scales) of template ``s % W`` and its own noise."""
    W = streams if templates is None else templates
    rng = np.random.default_rng(1)
    rows = np.arange(streams) % W
    freqs = rng.uniform(0.01, 0.2, size=(W, channels))[rows]
    phases = rng.uniform(0, 2 * np.pi, size=(W, channels))[rows]
    scale = rng.uniform(0.5, 2.0, size=(W, channels))[rows]

    def values(k: int, noise: np.random.Generator) -> np.ndarray:
        return scale * np.sin(freqs * k + phases) + noise.normal(0, 0.02, (streams, channels))

    return values


def seed_online_store(
    db: str | Path, streams: int, channels: int, L: int, templates: int, prefix: str = "s",
    ids: list[tuple[str, int]] | None = None,
) -> int:  # fmt: skip
    """Write ``streams`` online streams into the service's store, as a restart would find them.

    ``templates`` streams with the shapes of :func:`_signal` are stepped in-process (with the
    service's own runtime, the default windows and ``ar``) through warm-up and calibration;
    stream ``s`` gets a copy of template ``s % templates``'s detector state (buffer, ``k``,
    ``Sigma_hat``, ``tau_s``) and zeroed counters. Returns the last sequence number written
    (the load continues at the next one). The restored streams' ``ar`` fits start cold (a full
    refit on each row's first call), as after a real restart. ``ids``: ``(stream id, s)`` of
    the streams to write (default ``(prefix + str(s), s)`` for every ``s``; a shard's share,
    :mod:`fmguard.bench.shards`).
    """
    from ..payloads import encode_binary
    from ..store import Store

    rt = _bench_runtime(templates, forecaster="ar", defaults={"L": L})
    spec = rt._default_spec(channels)
    n = spec.T_w + spec.T_c
    values = _signal(templates, channels)
    noise = np.random.default_rng(2)
    for k in range(n):
        y = values(k, noise)
        for t in range(templates):
            p, e, a = encode_binary(k, y[t], time.time())
            rt.submit(f"t{t}", p, e, a)
        rt.run_round()
    states = [rt.streams[f"t{t}"] for t in range(templates)]
    if any(st.det.phase.value != "online" for st in states):
        raise RuntimeError(f"templates not online after {n} steps: {_phase_counts(states)}")
    det_states = [st.det.to_state() for st in states]
    cfg = states[0].spec.model_dump()
    if ids is None:
        ids = [(f"{prefix}{s}", s) for s in range(streams)]
    with Store(db) as store:
        for sid, _ in ids:
            store.put_stream(sid, cfg)
        store.put_snapshots([(sid, n - 1, det_states[s % templates], {}) for sid, s in ids])
    return n - 1


def loadgen(
    endpoint: str,
    streams: int,
    rate: float,
    duration: float,
    channels: int,
    encoding: str = "binary",
    closed_loop_ticks: int | None = None,
    prefix: str = "bench",
    warmup_ticks: int = 0,
    drain_s: float = 30.0,
    k0: int = 0,
    templates: int | None = None,
    shards: int = 1,
) -> dict[str, Any]:
    """Publish ``streams`` x ``channels`` at ``rate`` Hz; collect the estimates that come back.

    With ``warmup_ticks``, ticks ``0 .. warmup_ticks - 1`` go first as fast as the service
    answers (tick k is sent once every estimate of tick k - 2 is back: two ticks in flight),
    then ``duration * rate`` ticks at ``rate`` Hz (the measured window; ``window_cpu_s`` is
    this process's CPU over it). ``k0``: the first sequence number (after a store seeded by
    :func:`seed_online_store`); ``templates``: see :func:`_signal`. ``endpoint``: one, or
    several separated by commas (one per service shard, each stream named for its shard:
    :func:`fmguard.bench.shards.stream_name`). Runs in its own process
    (``python -m fmguard.bench.service --loadgen ...``).
    """
    import zenoh

    from ..keys import stream_id
    from ..payloads import decode_estimate, encode_binary, encode_json
    from ..zenoh_flags import make_config

    enc = encode_binary if encoding == "binary" else encode_json
    received = [0] * streams
    e2e: list[float] = []
    last_k = [-1] * streams
    out_of_order = [0]
    warming = [warmup_ticks > 0]
    tick_done = threading.Condition()
    lock = threading.Lock()

    def on_estimate(sample) -> None:
        now = time.time()
        d = decode_estimate(sample.payload.to_bytes(), str(sample.encoding))
        s = int(stream_id(str(sample.key_expr))[1:])
        with lock:
            received[s] += 1
            if d["k"] <= last_k[s]:
                out_of_order[0] += 1
            last_k[s] = d["k"]
            if d["t"] is not None:
                e2e.append(now - d["t"])
        if closed_loop_ticks is not None or warming[0]:
            with tick_done:
                tick_done.notify_all()

    signal, noise = _signal(streams, channels, templates), np.random.default_rng(1)

    def values(k: int) -> np.ndarray:
        return signal(k, noise)

    from .shards import stream_name

    endpoints = endpoint.split(",")
    # a peer, not a client, even with one endpoint: measured at S = 1,000 x 5 Hz (README,
    # "fmguard bench service"), a client session whose link carries both its measurements and
    # the estimates coming back stopped reading that link for Zenoh's lease (10 s) in 5 of 15
    # runs of 40 s, and the ticks in flight were lost when the lease closed it; as a peer, in
    # none of 20
    mode = "peer"
    session = zenoh.open(make_config(mode, connect=endpoints, listen=[]))
    sent = 0
    tick_times: list[float] = []
    try:
        sub = session.declare_subscriber(f"{prefix}/*/estimates", on_estimate)
        pubs = [
            session.declare_publisher(
                f"{prefix}/{stream_name(s, streams, shards)}/measurements",
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for s in range(streams)
        ]
        deadline = time.time() + 30
        while not all(p.matching_status for p in pubs):
            if time.time() > deadline:
                raise RuntimeError("the service's subscriber never matched")
            time.sleep(0.01)
        time.sleep(0.5)  # the first messages right after matching can be lost (field notes)
        tw0 = time.perf_counter()
        for k in range(k0, k0 + warmup_ticks):
            if k - k0 >= 2:
                with tick_done:
                    ok = tick_done.wait_for(
                        lambda n=(k - k0 - 1) * streams: sum(received) >= n, timeout=120
                    )
                if not ok:
                    raise RuntimeError(f"warmup tick {k}: estimates did not come back")
            y = values(k)
            for s, pub in enumerate(pubs):
                payload, e, att = enc(k, y[s], time.time())
                pub.put(payload, encoding=e, attachment=att)
            sent += streams
        if warmup_ticks:
            with tick_done:
                tick_done.wait_for(lambda: sum(received) >= sent, timeout=120)
        warmup_s = time.perf_counter() - tw0
        warming[0] = False
        n_ticks = closed_loop_ticks if closed_loop_ticks is not None else int(duration * rate)
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        t0, window_t0 = time.perf_counter(), time.time()
        k1 = k0 + warmup_ticks
        for k in range(k1, k1 + n_ticks):
            if closed_loop_ticks is None:
                delay = t0 + (k - k1) / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            y = values(k)
            t_tick = time.perf_counter()
            for s, pub in enumerate(pubs):
                payload, e, att = enc(k, y[s], time.time())
                pub.put(payload, encoding=e, attachment=att)
            sent += streams
            if closed_loop_ticks is not None:
                with tick_done:
                    ok = tick_done.wait_for(lambda n=sent: sum(received) >= n, timeout=600)
                if not ok:
                    raise RuntimeError(f"tick {k}: estimates did not come back")
                tick_times.append(time.perf_counter() - t_tick)
        send_s = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        deadline = time.time() + drain_s
        while sum(received) < sent and time.time() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    finally:
        session.close()
    return {
        "sent": sent,
        "sent_per_stream": sent // streams,
        "send_s": send_s,
        "warmup_s": warmup_s,
        "window_t0": window_t0,
        "window_cpu_s": ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime,
        "estimates_received": int(sum(received)),
        "received_per_stream": list(received),
        "estimates_out_of_order": out_of_order[0],
        "p50_e2e_ms": None if not e2e else 1e3 * _pct(e2e, 50),
        "p99_e2e_ms": None if not e2e else 1e3 * _pct(e2e, 99),
        "tick_s": tick_times,
    }


# --------------------------------------------------------------------------- the service side
class _Recorder:
    """Runtime listener: sample-to-publish latencies and the time span of processing.

    Only samples with ``seq >= measure_from`` count; ``on_first`` is called (in the worker's
    thread) with the first of them, which opens the measured window."""

    def __init__(self, measure_from: int = 0, on_first=None) -> None:
        self.latency: list[float] = []
        self.latency_online: list[float] = []
        self.first: float | None = None
        self.last: float | None = None
        self.count = 0
        self.online = 0
        self.max_age_s = 0.0  # pub_t - recv_t: queueing plus the round
        self.measure_from = measure_from
        self.on_first = on_first

    def __call__(self, ev) -> None:
        if ev.step.missing or ev.seq < self.measure_from:
            return
        self.count += 1
        if self.first is None:
            self.first = ev.recv_t
            if self.on_first is not None:
                self.on_first()
        self.last = ev.pub_t
        if ev.recv_t is not None:
            self.max_age_s = max(self.max_age_s, ev.pub_t - ev.recv_t)
        if ev.t is not None:
            lat = ev.pub_t - ev.t
            self.latency.append(lat)
            if ev.step.phase.value == "online":
                self.latency_online.append(lat)
        if ev.step.phase.value == "online":
            self.online += 1


def bench_service(
    streams: int,
    rate: float,
    duration: float,
    channels: int = 34,
    forecaster: str = "ar",
    forecaster_instance=None,
    L: int = 50,
    T_c: int | None = None,
    T_w: int | None = None,
    encoding: str = "binary",
    closed_loop_ticks: int | None = None,
    batch_wait_s: float = 0.0,
    estimates_encoding: str = "json",
    forecaster_options: dict[str, Any] | None = None,
    warmup_ticks: int = 0,
    drain_s: float = 30.0,
    restore_online: int | None = None,
    snapshot_interval: float | None = None,
    prefetch: bool = True,
    shard: Shard | None = None,
) -> dict[str, Any]:
    """Run the service here and the load generator in a subprocess; return the figures.

    The service is :class:`fmguard.serve.Service`, built as ``fmguard serve`` builds it (store,
    runtime, bus on its own Zenoh session), without HTTP.

    ``warmup_ticks``: the first ticks are sent as fast as the service answers them (see
    :func:`loadgen`) and left out of every figure; the measured window is the ``duration``
    seconds at ``rate`` that follow (latency, throughput, lag, CPU). After it, the service gets
    ``drain_s`` to catch up; what is still queued then is ``unprocessed_at_stop`` (backlog of a
    service slower than the offered load), not ``lost``.

    ``restore_online = W``: instead of a warm-up, the service starts from a store holding all
    ``streams`` online (:func:`seed_online_store`, ``W`` template shapes), as after a restart
    with online streams; the window opens at the first sample. ``snapshot_interval``: the
    service's setting (None: its default, 5 s); a large value measures the service without
    its periodic detector snapshots (a diagnostic). ``prefetch``: the service's setting
    (forecast each stream's next step right after publishing the last one). ``shard``: a
    :class:`fmguard.bench.shards.Shard`: this service takes one share of the ``streams``
    (its key expression), and the load generator is the one the shards' parent runs
    (:func:`fmguard.bench.shards.bench_sharded`).
    """
    from ..api.config import Settings
    from ..serve import Service
    from ..zenoh_flags import make_config

    # the default detector configuration unless the caller overrides its windows
    defaults: dict[str, Any] = {"L": L, "forecaster": forecaster}
    if T_c is not None:
        defaults["T_c"] = T_c
    if T_w is not None:
        defaults["T_w"] = T_w
    load_before = os.getloadavg()
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    tmp = tempfile.mkdtemp(prefix="fmguard-bench-")
    k0 = 0
    if restore_online is not None:
        if T_c is not None or T_w is not None:
            raise ValueError("restore_online needs the default detector windows")
        k0 = 1 + seed_online_store(
            Path(tmp) / "bench.db", streams, channels, L, min(restore_online, streams),
            ids=None if shard is None else shard.ids(streams),
        )  # fmt: skip
    settings = Settings(
        db=str(Path(tmp) / "bench.db"), prefix="bench", http=False, forecaster=forecaster,
        queue_size=100_000, batch_wait_ms=1e3 * batch_wait_s, prefetch=prefetch,
        estimates_encoding=estimates_encoding,
        keys=None if shard is None else shard.keys("bench"),
        **({} if snapshot_interval is None else {"snapshot_interval": snapshot_interval}),
        # a warm-up over the bus is the bench's setup: its fits run in their steps, so the
        # measured window opens with every stream online (the budget defers them by load)
        **({"calibration_budget_ms": 0.0} if warmup_ticks else {}),
    )  # fmt: skip
    service = Service(
        settings, make_config("peer", listen=[endpoint]), defaults=defaults,
        limits=bench_limits(streams),
        forecaster_options={forecaster: dict(forecaster_options or {})},
        forecasters=None if forecaster_instance is None else {forecaster: forecaster_instance},
    )  # fmt: skip
    runtime = service.runtime
    fc = runtime.forecaster(forecaster)
    window: dict[str, Any] = {}

    def open_window() -> None:  # in the worker's thread, at the first measured sample
        window["rusage"] = resource.getrusage(resource.RUSAGE_SELF)
        window["wall"] = time.perf_counter()
        window["worker_cpu"] = _thread_cpu_s("fmguard-worker")
        window["rss"] = _rss_bytes()
        for st in list(runtime.streams.values()):
            st.max_lag_s, st.max_queued = 0.0, 0

    measured = warmup_ticks or restore_online is not None
    rec = _Recorder(k0 + warmup_ticks, open_window if measured else None)
    runtime.add_listener(rec)
    rss_before = _rss_bytes()
    service.start()
    out_file = Path(tmp) / "loadgen.json"
    cmd = [
        sys.executable, "-m", "fmguard.bench.service", "--loadgen", "--endpoint", endpoint,
        "--streams", str(streams), "--rate", str(rate), "--duration", str(duration),
        "--channels", str(channels), "--encoding", encoding, "--out", str(out_file),
        "--warmup-ticks", str(warmup_ticks), "--drain-s", str(drain_s), "--k0", str(k0),
    ]  # fmt: skip
    if restore_online is not None:
        cmd += ["--templates", str(min(restore_online, streams))]
    if closed_loop_ticks is not None:
        cmd += ["--closed-loop-ticks", str(closed_loop_ticks)]
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    try:
        if shard is None:
            proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"load generator failed:\n{proc.stderr[-4000:]}")
            gen = json.loads(out_file.read_text())
        else:  # the parent runs the load generator for every shard
            gen = shard.serve_until_loaded(endpoint, k0)
        runtime.drain(drain_s)
        cpu1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - wall0
        child = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = {
            "wall_s": wall,
            "service_cpu_s": cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime,
            "loadgen_cpu_s": child.ru_utime + child.ru_stime,
        }
        if window:
            # the window: from the first measured sample to the end of the drain
            w_wall = time.perf_counter() - window["wall"]
            ru0 = window["rusage"]
            w_cpu = cpu1.ru_utime + cpu1.ru_stime - ru0.ru_utime - ru0.ru_stime
            w_worker = _thread_cpu_s("fmguard-worker") - window["worker_cpu"]
            cpu.update({
                "window_wall_s": w_wall,
                "window_service_cpu_s": w_cpu,
                "window_service_cpu_share": w_cpu / w_wall,
                "window_worker_cpu_s": w_worker,
                "window_worker_cpu_share": w_worker / w_wall,
                "window_loadgen_cpu_s": gen["window_cpu_s"],
                "window_loadgen_cpu_share": gen["window_cpu_s"] / max(gen["send_s"], 1e-9),
            })  # fmt: skip
        rss_end = _rss_bytes()
        unprocessed = runtime.intake.pending()
    finally:
        service.stop()
    with runtime.lock:
        states = list(runtime.streams.values())
    accepted = sum(s.counters["accepted"] for s in states)
    alarms = sum(s.counters["alarms"] for s in states)
    online_steps = sum(s.counters["online_steps"] for s in states)
    rejected = sum(sum(s.rejected.values()) for s in states)
    # where lost samples went missing: inside the sequence (a gap, filled with forecasts) or
    # at its end (a stream whose last sample never arrived)
    last_k = k0 + gen["sent_per_stream"] - 1  # the load generator's last sample
    missing_in_sequence = sum(s.counters["missing"] for s in states)
    short_at_end = sum(1 for s in states if s.last_seq is None or s.last_seq < last_k)
    if measured:
        # from the window's first send to the last publication (drain included); one tick
        # period added so that a service that keeps up reports the offered rate
        span = rec.last - gen["window_t0"] + 1 / rate if rec.count else float("nan")
        processed = rec.count
    else:
        span = (rec.last - rec.first) if rec.count > 1 else float("nan")
        processed = accepted
    hist = fc.hist  # the forecaster's latency histogram child
    f_sum, f_count = _hist_sum_count(hist)
    r_sum, r_count = _hist_sum_count(runtime.metrics.round_latency)
    here = streams if shard is None else len(shard.ids(streams))  # this service's streams
    offline = forecast_cost(fc.inner, here * channels, L, reps=3 if forecaster == "timesfm" else 10)
    lat = np.asarray(rec.latency)
    if shard is not None:
        shard.save_latency(lat)
    result: dict[str, Any] = {
        "benchmark": "service",
        "forecaster": fc.describe(),
        "streams": here,
        "rate_hz": rate,
        "channels": channels,
        "duration_s": duration,
        "encoding": encoding,
        "estimates_encoding": estimates_encoding,
        "L": L,
        "T_c": T_c,
        "samples_sent": gen["sent"],
        "samples_processed": accepted,
        "rejected": rejected,
        "lost": gen["sent"] - accepted - unprocessed,
        "unprocessed_at_stop": unprocessed,
        "missing_in_sequence": missing_in_sequence,
        "streams_short_at_end": short_at_end,
        "estimates_received": gen["estimates_received"],
        "estimates_missing": gen["sent"] - gen["estimates_received"],
        "channel_samples_per_s": processed * channels / span if span > 0 else None,
        "offered_channel_samples_per_s": here * rate * channels,
        "p50_latency_ms": 1e3 * _pct(lat, 50) if lat.size else None,
        "p99_latency_ms": 1e3 * _pct(lat, 99) if lat.size else None,
        "max_latency_ms": 1e3 * float(lat.max()) if lat.size else None,
        "p99_latency_online_ms": 1e3 * _pct(rec.latency_online, 99) if rec.latency_online else None,
        "p50_e2e_ms": gen["p50_e2e_ms"],
        "p99_e2e_ms": gen["p99_e2e_ms"],
        # alarms cost more than plain steps (alarm log commit, a second publication)
        "alarms": alarms,
        "online_steps": online_steps,
        "alarm_rate_online": alarms / online_steps if online_steps else None,
        "max_lag_s": max((s.max_lag_s for s in states), default=0.0),
        "max_queued": max((s.max_queued for s in states), default=0),
        "rounds": runtime.rounds,
        "mean_batch_streams": accepted / runtime.rounds if runtime.rounds else None,
        "forecast_calls": f_count,
        "forecast_ms_per_round": 1e3 * f_sum / f_count if f_count else None,
        "round_ms_mean": 1e3 * r_sum / r_count if r_count else None,
        "forecast_ms_full_batch": 1e3 * offline,
        "forecast_share_of_round_time": (f_sum / r_sum) if r_sum else None,
        "phases": _phase_counts(states),
        "send_s": gen["send_s"],
        "warmup_ticks": warmup_ticks,
        "restored_online_from_templates": restore_online,
        "first_measured_seq": k0 + warmup_ticks,
        "snapshot_interval_s": settings.snapshot_interval,
        "prefetch": prefetch,
        "warmup_s": gen["warmup_s"],
        "measured_samples": rec.count,
        "measured_online_steps": rec.online,
        "max_age_at_publish_s": rec.max_age_s,
        "cpu": cpu,
        "memory": {
            "rss_before_bytes": rss_before,
            "rss_online_bytes": window.get("rss"),
            "rss_end_bytes": rss_end,
            # at the window's opening: every stream online, before any backlog queues up
            "rss_per_stream_bytes": (window.get("rss", rss_end) - rss_before) / here,
        },
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg_1m_before": load_before[0],
            "loadavg_1m_after": os.getloadavg()[0],
        },
    }
    if closed_loop_ticks is not None:
        result["tick_s"] = gen["tick_s"]
        result["forecast_call_s"] = list(fc.recent)
    result["real_time"] = real_time(result)
    return result


def real_time(r: dict[str, Any]) -> bool:
    """The bench's verdict: nothing lost or left queued, every estimate delivered to the load
    generator (estimates are DROP by design, :mod:`fmguard.bus`: a missing one is the
    service's queue overflowing, or its subscriber falling behind), at least 98 % of the
    offered throughput, and no sample older than a second when processed."""
    return bool(
        r["lost"] == 0
        and r.get("estimates_missing", 0) == 0
        and r["unprocessed_at_stop"] == 0
        and r["channel_samples_per_s"] is not None
        and r["channel_samples_per_s"] >= 0.98 * r["offered_channel_samples_per_s"]
        and r["max_lag_s"] < 1.0
    )


def _rss_bytes() -> int:
    """This process's resident set size (Linux: /proc/self/statm)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _thread_cpu_s(name: str) -> float:
    """CPU seconds (user + system) of this process's thread called ``name`` (Linux)."""
    for t in threading.enumerate():
        if t.name == name and t.native_id is not None:
            with open(f"/proc/self/task/{t.native_id}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return float("nan")


def _hist_sum_count(hist) -> tuple[float, float]:
    total = count = 0.0
    for metric in hist.collect():
        for s in metric.samples:
            if s.name.endswith("_sum"):
                total += s.value
            elif s.name.endswith("_count"):
                count += s.value
    return total, count


def _phase_counts(states) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in states:
        out[s.det.phase.value] = out.get(s.det.phase.value, 0) + 1
    return out


# --------------------------------------------------------------------------- TimesFM sweep
def bench_timesfm(
    streams: list[int],
    channels: int,
    L: int,
    ticks: int,
    batch_wait_s: float,
    device: str,
    small: bool = False,
) -> dict[str, Any]:
    """Closed-loop service ticks vs the bare batched forward pass, full-size random weights.

    The service runs without forecasting ahead (``prefetch=False``), so each tick holds its
    own forward pass: the overhead is measured on the path that contains it.

    Timed ticks are calibration-phase steps (forecast, residual, buffer write); an online step
    adds one m x m quadratic form, negligible next to the forward pass.
    """
    from ..forecasters.timesfm_backend import FULL_SIZE, SMALL_SIZE, TimesFMForecaster

    size = SMALL_SIZE if small else FULL_SIZE
    fc = TimesFMForecaster.random(size, max_context=L, device=device)
    # warmup steps need no forecast (cheap ticks); by its end every context holds L values,
    # as in steady state; calibration and online steps all make the batched forward pass
    T_w = L + 1
    T_c = max(channels + 1, 2 + ticks)  # every timed tick is a forecasting tick
    rows = []
    for S in streams:
        r = bench_service(
            S, rate=1.0, duration=0, channels=channels, forecaster="timesfm",
            forecaster_instance=fc, L=L, T_c=T_c, T_w=T_w, closed_loop_ticks=T_w + ticks,
            batch_wait_s=batch_wait_s, prefetch=False,
        )  # fmt: skip
        tick = np.asarray(r["tick_s"][T_w + 1 :])  # forecasting ticks, first one excluded
        # the forward pass of each of those ticks, timed inside the service: pairing each tick
        # with its own forward makes the ratio robust to load from other processes
        calls = np.asarray(r["forecast_call_s"][-tick.size :])
        paired = calls.size == tick.size and r["forecast_calls"] == ticks
        fwd = r["forecast_ms_full_batch"] / 1e3
        r["tick_ms_median"] = 1e3 * float(np.median(tick))
        r["forward_in_service_ms_median"] = 1e3 * float(np.median(calls))
        r["forward_ms_median"] = 1e3 * fwd
        r["overhead_vs_forward"] = float(np.median(tick / calls - 1.0)) if paired else None
        r["overhead_ms_median"] = 1e3 * float(np.median(tick - calls)) if paired else None
        r["tick_vs_offline_forward"] = float(np.median(tick) / fwd - 1.0)
        rows.append(r)
        label = "small" if small else "full-size"
        ov = r["overhead_vs_forward"]
        print(
            f"timesfm ({label} random weights) S={S}: tick {r['tick_ms_median']:.1f} ms, "
            f"its forward pass {r['forward_in_service_ms_median']:.1f} ms, "
            f"overhead_vs_forward {'n/a' if ov is None else f'{ov:+.4f}'} "
            f"({r['overhead_ms_median']:.1f} ms); offline bare forward "
            f"{r['forward_ms_median']:.1f} ms",
            flush=True,
        )
    return {
        "benchmark": "service-timesfm",
        "weights": "random (timings only, not TimesFM results)",
        "size": "small (2 layers, width 128)" if small else "full (TimesFM 2.5, 200M)",
        "forecaster": fc.describe(),
        "rows": rows,
        "overhead_vs_forward": {str(r["streams"]): r["overhead_vs_forward"] for r in rows},
    }


def _summary(r: dict[str, Any]) -> str:
    def f(x, fmt="{:.2f}"):
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)

    shards = f" over {r['shards']} processes" if r.get("shards", 1) > 1 else ""
    return (
        f"service bench [{r['forecaster']['name']}] S={r['streams']}{shards} "
        f"x m={r['channels']} at "
        f"{r['rate_hz']:g} Hz for {r['duration_s']:g} s ({r['estimates_encoding']} estimates): "
        f"{f(r['channel_samples_per_s'], '{:,.0f}')} channel-samples/s "
        f"(offered {r['offered_channel_samples_per_s']:,.0f}), "
        f"latency p50 {f(r['p50_latency_ms'])} ms p99 {f(r['p99_latency_ms'])} ms "
        f"(e2e p99 {f(r['p99_e2e_ms'])} ms), max lag {f(r['max_lag_s'], '{:.3f}')} s, "
        f"lost {r['lost']}{_where_lost(r)}, "
        f"estimates missing {r.get('estimates_missing', 'n/a')}, "
        f"forecast {f(r['forecast_ms_per_round'])} ms/round "
        f"(full batch {f(r['forecast_ms_full_batch'])} ms), "
        f"{r['mean_batch_streams'] and round(r['mean_batch_streams'], 1)} streams/round, "
        f"real time: {r['real_time']}"
    )


def _where_lost(r: dict[str, Any]) -> str:
    """Where the lost samples went missing, when some did (empty otherwise)."""
    if not r["lost"] or "missing_in_sequence" not in r:
        return ""
    return (
        f" ({r['missing_in_sequence']} in gaps, {r['streams_short_at_end']} streams without "
        "their last sample)"
    )


def run(args: argparse.Namespace) -> int:
    if args.sweep or args.quick:
        S = list(sweep.QUICK_STREAMS) if args.quick else _ints(args.sweep_streams)
        duration = 2.0 if args.quick else args.duration
        drain = 5.0 if args.drain_s is None else args.drain_s
        result = sweep.sweep(
            S, args.rate, duration, args.channels, args.L, args.out_dir, drain_s=drain,
            warm_start=args.warm_start,
        )  # fmt: skip
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2))
        return 0
    streams = _ints(args.streams)
    if args.round_cost_compare:
        rows = [round_cost_compare(S, args.channels, args.L, profile=args.profile) for S in streams]
        for rc in rows:
            print(_compare_summary(rc), flush=True)
            if "profile" in rc:
                print(rc["profile"], flush=True)
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(rows[0] if len(rows) == 1 else rows, indent=2))
            print(f"wrote {args.json}")
        return 0
    if args.forecaster == "timesfm":
        if not args.random_weights:
            print("bench service: --forecaster timesfm needs --random-weights here (no "
                  "checkpoint is reachable)", file=sys.stderr)  # fmt: skip
            return 2
        wait = 0.05 if args.batch_wait_ms is None else args.batch_wait_ms / 1e3
        result = bench_timesfm(
            streams, args.channels, args.L, args.ticks, wait, args.device, args.small
        )
    else:
        wait = 0.0 if args.batch_wait_ms is None else args.batch_wait_ms / 1e3
        options = {}
        if args.ar_threads is not None and args.forecaster == "ar":
            options["threads"] = args.ar_threads
        results = []
        for S in streams:
            warm = sweep.warmup_ticks(args.channels, args.L) if args.warm_up else 0
            if (args.warm_up or args.restore_online) and args.T_c is not None:
                print("bench service: --warm-up uses the default windows (no --T-c)",
                      file=sys.stderr)  # fmt: skip
                return 2
            if args.shards > 1:
                if not args.restore_online or args.forecaster != "ar":
                    print("bench service: --shards needs --restore-online and ar",
                          file=sys.stderr)  # fmt: skip
                    return 2
                from .shards import bench_sharded

                r = bench_sharded(
                    S, args.rate, args.duration, args.channels, args.shards, L=args.L,
                    estimates_encoding=args.estimates_encoding,
                    drain_s=5.0 if args.drain_s is None else args.drain_s,
                    prefetch=args.prefetch, snapshot_interval=args.snapshot_interval,
                    templates=sweep.TEMPLATES,
                )  # fmt: skip
                print(_summary(r), flush=True)
                results.append(r)
                continue
            r = bench_service(
                S, args.rate, args.duration, args.channels, args.forecaster, L=args.L,
                T_c=args.T_c, encoding=args.encoding, batch_wait_s=wait,
                estimates_encoding=args.estimates_encoding, forecaster_options=options,
                warmup_ticks=warm, drain_s=30.0 if args.drain_s is None else args.drain_s,
                restore_online=sweep.TEMPLATES if args.restore_online else None,
                snapshot_interval=args.snapshot_interval, prefetch=args.prefetch,
            )  # fmt: skip
            print(_summary(r), flush=True)
            if args.round_cost:
                rc = round_cost(
                    S, args.channels, args.L, args.forecaster, args.T_c,
                    estimates_encoding=args.estimates_encoding, forecaster_options=options,
                )  # fmt: skip
                rc["estimates_encoding"] = args.estimates_encoding
                r["round_cost_in_process"] = rc
                print(
                    f"  in-process round at S={S}: {rc['round_ms']:.1f} ms = forecast "
                    f"{rc['forecast_ms']:.1f} ms + rest {rc['rest_ms']:.1f} ms "
                    f"({rc['rest_us_per_stream']:.0f} us/stream); "
                    f"ceiling {rc['max_rate_hz']:.0f} Hz",
                    flush=True,
                )
            results.append(r)
        result = results[0] if len(results) == 1 else {"benchmark": "service", "rows": results}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0


def _ints(text: str) -> list[int]:
    return [int(s) for s in str(text).split(",") if s.strip()]


def _loadgen_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="fmguard.bench.service --loadgen")
    p.add_argument("--loadgen", action="store_true")
    p.add_argument("--endpoint", required=True)
    p.add_argument("--streams", type=int, required=True)
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--channels", type=int, required=True)
    p.add_argument("--encoding", default="binary")
    p.add_argument("--closed-loop-ticks", type=int, default=None)
    p.add_argument("--warmup-ticks", type=int, default=0)
    p.add_argument("--drain-s", type=float, default=30.0)
    p.add_argument("--k0", type=int, default=0)
    p.add_argument("--templates", type=int, default=None)
    p.add_argument("--shards", type=int, default=1)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    r = loadgen(
        a.endpoint, a.streams, a.rate, a.duration, a.channels, a.encoding, a.closed_loop_ticks,
        warmup_ticks=a.warmup_ticks, drain_s=a.drain_s, k0=a.k0, templates=a.templates,
        shards=a.shards,
    )  # fmt: skip
    Path(a.out).write_text(json.dumps(r))
    return 0


if __name__ == "__main__":
    if "--shard-serve" in sys.argv[1:]:
        from .shards import shard_main

        sys.exit(shard_main(sys.argv[1:]))
    sys.exit(_loadgen_main(sys.argv[1:]))
