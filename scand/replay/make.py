"""The shipped recordings (``tests/data/recordings/``), made from the built-in scan patterns.

Each is what a ``{prefix}/toolpath`` subscriber would have recorded from a scan-path generator
publishing a built-in pattern (:func:`scand.patterns.builtin_paths`) with the default cell's
Δt, ``LEAD`` locations ahead (as the demo's generator does), with some trouble added:

- ``spherical``: the meridians, 120 locations as JSON (``xyz`` + ``ypr``), one per sample;
- ``zigzag-msgpack``: the zigzag (the table has to turn: delayed moves), 100 locations as
  msgpack, with a location carrying a NaN (its slot is not measured), a repeated seq, and a
  sample with an unsupported encoding (``zenoh/bytes``) before the good one;
- ``cylindrical-stall-burst``: the helix, 160 locations as JSON: 60, then nothing for
  ``STALL_S`` s (longer than the default ``daemon.stall_timeout_s``, 1 s, plus the ticks the
  daemon is behind the stream after its first delayed move), then a burst of 60 locations in
  one array sample and 10 single samples at the same instant, then the rest; a malformed
  JSON sample (a bare NaN) and a DELETE sample arrive during the stall.

:func:`make_recordings` builds them; ``python -m scand.replay make-recordings [DIR]`` writes
them (and ``--expected`` their expected command streams, see :mod:`scand.replay.__main__`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from scand.config import Config, default_config
from scand.patterns import builtin_paths, to_locations
from scand.replay.format import (
    RecordedSample,
    Recording,
    RecordingHeader,
    read_recording,
    write_recording,
)
from scand.toolpath import Location, encode_location, encode_payload

if TYPE_CHECKING:
    from scand.replay.harness import DaemonReplay

__all__ = [
    "EXPECTED_SUFFIX",
    "LEAD",
    "RECORDINGS",
    "RECORDING_SUFFIX",
    "STALL_S",
    "command_stream",
    "expected_path",
    "make_recordings",
    "recording_name",
    "recording_paths",
    "write_expected",
    "write_recordings",
]

LEAD = 3  # locations published ahead of the schedule (the demo generator's lead)
STALL_S = 5.0  # s, the pause of cylindrical-stall-burst (> the default stall_timeout_s, 1 s)

_JSON = "application/json"
_MSGPACK = "application/msgpack"


def _times(n: int, dt: float, lead: int = LEAD) -> list[float]:
    """When location i is published: ``(i − lead)·dt`` s, the first ``lead + 1`` at 0."""
    return [max(0, i - lead) * dt for i in range(n)]


def _locations(config: Config, pattern: str, steps: int) -> list[Location]:
    dt = config.cell.dt
    poses = builtin_paths(dt, steps)[pattern]
    return to_locations(poses, path_id=f"rec-{pattern}", form="ypr")


def _header(config: Config, comment: str) -> RecordingHeader:
    return RecordingHeader(key=f"{config.key_prefix}/toolpath", cell=config.cell.id,
                           dt=config.cell.dt, comment=comment)


def _spherical(config: Config) -> Recording:
    dt = config.cell.dt
    locs = _locations(config, "spherical", 120)
    samples = [RecordedSample(t, _JSON, encode_location(loc))
               for t, loc in zip(_times(len(locs), dt), locs, strict=True)]
    return Recording(_header(config, "built-in spherical pattern, 120 locations, JSON, "
                                     f"{LEAD} ahead; made by scand.replay.make"), samples)


def _zigzag_msgpack(config: Config) -> Recording:
    dt = config.cell.dt
    locs = _locations(config, "zigzag", 100)
    times = _times(len(locs), dt)
    samples: list[RecordedSample] = []
    for i, (t, loc) in enumerate(zip(times, locs, strict=True)):
        if i == 30:  # a NaN in the position: rejected, its slot kept as not measured
            assert loc.xyz is not None
            bad = Location(seq=loc.seq, xyz=[math.nan, *loc.xyz[1:]], ypr=loc.ypr, path=loc.path)
            samples.append(RecordedSample(t, _MSGPACK, encode_location(bad, "msgpack")))
            continue
        if i == 50:  # first with an encoding scand does not read, then as it should be
            samples.append(RecordedSample(t, "zenoh/bytes", encode_location(loc, "msgpack")))
        samples.append(RecordedSample(t, _MSGPACK, encode_location(loc, "msgpack")))
        if i == 31:  # seq 31 again: rejected as a repeat
            samples.append(RecordedSample(t, _MSGPACK, encode_location(loc, "msgpack")))
    return Recording(_header(config, "built-in zigzag pattern, 100 locations, msgpack, "
                                     f"{LEAD} ahead; seq 30 carries a NaN, seq 31 repeats, "
                                     "seq 50 first as zenoh/bytes; made by scand.replay.make"),
                     samples)


def _cylindrical_stall_burst(config: Config) -> Recording:
    dt = config.cell.dt
    locs = _locations(config, "cylindrical", 160)
    samples: list[RecordedSample] = []
    times = _times(60, dt)
    samples += [RecordedSample(t, _JSON, encode_location(loc))
                for t, loc in zip(times, locs[:60], strict=True)]
    t_stall = times[-1]
    samples.append(RecordedSample(t_stall + 0.5, _JSON,
                                  b'{"seq": 60, "xyz": [NaN, 0.0, 0.0], "ypr": [0, 90, 0]}'))
    samples.append(RecordedSample(t_stall + 1.0, "zenoh/bytes", b"", "delete"))
    t_burst = t_stall + STALL_S
    samples.append(RecordedSample(t_burst, _JSON, encode_payload(locs[60:120])))
    samples += [RecordedSample(t_burst, _JSON, encode_location(loc)) for loc in locs[120:130]]
    samples += [RecordedSample(t_burst + (k + 1) * dt, _JSON, encode_location(loc))
                for k, loc in enumerate(locs[130:])]
    return Recording(_header(config, "built-in cylindrical pattern, 160 locations, JSON: 60, a "
                                     f"{STALL_S:g} s stall (a malformed sample and a DELETE in "
                                     "it), a burst of 70 (one array of 60, 10 singles), the "
                                     "rest; made by scand.replay.make"), samples)


RECORDINGS: dict[str, Callable[[Config], Recording]] = {
    "spherical": _spherical,
    "zigzag-msgpack": _zigzag_msgpack,
    "cylindrical-stall-burst": _cylindrical_stall_burst,
}
"""The shipped recordings by name (the file is ``<name>.rec.jsonl``)."""


def make_recordings(config: Config | None = None) -> dict[str, Recording]:
    """Every shipped recording, built for ``config`` (default: the built-in cell)."""
    config = config if config is not None else default_config()
    return {name: make(config) for name, make in RECORDINGS.items()}


RECORDING_SUFFIX = ".rec.jsonl"
"""A recording file's name ends so: ``<name>.rec.jsonl``."""

EXPECTED_SUFFIX = ".expected.jsonl"
"""Its expected command stream lies beside it: ``<name>.expected.jsonl``."""


def recording_name(path: str | os.PathLike[str]) -> str:
    """``<name>`` of ``<dir>/<name>.rec.jsonl``."""
    base = Path(path).name
    return base[: -len(RECORDING_SUFFIX)] if base.endswith(RECORDING_SUFFIX) else Path(base).stem


def expected_path(path: str | os.PathLike[str]) -> Path:
    """Where the expected command stream of recording ``path`` lies."""
    return Path(path).with_name(recording_name(path) + EXPECTED_SUFFIX)


def recording_paths(directory: str | os.PathLike[str]) -> list[Path]:
    """Every ``*.rec.jsonl`` in ``directory``, sorted by name."""
    return sorted(Path(directory).glob("*" + RECORDING_SUFFIX))


def write_recordings(directory: str | os.PathLike[str],
                     config: Config | None = None) -> list[Path]:
    """Write every shipped recording into ``directory`` (created if missing); their paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, recording in make_recordings(config).items():
        path = out / (name + RECORDING_SUFFIX)
        write_recording(path, recording)
        paths.append(path)
    return paths


async def command_stream(path: str | os.PathLike[str],
                         config: Config | None = None) -> DaemonReplay:
    """Replay recording ``path`` through the daemon of ``config`` (default: the built-in
    cell, on a free loopback port) on virtual time: its command stream."""
    from scand.replay.harness import replay_config, replay_through_daemon

    recording = read_recording(path)
    return await replay_through_daemon(replay_config(config), recording,
                                       name=recording_name(path))


async def write_expected(path: str | os.PathLike[str], config: Config | None = None) -> Path:
    """Replay recording ``path`` through the daemon and write its expected command stream
    beside it. Raises ``ValueError`` when the records and the simulators disagree."""
    replay = await command_stream(path, config)
    if replay.mismatches:
        raise ValueError(f"{path}: the records and the simulators disagree: "
                         + "; ".join(replay.mismatches[:5]))
    target = expected_path(path)
    target.write_text(replay.text(), encoding="utf-8")
    return target
