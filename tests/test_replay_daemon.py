"""Recorded streams replayed through the real daemon on virtual time (scand.replay.harness).

Each recording in tests/data/recordings/ (``*.rec.jsonl``) goes through ``run_daemon`` with
the three simulators, a real Zenoh session feeding it and the planner waited for on every
tick. The command stream — what the table, the robot and the probe received, tick by tick,
and the events — must be byte-identical on two runs and equal to the stored
``*.expected.jsonl``. After a change meant to change the daemon's commands, regenerate the
expected streams and review the diff::

    SCAND_UPDATE_EXPECTED=1 python3 -m pytest -q tests/test_replay_daemon.py
    # or: python -m scand.replay expected
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import pytest

from scand.config import default_config
from scand.patterns import generate, to_locations
from scand.replay.format import RecordedSample, Recording, RecordingHeader, read_recording
from scand.replay.harness import STREAM_FORMAT, replay_config, replay_through_daemon
from scand.replay.make import (
    RECORDINGS,
    command_stream,
    expected_path,
    recording_name,
    recording_paths,
)
from scand.toolpath import Location, decode_payload, encode_location

pytestmark = pytest.mark.usefixtures("no_leaked_tasks")

DATA = Path(__file__).parent / "data" / "recordings"
UPDATE = os.environ.get("SCAND_UPDATE_EXPECTED", "") not in ("", "0")


def _lines(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines()]


def _first_difference(got: str, want: str) -> str:
    a, b = got.splitlines(), want.splitlines()
    for i, (x, y) in enumerate(zip(a, b, strict=False), start=1):
        if x != y:
            return f"line {i} differs:\n  got  {x}\n  want {y}"
    return f"got {len(a)} lines, want {len(b)}"


NAMES = [recording_name(p) for p in recording_paths(DATA)]


def test_the_shipped_recordings_are_all_here() -> None:
    assert set(RECORDINGS) <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
async def test_a_recording_gives_the_same_commands_on_every_run(name: str) -> None:
    path = DATA / f"{name}.rec.jsonl"
    recording = read_recording(path)
    first = await command_stream(path)
    second = await command_stream(path)

    assert first.mismatches == []
    assert second.mismatches == []
    assert first.delivered == second.delivered == len(recording.samples)
    assert first.text() == second.text(), _first_difference(second.text(), first.text())

    expected = expected_path(path)
    if UPDATE:
        expected.write_text(first.text(), encoding="utf-8")
    assert first.text() == expected.read_text(encoding="utf-8"), (
        f"{name}: the command stream differs from {expected.name} "
        f"({_first_difference(first.text(), expected.read_text(encoding='utf-8'))}); if the "
        "change is meant, regenerate with SCAND_UPDATE_EXPECTED=1 and review the diff")

    lines = _lines(first.text())
    header, ticks = lines[0], [x for x in lines if "tick" in x and "event" not in x]
    events = [x["event"] for x in lines if "event" in x]
    assert header == {"format": STREAM_FORMAT, "version": 1, "recording": name,
                      "planner": default_config().daemon.planner, "dt": 0.1}
    assert [x["tick"] for x in ticks] == list(range(1, len(ticks) + 1))  # every tick, in order
    n = sum(isinstance(i, Location) and not i.end for s in recording.samples
            if s.kind == "put" for i in decode_payload(s.payload, s.encoding)) + 1
    s = first.summary
    assert s.path_done
    assert events.count("path_done") == 1
    assert s.measured + s.not_measured == n  # every location measured or reported
    assert s.measured == len(first.sent.probe) == s.probe_count  # each pulse reached the probe
    assert sorted(x["seq"] for x in ticks if x["seq"] is not None) == [
        seq for seq, _ in first.sent.probe]
    w_max, a_max = 30.0, 20.0  # deg/s, deg/s²: the default cell's limits
    assert all(abs(x["omega"]) <= w_max + 1e-9 and abs(x["alpha"]) <= a_max + 1e-6
               for x in ticks)
    assert ticks[-1]["omega"] == 0.0  # at rest at the end
    if name == "zigzag-msgpack":
        assert events.count("rejected") == 3  # the NaN, the repeat, the unsupported encoding
        assert "delay" in events
    if name == "cylindrical-stall-burst":
        assert events.count("stalled") == 1  # the pause was longer than stall_timeout_s
        assert events.count("rejected") == 2  # the malformed sample, the DELETE
        stalled = next(x for x in lines if x.get("event") == "stalled")
        resting = [x for x in ticks if x["tick"] >= stalled["tick"] and x["seq"] is None]
        assert resting
        assert resting[0]["tick"] == stalled["tick"]


async def test_samples_enter_at_the_tick_their_recorded_time_falls_in() -> None:
    """A slow generator (one location every 0.25 s, Δt 0.1 s): each location is measured no
    earlier than the tick after its recorded arrival, and the path starts at the tick of
    the first sample."""
    config = replay_config()
    dt = config.cell.dt
    locs = to_locations(generate("hold", steps=12, yaw=40.0), path_id="slow")
    times = [0.25 * i for i in range(len(locs))]
    recording = Recording(RecordingHeader(key=f"{config.key_prefix}/toolpath"),
                          [RecordedSample(t, "application/json", encode_location(loc))
                           for t, loc in zip(times, locs, strict=True)])
    lead = 2
    replay = await replay_through_daemon(config, recording, name="slow", lead_ticks=lead)
    assert replay.mismatches == []
    arrival = {loc.seq: 1 + lead + math.ceil(t / dt - 1e-9)  # the tick it is planned in
               for t, loc in zip(times, locs, strict=True)}
    measured = {r["seq"]: r["tick"] for r in replay.records if r["seq"] is not None}
    assert sorted(measured) == list(range(len(locs)))
    for seq, tick in measured.items():
        assert tick >= arrival[seq], (seq, tick, arrival[seq])
    starts = [e for e in replay.events if e["kind"] == "path_start"]
    assert [e["tick"] for e in starts] == [arrival[0]]
    # the daemon waits for the stream: most locations are measured right at their tick
    assert sum(measured[s] == arrival[s] for s in measured) >= len(locs) // 2


def test_the_regeneration_command_writes_the_same_expected_stream(tmp_path: Path) -> None:
    """``python -m scand.replay expected DIR NAME`` (what a maintainer runs after a meant
    change) writes exactly the stored stream for an unchanged daemon."""
    from scand.replay.__main__ import main

    name = "zigzag-msgpack"
    (tmp_path / f"{name}.rec.jsonl").write_bytes((DATA / f"{name}.rec.jsonl").read_bytes())
    assert main(["expected", str(tmp_path), name]) == 0
    assert (tmp_path / f"{name}.expected.jsonl").read_bytes() == (
        DATA / f"{name}.expected.jsonl").read_bytes()
    assert main(["expected", str(tmp_path), "nothing-here"]) == 2
