"""``scand replay FILE``: publish a recording back to a cell's ``{prefix}/toolpath``.

``scand replay run.rec.jsonl [--speed F | --burst] [--wait S] [--config PATH]
[--connect EP]… [--listen EP]… [--mode M] [--prefix P]`` waits for a subscriber of
``{prefix}/toolpath`` (a daemon; ``--wait`` seconds at most, 0: not at all), then publishes
every recorded sample with its own Zenoh encoding and payload bytes, at its recorded time
divided by ``--speed`` (default 1: real time; 0 or ``--burst``: as fast as possible, in
order), and prints one line saying what it sent and how close to the schedule. The key's
prefix is ``--prefix``, else the config's (the recording's own key is in its header, for
information). Exit codes: 0 sent, 1 the file is bad, Zenoh failed or no subscriber came,
2 bad usage, 78 configuration error.
"""

from __future__ import annotations

import argparse
import asyncio
import math
from typing import TYPE_CHECKING

from scand.commands.common import EXIT_CONFIG, add_config_argument, die
from scand.commands.record import add_zenoh_arguments, stop_on_signals

if TYPE_CHECKING:
    from scand.config import Config
    from scand.replay.format import Recording

EXIT_FAILED = 1
EXIT_USAGE = 2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="publish a recording (scand record) back to a cell's toolpath key",
        description="Publish a recording's samples to {prefix}/toolpath over Zenoh with their "
                    "recorded timing (or faster: --speed; or as fast as possible: --burst), "
                    "each with its own encoding and payload bytes (docs/replay.md).")
    p.add_argument("file", metavar="FILE", help="the recording (scand record's output)")
    p.add_argument("--speed", type=float, default=1.0, metavar="FACTOR",
                   help="time factor: 2 replays twice as fast; 0: as fast as possible "
                        "(default 1, the recorded timing)")
    p.add_argument("--burst", action="store_true", help="as fast as possible (--speed 0)")
    p.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="wait this long at most for a subscriber before the first sample "
                        "(default 10 s; 0: do not wait)")
    add_zenoh_arguments(p)
    add_config_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from scand.config import ConfigError, load_config
    from scand.ops.logging import configure_logging
    from scand.replay.format import RecordingError, read_recording

    speed = 0.0 if args.burst else args.speed
    if not (math.isfinite(speed) and speed >= 0):
        return die(f"replay: --speed must be a factor ≥ 0, got {args.speed:g}", EXIT_USAGE)
    if not (math.isfinite(args.wait) and args.wait >= 0):
        return die(f"replay: --wait must be a number of seconds ≥ 0, got {args.wait:g}",
                   EXIT_USAGE)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return die(str(exc), EXIT_CONFIG)
    try:
        recording = read_recording(args.file)
    except RecordingError as exc:
        return die(f"replay: {exc}", EXIT_FAILED)
    except OSError as exc:
        return die(f"replay: cannot read {args.file}: {exc.strerror or exc}", EXIT_FAILED)
    configure_logging(config.daemon.log_format, level="warning")
    return asyncio.run(_replay(args, config, recording, speed))


async def _replay(args: argparse.Namespace, config: Config, recording: Recording,
                  speed: float) -> int:
    import zenoh

    from scand.config import ConfigError
    from scand.replay.live import replay_stream, session_config

    key = f"{args.prefix or config.key_prefix}/toolpath"
    zcfg = session_config(config.zenoh, connect=args.connect, listen=args.listen,
                          mode=args.mode)
    stop = asyncio.Event()
    with stop_on_signals(stop):
        task = asyncio.ensure_future(replay_stream(recording, zcfg, key, speed=speed,
                                                   wait_s=args.wait))
        stopper = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait([task, stopper], return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
            if not task.done():
                task.cancel()
        try:
            report = await task
        except asyncio.CancelledError:
            return die("replay: stopped by a signal", EXIT_FAILED)
        except TimeoutError as exc:
            return die(f"replay: {exc}", EXIT_FAILED)
        except ConfigError as exc:
            return die(str(exc), EXIT_CONFIG)
        except (zenoh.ZError, OSError) as exc:
            return die(f"replay: {exc}", EXIT_FAILED)
    print(f"scand replay: {report.line()}", flush=True)
    return 0
