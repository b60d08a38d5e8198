"""``fmguard plant``: simulate a plant and publish its outputs on the bus.

Publishes y[k] on ``<prefix>/<id>/raw`` (for an attacker to relay) or, with ``--direct``,
straight on ``<prefix>/<id>/measurements``; and its true state on ``<prefix>/<id>/truth``.

Pacing: ``--rate HZ`` sends at a fixed rate; ``--lockstep`` (or ``--rate 0``) sends k+1 only
once the service has answered step k on ``<prefix>/<id>/estimates`` (or rejected it on
``<prefix>/<id>/errors``), so a run is as fast as the service and deterministic for a seed.
A step the service has not answered within ``--lockstep-timeout`` is logged and the plant goes
on (the service counts the gap), so a lost sample never hangs it.

Examples::

    fmguard plant --model mass-spring --stream ms-1 --lockstep --seed 0 --steps 200
    fmguard plant --model ieee14 --stream grid --rate 50 --direct -e tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import json
import logging
import time

from .common import (
    MODELS,
    Inbox,
    Keys,
    ProcessError,
    add_common_args,
    bus_session,
    check_stream_id,
    declare_alive,
    json_publisher,
    make_plant,
    open_session,
    put_json,
    put_measurement,
    run_guarded,
    undeclare,
    wait_matching,
)

log = logging.getLogger("fmguard.plant")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", choices=MODELS, required=True, help="which plant")
    add_common_args(parser)
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument(
        "--rate", type=float, default=None, help="samples per second (10; 0 = lockstep)"
    )
    pace.add_argument("--lockstep", action="store_true", help="wait for the service's estimate")
    parser.add_argument("--lockstep-timeout", type=float, default=10.0, help="seconds per step")
    parser.add_argument(
        "--ack-key", default="estimates", metavar="KIND",
        help="lockstep: the key <prefix>/<id>/KIND whose k acknowledges a step (estimates); "
        "an orchestrator can gate the plant through a key of its own",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=None, help="noise seed")
    parser.add_argument("--steps", type=int, default=None, help="stop after N samples (forever)")
    parser.add_argument(
        "--direct", action="store_true",
        help="publish on <prefix>/<id>/measurements (no attacker in between)",
    )  # fmt: skip
    parser.add_argument(
        "--wait-subscriber", type=float, default=30.0,
        help="seconds to wait for a subscriber before sending anyway (30)",
    )  # fmt: skip


def main(
    conf,
    *,
    model: str,
    stream: str,
    prefix: str = "fmguard",
    rate: float = 10.0,
    lockstep: bool = False,
    lockstep_timeout: float = 10.0,
    seed: int | None = None,
    steps: int | None = None,
    direct: bool = False,
    wait_subscriber: float = 30.0,
    ack_key: str = "estimates",
) -> int:
    """Run the plant until ``steps`` samples are sent or a signal arrives."""
    check_stream_id(stream)
    check_stream_id(ack_key)
    if steps is not None and steps < 0:
        raise ProcessError(f"--steps must be >= 0, got {steps}")
    if rate < 0 or lockstep_timeout <= 0:
        raise ProcessError("--rate must be >= 0 and --lockstep-timeout > 0")
    lockstep = lockstep or rate == 0
    plant = make_plant(model, seed)
    keys = Keys(prefix, stream)
    out_key = keys("measurements" if direct else "raw")
    sent = timeouts = 0
    with bus_session(conf) as (stop, session):
        pub = json_publisher(session, out_key)
        truth = json_publisher(session, keys("truth"))
        acks = Inbox()
        subs = []
        if lockstep:
            subs = [
                session.declare_subscriber(keys(ack_key), acks),
                session.declare_subscriber(keys("errors"), acks),
            ]
        token = declare_alive(session, keys, "plant")
        wait_matching(pub, stop, wait_subscriber, out_key)
        log.info(
            "%s plant %r -> %s (%s)", model, stream, out_key,
            "lockstep" if lockstep else f"{rate:g} Hz",
        )  # fmt: skip
        acked = -1
        t_next = time.monotonic()
        k = 0
        while not stop.stopped and (steps is None or k < steps):
            x = plant.x.copy()
            y = plant.step()
            t = time.time()
            put_json(truth, {"k": k, "x": x, "y": y, "t": t})
            put_measurement(pub, k, y, t)
            sent += 1
            if lockstep:
                deadline = time.monotonic() + lockstep_timeout
                while acked < k and not stop.stopped:
                    item = acks.get(timeout=min(0.1, max(deadline - time.monotonic(), 0)))
                    if item is not None:
                        acked = max(acked, _ack_k(item[1]))
                    elif time.monotonic() >= deadline:
                        timeouts += 1
                        log.warning("no estimate for k=%d after %.1fs", k, lockstep_timeout)
                        break
            elif rate > 0:
                t_next += 1.0 / rate
                stop.sleep(t_next - time.monotonic())
            k += 1
        undeclare(token, *subs)
    log.info("plant %r sent %d samples (%d lockstep timeouts)", stream, sent, timeouts)
    return 0


def _ack_k(payload: bytes) -> int:
    try:
        k = json.loads(payload).get("k")
    except (ValueError, AttributeError):
        return -1
    return k if isinstance(k, int) else -1


def run(args: argparse.Namespace) -> int:
    from fmguard.zenoh_flags import zenoh_config

    def go(a: argparse.Namespace) -> int:
        rate = 10.0 if a.rate is None else a.rate
        return main(
            zenoh_config(a), model=a.model, stream=a.stream, prefix=a.prefix, rate=rate,
            lockstep=a.lockstep, lockstep_timeout=a.lockstep_timeout, seed=a.seed,
            steps=a.steps, direct=a.direct, wait_subscriber=a.wait_subscriber,
            ack_key=a.ack_key,
        )  # fmt: skip

    return run_guarded("plant", go, args)


__all__ = ["configure_parser", "main", "run", "open_session"]
