"""What the bus processes (``fmguard plant``, ``attack``, ``operator``, ``demo``) share.

Keys of one stream ``<prefix>/<id>/...`` (``prefix`` defaults to ``fmguard``)::

    raw           plant -> attacker     the true outputs y[k] (fmguard.payloads JSON)
    measurements  -> service, operator  y~[k], what the service hears (same format)
    truth         plant                 {"k", "x": true state x[k], "y": true y[k]}
    injected      attacker              {"k", "a": y~[k] - y[k], "active": [kinds], "scale"}
    primary       operator              {"k", "g_p", "tau_p", "alarm"} (the dashboard reads it)
    primary_state operator              {"k", "x_hat": x_hat_p[k]} (estimation, for mitigation)
    estimates     service               every step (fmguard.payloads.encode_estimate)
    errors        service               every rejected sample (reason, k)
    alive/<role>  every process         a liveliness token, declared once its subscribers are
                                        up: orchestrators wait for it before starting the plant

Process rules (field notes, section 4): Zenoh callbacks only enqueue (:class:`Inbox`), every
publisher sets its encoding and uses congestion control BLOCK, sessions are closed explicitly
(a session left open with a callback subscriber hangs interpreter exit), and SIGINT/SIGTERM set
a flag (:class:`Stopper`) that the main loop checks, so every process exits 0 on a signal.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from fmguard.keys import last_chunk

from ..params import BY_MODEL

log = logging.getLogger("fmguard.processes")

MODELS = ("mass-spring", "ieee14")

#: per model: the paper's experiment (Sec. IV): the operator's alpha_p, Delta alpha_p, the
#: secondary detector's parameters and the channel count m (:mod:`fmguard.simulators.params`)
MODEL_DEFAULTS = BY_MODEL


class ProcessError(ValueError):
    """Bad flags or values for a bus process (exit status 2 with the message)."""


@dataclass(frozen=True)
class Keys:
    """The key expressions of one stream."""

    prefix: str
    stream: str

    def __call__(self, kind: str) -> str:
        return f"{self.prefix}/{self.stream}/{kind}"

    def alive(self, role: str) -> str:
        return f"{self.prefix}/{self.stream}/alive/{role}"


def check_stream_id(sid: str) -> str:
    """A stream id is one key chunk: no ``/``, no wildcard, no ``$``, not empty."""
    if not sid or any(c in sid for c in "/*$?#"):
        raise ProcessError(f"stream id must be one key chunk without / * $ ? #, got {sid!r}")
    return sid


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """The common Zenoh flags (clients by default) plus ``--stream`` and ``--prefix``."""
    from fmguard.zenoh_flags import add_zenoh_args

    parser.add_argument("--stream", required=True, help="stream id (one key chunk)")
    parser.add_argument("--prefix", default="fmguard", help="key prefix (fmguard)")
    add_zenoh_args(parser, default_listen=False)


def open_session(args: argparse.Namespace):
    import zenoh
    from fmguard.zenoh_flags import zenoh_config

    return zenoh.open(zenoh_config(args))


class Stopper:
    """SIGINT/SIGTERM set :attr:`event` (handlers restored on exit); use as a context manager."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum, _frame) -> None:
        self.signal = signum
        self.event.set()

    def __enter__(self) -> Stopper:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    @property
    def stopped(self) -> bool:
        return self.event.is_set()

    def sleep(self, seconds: float) -> bool:
        """Sleep up to ``seconds``; True if a stop was requested meanwhile."""
        return self.event.wait(max(0.0, seconds))


@contextmanager
def bus_session(conf) -> Iterator[tuple[Stopper, Any]]:
    """A process's Zenoh session: yields ``(stop, session)`` with SIGINT/SIGTERM caught by a
    :class:`Stopper`, and closes the session explicitly on the way out (process rules above)."""
    import zenoh

    with Stopper() as stop:
        session = zenoh.open(conf)
        try:
            yield stop, session
        finally:
            session.close()


def undeclare(*entities) -> None:
    """Undeclare liveliness tokens and subscribers, in order (before the session closes)."""
    for e in entities:
        e.undeclare()


class Inbox:
    """A Zenoh callback that only enqueues ``(key, payload, encoding, attachment)``."""

    def __init__(self, maxsize: int = 0) -> None:
        self.q: queue.Queue = queue.Queue(maxsize)

    def __call__(self, sample) -> None:
        att = sample.attachment
        self.q.put(
            (
                str(sample.key_expr),
                sample.payload.to_bytes(),
                str(sample.encoding),
                None if att is None else att.to_bytes(),
            )
        )

    def get(self, timeout: float = 0.1):
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None


def json_publisher(session, key: str):
    import zenoh

    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def put_json(pub, obj: dict[str, Any]) -> None:
    pub.put(json.dumps(obj, separators=(",", ":"), default=_jsonable).encode())


def put_measurement(pub, k: int, y: np.ndarray, t: float | None) -> None:
    """Publish y in the service's JSON measurement format (fmguard.payloads.encode_json)."""
    from fmguard.payloads import encode_json

    payload, _, _ = encode_json(k, y, t)
    pub.put(payload)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def wait_matching(pub, stop: Stopper, timeout: float, what: str) -> bool:
    """Wait until ``pub`` has a matching subscriber (then a short settle: the first message
    right after matching can be lost, field notes sec. 4). False on timeout or stop."""
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching:
        if stop.stopped or time.monotonic() > deadline:
            log.warning("no subscriber for %s after %.1fs", what, timeout)
            return False
        stop.sleep(0.02)
    stop.sleep(0.2)
    return True


def make_plant(model: str, seed: int | None):
    """The simulated plant: mass-spring (3 sensors) or IEEE 14-bus (34 outputs)."""
    if model == "mass-spring":
        from fmguard.simulators.lti import MassSpring

        return MassSpring(seed=seed)
    if model == "ieee14":
        from fmguard.simulators.ieee14 import IEEE14

        return IEEE14(seed=seed)
    raise ProcessError(f"model must be one of {', '.join(MODELS)}, got {model!r}")


def primary_detector(model: str, alpha_p: float | None = None):
    """The operator's model-based detector, knowing the model (not the noise realisation).

    mass-spring: Luenberger observer (eq. 9), poles 0.5 +- 0.1j, x_hat0 = x[0] = [1, 0]
    (the paper's operator knows the initial state), analytic Sigma_p, tau_p from Prop. 1.
    ieee14: the Joseph-form EKF (eq. 11-12) from x_hat0 = x[0], S_k in the test.
    The Theorem 1/2 attacker builds the very same detector (full model knowledge).
    """
    alpha = MODEL_DEFAULTS[model].alpha_p if alpha_p is None else alpha_p
    plant = make_plant(model, seed=None)
    if model == "mass-spring":
        from fmguard.simulators.observer import LuenbergerObserver

        return LuenbergerObserver(
            plant.A, plant.C, Sigma_v=plant.Sigma_v, Sigma_w=plant.Sigma_w,
            alpha_p=alpha, x_hat0=plant.x0,
        )  # fmt: skip
    from fmguard.simulators.ekf import ekf_for

    return ekf_for(plant, alpha_p=alpha)


def declare_alive(session, keys: Keys, role: str):
    """Liveliness token ``<prefix>/<id>/alive/<role>`` (undeclared when the session closes)."""
    return session.liveliness().declare_token(keys.alive(role))


def wait_alive(session, keys: Keys, roles: list[str], timeout: float = 30.0) -> None:
    """Block until every role's liveliness token is visible (orchestrators, tests)."""
    deadline = time.monotonic() + timeout
    missing = set(roles)
    while missing:
        seen = set()
        for reply in session.liveliness().get(f"{keys.prefix}/{keys.stream}/alive/*", timeout=2):
            if reply.ok is not None:
                seen.add(last_chunk(str(reply.ok.key_expr)))
        missing -= seen
        if not missing:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"processes not alive after {timeout}s: {sorted(missing)}")
        time.sleep(0.1)


def run_guarded(name: str, fn, args: argparse.Namespace) -> int:
    """Run a process main; bad values exit 2 with a one-line message, never a traceback."""
    import sys

    try:
        return fn(args)
    except (ProcessError, ValueError) as exc:
        print(f"fmguard {name}: {exc}", file=sys.stderr)
        return 2
