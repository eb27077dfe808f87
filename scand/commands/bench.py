"""``scand bench WHAT``: the speed benchmarks whose figures docs/benchmarks.md records."""

from __future__ import annotations

import argparse
import importlib

#: Benchmark modules under :mod:`scand.bench`; each has ``NAME``, ``HELP``,
#: ``add_arguments(parser)`` and ``run(args) -> int``.
BENCH_MODULES: tuple[str, ...] = (
    "scand.bench.ik",
    "scand.bench.maps",
    "scand.bench.plan",
    "scand.bench.loop",
    "scand.bench.soak",
)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="run a speed benchmark and print its figures")
    which = parser.add_subparsers(dest="bench", metavar="WHAT", required=True)
    for name in BENCH_MODULES:
        module = importlib.import_module(name)
        p = which.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        p.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
        p.add_argument(
            "--cpu", type=int, default=None,
            help="pin the process to this CPU (default: the first one it may run on)",
        )
        module.add_arguments(p)
        p.set_defaults(func=module.run)
