"""``scand run``: the daemon, or (``--sim``) the whole cell simulated with a scan-path generator.

``scand run [--config PATH]`` runs the daemon with the devices the config names (without
``--config``: ``/etc/scand/scand.toml`` where it exists, else the built-in default cell) until
SIGTERM or SIGINT, then brings the table to rest, holds the arm and exits 0.
``scand run --sim [--pattern NAME] [--steps N] [--planner NAME] [--rate HZ] [--picture PATH]``
runs the demo
(:mod:`scand.daemon.demo`): the three simulators, a generator publishing a built-in pattern
over a second Zenoh session, live progress, a summary and a picture; it exits 0 when the scan
completed. Exit codes: 0 done, 1 a device or the bus failed (or the demo's scan did not
complete), 2 bad usage or an unknown planner, 78 configuration error.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections.abc import Awaitable
from pathlib import Path
from typing import TYPE_CHECKING

from scand.commands.common import EXIT_CONFIG, add_config_argument, die

if TYPE_CHECKING:
    from scand.config import Config

#: Exit codes.
EXIT_FAILED = 1
EXIT_USAGE = 2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run the daemon (--sim: the simulated cell with a scan-path generator)",
        description="Run the scand daemon: plan the table and drive the robot, the table and "
                    "the probe in step, tick by tick, from the toolpath received over Zenoh. "
                    "With --sim, run the whole cell simulated: three device simulators and a "
                    "generator publishing a built-in scan pattern; show progress, print a "
                    "summary and write a picture of the run. See docs/daemon.md.")
    p.add_argument("--sim", action="store_true",
                   help="simulate the three devices and publish a built-in scan pattern")
    p.add_argument("--pattern", default=None, metavar="NAME",
                   help="built-in scan pattern of --sim (default cylindrical; "
                        "see scand toolpath --list)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="locations of the --sim pattern (default 200)")
    p.add_argument("--planner", default=None, metavar="NAME",
                   help="planner plugin (default: the config's daemon.planner)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="tick rate, 1/Δt (default: the config's cell.dt)")
    p.add_argument("--picture", default=None, metavar="PATH",
                   help="where --sim writes the picture of the run (default scand-run.png)")
    add_config_argument(p)
    p.set_defaults(func=run)


#: Where the daemon reads its config when ``--config`` is not given (the unit installs it).
SYSTEM_CONFIG = Path("/etc/scand/scand.toml")


def config_path(given: str | None, *, sim: bool) -> str | None:
    """The config to load: ``--config``, else (not --sim) the system config when it exists,
    else None (the built-in default cell)."""
    if given is not None:
        return given
    if not sim and SYSTEM_CONFIG.is_file():
        return str(SYSTEM_CONFIG)
    return None


def run(args: argparse.Namespace) -> int:
    from scand.config import ConfigError, load_config
    from scand.daemon.demo import DEFAULT_PATTERN, DEFAULT_PICTURE, DEFAULT_STEPS, demo_config
    from scand.ops.logging import configure_logging

    if not args.sim:
        for flag in ("pattern", "steps", "picture"):
            if getattr(args, flag) is not None:
                return die(f"--{flag} needs --sim", EXIT_USAGE)
    if args.steps is not None and args.steps < 1:
        return die(f"--steps: must be ≥ 1, got {args.steps}", EXIT_USAGE)
    path = config_path(args.config, sim=args.sim)
    try:
        config = demo_config(load_config(path), rate_hz=args.rate, planner=args.planner)
        check_zenoh(config, path or "scand/data/scand.toml")
    except ConfigError as exc:
        return die(str(exc), EXIT_CONFIG)
    except ValueError as exc:
        return die(str(exc), EXIT_USAGE)
    if args.sim:
        configure_logging(config.daemon.log_format, level="error")  # the summary tells
        return asyncio.run(_demo(config, args.pattern or DEFAULT_PATTERN,
                                 args.steps or DEFAULT_STEPS, args.picture or DEFAULT_PICTURE))
    configure_logging(config.daemon.log_format, background=True)  # the loop never waits on it
    return asyncio.run(_daemon(config))


def check_zenoh(config: Config, source: str) -> None:
    """Check ``[zenoh]`` as the bus will use it, before anything starts: the TLS files can be
    read and Zenoh accepts every value (access-control key expressions included). Raises
    :class:`~scand.config.ConfigError` naming ``source`` (the config file) and the key."""
    from scand.daemon.zenoh_config import build_zenoh_config, check_tls_files

    check_tls_files(config.zenoh, source=source)
    build_zenoh_config(config.zenoh, source=source)


async def _guarded(coro: Awaitable[int]) -> int:
    """Await ``coro``; map the start-up failures to exit codes."""
    from scand.config import ConfigError
    from scand.daemon.bus import BusError
    from scand.links.errors import LinkError
    from scand.planning.interface import PlannerError

    try:
        return await coro
    except PlannerError as exc:
        return die(str(exc), EXIT_USAGE)
    except ConfigError as exc:
        return die(str(exc), EXIT_CONFIG)
    except (BusError, LinkError, OSError) as exc:
        return die(str(exc), EXIT_FAILED)


def _stop_on_signals(stop: asyncio.Event) -> list[signal.Signals]:
    """SIGTERM and SIGINT set ``stop``; return the signals handled."""
    loop = asyncio.get_running_loop()
    handled: list[signal.Signals] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
            handled.append(sig)
    return handled


def _remove_signals(handled: list[signal.Signals]) -> None:
    loop = asyncio.get_running_loop()
    for sig in handled:
        loop.remove_signal_handler(sig)


async def _daemon(config: Config) -> int:
    from scand.daemon.daemon import run_daemon

    stop = asyncio.Event()
    handled = _stop_on_signals(stop)

    async def go() -> int:
        await run_daemon(config, sim=False, stop_event=stop)
        return 0

    try:
        return await _guarded(go())
    finally:
        _remove_signals(handled)


async def _demo(config: Config, pattern: str, steps: int, picture: str) -> int:
    from scand.daemon.demo import run_demo

    stop = asyncio.Event()
    handled = _stop_on_signals(stop)

    async def go() -> int:
        try:
            result = await run_demo(config, pattern=pattern, steps=steps, picture=picture,
                                    stop=stop)
        except ValueError as exc:
            return die(str(exc), EXIT_USAGE)
        return result.exit_code()

    try:
        return await _guarded(go())
    finally:
        _remove_signals(handled)
        sys.stdout.flush()
