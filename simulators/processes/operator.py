"""``fmguard operator``: the operator's model-based primary detector as a bus process.

mass-spring: Luenberger observer (eq. 9) with the chi-square test (3), tau_p from Prop. 1;
ieee14: the Joseph-form EKF (eq. 11-12) testing g_p = z_p' S_k^-1 z_p. For every sample of
``<prefix>/<id>/measurements`` it publishes on ``<prefix>/<id>/primary``::

    {"k": k, "g_p": g_p[k], "tau_p": tau_p, "alarm": g_p[k] > tau_p}

(the dashboard's format) and its state estimate x_hat_p[k] on ``<prefix>/<id>/primary_state``.

``--mitigated``: instead of the raw measurements, the detector consumes the service's mitigated
estimates (the ``estimate`` field of ``<prefix>/<id>/estimates``: y~[k] when the secondary
detector raised no alarm, its forecast y_hat[k] on an alarm), which is how the paper uses the
forecasts for robust state estimation (Sec. IV, mitigation). It then publishes on
``primary_mitigated`` and ``primary_state_mitigated`` instead, so that both operators can run
side by side on one stream (liveliness role ``operator-mitigated``).

A gap in ``k`` (a lost or rejected sample) is counted and logged; the detector then steps on
the next sample it gets (it has no measurement to correct with for the missing steps).
"""

from __future__ import annotations

import argparse
import json
import logging

import numpy as np

from .common import (
    MODELS,
    Inbox,
    Keys,
    add_common_args,
    bus_session,
    check_stream_id,
    declare_alive,
    json_publisher,
    primary_detector,
    put_json,
    run_guarded,
    undeclare,
)

log = logging.getLogger("fmguard.operator")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", choices=MODELS, required=True, help="the plant's model")
    add_common_args(parser)
    parser.add_argument(
        "--alpha-p", type=float, default=None,
        help="nominal false-alarm rate (0.005 mass-spring, 0.001 ieee14, as the paper)",
    )  # fmt: skip
    parser.add_argument(
        "--mitigated", action="store_true",
        help="run on the service's mitigated estimates instead of the measurements",
    )  # fmt: skip


def _sample(payload: bytes, encoding: str, att: bytes | None, mitigated: bool):
    """(k, y) from a measurement or, with ``mitigated``, from an estimate; None if unusable."""
    if mitigated:
        try:
            d = json.loads(payload)
            k, est = d["k"], d.get("estimate")
        except (ValueError, KeyError, TypeError):
            return None
        if not isinstance(k, int) or est is None:
            return None
        y = np.asarray(est, dtype=np.float64)
        return (k, y) if np.all(np.isfinite(y)) else None
    from fmguard.payloads import PayloadError, decode

    try:
        m = decode(payload, encoding, att)
    except PayloadError:
        return None
    return m.k, m.y


def main(
    conf,
    *,
    model: str,
    stream: str,
    prefix: str = "fmguard",
    alpha_p: float | None = None,
    mitigated: bool = False,
) -> int:
    from fmguard.simulators.base import SimulatorError

    check_stream_id(stream)
    det = primary_detector(model, alpha_p)
    keys = Keys(prefix, stream)
    steps = alarms = gaps = bad = 0
    last_k: int | None = None
    with bus_session(conf) as (stop, session):
        suffix = "_mitigated" if mitigated else ""
        primary = json_publisher(session, keys("primary" + suffix))
        state = json_publisher(session, keys("primary_state" + suffix))
        inbox = Inbox()
        sub = session.declare_subscriber(keys("estimates" if mitigated else "measurements"), inbox)
        token = declare_alive(session, keys, "operator-mitigated" if mitigated else "operator")
        log.info("%s primary detector on %s, tau_p=%.3f", model, sub.key_expr, det.tau_p)
        while not stop.stopped:
            item = inbox.get(timeout=0.1)
            if item is None:
                continue
            got = _sample(item[1], item[2], item[3], mitigated)
            if got is None:
                bad += 1
                continue
            k, y = got
            if last_k is not None and k <= last_k:
                bad += 1  # duplicate or out of order: the filter cannot go back
                continue
            if last_k is not None and k > last_k + 1:
                gaps += 1
                log.warning("gap: k=%d after k=%d", k, last_k)
            last_k = k
            try:
                x_hat, _, g_p = det.update(y)[:3]
            except SimulatorError as exc:  # wrong number of channels
                bad += 1
                log.warning("sample k=%d unusable: %s", k, exc)
                continue
            g_p = float(g_p)
            alarm = bool(g_p > det.tau_p)
            steps += 1
            alarms += alarm
            put_json(primary, {"k": k, "g_p": g_p, "tau_p": det.tau_p, "alarm": alarm})
            put_json(state, {"k": k, "x_hat": x_hat})
        undeclare(token, sub)
    log.info("operator: %d steps, %d alarms, %d gaps, %d unusable", steps, alarms, gaps, bad)
    return 0


def run(args: argparse.Namespace) -> int:
    from fmguard.zenoh_flags import zenoh_config

    def go(a: argparse.Namespace) -> int:
        return main(
            zenoh_config(a), model=a.model, stream=a.stream, prefix=a.prefix,
            alpha_p=a.alpha_p, mitigated=a.mitigated,
        )  # fmt: skip

    return run_guarded("operator", go, args)
