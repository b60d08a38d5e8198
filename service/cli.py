"""The ``fmguard`` console command.

Each subcommand lives in its own module, which exposes::

    def configure_parser(parser: argparse.ArgumentParser) -> None
    def run(args: argparse.Namespace) -> int

Modules are listed in :data:`COMMANDS`; they are imported when the parser is built, so they
must keep heavy imports (torch, timesfm, zenoh) inside functions.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from fmguard.optional import import_optional

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("fmguard.bench.cli", "benchmarks (forecast, service)"),
    "serve": ("fmguard.serve", "run the detector service (Zenoh in, alarms out, HTTP API)"),
    "reproduce": ("fmguard.simulators.reproduce", "reproduce the paper's experiments in-process"),
    "evaluate": ("fmguard.simulators.evaluate_cli", "detection statistics, attack by attack"),
    "plant": ("fmguard.simulators.processes.plant", "simulate a plant and publish its outputs"),
    "attack": ("fmguard.simulators.processes.attack", "man-in-the-middle attacker relay"),
    "operator": (
        "fmguard.simulators.processes.operator",
        "the operator's primary model-based detector",
    ),
    "demo": ("fmguard.simulators.processes.demo", "one-command end-to-end demo"),
    "status": ("fmguard.clients.cli", "status of one stream"),
    "streams": ("fmguard.clients.cli", "list streams"),
    "watch": ("fmguard.clients.cli", "live terminal view of one stream"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fmguard", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        module = import_optional(module_name)
        if module is None:
            continue  # subcommand not built yet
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
