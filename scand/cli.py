"""The ``scand`` command: a thin front over the library.

Each subcommand lives in its own module under :mod:`scand.commands` with a ``register``
function that adds its parser; nothing imports this module.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: Subcommand modules, in the order ``scand --help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "scand.commands.demo",
    "scand.commands.plan",
    "scand.commands.bench",
    "scand.commands.toolpath",
    "scand.commands.map",
    "scand.commands.run",
    "scand.commands.router",
    "scand.commands.record",
    "scand.commands.replay",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="scand",
        description="Plans and drives the rotary table of a robotic laser-scanning cell.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _version() -> str:
    from scand import __version__

    return f"scand {__version__}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``scand`` with ``argv`` (default: the process arguments); returns the exit code."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
