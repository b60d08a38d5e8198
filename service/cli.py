"""The ``fmguard`` console command.

Each subcommand lives in its own module, which exposes::

    def configure_parser(parser: argparse.ArgumentParser) -> None
    def run(args: argparse.Namespace) -> int

Modules are listed in :data:`COMMANDS` and imported with this one, so they must keep heavy
imports (torch, timesfm, zenoh) inside functions.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from types import ModuleType

from fmguard import serve
from fmguard.bench import cli as bench
from fmguard.clients import cli as clients
from fmguard.simulators import evaluate_cli, reproduce
from fmguard.simulators.processes import attack, demo, operator, plant

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[ModuleType, str]] = {
    "bench": (bench, "benchmarks (forecast, service)"),
    "serve": (serve, "run the detector service (Zenoh in, alarms out, HTTP API)"),
    "reproduce": (reproduce, "reproduce the paper's experiments in-process"),
    "evaluate": (evaluate_cli, "detection statistics, plant x attack x detector"),
    "plant": (plant, "simulate a plant and publish its outputs"),
    "attack": (attack, "man-in-the-middle attacker relay"),
    "operator": (operator, "the operator's primary model-based detector"),
    "demo": (demo, "one-command end-to-end demo"),
    "status": (clients, "status of one stream"),
    "streams": (clients, "list streams"),
    "watch": (clients, "live terminal view of one stream"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fmguard", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        configure = getattr(module, f"configure_{name}_parser", None) or module.configure_parser
        configure(p)
        runner = getattr(module, f"run_{name}", None) or module.run
        p.set_defaults(_run=runner)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=os.environ.get("FMGUARD_LOG", "INFO").upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
