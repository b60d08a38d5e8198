"""The common Zenoh flags of every fmguard bus process, as in the zenoh-python examples.

``add_zenoh_args(parser)`` adds::

    -m/--mode {peer,client,router}   session mode (default peer)
    -e/--connect ENDPOINT            endpoints to connect to (repeatable)
    -l/--listen ENDPOINT             endpoints to listen on (repeatable)
    -c/--config FILE                 a json5 Zenoh configuration file (flags override it)
    --cfg KEY:VALUE                  one json5 value inserted at KEY (repeatable)
    --no-multicast-scouting          kept for the examples' compatibility; it is the default
    --multicast-scouting             turn multicast scouting back on (off by default)

``zenoh_config(args)`` turns them into a :class:`zenoh.Config`; :func:`make_config` does the same
from plain typed arguments (tests and in-process clients).

Loopback by default: a process given neither ``--listen`` nor ``--connect`` listens on
``tcp/127.0.0.1:7447`` (the service's default endpoint). A process given only ``--connect``
listens on nothing in client mode and on an ephemeral loopback port in peer/router mode, so no
Zenoh default (all interfaces, multicast scouting) ever leaks onto the network.

``zenoh`` is imported inside functions so the CLI stays light.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

#: the service's default endpoint (loopback only)
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


class ZenohConfigError(ValueError):
    """The Zenoh flags do not make a valid configuration."""


def add_zenoh_args(parser: argparse.ArgumentParser, *, default_listen: bool = True) -> None:
    """Add the common Zenoh flags to ``parser`` (in their own argument group).

    ``default_listen=False`` is for pure clients of the service (simulators, CLIs): with no flag
    they connect to :data:`DEFAULT_ENDPOINT` instead of listening on it.
    """
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "-m", "--mode", choices=MODES, default=None,
        help="session mode (default: the config file's, else peer)",
    )  # fmt: skip
    g.add_argument(
        "-e", "--connect", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )  # fmt: skip
    g.add_argument(
        "-l", "--listen", action="append", default=[], metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT} with no -e)",
    )  # fmt: skip
    g.add_argument("-c", "--config", metavar="FILE", help="json5 Zenoh configuration file")
    g.add_argument(
        "--cfg", action="append", default=[], metavar="KEY:VALUE",
        help="insert a json5 VALUE at KEY, e.g. 'transport/shared_memory/enabled:false'",
    )  # fmt: skip
    g.add_argument(
        "--no-multicast-scouting", dest="multicast_scouting", action="store_false",
        help="disable multicast scouting (the default)",
    )  # fmt: skip
    g.add_argument(
        "--multicast-scouting", dest="multicast_scouting", action="store_true",
        help="enable multicast scouting (off by default: loopback deployments)",
    )  # fmt: skip
    parser.set_defaults(multicast_scouting=False, _zenoh_default_listen=default_listen)


def make_config(
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] | None = None,
    config_file: str | None = None,
    cfg: Sequence[str] = (),
    multicast_scouting: bool = False,
    default_listen: bool = True,
) -> zenoh.Config:
    """A :class:`zenoh.Config` from plain arguments (see the module docstring for defaults).

    With a ``config_file``, its mode and endpoints stand unless flags override them; without
    one, the mode defaults to ``peer`` and the endpoints to loopback. Multicast scouting is set
    from ``multicast_scouting`` (off) either way.
    """
    import zenoh

    if mode is None and not config_file:
        mode = "peer"
    if mode is not None and mode not in MODES:
        raise ZenohConfigError(f"mode must be one of {MODES}, got {mode!r}")
    if config_file:
        if not os.path.exists(config_file):
            raise ZenohConfigError(f"zenoh config file {config_file!r} not found")
        conf = zenoh.Config.from_file(config_file)
    else:
        conf = zenoh.Config()
    connect = list(connect)
    listen = list(listen or [])
    if not config_file:
        if not listen and not connect:
            if default_listen:
                listen = [DEFAULT_ENDPOINT]
            else:
                connect = [DEFAULT_ENDPOINT]
        if not listen and mode != "client":
            listen = ["tcp/127.0.0.1:0"]  # never Zenoh's default of all interfaces
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen and mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    for item in cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ZenohConfigError(f"--cfg expects KEY:VALUE, got {item!r}")
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh.ZError: not a ValueError
            raise ZenohConfigError(f"--cfg {item!r}: {exc}") from exc
    return conf


#: the service's transport settings (json5 values by key), where its configuration leaves
#: Zenoh's defaults (:func:`service_transport`). ``data_low`` is the queue of the estimates
#: (priority DATA_LOW, congestion control DROP): Zenoh's 2 batches (96 KiB on TCP) hold about
#: 160 binary 34-channel estimates, less than one round of a loaded service (a round publishes
#: one per stream, up to several hundred), and a DROP put into a full queue waits up to
#: ``congestion_control/drop/wait_before_drop`` (1 ms) on the worker before it drops. 16
#: batches, the most Zenoh allows (17 or more panics when a link opens), allocated lazily: on
#: a TCP link here a batch is 48 KiB, so 768 KiB, about 1,300 binary estimates or 500 JSON ones
#: (a larger round pauses for the transmit thread: ``fmguard.runtime.publishing``). Measured
#: (``fmguard bench service --restore-online --streams 1000 --rate 5 --duration 30``, JSON
#: estimates, alternated): estimates the subscriber never got 10,049 and 6,459 with 2, 347 and
#: 1 with 16; p99 502 and 319 ms against 231 and 244 ms; max lag 0.47 and 0.29 s against 0.21
#: and 0.22 s.
SERVICE_TRANSPORT = {"transport/link/tx/queue/size/data_low": "16"}


def service_transport(conf: zenoh.Config) -> dict[str, str]:
    """Insert :data:`SERVICE_TRANSPORT` into ``conf`` where it holds Zenoh's default value;
    a value a config file or ``--cfg`` set to anything else stands. Returns what was set."""
    import zenoh

    zenoh_default = zenoh.Config()
    applied = {}
    for key, value in SERVICE_TRANSPORT.items():
        if json.loads(conf.get_json(key)) == json.loads(zenoh_default.get_json(key)):
            conf.insert_json5(key, value)
            applied[key] = value
    return applied


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """The :class:`zenoh.Config` described by the flags of :func:`add_zenoh_args`."""
    return make_config(
        mode=args.mode,
        connect=args.connect,
        listen=args.listen,
        config_file=args.config,
        cfg=args.cfg,
        multicast_scouting=args.multicast_scouting,
        default_listen=getattr(args, "_zenoh_default_listen", True),
    )


def zenoh_argv(
    mode: str = "peer", connect: Sequence[str] = (), listen: Sequence[str] = ()
) -> list[str]:
    """The flags that reproduce a configuration, for launching subprocesses."""
    argv = ["-m", mode]
    for e in connect:
        argv += ["-e", e]
    for e in listen:
        argv += ["-l", e]
    return argv
