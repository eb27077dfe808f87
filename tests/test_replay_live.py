"""Recording and replaying over real Zenoh, in real time (scand.replay.live, scand record,
scand replay): sessions on loopback, free ports, short streams.

The recorder keeps every sample's encoding and bytes and its arrival time; a replay at
``--speed 10`` puts the same bytes out at a tenth of the recorded times.
"""

from __future__ import annotations

import asyncio
import io
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh

from scand.cli import main
from scand.config import ZenohConfig
from scand.daemon.zenoh_config import free_loopback_port as free_port
from scand.patterns import generate, to_locations
from scand.replay.format import (
    RecordedSample,
    Recording,
    RecordingHeader,
    read_recording,
    write_recording,
)
from scand.replay.live import (
    in_thread,
    matching,
    open_session,
    record_stream,
    replay_stream,
    session_config,
)
from scand.toolpath import encode_location

pytestmark = pytest.mark.usefixtures("no_leaked_tasks")

KEY = "scand/replaytest/toolpath"
WAIT_S = 20.0  # s, longest any step may take before the test fails
JSON, MSGPACK = "application/json", "application/msgpack"


def stream() -> list[RecordedSample]:
    """A short stream, 1.2 s: locations as JSON and msgpack, bad samples, a DELETE, a pause."""
    locs = to_locations(generate("hold", steps=12, yaw=40.0), path_id="live")
    times = [0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.7, 0.75, 0.8, 0.9, 1.0, 1.2]
    out = [RecordedSample(t, JSON if i % 3 else MSGPACK,
                          encode_location(loc, "json" if i % 3 else "msgpack"))
           for i, (t, loc) in enumerate(zip(times, locs, strict=True))]
    out.insert(3, RecordedSample(0.15, JSON, b'{"seq": 3, "xyz": [NaN, 0, 0]}'))
    out.insert(5, RecordedSample(0.2, "zenoh/bytes", b"\x00\xffnot a location"))
    out.insert(8, RecordedSample(0.7, "zenoh/bytes", b"", "delete"))
    return out


def same_bytes(got: list[RecordedSample], want: list[RecordedSample]) -> None:
    assert [(s.kind, s.encoding, s.payload) for s in got] == [
        (s.kind, s.encoding, s.payload) for s in want]


class Listener:
    """A subscriber of a second session: (perf_counter, sample) of every sample."""

    def __init__(self) -> None:
        self.got: list[tuple[float, RecordedSample]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        delete = sample.kind == zenoh.SampleKind.DELETE
        item = RecordedSample(0.0, str(sample.encoding),
                              b"" if delete else sample.payload.to_bytes(),
                              "delete" if delete else "put")
        with self.lock:
            self.got.append((now, item))

    def count(self) -> int:
        with self.lock:
            return len(self.got)


async def wait_for(cond: object, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.005)


async def test_record_then_replay_faster_keeps_bytes_and_timing() -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    samples = stream()
    # 1. record a stream published on its schedule by another session
    ready = asyncio.Event()
    out = io.BytesIO()
    header = RecordingHeader(key=KEY, cell="replaytest", dt=0.1)
    recorder = asyncio.create_task(record_stream(
        session_config(ZenohConfig(), listen=[endpoint]), KEY, out, header,
        max_samples=len(samples), on_ready=ready.set))
    await asyncio.wait_for(ready.wait(), WAIT_S)
    session = await in_thread(open_session, session_config(ZenohConfig(), connect=[endpoint]))
    try:
        pub = session.declare_publisher(KEY)
        await wait_for(lambda: matching(pub), "the recorder to subscribe")
        put_at: list[float] = []
        t0 = time.perf_counter()
        for s in samples:
            await asyncio.sleep(max(0.0, t0 + s.t - time.perf_counter()))
            put_at.append(time.perf_counter() - t0)
            if s.kind == "delete":
                pub.delete()
            else:
                pub.put(s.payload, encoding=zenoh.Encoding(s.encoding))
        report = await asyncio.wait_for(recorder, WAIT_S)
        pub.undeclare()
    finally:
        await in_thread(session.close)
    assert report.stopped_by == "count"
    assert report.samples == len(samples)
    recording = read_recording(io.BytesIO(out.getvalue()))
    assert recording.header == header
    same_bytes(recording.samples, samples)  # bad ones too, exactly as they came
    for s, sent in zip(recording.samples, put_at, strict=True):
        assert s.t == pytest.approx(sent - put_at[0], abs=0.03)
    assert recording.duration_s == pytest.approx(1.2, abs=0.03)

    # 2. replay it ten times faster to a subscriber
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    listener = Listener()
    other = await in_thread(open_session, session_config(ZenohConfig(), listen=[endpoint]))
    try:
        sub = other.declare_subscriber(KEY, listener)
        sent = await replay_stream(recording, session_config(ZenohConfig(), connect=[endpoint]),
                                   KEY, speed=10.0, wait_s=WAIT_S)
        await wait_for(lambda: listener.count() >= len(samples), "the replayed samples")
        sub.undeclare()
    finally:
        await in_thread(other.close)
    assert sent.samples == len(samples)
    assert sent.speed == 10.0
    got = [item for _, item in listener.got]
    same_bytes(got, recording.samples)
    arrivals = [t - listener.got[0][0] for t, _ in listener.got]
    for arrived, s in zip(arrivals, recording.samples, strict=True):
        assert arrived == pytest.approx(s.t / 10.0, abs=0.03)
    ratio = arrivals[-1] / recording.duration_s
    assert 0.07 < ratio < 0.13, ratio  # ten times faster, not real time, not a burst


async def test_record_stops_after_its_duration_and_on_stop() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zcfg = session_config(ZenohConfig(), listen=[endpoint])
    out = io.BytesIO()
    t0 = time.monotonic()
    report = await record_stream(zcfg, KEY, out, RecordingHeader(key=KEY), duration_s=0.3)
    assert report.stopped_by == "duration"
    assert report.samples == 0
    assert 0.3 <= time.monotonic() - t0 < 5.0
    assert read_recording(io.BytesIO(out.getvalue())).samples == []
    stop = asyncio.Event()
    task = asyncio.create_task(record_stream(zcfg, KEY, io.BytesIO(), RecordingHeader(key=KEY),
                                             stop=stop, on_ready=stop.set))
    assert (await asyncio.wait_for(task, WAIT_S)).stopped_by == "stop"


async def test_scand_record_and_scand_replay_round_trip(tmp_path: Path) -> None:
    """The two commands as processes: ``scand record --until-end`` listening, ``scand replay
    --speed 10`` connecting to it; the file that comes out holds the same samples at a tenth
    of the times."""
    dt = 0.1
    locs = to_locations(generate("hold", steps=15, yaw=40.0), path_id="cli")
    samples = [RecordedSample(i * dt, JSON, encode_location(loc)) for i, loc in enumerate(locs)]
    samples.insert(5, RecordedSample(0.45, MSGPACK, msgspec.msgpack.encode({"seq": "x"})))
    source = tmp_path / "source.rec.jsonl"
    write_recording(source, Recording(RecordingHeader(key=KEY), samples))
    target = tmp_path / "copy.rec.jsonl"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cli = [sys.executable, "-m", "scand.cli"]
    record = await asyncio.create_subprocess_exec(
        *cli, "record", "-o", str(target), "--until-end", "--listen", endpoint,
        "--prefix", "scand/replaytest", "--comment", "round trip",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    replay = None
    try:
        assert record.stderr is not None
        line = await asyncio.wait_for(record.stderr.readline(), WAIT_S)
        assert b"recording scand/replaytest/toolpath" in line, line
        replay = await asyncio.create_subprocess_exec(
            *cli, "replay", str(source), "--speed", "10", "--connect", endpoint,
            "--prefix", "scand/replaytest", stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE)
        replay_out, replay_err = await asyncio.wait_for(replay.communicate(), WAIT_S)
        assert replay.returncode == 0, replay_err
        _record_out, record_err = await asyncio.wait_for(record.communicate(), WAIT_S)
        assert record.returncode == 0, record_err
    finally:
        for proc in (record, replay):
            if proc is not None and proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert f"replayed {len(samples)} samples".encode() in replay_out, replay_out
    assert b"stopped by a path's end location" in record_err, record_err
    copy = read_recording(target)
    assert copy.header.key == KEY
    assert copy.header.comment == "round trip"
    assert copy.header.started is not None
    assert copy.header.dt == 0.1
    same_bytes(copy.samples, samples)
    for got, want in zip(copy.samples, samples, strict=True):
        assert got.t == pytest.approx(want.t / 10.0, abs=0.03)


def test_command_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.rec.jsonl"
    bad.write_text('{"format":"scand-recording","version":1,"key":"k"}\n{"t":-1}\n')
    assert main(["replay", str(bad)]) == 1
    assert f"{bad}:2: t must be" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "none.rec.jsonl")]) == 1
    assert "cannot read" in capsys.readouterr().err
    assert main(["replay", str(bad), "--speed", "-1"]) == 2
    assert "--speed" in capsys.readouterr().err
    assert main(["record", "--duration", "0"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert main(["record", "--count", "0"]) == 2
    good = tmp_path / "good.rec.jsonl"
    write_recording(good, Recording(RecordingHeader(key=KEY),
                                    [RecordedSample(0.0, JSON, b'{"seq":0}')]))
    nobody = f"tcp/127.0.0.1:{free_port()}"
    assert main(["replay", str(good), "--connect", nobody, "--wait", "0.2", "--burst"]) == 1
    assert "no subscriber" in capsys.readouterr().err
