"""Helpers shared by subcommands: loading the config and reporting its errors."""

from __future__ import annotations

import argparse
import sys

#: Exit code for a configuration error (sysexits EX_CONFIG, what systemd expects).
EXIT_CONFIG = 78


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--config PATH`` (default: the packaged default config)."""
    parser.add_argument(
        "--config",
        metavar="PATH",
        default=None,
        help="cell and daemon configuration (TOML); default: the built-in default cell",
    )


def die(message: str, code: int = 1) -> int:
    """Print ``scand: message`` on stderr and return ``code`` for the caller to exit with."""
    print(f"scand: {message}", file=sys.stderr)
    return code
