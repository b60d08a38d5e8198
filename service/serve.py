"""``fmguard serve``: the detector service (Zenoh in, alarms and estimates out, HTTP control).

One process: a Zenoh session (:mod:`fmguard.bus`), the inference worker
(:mod:`fmguard.runtime`), the SQLite state (:mod:`fmguard.store`) and the FastAPI app
(:mod:`fmguard.api`) on uvicorn. On start every stream in the database resumes in its phase
with its calibration. SIGINT/SIGTERM stop it cleanly (final snapshots, session closed).

Examples::

    fmguard serve                                   # peer on tcp/127.0.0.1:7447, HTTP :8000
    fmguard serve -m client -e tcp/127.0.0.1:7447 --db /var/lib/fmguard.db --token "$T"
    fmguard serve --keys 'fmguard/sub-a$*/measurements'   # one of several instances
    fmguard serve --admit pattern --admit-pattern 'plant-[0-9]+' --max-streams 64

Limits (:mod:`fmguard.limits`): every ``--max-*`` and the admission, sequence, shedding and
retention flags, also read from ``FMGUARD_<NAME>`` (``FMGUARD_MAX_STREAMS=64``).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from typing import Any

from .zenoh_flags import add_zenoh_args, service_transport, zenoh_config

log = logging.getLogger("fmguard.serve")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_zenoh_args(parser)
    g = parser.add_argument_group("service")
    g.add_argument("--prefix", default=None, help="key prefix (default fmguard)")
    g.add_argument("--keys", default=None, help="measurement key expression to subscribe to")
    g.add_argument("--db", default=None, help="SQLite state file (default fmguard.db)")
    g.add_argument("--forecaster", default=None, help="default forecaster (ar)")
    g.add_argument(
        "--forecaster-options", default=None, metavar="JSON",
        help='per-forecaster options, e.g. \'{"ar": {"order": 8}}\'',
    )  # fmt: skip
    g.add_argument("--queue-size", type=int, default=None, help="bound of each stream's queue")
    g.add_argument("--snapshot-interval", type=float, default=None, help="seconds (5)")
    g.add_argument(
        "--estimates-block", action="store_true", default=None,
        help="estimates with congestion control BLOCK (default DROP: a slow subscriber of "
        "estimates cannot stall the service; alarms and errors always BLOCK)",
    )  # fmt: skip
    g.add_argument(
        "--batch-wait-ms", type=float, default=None,
        help="wait up to this long for every stream's sample before a round (0; try 50 with "
        "timesfm, whose per-call cost makes one call for all streams matter)",
    )  # fmt: skip
    g.add_argument(
        "--no-prefetch", dest="prefetch", action="store_false", default=None,
        help="forecast each stream's next step when its sample arrives, not ahead of it "
        "(default: ahead, right after the step is published; fmguard.engine.batch.prefetch)",
    )  # fmt: skip
    g.add_argument(
        "--calibration-budget-ms", type=float, default=None,
        help="worker time per round for calibration fits (5; 0: each fit in its stream's "
        "step): streams that complete their windows together are fitted over several rounds "
        "and idle time instead of stalling every other stream",
    )  # fmt: skip
    g.add_argument(
        "--estimates-encoding", choices=("json", "binary"), default=None,
        help="estimates as JSON (default) or binary (fmguard.payloads.encode_estimate_binary)",
    )  # fmt: skip
    g.add_argument(
        "--estimates-burst-kb", type=int, default=None,
        help="pause 0.5 ms after every this many KiB of a round's estimates, so Zenoh's "
        "transmit thread sends them before its queue (768 KiB on TCP) overflows and drops "
        "(default 256; 0: never; fmguard.runtime.publishing)",
    )  # fmt: skip
    lim = parser.add_argument_group(
        "limits (bus and runtime; each also FMGUARD_<NAME>, e.g. FMGUARD_MAX_STREAMS)"
    )
    for flag, dest, typ, text in LIMIT_FLAGS:
        lim.add_argument(flag, dest=dest, type=typ, default=None, help=text)
    lim.add_argument(
        "--admit", choices=("any", "configured", "pattern"), default=None,
        help="which new stream ids from the bus may create a stream (default: any when the "
        "HTTP API is loopback-only without a token, configured otherwise)",
    )  # fmt: skip
    lim.add_argument("--admit-pattern", default=None, metavar="REGEX",
                     help="with --admit pattern: ids that fully match REGEX")  # fmt: skip
    lim.add_argument(
        "--allow-restart", action=argparse.BooleanOptionalAction, default=None,
        help="accept k=0 after k>0 as a sequence restart (default on)",
    )  # fmt: skip
    lim.add_argument("--shed", choices=("drop-newest", "drop-oldest"), default=None,
                     help="what a full stream queue drops (drop-newest)")  # fmt: skip
    d = parser.add_argument_group("defaults for streams first seen on the bus")
    d.add_argument("--L", type=int, default=None, dest="L", help="context length (50)")
    d.add_argument("--T-w", type=int, default=None, dest="T_w", help="warmup (L+1)")
    d.add_argument("--T-c", type=int, default=None, dest="T_c",
                   help="calibration (max(500, 20m); profile paper: max(20, 3m))")  # fmt: skip
    d.add_argument("--alpha-s", type=float, default=None, dest="alpha_s", help="FAR (0.005)")
    d.add_argument("--theta", type=float, default=None, help="buffer blend (0.8)")
    d.add_argument("--threshold", choices=("exact", "chi2"), default=None)
    d.add_argument("--profile", choices=("default", "paper"), default=None,
                   help="detector profile (default)")  # fmt: skip
    d.add_argument(
        "--tests", type=_test_list, default=None,
        help="tests, comma-separated (default: step,cusum,lower,replay,horizon; a grid feed: "
        "step,cusum,lower,replay,horizon,parity)",
    )  # fmt: skip
    h = parser.add_argument_group("http")
    h.add_argument("--http-host", default=None, help="bind address (127.0.0.1)")
    h.add_argument("--http-port", type=int, default=None, help="port (8000; 0 = any free)")
    h.add_argument("--no-http", action="store_true", help="no HTTP API (bus only)")
    h.add_argument("--token", default=None, help="bearer token, 16+ characters (FMGUARD_TOKEN)")
    h.add_argument("--max-body-bytes", type=int, default=None, help="body limit (65536; 413)")
    h.add_argument("--header-timeout", type=float, default=None, help="seconds for headers (10)")
    h.add_argument("--body-timeout", type=float, default=None, help="seconds for a body (10)")
    h.add_argument("--timeout-keep-alive", type=int, default=None, help="idle seconds (5)")
    h.add_argument("--max-header-bytes", type=int, default=None, help="headers (16384; 431)")
    h.add_argument(
        "--limit-concurrency", type=int, default=None,
        help="connections or requests at once (128; 503 beyond)",
    )  # fmt: skip
    h.add_argument("--max-sse-clients", type=int, default=None, help="live feeds (32; 503)")
    h.add_argument(
        "--rate-limit-per-s", type=float, default=None,
        help="mutating requests per second per client IP (20; 429 beyond; 0 off)",
    )  # fmt: skip
    h.add_argument("--rate-limit-burst", type=int, default=None, help="bucket size (40)")
    h.add_argument(
        "--allowed-hosts", default=None, metavar="H1,H2",
        help="Host header names accepted besides the bind address and localhost ('*' any)",
    )  # fmt: skip
    h.add_argument(
        "--cors-origins", default=None, metavar="O1,O2",
        help="foreign origins (scheme://host[:port]) allowed to call mutating endpoints",
    )  # fmt: skip


#: ``(flag, Limits field, type, help)`` of the numeric limits (fmguard.limits.Limits)
LIMIT_FLAGS = (
    ("--max-streams", "max_streams", int, "streams in all (256)"),
    ("--max-channels", "max_channels", int, "channels m per stream (256)"),
    ("--max-L", "max_L", int, "context length L per stream (512)"),
    ("--max-T-w", "max_T_w", int, "warmup T_w per stream (10000)"),
    ("--max-T-c", "max_T_c", int, "calibration T_c per stream (20000)"),
    ("--max-parity-learn", "max_parity_learn", int, "parity learning samples per stream (100000)"),
    ("--max-payload-bytes", "max_payload_bytes", int, "bytes per sample (262144)"),
    ("--new-streams-per-s", "new_streams_per_s", float, "stream creations per second (10)"),
    ("--new-streams-burst", "new_streams_burst", int, "stream creations at once (20)"),
    ("--idle-timeout", "idle_timeout", float,
     "seconds after which an idle auto-created stream is removed (3600; 0 never)"),
    ("--max-jump", "max_jump", int,
     "largest forward jump of k, in samples (1000); beyond: suspected_forgery"),
    ("--forgery-resync", "forgery_resync", int,
     "consecutive consistent samples that confirm a jump (20)"),
    ("--max-fill-per-round", "max_fill_per_round", int,
     "missing steps filled with forecasts per stream per round (32)"),
    ("--publish-block-timeout", "publish_block_timeout_s", float,
     "an alarm/error put slower than this is counted as slow (1.0 s)"),
    ("--alarm-retention-days", "alarm_retention_days", float,
     "alarm runs kept this many days (30; 0 forever)"),
    ("--alarm-retention-rows", "alarm_retention_rows", int,
     "alarm runs kept at most (100000; 0 no cap)"),
)  # fmt: skip


def limits_from_args(args: argparse.Namespace):
    """:class:`fmguard.limits.Limits` from flags over ``FMGUARD_*`` environment variables."""
    from .limits import Limits

    overrides: dict[str, Any] = {}
    names = [dest for _, dest, _, _ in LIMIT_FLAGS]
    for name in (*names, "admit", "admit_pattern", "allow_restart", "shed", "estimates_block"):
        v = getattr(args, name, None)
        if v is not None:
            overrides[name] = v
    return Limits(**overrides)


def settings_from_args(args: argparse.Namespace):
    """:class:`Settings` from flags over ``FMGUARD_*`` environment variables."""
    from .api.config import Settings

    overrides: dict[str, Any] = {}
    for name in (
        "http_host", "http_port", "token", "db", "prefix", "keys", "forecaster", "queue_size",
        "snapshot_interval", "estimates_encoding", "estimates_burst_kb", "batch_wait_ms",
        "prefetch",
        "calibration_budget_ms", "max_body_bytes",
        "header_timeout", "body_timeout", "timeout_keep_alive", "max_header_bytes",
        "limit_concurrency", "max_sse_clients", "rate_limit_per_s", "rate_limit_burst",
        "allowed_hosts", "cors_origins", "max_L", "max_T_w", "max_T_c", "max_parity_learn",
    ):  # fmt: skip
        v = getattr(args, name, None)
        if v is not None:
            overrides[name] = v
    if getattr(args, "no_http", False):
        overrides["http"] = False
    return Settings(**overrides)


def _test_list(text: str) -> tuple[str, ...]:
    """``--tests step,cusum,parity`` -> a tuple of test names (checked by the stream model)."""
    from typing import get_args

    from .engine.detector import TestName

    names = tuple(t.strip() for t in text.split(",") if t.strip())
    unknown = [t for t in names if t not in get_args(TestName)]
    if not names or unknown:
        raise argparse.ArgumentTypeError(
            f"unknown test(s) {', '.join(unknown) or '(none given)'}; choose from "
            f"{', '.join(get_args(TestName))}"
        )
    return names


def stream_defaults(args: argparse.Namespace) -> dict[str, Any]:
    return {
        k: getattr(args, k)
        for k in ("L", "T_w", "T_c", "alpha_s", "theta", "threshold", "profile", "tests")
        if getattr(args, k, None) is not None
    }


class Service:
    """A running service; ``start()`` then ``stop()`` (or ``run()`` to block until a signal)."""

    def __init__(
        self,
        settings,
        zenoh_conf,
        *,
        defaults: dict[str, Any] | None = None,
        forecaster_options: dict[str, dict[str, Any]] | None = None,
        forecasters: dict[str, Any] | None = None,
        limits=None,
    ) -> None:
        """``forecasters``: already built forecasters by name (e.g. TimesFM on random weights,
        for the benchmark), used instead of building them from ``forecaster_options``;
        ``limits``: :class:`fmguard.limits.Limits` (``None``: from the environment)."""
        from .api.config import is_loopback
        from .limits import Limits, admission
        from .runtime import Runtime
        from .store import Store

        self.limits = limits = limits if limits is not None else Limits()
        #: the admission policy in force (fmguard.limits.admission states the rule)
        self.admit = admission(
            limits, http=settings.http, loopback=is_loopback(settings.http_host),
            token=settings.token,
        )  # fmt: skip
        self.settings = settings
        self.zenoh_conf = zenoh_conf
        self.store = Store(settings.db)
        self.runtime = Runtime(
            self.store,
            None,
            forecaster=settings.forecaster,
            forecaster_options=forecaster_options,
            defaults=defaults,
            queue_size=settings.queue_size,
            snapshot_interval=settings.snapshot_interval,
            estimates_encoding=settings.estimates_encoding,
            estimates_burst_bytes=settings.estimates_burst_kb * 1024,
            batch_wait_s=settings.batch_wait_ms / 1e3,
            prefetch=settings.prefetch,
            calibration_budget_ms=settings.calibration_budget_ms,
            limits=limits,
            admit=self.admit,
        )
        for name, instance in (forecasters or {}).items():
            self.runtime.register_forecaster(name, instance)
        # validate the stream defaults now, not on the first sample
        spec = self.runtime._default_spec(1)
        for name, cap in (
            ("L", settings.max_L),
            ("T_w", settings.max_T_w),
            ("T_c", settings.max_T_c),
        ):
            if getattr(spec, name) is not None and getattr(spec, name) > cap:
                raise ValueError(
                    f"--{name.replace('_', '-')} {getattr(spec, name)} exceeds the limit {cap} "
                    f"(--max-{name.replace('_', '-')})"
                )
        self.runtime.forecaster()
        self.session = None
        self.bus = None
        self.server = None
        self._http_thread: threading.Thread | None = None
        self.app = None

    def start(self, *, http_in_thread: bool = True) -> Service:
        import zenoh

        from .bus import Bus

        n = self.runtime.restore()
        if n:
            log.info("resumed %d stream(s) from %s", n, self.settings.db)
        tuned = service_transport(self.zenoh_conf)
        if tuned:
            log.info("zenoh transport: %s", ", ".join(f"{k}={v}" for k, v in tuned.items()))
        self.session = zenoh.open(self.zenoh_conf)
        self.bus = Bus(
            self.session,
            self.runtime,
            prefix=self.settings.prefix,
            keys=self.settings.keys,
            estimates_block=self.limits.estimates_block,
            estimates_encoding=self.settings.estimates_encoding,
            block_timeout_s=self.limits.publish_block_timeout_s,
        )
        self.runtime.sink = self.bus
        self.runtime.start()
        self.bus.start()
        if self.settings.http:
            self._make_server()
            if http_in_thread:
                self._http_thread = threading.Thread(
                    target=self.server.run, name="fmguard-http", daemon=True
                )
                self._http_thread.start()
        return self

    def _make_server(self) -> None:
        import uvicorn

        from .api.main import create_app
        from .api.server import uvicorn_config

        self.app = create_app(self.runtime, self.settings, bus=self.bus)
        config = uvicorn.Config(
            self.app,
            host=self.settings.http_host,
            port=self.settings.http_port,
            log_level="warning",
            access_log=False,
            lifespan="on",
            # a response still open after this long does not hold a shutdown up (the dashboard's
            # feeds end on their own when ``app.state.stopping`` is set or on SIGTERM)
            timeout_graceful_shutdown=2,
            # connections, keep-alive, header size and header timeout (README, "Limits")
            **uvicorn_config(self.settings),
        )
        self.server = uvicorn.Server(config)

    @property
    def http_port(self) -> int | None:
        """The bound HTTP port (useful with ``--http-port 0``), once the server has started."""
        if self.server is None or not self.server.started:
            return None
        for srv in self.server.servers:
            for sock in srv.sockets:
                return sock.getsockname()[1]
        return None

    def stop(self) -> None:
        if self.app is not None:
            self.app.state.stopping.set()  # open dashboard feeds end
        if self.server is not None:
            self.server.should_exit = True
            if self._http_thread is not None:
                self._http_thread.join(10)
        if self.bus is not None:
            self.bus.stop_intake()
        self.runtime.stop()  # finishes its round, publishing through the bus, then snapshots
        if self.bus is not None:
            self.bus.close()
        self.runtime.sink = None
        if self.session is not None:
            self.session.close()
            self.session = None
        self.store.close()

    def run(self) -> None:
        """Serve until SIGINT/SIGTERM (uvicorn's handlers when HTTP is on)."""
        stop = threading.Event()

        def on_signal(signum, frame) -> None:
            log.info("signal %d: shutting down", signum)
            stop.set()
            if self.server is not None:
                self.server.should_exit = True

        # uvicorn restores these after its own handlers and re-raises the signal it caught:
        # ours then just records it, so the clean shutdown below runs and the exit code is 0
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
        self.start(http_in_thread=False)
        try:
            if self.server is not None:
                self.server.run()  # returns on SIGINT/SIGTERM
            else:
                stop.wait()
        finally:
            self.stop()
            log.info("stopped")


def main(
    zenoh_conf,
    settings,
    defaults: dict[str, Any] | None = None,
    forecaster_options: dict[str, dict[str, Any]] | None = None,
    limits=None,
) -> int:
    service = Service(
        settings, zenoh_conf, defaults=defaults, forecaster_options=forecaster_options,
        limits=limits,
    )  # fmt: skip
    log.info(
        "admission of new bus streams: %s; at most %d streams", service.admit,
        service.limits.max_streams,
    )  # fmt: skip
    if settings.http:
        who = "token required for changes" if settings.token else "no token: loopback only"
        log.info("HTTP on http://%s:%d (%s)", settings.http_host, settings.http_port, who)
    service.run()
    return 0


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .api.config import UnsafeBindError, one_line

    try:
        settings = settings_from_args(args)
        limits = limits_from_args(args)
    except (UnsafeBindError, ValidationError) as exc:
        print(f"fmguard serve: {one_line(exc)}", file=sys.stderr)
        return 2
    try:
        options = json.loads(args.forecaster_options) if args.forecaster_options else None
        conf = zenoh_config(args)
        return main(conf, settings, stream_defaults(args), options, limits)
    except ValueError as exc:
        print(f"fmguard serve: {exc}", file=sys.stderr)
        return 2
