"""``fmguard bench forecast|ar|service|soak``: benchmarks that print and save their figures.

Each benchmark module exposes ``configure_parser(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
from types import ModuleType

from . import ar, forecast, service, soak

BENCHMARKS: dict[str, tuple[ModuleType, str]] = {
    "forecast": (forecast, "forecaster seconds per detection step"),
    "ar": (ar, "ar forecaster: full refit vs sliding-window update, numpy vs numba, ms/step"),
    "service": (service, "end-to-end service throughput and latency over Zenoh"),
    "soak": (soak, "minutes of steady load, one stream locked in alarm: loss, RSS, database"),
}


def configure_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    for name, (module, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.configure_parser(p)
        p.set_defaults(_bench_run=module.run)


def run(args: argparse.Namespace) -> int:
    return int(args._bench_run(args) or 0)
