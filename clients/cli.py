"""``fmguard status ID``, ``fmguard streams`` and ``fmguard watch ID``.

``status`` and ``streams`` ask the HTTP API (``--url``, default ``$FMGUARD_URL`` or
http://127.0.0.1:8000; ``--json`` for the raw document). ``watch`` is a live terminal view from
the bus: one line per step of the service's g_s against tau_s (a bar, ``ALARM`` on an alarm)
and, when an operator runs, its g_p against tau_p; Ctrl-C (or ``--count N`` steps) ends it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

DEFAULT_URL = "http://127.0.0.1:8000"


def _add_http(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--url", default=os.environ.get("FMGUARD_URL", DEFAULT_URL), help="service base URL"
    )
    parser.add_argument("--token", default=os.environ.get("FMGUARD_TOKEN"), help="bearer token")
    parser.add_argument("--json", action="store_true", help="print the JSON document")


def configure_status_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stream", metavar="ID", help="stream id")
    _add_http(parser)


def configure_streams_parser(parser: argparse.ArgumentParser) -> None:
    _add_http(parser)


def configure_watch_parser(parser: argparse.ArgumentParser) -> None:
    from fmguard.zenoh_flags import add_zenoh_args

    parser.add_argument("stream", metavar="ID", help="stream id")
    parser.add_argument("--prefix", default="fmguard", help="key prefix (fmguard)")
    parser.add_argument("--count", type=int, default=None, help="stop after N steps")
    parser.add_argument("--width", type=int, default=40, help="bar width (40)")
    add_zenoh_args(parser, default_listen=False)


def _fail(cmd: str, exc: Exception) -> int:
    print(f"fmguard {cmd}: {exc}", file=sys.stderr)
    return 1


def run_status(args: argparse.Namespace) -> int:
    import httpx

    from .client import Client, ServiceError

    try:
        with Client(args.url, token=args.token) as c:
            st = c.status(args.stream)
    except (ServiceError, httpx.HTTPError) as exc:
        return _fail("status", exc)
    if args.json:
        print(json.dumps(st.model_dump(), indent=2))
        return 0
    cal = st.calibration
    rate = "-" if st.alarm_rate is None else f"{100 * st.alarm_rate:.2f} %"
    tau = "-" if st.tau_s is None else f"{st.tau_s:.3f}"
    g = "-" if st.last_g_s is None else f"{st.last_g_s:.3f}"
    print(f"stream      {st.id}")
    print(f"phase       {st.phase} (k={st.k}, last seq {st.last_seq})")
    print(f"samples     {st.samples} accepted, {st.rejected_total} rejected {st.rejected or ''}")
    print(f"gaps        {st.gaps} ({st.missing} missing, {st.filled} filled)")
    print(f"calibration {cal.progress}/{cal.T_c} ({cal.threshold} threshold), tau_s {tau}")
    print(f"alarms      {st.alarms} over {st.online_steps} online steps ({rate})")
    print(f"last g_s    {g}")
    print(f"lag         {st.lag.queued} queued, {st.lag.lag_s:.4f} s")
    print(f"forecaster  {st.forecaster.get('name')}")
    return 0


def run_streams(args: argparse.Namespace) -> int:
    import httpx

    from .client import Client, ServiceError

    try:
        with Client(args.url, token=args.token) as c:
            streams = c.streams()
    except (ServiceError, httpx.HTTPError) as exc:
        return _fail("streams", exc)
    if args.json:
        print(json.dumps(streams.model_dump(), indent=2))
        return 0
    print(f"{'id':<24} {'phase':<12} {'k':>8} {'m':>4} {'alarms':>7} forecaster")
    for s in streams.data:
        print(f"{s.id:<24} {s.phase:<12} {s.k:>8} {s.channels:>4} {s.alarms:>7} {s.forecaster}")
    print(f"{streams.count} stream(s)")
    return 0


def bar(g: float | None, tau: float | None, width: int) -> str:
    """``|####....|`` of g/tau on a log-free linear scale up to 2 tau (``>`` beyond)."""
    if g is None or not tau:
        return " " * (width + 2)
    frac = g / (2 * tau)
    n = min(width, int(round(frac * width)))
    mark = width // 2
    cells = ["#" if i < n else ("|" if i == mark else ".") for i in range(width)]
    return "[" + "".join(cells) + ("]" if frac <= 1 else ">")


def run_watch(args: argparse.Namespace) -> int:
    import json as _json

    from fmguard.simulators.processes.common import Inbox, bus_session, undeclare
    from fmguard.zenoh_flags import zenoh_config

    try:
        conf = zenoh_config(args)
    except ValueError as exc:
        return _fail("watch", exc)
    base = f"{args.prefix}/{args.stream}"
    shown = 0
    last_p: dict | None = None
    with bus_session(conf) as (stop, session):
        inbox = Inbox()
        subs = [
            session.declare_subscriber(f"{base}/estimates", inbox),
            session.declare_subscriber(f"{base}/primary", inbox),
        ]
        print(f"watching {base} (Ctrl-C to stop); bar: g/tau, '|' = threshold", flush=True)
        while not stop.stopped and (args.count is None or shown < args.count):
            item = inbox.get(timeout=0.2)
            if item is None:
                continue
            try:
                d = _json.loads(item[1])
            except ValueError:
                continue
            if item[0].endswith("/primary"):
                last_p = d
                continue
            g, tau = d.get("g_s"), d.get("tau_s")
            gs = "   -    " if g is None else f"{g:8.2f}"
            ts = "   -    " if tau is None else f"{tau:8.2f}"
            line = f"k={d.get('k'):>7} {d.get('phase', '?'):<11} g_s {gs} / {ts} "
            line += bar(g, tau, args.width)
            line += "  ALARM" if d.get("alarm") else "       "
            if last_p is not None:
                flag = " ALARM" if last_p.get("alarm") else ""
                line += f"  g_p[{last_p['k']}] {last_p['g_p']:.2f}/{last_p['tau_p']:.2f}{flag}"
            print(line, flush=True)
            shown += 1
        undeclare(*subs)
    return 0
