"""``scand record``: record a cell's ``{prefix}/toolpath`` stream, with its timing, to a file.

``scand record -o run.rec.jsonl [--config PATH] [--connect EP]… [--listen EP]… [--mode M]
[--prefix P] [--duration S] [--until-end] [--count N] [--comment TEXT]`` subscribes to
``{prefix}/toolpath`` and writes every sample it receives — good or bad, exactly as it came —
as a recording (docs/replay.md) until SIGINT or SIGTERM, ``--duration`` seconds, ``--count``
samples, or (``--until-end``) a path's ``end`` location. By default its Zenoh session is a
peer that connects to where the config's daemon listens; ``--connect`` and ``--listen`` put
it elsewhere. A line on stderr says when it is subscribed, another what it recorded.
Exit codes: 0 done, 1 Zenoh or the file failed, 2 bad usage, 78 configuration error.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime
import math
import signal
import sys
from collections.abc import Iterator
from typing import IO, TYPE_CHECKING

from scand.commands.common import EXIT_CONFIG, add_config_argument, die

if TYPE_CHECKING:
    from scand.config import Config

EXIT_FAILED = 1
EXIT_USAGE = 2


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    """``--connect``, ``--listen``, ``--mode`` and ``--prefix`` (shared with ``scand replay``)."""
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                        "default: where the config's daemon listens)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on instead (repeatable; then connect "
                        "nowhere unless --connect is given)")
    p.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh session mode (default peer)")
    p.add_argument("--prefix", default=None, metavar="PREFIX",
                   help="key prefix (default: the config's, scand/<cell id>)")


@contextlib.contextmanager
def stop_on_signals(stop: asyncio.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` while inside (on the running event loop)."""
    loop = asyncio.get_running_loop()
    handled: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
            handled.append(sig)
    try:
        yield
    finally:
        for sig in handled:
            loop.remove_signal_handler(sig)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record", help="record a cell's toolpath stream with its timing (for scand replay)",
        description="Subscribe to {prefix}/toolpath over Zenoh and write every sample, as it "
                    "came and when it came, to a recording file (JSON Lines, docs/replay.md), "
                    "until SIGINT/SIGTERM, --duration, --count or --until-end.")
    p.add_argument("-o", "--output", default="-", metavar="FILE",
                   help="the recording file (default: stdout)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this many seconds")
    p.add_argument("--count", type=int, default=None, metavar="N",
                   help="stop after this many samples")
    p.add_argument("--until-end", action="store_true",
                   help="stop after a sample holding a path's end location (end: true)")
    p.add_argument("--comment", default=None, metavar="TEXT",
                   help="free text for the recording's header")
    add_zenoh_arguments(p)
    add_config_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from scand.config import ConfigError, load_config
    from scand.ops.logging import configure_logging

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        return die(f"record: --duration must be a positive number of seconds, got "
                   f"{args.duration:g}", EXIT_USAGE)
    if args.count is not None and args.count < 1:
        return die(f"record: --count must be ≥ 1, got {args.count}", EXIT_USAGE)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return die(str(exc), EXIT_CONFIG)
    configure_logging(config.daemon.log_format, level="warning")
    try:
        out: IO[bytes] = (sys.stdout.buffer if args.output == "-"
                          else open(args.output, "wb"))  # noqa: SIM115
    except OSError as exc:
        return die(f"record: cannot write {args.output}: {exc.strerror or exc}", EXIT_FAILED)
    try:
        return asyncio.run(_record(args, config, out))
    finally:
        if out is not sys.stdout.buffer:
            out.close()


async def _record(args: argparse.Namespace, config: Config, out: IO[bytes]) -> int:
    import zenoh

    from scand.config import ConfigError
    from scand.replay.format import RecordingHeader
    from scand.replay.live import record_stream, session_config

    prefix = args.prefix or config.key_prefix
    key = f"{prefix}/toolpath"
    zcfg = session_config(config.zenoh, connect=args.connect, listen=args.listen,
                          mode=args.mode)
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    header = RecordingHeader(key=key, cell=config.cell.id, dt=config.cell.dt, started=started,
                             comment=args.comment)
    where = ", ".join([*(f"listen {e}" for e in zcfg.listen),
                       *(f"connect {e}" for e in zcfg.connect)]) or "nowhere"
    name = "stdout" if args.output == "-" else args.output

    def ready() -> None:
        print(f"scand record: recording {key} ({zcfg.mode}, {where}) to {name}",
              file=sys.stderr, flush=True)

    stop = asyncio.Event()
    try:
        with stop_on_signals(stop):
            report = await record_stream(zcfg, key, out, header, stop=stop,
                                         duration_s=args.duration, until_end=args.until_end,
                                         max_samples=args.count, dt=config.cell.dt,
                                         on_ready=ready)
    except ConfigError as exc:
        return die(str(exc), EXIT_CONFIG)
    except (zenoh.ZError, OSError) as exc:
        return die(f"record: {exc}", EXIT_FAILED)
    print(f"scand record: {report.line()}", file=sys.stderr, flush=True)
    return 0
