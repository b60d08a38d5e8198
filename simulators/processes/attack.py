"""``fmguard attack``: a man-in-the-middle relay ``<prefix>/<id>/raw`` -> ``.../measurements``.

Every raw sample y[k] is relayed as y~[k] (eq. 5) with the same ``k`` and timestamp; what was
added, y~[k] - y[k], is published on ``<prefix>/<id>/injected``. Kinds:

``replay``    eq. (6): record y[start - record_len .. start - 1], replay it in a loop.
``stealthy``  Theorem 1 (mass-spring, against the Luenberger chi-square detector) or Theorem 2
              (ieee14, against the EKF), attack on start..stop-1, budget Delta tau* from
              eq. (15) for ``--delta-alpha-p``; the attacker knows the model and builds the
              operator's detector itself (:func:`..common.primary_detector`).
``adaptive``  the Theorem 1 attack scaled online by s[k] in (0, 1] from black-box access to
              the service's g_s (its ``estimates`` key): s shrinks by ``--adapt-eta`` when the
              last g_s exceeds ``--adapt-rho`` tau_s and grows back otherwise. A streaming
              stand-in for the paper's SPSA attacker (Sec. IV-A.4), which optimises over repeated
              trials and cannot run on one live stream; a scaled Theorem 1 attack has budget
              s^2 Delta tau*, so it stays stealthy against g_p. mass-spring only.
``bias``      a constant offset ``--bias`` on every channel.

Several attacks can be chained in one relay, in order, each with its own window: repeat
``--kind`` with one ``--start`` (and optionally one ``--stop``) each::

    fmguard attack --stream grid --model ieee14 \
        --kind replay --start 510 --stop 570 --kind stealthy --start 950 --stop 1001

A later attack sees the earlier ones' output as its input; a Theorem 2 attacker therefore
tracks exactly the filter the operator runs (both see the relayed stream before its start).

The relay only starts listening once its measurement publisher has a subscriber (the service),
so a lockstep plant waits for the whole chain.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .common import (
    MODEL_DEFAULTS,
    MODELS,
    Inbox,
    Keys,
    ProcessError,
    add_common_args,
    bus_session,
    check_stream_id,
    declare_alive,
    json_publisher,
    primary_detector,
    put_json,
    put_measurement,
    run_guarded,
    undeclare,
    wait_matching,
)

log = logging.getLogger("fmguard.attack")

KINDS = ("replay", "stealthy", "adaptive", "bias")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    parser.add_argument(
        "--kind", choices=KINDS, action="append", required=True,
        help="attack kind (repeat to chain attacks, each with its --start/--stop)",
    )  # fmt: skip
    parser.add_argument("--start", type=int, action="append", default=[], help="k_a (per kind)")
    parser.add_argument(
        "--stop", type=int, action="append", default=[],
        help="first step after the attack (per kind; replay/bias: none = forever)",
    )  # fmt: skip
    parser.add_argument("--model", choices=MODELS, default=None, help="stealthy/adaptive model")
    parser.add_argument("--record-len", type=int, default=11, help="replay: samples recorded (11)")
    parser.add_argument(
        "--delta-alpha-p", type=float, default=None,
        help="stealthy: allowed FAR increase (0.0044 mass-spring, 0.0092 ieee14, as the paper)",
    )  # fmt: skip
    parser.add_argument(
        "--w", default=None,
        help="stealthy: weighting vector, comma-separated (default: position for mass-spring, "
        "the 14 frequencies for ieee14)",
    )  # fmt: skip
    parser.add_argument("--bias", type=float, default=0.05, help="bias: offset per channel")
    parser.add_argument("--adapt-rho", type=float, default=0.5, help="adaptive: g_s/tau_s target")
    parser.add_argument("--adapt-eta", type=float, default=0.3, help="adaptive: step of s")
    parser.add_argument(
        "--adapt-wait", type=float, default=1.0,
        help="adaptive: seconds to wait for the g_s of step k-1 before injecting at k (1)",
    )  # fmt: skip
    parser.add_argument(
        "--wait-subscriber", type=float, default=30.0,
        help="seconds to wait for the service before relaying anyway (30)",
    )  # fmt: skip


@dataclass
class AttackSpec:
    """One attack of the chain (plain values, as the flags give them)."""

    kind: str
    start: int
    stop: int | None = None
    options: dict[str, Any] = field(default_factory=dict)


def specs_from_args(args: argparse.Namespace) -> list[AttackSpec]:
    kinds, starts, stops = args.kind, args.start, args.stop
    if len(starts) != len(kinds):
        raise ProcessError(
            f"give one --start per --kind ({len(kinds)} kinds, {len(starts)} starts)"
        )
    if len(stops) > len(kinds):
        raise ProcessError(f"more --stop ({len(stops)}) than --kind ({len(kinds)})")
    stops = list(stops) + [None] * (len(kinds) - len(stops))
    return [AttackSpec(k, s, e) for k, s, e in zip(kinds, starts, stops, strict=True)]


class Adaptive:
    """Theorem 1 attack scaled by s[k], adapted from the service's published g_s (docstring)."""

    def __init__(self, inner, rho: float, eta: float) -> None:
        if rho <= 0 or not 0 < eta < 1:
            raise ProcessError(f"need adapt-rho > 0 and 0 < adapt-eta < 1, got {rho}, {eta}")
        self.inner, self.rho, self.eta = inner, rho, eta
        self.scale = 1.0
        self.k_a, self.T = inner.k_a, inner.T
        self._seen: int = -1

    @property
    def last_seen(self) -> int:
        """The last step whose g_s was observed (-1: none)."""
        return self._seen

    def observe(self, k: int, g_s: float | None, tau_s: float | None) -> None:
        """One published (g_s, tau_s) of step ``k`` of the service (in order, once each)."""
        if k <= self._seen:
            return
        self._seen = k
        if g_s is None or not tau_s or not self.active(k):
            return
        if g_s > self.rho * tau_s:
            self.scale *= 1.0 - self.eta
        else:
            self.scale = min(1.0, self.scale * (1.0 + 0.5 * self.eta))

    def active(self, k: int) -> bool:
        return self.inner.active(k)

    def apply(self, k: int, y):
        y = np.asarray(y, dtype=np.float64)
        return y + self.scale * (self.inner.apply(k, y) - y)


def _weights(model: str, w: str | None) -> np.ndarray:
    if w is not None:
        try:
            return np.array([float(v) for v in w.split(",")])
        except ValueError:
            raise ProcessError(f"--w must be comma-separated numbers, got {w!r}") from None
    if model == "mass-spring":
        return np.array([1.0, 0.0])  # the position of the mass
    v = np.zeros(27)
    v[13:] = 1.0  # the 14 bus frequencies
    return v


def build_attack(spec: AttackSpec, *, model: str | None, options: dict[str, Any]):
    """The simulators' attack object for one spec (raises ProcessError on bad values)."""
    from fmguard.simulators.attacks import (
        BiasAttack,
        ReplayAttack,
        StealthyEKFAttack,
        StealthyLTIAttack,
    )
    from fmguard.simulators.base import SimulatorError

    try:
        if spec.kind == "replay":
            n = options.get("record_len", 11)
            if n < 1 or spec.start - n < 0:
                raise ProcessError(f"replay needs 1 <= --record-len <= --start, got {n}")
            return ReplayAttack(spec.start - n, spec.start - 1, spec.start, spec.stop)
        if spec.kind == "bias":
            return BiasAttack(options.get("bias", 0.05), spec.start, spec.stop)
        if model is None:
            raise ProcessError(f"--kind {spec.kind} needs --model (it uses the plant's model)")
        if spec.stop is None:
            raise ProcessError(f"--kind {spec.kind} needs a --stop (its horizon T)")
        d_alpha = options.get("delta_alpha_p")
        d_alpha = MODEL_DEFAULTS[model].delta_alpha_p if d_alpha is None else d_alpha
        w = _weights(model, options.get("w"))
        det = primary_detector(model)
        if model == "mass-spring":
            inner = StealthyLTIAttack.from_observer(
                det, delta_alpha_p=d_alpha, w=w, k_a=spec.start, T=spec.stop
            )
        else:
            if spec.kind == "adaptive":
                raise ProcessError("--kind adaptive is for --model mass-spring (Theorem 1)")
            inner = StealthyEKFAttack(det, delta_alpha_p=d_alpha, w=w, k_a=spec.start, T=spec.stop)
        if spec.kind == "adaptive":
            return Adaptive(inner, options.get("adapt_rho", 0.5), options.get("adapt_eta", 0.3))
        return inner
    except SimulatorError as exc:
        raise ProcessError(f"--kind {spec.kind}: {exc}") from None


class Relay:
    """The attack chain: y -> y~ for each k, never raising on the data path."""

    def __init__(self, specs: list[AttackSpec], attacks: list[Any]) -> None:
        self.specs, self.attacks = specs, attacks
        self.failed: set[int] = set()
        self.errors = 0

    def apply(self, k: int, y: np.ndarray) -> tuple[np.ndarray, list[str]]:
        from fmguard.simulators.base import SimulatorError

        y_cur = y
        active: list[str] = []
        for i, (spec, att) in enumerate(zip(self.specs, self.attacks, strict=True)):
            if i in self.failed:
                continue
            try:
                y_next = att.apply(k, y_cur)
            except SimulatorError as exc:  # e.g. a gap: the attack cannot follow the stream
                self.errors += 1
                self.failed.add(i)
                log.error("attack %d (%s) disabled at k=%d: %s", i, spec.kind, k, exc)
                continue
            if att.active(k):
                active.append(spec.kind)
            y_cur = y_next
        return y_cur, active


def main(
    conf,
    *,
    stream: str,
    specs: list[AttackSpec],
    prefix: str = "fmguard",
    model: str | None = None,
    options: dict[str, Any] | None = None,
    wait_subscriber: float = 30.0,
    adapt_wait: float = 1.0,
) -> int:
    from fmguard.payloads import PayloadError, decode

    check_stream_id(stream)
    options = options or {}
    attacks = [build_attack(s, model=model, options=options) for s in specs]
    relay = Relay(specs, attacks)
    adaptive = [a for a in attacks if isinstance(a, Adaptive)]
    keys = Keys(prefix, stream)
    relayed = bad = 0
    with bus_session(conf) as (stop, session):
        pub = json_publisher(session, keys("measurements"))
        injected = json_publisher(session, keys("injected"))
        wait_matching(pub, stop, wait_subscriber, keys("measurements"))
        inbox = Inbox()
        subs = [session.declare_subscriber(keys("raw"), inbox)]
        if adaptive:
            subs.append(session.declare_subscriber(keys("estimates"), inbox))
        token = declare_alive(session, keys, "attack")
        log.info(
            "relay %s -> %s: %s", keys("raw"), keys("measurements"),
            ", ".join(f"{s.kind}[{s.start},{s.stop})" for s in specs),
        )  # fmt: skip
        while not stop.stopped:
            item = inbox.get(timeout=0.1)
            if item is None:
                continue
            key, payload, encoding, att = item
            if key.endswith("/estimates"):
                _observe(adaptive, payload)
                continue
            try:
                meas = decode(payload, encoding, att)
            except PayloadError as exc:
                bad += 1
                log.warning("unreadable raw sample (%s)", exc)
                continue
            if adaptive:
                _await_g_s(adaptive, inbox, meas.k, adapt_wait, stop)
            y_tilde, active = relay.apply(meas.k, meas.y)
            put_measurement(pub, meas.k, y_tilde, meas.t)
            scale = adaptive[0].scale if adaptive else None
            put_json(
                injected,
                {"k": meas.k, "a": y_tilde - meas.y, "active": active, "scale": scale},
            )
            relayed += 1
        undeclare(token, *subs)
    log.info("relayed %d samples (%d unreadable, %d attack errors)", relayed, bad, relay.errors)
    return 0


def _await_g_s(adaptive: list[Adaptive], inbox: Inbox, k: int, wait: float, stop) -> None:
    """Query access: before injecting at step k, wait up to ``wait`` s for the service's g_s
    of step k-1 (it travels a different path than the raw sample k, so it may come second).
    Raw samples taken meanwhile go back to the queue's front, in order."""
    if not any(a.active(k) and a.last_seen < k - 1 for a in adaptive):
        return
    deadline = time.monotonic() + wait
    held = []
    while any(a.active(k) and a.last_seen < k - 1 for a in adaptive) and not stop.stopped:
        left = deadline - time.monotonic()
        if left <= 0:
            log.warning("no g_s for k=%d after %.2fs: injecting with the last scale", k - 1, wait)
            break
        item = inbox.get(timeout=min(left, 0.05))
        if item is None:
            continue
        if item[0].endswith("/estimates"):
            _observe(adaptive, item[1])
        else:
            held.append(item)
    if held:
        with inbox.q.mutex:
            inbox.q.queue.extendleft(reversed(held))


def _observe(adaptive: list[Adaptive], payload: bytes) -> None:
    try:
        d = json.loads(payload)
        k, g_s, tau_s = d["k"], d.get("g_s"), d.get("tau_s")
    except (ValueError, KeyError, TypeError):
        return
    for a in adaptive:
        a.observe(k, g_s, tau_s)


def run(args: argparse.Namespace) -> int:
    from fmguard.zenoh_flags import zenoh_config

    def go(a: argparse.Namespace) -> int:
        options = {
            "record_len": a.record_len, "delta_alpha_p": a.delta_alpha_p, "w": a.w,
            "bias": a.bias, "adapt_rho": a.adapt_rho, "adapt_eta": a.adapt_eta,
        }  # fmt: skip
        return main(
            zenoh_config(a), stream=a.stream, specs=specs_from_args(a), prefix=a.prefix,
            model=a.model, options=options, wait_subscriber=a.wait_subscriber,
            adapt_wait=a.adapt_wait,
        )  # fmt: skip

    return run_guarded("attack", go, args)
