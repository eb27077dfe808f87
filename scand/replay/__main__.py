"""``python -m scand.replay``: make the shipped recordings and their expected command streams.

::

    python -m scand.replay make-recordings [DIR] [--expected]   # the built-in recordings
    python -m scand.replay expected [DIR] [NAME ...]            # expected streams only

``DIR`` defaults to ``tests/data/recordings``. ``make-recordings`` writes ``<name>.rec.jsonl``
for every recording of :data:`scand.replay.make.RECORDINGS`; with ``--expected`` it then
writes the expected command streams too. ``expected`` replays every ``*.rec.jsonl`` in
``DIR`` (or only the ``NAME`` ones) through the daemon with the built-in cell and writes
``<name>.expected.jsonl`` beside each. Run it after a change that is meant to change the
daemon's commands, and review the diff.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Sequence
from pathlib import Path

DEFAULT_DIR = Path("tests") / "data" / "recordings"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m scand.replay",
                                description="Make the shipped toolpath recordings and their "
                                            "expected command streams (docs/replay.md).")
    sub = p.add_subparsers(dest="what", required=True, metavar="COMMAND")
    make = sub.add_parser("make-recordings", help="write the built-in recordings")
    make.add_argument("dir", nargs="?", default=str(DEFAULT_DIR), metavar="DIR",
                      help=f"where to write them (default {DEFAULT_DIR})")
    make.add_argument("--expected", action="store_true",
                      help="also write their expected command streams")
    exp = sub.add_parser("expected", help="write the expected command streams of recordings")
    exp.add_argument("dir", nargs="?", default=str(DEFAULT_DIR), metavar="DIR",
                     help=f"the recordings' folder (default {DEFAULT_DIR})")
    exp.add_argument("names", nargs="*", metavar="NAME",
                     help="only these recordings (<NAME>.rec.jsonl); default every one")
    return p


async def _expected(paths: Sequence[Path]) -> None:
    from scand.replay.make import write_expected

    for path in paths:
        print(f"wrote {await write_expected(path)}")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns the exit code (0 ok, 1 a failure, 2 bad usage)."""
    from scand.ops.logging import configure_logging
    from scand.replay.make import RECORDING_SUFFIX, recording_paths, write_recordings

    args = _parser().parse_args(argv)
    configure_logging("console", level="error")
    directory = Path(args.dir)
    if args.what == "make-recordings":
        paths = write_recordings(directory)
        for path in paths:
            print(f"wrote {path}")
        if not args.expected:
            return 0
    else:
        paths = recording_paths(directory)
        if args.names:
            paths = [directory / (name + RECORDING_SUFFIX) for name in args.names]
            missing = [str(p) for p in paths if not p.is_file()]
            if missing:
                print(f"python -m scand.replay: no such recording: {', '.join(missing)}",
                      file=sys.stderr)
                return 2
        if not paths:
            print(f"python -m scand.replay: no *{RECORDING_SUFFIX} in {directory}",
                  file=sys.stderr)
            return 2
    try:
        asyncio.run(_expected(paths))
    except (OSError, ValueError, RuntimeError) as err:
        print(f"python -m scand.replay: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
