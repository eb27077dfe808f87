"""The recording file (scand.replay.format) and the shipped recordings (scand.replay.make).

No Zenoh and no daemon here: the format round-trips every payload byte for byte, rejects bad
files naming the line, and the shipped recordings are exactly what the generator makes.
"""

from __future__ import annotations

import io
import itertools
import json
from pathlib import Path

import msgspec
import pytest

from scand.config import default_config
from scand.replay.format import (
    RecordedSample,
    Recording,
    RecordingError,
    RecordingHeader,
    decode_sample_line,
    encode_sample_line,
    read_recording,
    replay_offsets,
    write_recording,
)
from scand.replay.make import (
    EXPECTED_SUFFIX,
    RECORDINGS,
    STALL_S,
    expected_path,
    make_recordings,
    recording_name,
    recording_paths,
    write_recordings,
)
from scand.toolpath import Location, Rejection, decode_payload

DATA = Path(__file__).parent / "data" / "recordings"
JSON = "application/json"
MSGPACK = "application/msgpack"


def roundtrip(sample: RecordedSample) -> tuple[bytes, RecordedSample]:
    line = encode_sample_line(sample)
    assert line.endswith(b"\n")
    assert line.count(b"\n") == 1
    return line, decode_sample_line(line.rstrip(b"\n"))


@pytest.mark.parametrize(("encoding", "payload", "form"), [
    (JSON, b'{"seq":0,"xyz":[1.0,2.0,3.0],"ypr":[0,90,0]}', "payload"),
    (JSON, b'{"seq": 0 , "xyz":[1e0, 2.50, -0.0],"ypr":[0,90,0]}', "payload"),  # spelling kept
    (JSON, b'[{"seq":1},{"seq":2}]', "payload"),
    (JSON, b"null", "payload"),
    (JSON, b' {"seq":0}', "text"),  # a leading blank would not survive inside the line
    (JSON, b'{"seq":0}\n', "text"),
    (JSON, b'{"seq": 1, "xyz": [NaN, 0, 0]}', "text"),  # not JSON: a bare NaN
    (JSON, b'{"seq": 1, "xyz": [', "text"),  # cut short
    (JSON, b"", "text"),
    (JSON, b"\xff\xfe{", "b64"),  # not UTF-8
    (MSGPACK, msgspec.msgpack.encode({"seq": 3, "xyz": [1.0, 2.0, 3.0]}), "b64"),
    (MSGPACK, b'{"seq":0}', "b64"),  # msgpack that looks like JSON text stays bytes
    ("zenoh/bytes", b'{"seq":0}', "text"),
    ("text/plain;charset=utf-8", "é ∞".encode(), "text"),
    ("application/json;schema=x", b'{"seq":0}', "payload"),
])
def test_every_payload_comes_back_byte_for_byte(encoding: str, payload: bytes, form: str) -> None:
    sample = RecordedSample(1.25, encoding, payload)
    line, back = roundtrip(sample)
    assert back == sample
    fields = json.loads(line)
    assert form in fields
    assert set(fields) == {"t", "encoding", form}
    if form == "payload":  # the payload is the line's own JSON value, exactly those bytes
        assert payload in line


def test_delete_samples_and_times() -> None:
    line, back = roundtrip(RecordedSample(0.5, "zenoh/bytes", b"", "delete"))
    assert json.loads(line) == {"t": 0.5, "kind": "delete", "encoding": "zenoh/bytes"}
    assert back.kind == "delete"
    assert back.payload == b""
    _, back = roundtrip(RecordedSample(1.0000004, JSON, b"1"))
    assert back.t == 1.0  # microseconds
    with pytest.raises(ValueError, match="t must be"):
        encode_sample_line(RecordedSample(-1.0, JSON, b"1"))
    with pytest.raises(ValueError, match="kind"):
        encode_sample_line(RecordedSample(0.0, JSON, b"1", "post"))  # type: ignore[arg-type]


def _file(*lines: str) -> io.BytesIO:
    return io.BytesIO("".join(line + "\n" for line in lines).encode())


HEADER = '{"format":"scand-recording","version":1,"key":"scand/cell1/toolpath"}'


@pytest.mark.parametrize(("lines", "where", "reason"), [
    ((), 1, "no header"),
    (('{"format":"other","version":1,"key":"k"}',), 1, "format is 'other'"),
    (('{"format":"scand-recording","version":2,"key":"k"}',), 1, "version 2 is not supported"),
    (('{"version":1,"key":"k"}',), 1, "bad header"),
    ((HEADER, '{"t":0.0,"encoding":"application/json"}'), 2, "exactly one of payload"),
    ((HEADER, '{"t":0.0,"encoding":"x","text":"a","b64":"YQ=="}'), 2, "payload, text, b64"),
    ((HEADER, '{"t":0.0,"encoding":"x","b64":"!!"}'), 2, "not base64"),
    ((HEADER, '{"t":0.0,"kind":"delete","encoding":"x","text":"a"}'), 2, "no payload"),
    ((HEADER, '{"t":0.0,"encoding":"x","text":"a","colour":1}'), 2, "colour"),
    ((HEADER, '{"t":1.0,"encoding":"x","text":"a"}', '{"t":0.5,"encoding":"x","text":"b"}'),
     3, "goes back"),
    ((HEADER, '{"t":0.0,"encoding":"x","text":"a"}', "", '{"t":1,"encoding":"x","text":"b"}'),
     3, "blank line inside"),
    ((HEADER, '{"t":0.0,"encoding":"x","text":'), 2, "malformed JSON"),
])
def test_bad_files_name_the_line(lines: tuple[str, ...], where: int, reason: str) -> None:
    with pytest.raises(RecordingError, match=reason) as info:
        read_recording(_file(*lines))
    assert info.value.line == where
    assert str(info.value).startswith(f"<recording>:{where}: ")


def test_write_then_read_a_whole_recording(tmp_path: Path) -> None:
    header = RecordingHeader(key="scand/c/toolpath", cell="c", dt=0.05, comment="x")
    samples = [RecordedSample(0.0, JSON, b'{"seq":0}'), RecordedSample(0.05, MSGPACK, b"\x90"),
               RecordedSample(0.05, "zenoh/bytes", b"", "delete")]
    path = tmp_path / "a.rec.jsonl"
    write_recording(path, Recording(header, samples))
    first = json.loads(path.read_bytes().splitlines()[0])
    assert list(first)[:2] == ["format", "version"]  # always first, always there
    back = read_recording(path)
    assert back.header == header
    assert back.samples == samples
    assert back.duration_s == 0.05
    assert back.payload_bytes == 10
    assert read_recording(io.BytesIO(path.read_bytes() + b"\n\n")).samples == samples  # tail ok


def test_replay_offsets_divide_by_speed() -> None:
    samples = [RecordedSample(t, JSON, b"1") for t in (0.0, 0.5, 2.0)]
    assert replay_offsets(samples, 1.0) == [0.0, 0.5, 2.0]
    assert replay_offsets(samples, 10.0) == [0.0, 0.05, 0.2]
    assert replay_offsets(samples, 0.0) == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="speed"):
        replay_offsets(samples, -1.0)


# ------------------------------------------------------------------ the shipped recordings


def test_shipped_recordings_are_what_the_generator_makes(tmp_path: Path) -> None:
    """``python -m scand.replay make-recordings`` regenerates the shipped files exactly."""
    paths = write_recordings(tmp_path)
    assert [p.name for p in paths] == [f"{name}.rec.jsonl" for name in RECORDINGS]
    shipped = {p.name for p in recording_paths(DATA)}
    assert {p.name for p in paths} <= shipped  # (a recording of a real cell may join them)
    for path in paths:
        assert (DATA / path.name).read_bytes() == path.read_bytes(), path.name
        assert expected_path(DATA / path.name).is_file(), f"no expected stream for {path.name}"
        assert expected_path(path).name == recording_name(path) + EXPECTED_SUFFIX
        assert (DATA / path.name).stat().st_size < 64 * 1024  # small


def _items(sample: RecordedSample) -> list[Location | Rejection]:
    if sample.kind != "put":
        return [Rejection(None, None, "delete")]
    return decode_payload(sample.payload, sample.encoding, dt=default_config().cell.dt)


def test_recordings_carry_their_trouble() -> None:
    recs = {name: read_recording(DATA / f"{name}.rec.jsonl") for name in RECORDINGS}
    for name, made in make_recordings().items():  # the files hold the generator's samples
        assert [(s.encoding, s.payload, s.kind) for s in recs[name].samples] == [
            (s.encoding, s.payload, s.kind) for s in made.samples]
        assert [s.t for s in recs[name].samples] == pytest.approx([s.t for s in made.samples],
                                                                  abs=1e-6)
    for name, rec in recs.items():
        locations = [i for s in rec.samples for i in _items(s) if isinstance(i, Location)]
        assert locations[-1].end, name
        assert len(locations) <= 200, name
        assert rec.header.key == "scand/cell1/toolpath"
        assert rec.header.dt == 0.1

    zigzag = recs["zigzag-msgpack"]
    assert {s.encoding for s in zigzag.samples} == {MSGPACK, "zenoh/bytes"}
    rejected = [i for s in zigzag.samples for i in _items(s) if isinstance(i, Rejection)]
    assert len(rejected) == 2  # the NaN, the unsupported encoding (the repeat is valid alone)

    stall = recs["cylindrical-stall-burst"]
    good = [s for s in stall.samples if any(isinstance(i, Location) for i in _items(s))]
    longest = max(b.t - a.t for a, b in itertools.pairwise(good))
    assert longest == pytest.approx(STALL_S)
    assert longest > default_config().daemon.stall_timeout_s  # a stall for the daemon
    gaps = [b.t - a.t for a, b in zip(stall.samples, stall.samples[1:], strict=False)]
    assert max(gaps) < STALL_S  # a malformed sample and a DELETE arrive during the stall
    burst_t = max(s.t for s in stall.samples if len(_items(s)) > 1)
    at_burst = [i for s in stall.samples if s.t == burst_t for i in _items(s)]
    assert sum(isinstance(i, Location) for i in at_burst) == 70  # many locations at once
    kinds = {s.kind for s in stall.samples}
    assert kinds == {"put", "delete"}
    assert any(s.payload.startswith(b'{"seq": 60, "xyz": [NaN') for s in stall.samples)
