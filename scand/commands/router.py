"""``scand router``: a Zenoh router for a plant network with many cells.

``scand router [--listen ENDPOINT]… [--connect ENDPOINT]… [--config FILE.json5]`` runs a
Zenoh router (:mod:`scand.daemon.router`: a session of eclipse-zenoh in mode ``router``; no
``zenohd`` binary needed) until SIGTERM or SIGINT. The daemons of the cells connect to it in
client mode, each under its own key prefix ``scand/<cell>``. It listens on
``tcp/127.0.0.1:7447`` unless ``--listen`` (repeatable) or the file says otherwise, with
scouting off. Logs (structlog, ``--log-format``) say where it listens and which nodes come
and go. Exit codes: 0 stopped by a signal, 1 the router did not open (a port in use), 2 bad
usage, 78 a bad endpoint or config file.
"""

from __future__ import annotations

import argparse
import asyncio
from typing import TYPE_CHECKING

from scand.commands.common import EXIT_CONFIG, die

if TYPE_CHECKING:
    import zenoh

#: Exit codes.
EXIT_FAILED = 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router", help="run a Zenoh router for several cells on one network",
        description="Run a Zenoh router (eclipse-zenoh's router mode, in this process) until "
                    "SIGTERM or SIGINT. The daemons of a plant's cells connect to it in client "
                    "mode, and scan-path generators, CAM stations and monitors reach every "
                    "cell's keys (scand/<cell>/…) through it. See docs/deployment.md.")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint proto/address to accept connections on, repeatable "
                        "(default: the --config file's, else tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint of another router to connect to, repeatable (default none)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 config to start from (TLS, access control …); mode is "
                        "always router, and --listen / --connect replace its endpoints")
    p.add_argument("--log-format", choices=("auto", "json", "console"), default="auto",
                   help="log lines as JSON or for a console (default auto: JSON unless on a "
                        "terminal)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from scand.config import ConfigError
    from scand.daemon.router import router_config
    from scand.ops.logging import configure_logging

    try:
        config = router_config(args.listen, connect=args.connect, config_file=args.config)
    except ConfigError as exc:
        return die(str(exc), EXIT_CONFIG)
    configure_logging(args.log_format)
    return asyncio.run(_serve(config))


async def _serve(config: zenoh.Config) -> int:
    from scand.commands.run import _remove_signals, _stop_on_signals
    from scand.daemon.router import RouterError, serve_router

    stop = asyncio.Event()
    handled = _stop_on_signals(stop)
    try:
        await serve_router(config, stop)
    except RouterError as exc:
        return die(str(exc), EXIT_FAILED)
    finally:
        _remove_signals(handled)
    return 0
