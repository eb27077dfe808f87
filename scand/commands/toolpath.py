"""``scand toolpath PATTERN``: write a scan pattern's probe locations as a toolpath file.

The output is SPEC section 2 JSON Lines (one location a line, ``seq`` from 0, ``end: true`` on
the last), on stdout unless ``-o FILE`` is given. ``scand toolpath --list`` lists the
patterns. A bad parameter gives one line on stderr naming it and exit code 2.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
from typing import Any, NoReturn

from scand.patterns import DESCRIPTIONS, PATTERNS, pattern_parameters, to_locations

#: Exit code for a bad parameter (argparse's usage-error code).
EXIT_USAGE = 2

#: The pattern parameters the command exposes: (option, keyword, type, help).
_OPTIONS: tuple[tuple[str, str, type, str], ...] = (
    ("--standoff", "standoff", float, "mm from the probe to the measured point (70..250)"),
    ("--density", "density", float, "mm between passes (line spacing)"),
    ("--speed", "speed", float, "mm/s of the measured spot along the surface"),
    ("--steps", "steps", int, "number of locations (sets the speed; for hold: how long)"),
    ("--dt", "dt", float, "s between consecutive locations"),
    ("--radius", "radius", float, "mm, sphere or cylinder radius"),
    ("--height", "height", float,
     "mm: sphere centre, cylinder height, box top, or hold's looked-at point"),
    ("--length", "length", float, "mm, box top along x (the pass direction)"),
    ("--width", "width", float, "mm, box top along y"),
    ("--tilt", "tilt", float, "deg, probe tilt about the pass direction (zigzag_tilted)"),
    ("--mode", "mode", str, "spherical: meridians|spiral; cylindrical: helix|rings"),
    ("--lat-top", "lat_top", float, "deg, highest latitude (spherical)"),
    ("--lat-bottom", "lat_bottom", float, "deg, lowest latitude (spherical)"),
    ("--margin", "margin", float, "mm left unscanned at the cylinder's top and bottom"),
    ("--start-longitude", "start_longitude", float,
     "deg, longitude of the first location (180 faces the robot at θ = 0)"),
    ("--yaw", "yaw", float, "deg, hold pose yaw"),
    ("--pitch", "pitch", float, "deg, hold pose pitch"),
    ("--roll", "roll", float, "deg, hold pose roll"),
    ("--distance", "distance", float, "mm, hold pose distance to the looked-at point"),
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "toolpath",
        help="write a scan pattern (spherical, cylindrical, zigzag, …) as a toolpath file",
        description="Write the probe locations of a scan pattern (paper Fig. 2) as a SPEC "
                    "section 2 JSON Lines toolpath, in the workpiece frame W (mm, deg). "
                    "Parameters not given take the pattern's defaults (docs/patterns.md).",
    )
    p.add_argument("pattern", nargs="?", metavar="PATTERN",
                   help=f"one of: {', '.join(PATTERNS)}")
    p.add_argument("--list", action="store_true", help="list the patterns and exit")
    for option, dest, kind, text in _OPTIONS:
        metavar = {"float": "X", "int": "N", "str": "NAME"}[kind.__name__]
        p.add_argument(option, dest=dest, type=_typed(option, kind), default=None,
                       metavar=metavar, help=text)
    p.add_argument("--path-id", metavar="ID", default=None, help="path id written on every line")
    p.add_argument("--form", choices=("T", "ypr"), default="T",
                   help="pose form: 4x4 matrix T (default) or xyz + Adept ypr")
    p.add_argument("--time", action="store_true", help="write t = seq · dt on every line")
    p.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="output file (default: stdout)")
    p.set_defaults(func=run)
    _one_line_errors(p)


def _typed(option: str, kind: type) -> Any:
    """An argparse ``type`` converting to ``kind``, its error naming ``option``."""

    def convert(text: str) -> Any:
        if kind is str:
            return text
        try:
            value = kind(text)
        except ValueError:
            noun = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not finite")
        return value

    convert.__name__ = option
    return convert


def _one_line_errors(parser: argparse.ArgumentParser) -> None:
    """Make ``parser`` report a usage error as one line on stderr (exit code 2)."""

    def error(message: str) -> NoReturn:
        _fail(message)

    parser.error = error  # type: ignore[method-assign]


def _fail(message: str) -> NoReturn:
    """Report a usage error from inside argparse (which expects no return): exit code 2."""
    raise SystemExit(_bad(message))


def _bad(message: str) -> int:
    """Print ``scand toolpath: message`` on stderr; return the usage-error exit code 2."""
    print(f"scand toolpath: {message}", file=sys.stderr)
    return EXIT_USAGE


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, io.UnsupportedOperation):
        pass


def _listing() -> str:
    width = max(len(name) for name in PATTERNS)
    return "\n".join(f"{name:<{width}}  {DESCRIPTIONS[name]}" for name in PATTERNS)


def run(args: argparse.Namespace) -> int:
    if args.list:
        print(_listing())
        return 0
    if args.pattern is None:
        return _bad("give a PATTERN (one of " + ", ".join(PATTERNS) + ") or --list")
    if args.pattern not in PATTERNS:
        return _bad(f"unknown pattern {args.pattern!r}; choose from {', '.join(PATTERNS)}")
    accepted = pattern_parameters(args.pattern)
    params: dict[str, Any] = {}
    for option, dest, _, _ in _OPTIONS:
        value = getattr(args, dest)
        if value is None:
            continue
        if dest not in accepted:
            return _bad(f"{option} does not apply to the {args.pattern} pattern")
        params[dest] = value
    if args.pattern != "hold" and "steps" in params and "speed" in params:
        return _bad("give --speed or --steps, not both (--steps sets the speed)")
    try:
        poses = PATTERNS[args.pattern](**params)
        dt = params.get("dt", accepted["dt"])
        locations = to_locations(poses, path_id=args.path_id,
                                 dt=dt if args.time else None, form=args.form)
    except ValueError as err:
        return _bad(str(err))
    from scand.toolpath import ToolpathError, write_toolpath

    try:
        if args.output in (None, "-"):
            write_toolpath(sys.stdout, locations, dt=dt if args.time else None)
            sys.stdout.flush()
        else:
            write_toolpath(args.output, locations, dt=dt if args.time else None)
    except ToolpathError as err:  # a bad --path-id: the writer checks every location
        return _bad(f"--path-id: {err.reason}" if "path id" in err.reason else str(err))
    except BrokenPipeError:  # the reader went away (``scand toolpath … | head``)
        _silence_stdout()
        return 1
    except OSError as err:
        where = "stdout" if args.output in (None, "-") else args.output
        print(f"scand toolpath: cannot write {where}: {err.strerror or err}", file=sys.stderr)
        return 1
    return 0
