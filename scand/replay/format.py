"""The recording file: a toolpath stream with its timing, as JSON Lines (docs/replay.md).

A recording holds what a ``{prefix}/toolpath`` subscriber received, sample by sample, exactly
as it came: the Zenoh encoding, the payload bytes (good or bad), and when it arrived. The first
line is a header, every other line one sample::

    {"format":"scand-recording","version":1,"key":"scand/cell1/toolpath","cell":"cell1","dt":0.1}
    {"t":0.0,"encoding":"application/json","payload":{"seq":0,"xyz":[1.0,2.0,3.0],"ypr":[0,90,0]}}
    {"t":0.1,"encoding":"application/msgpack","b64":"haNzZXEB..."}
    {"t":0.2,"encoding":"application/json","text":"{\\"seq\\": 2, \\"xyz\\": [NaN"}
    {"t":0.3,"kind":"delete","encoding":"zenoh/bytes"}

A sample line has ``t`` (s since the first sample, monotonic clock, never decreasing), the
Zenoh ``encoding`` string as received, ``kind`` (``"put"``, the default, left out, or
``"delete"``) and, for a put, exactly one of:

- ``payload``: the payload bytes *are* this JSON value, byte for byte as it stands in the
  line (a JSON-encoded payload that is one line of valid JSON without surrounding blanks);
- ``text``: the payload is this string, UTF-8 encoded (text that is not such JSON: malformed
  JSON, a bare NaN, …);
- ``b64``: the payload in standard base64 (msgpack, or any bytes that are not UTF-8).

:func:`encode_sample_line` picks the first form that gives the bytes back exactly (it checks);
:func:`read_recording` reads the ``payload`` form with :class:`msgspec.Raw`, so the bytes come
back unchanged, whitespace, number spelling and key order included.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import io
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final, Literal

import msgspec

from scand.toolpath import normalize_encoding

__all__ = [
    "FORMAT",
    "VERSION",
    "RecordedSample",
    "Recording",
    "RecordingError",
    "RecordingHeader",
    "RecordingWriter",
    "decode_sample_line",
    "encode_header_line",
    "encode_sample_line",
    "read_recording",
    "replay_offsets",
    "write_recording",
]

FORMAT: Final = "scand-recording"
"""The header's ``format``."""

VERSION: Final = 1
"""The version of the format this module reads and writes."""

SampleKind = Literal["put", "delete"]

_T_DIGITS: Final = 6  # t is written rounded to the microsecond


class RecordingError(ValueError):
    """A recording file that cannot be read: ``file:line: reason``."""

    def __init__(self, file: str, line: int, reason: str) -> None:
        super().__init__(f"{file}:{line}: {reason}")
        self.file = file
        self.line = line
        self.reason = reason


class RecordingHeader(msgspec.Struct, forbid_unknown_fields=True):
    """The first line of a recording (written after ``format`` and ``version``).

    ``key``: the Zenoh key recorded (``{prefix}/toolpath``); ``cell``: the cell id and ``dt``
    (s): the Δt of the config used when recording (for information: a replay keeps the
    recorded times whatever its Δt); ``started``: when recording started (UTC, ISO 8601), or
    absent; ``comment``: free text (what was recorded, how it was made).
    """

    key: str
    cell: str | None = None
    dt: float | None = None  # s
    started: str | None = None
    comment: str | None = None


@dataclass(frozen=True)
class RecordedSample:
    """One received sample: ``t`` (s since the first sample), the Zenoh ``encoding`` string
    as received, the ``payload`` bytes and the sample ``kind``."""

    t: float  # s, since the recording's first sample
    encoding: str
    payload: bytes = b""
    kind: SampleKind = "put"


@dataclass
class Recording:
    """A whole recording: its header and its samples in arrival order."""

    header: RecordingHeader
    samples: list[RecordedSample] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        """Seconds from the first sample to the last (0 for none or one)."""
        return self.samples[-1].t if self.samples else 0.0

    @property
    def payload_bytes(self) -> int:
        """Total payload size (bytes)."""
        return sum(len(s.payload) for s in self.samples)


class _Line(msgspec.Struct, forbid_unknown_fields=True):
    """The wire form of a sample line (see the module docstring)."""

    t: float
    encoding: str = ""
    kind: str = "put"
    payload: msgspec.Raw = msgspec.Raw()  # empty: absent
    text: str | None = None
    b64: str | None = None


class _Header(msgspec.Struct, forbid_unknown_fields=True):
    """The wire form of the header: ``format`` and ``version`` must be there."""

    format: str
    version: int
    key: str
    cell: str | None = None
    dt: float | None = None
    started: str | None = None
    comment: str | None = None


_LINE_DECODER = msgspec.json.Decoder(_Line)
_HEADER_DECODER = msgspec.json.Decoder(_Header)
_ENCODER = msgspec.json.Encoder()


def encode_header_line(header: RecordingHeader) -> bytes:
    """The header as one JSON line (with its ``\\n``): ``format`` and ``version`` first,
    always; the optional fields when given."""
    fields: dict[str, Any] = {"format": FORMAT, "version": VERSION}
    for name in header.__struct_fields__:
        if (value := getattr(header, name)) is not None:
            fields[name] = value
    return _ENCODER.encode(fields) + b"\n"


def _prefix(sample: RecordedSample) -> bytearray:
    t = round(float(sample.t), _T_DIGITS) + 0.0  # + 0.0: never "-0.0"
    out = bytearray(b'{"t":')
    out += _ENCODER.encode(t)
    if sample.kind != "put":
        out += b',"kind":' + _ENCODER.encode(sample.kind)
    out += b',"encoding":' + _ENCODER.encode(sample.encoding)
    return out


def _embeddable(sample: RecordedSample) -> bool:
    """Whether the payload can stand in the line as its own JSON value, byte for byte."""
    data = sample.payload
    if not data or normalize_encoding(sample.encoding) != "json":
        return False
    if b"\n" in data or b"\r" in data or data[:1] in (b" ", b"\t") or data[-1:] in (b" ", b"\t"):
        return False
    try:
        data.decode("utf-8")
        msgspec.json.decode(data)
    except (UnicodeDecodeError, msgspec.DecodeError, RecursionError):
        return False
    return True


def encode_sample_line(sample: RecordedSample) -> bytes:
    """``sample`` as one line of the recording (with its ``\\n``), in the first of the
    ``payload`` / ``text`` / ``b64`` forms that reads back to the same bytes."""
    if not math.isfinite(sample.t) or sample.t < 0:
        raise ValueError(f"t must be a finite number of seconds ≥ 0, got {sample.t!r}")
    if sample.kind not in ("put", "delete"):
        raise ValueError(f"kind must be 'put' or 'delete', got {sample.kind!r}")
    head = _prefix(sample)
    if sample.kind == "delete":
        return bytes(head + b"}\n")
    data = bytes(sample.payload)
    if _embeddable(sample):
        line = bytes(head + b',"payload":' + data + b"}\n")
        with contextlib.suppress(msgspec.DecodeError, msgspec.ValidationError):
            if bytes(_LINE_DECODER.decode(line).payload) == data:  # exactly these bytes back
                return line
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and normalize_encoding(sample.encoding) != "msgpack":
        return bytes(head + b',"text":' + _ENCODER.encode(text) + b"}\n")
    return bytes(head + b',"b64":' + _ENCODER.encode(base64.b64encode(data).decode()) + b"}\n")


def decode_sample_line(line: bytes) -> RecordedSample:
    """One sample line back to a :class:`RecordedSample`; raises ``ValueError(reason)``."""
    try:
        raw = _LINE_DECODER.decode(line)
    except msgspec.ValidationError as err:
        raise ValueError(f"bad sample line: {err}") from None
    except msgspec.DecodeError as err:
        raise ValueError(f"malformed JSON: {err}") from None
    if not math.isfinite(raw.t) or raw.t < 0:
        raise ValueError(f"t must be a finite number of seconds ≥ 0, got {raw.t!r}")
    forms = [name for name, given in (("payload", len(raw.payload) > 0),
                                      ("text", raw.text is not None),
                                      ("b64", raw.b64 is not None)) if given]
    if raw.kind == "delete":
        if forms:
            raise ValueError(f"a delete sample carries no payload, got {forms[0]}")
        return RecordedSample(raw.t, raw.encoding, b"", "delete")
    if raw.kind != "put":
        raise ValueError(f"kind must be 'put' or 'delete', got {raw.kind!r}")
    if len(forms) != 1:
        raise ValueError("a put sample has exactly one of payload, text, b64; got "
                         + (", ".join(forms) or "none"))
    if raw.text is not None:
        data = raw.text.encode("utf-8")
    elif raw.b64 is not None:
        try:
            data = base64.b64decode(raw.b64, validate=True)
        except (binascii.Error, ValueError) as err:
            raise ValueError(f"b64 is not base64: {err}") from None
    else:
        data = bytes(raw.payload)
    return RecordedSample(raw.t, raw.encoding, data, "put")


def _name(file: Any) -> str:
    if isinstance(file, str | os.PathLike):
        return os.fspath(file)
    return str(getattr(file, "name", "<recording>"))


def _lines(f: IO[bytes]) -> Iterator[tuple[int, bytes]]:
    for number, line in enumerate(f, start=1):
        yield number, line.rstrip(b"\r\n")


def read_recording(file: str | os.PathLike[str] | IO[bytes]) -> Recording:
    """Read a whole recording (a path or a binary file). Raises :class:`RecordingError`
    naming the first bad line: a missing or unknown header, another format or version, a bad
    sample line, a time that goes back."""
    name = _name(file)
    with contextlib.ExitStack() as stack:
        f: IO[bytes] = (stack.enter_context(open(file, "rb"))
                        if isinstance(file, str | os.PathLike) else file)
        lines = _lines(f)
        first = next(lines, None)
        if first is None or not first[1].strip():
            raise RecordingError(name, 1, "no header: the file is empty")
        header = _read_header(name, first[1])
        samples: list[RecordedSample] = []
        last_t = 0.0
        blank_at: int | None = None
        for number, line in lines:
            if not line.strip():
                blank_at = blank_at or number
                continue
            if blank_at is not None:
                raise RecordingError(name, blank_at, "blank line inside the recording")
            try:
                sample = decode_sample_line(line)
            except ValueError as err:
                raise RecordingError(name, number, str(err)) from None
            if sample.t < last_t:
                raise RecordingError(name, number, f"t {sample.t:g} s goes back after "
                                                   f"{last_t:g} s")
            last_t = sample.t
            samples.append(sample)
    return Recording(header, samples)


def _read_header(name: str, line: bytes) -> RecordingHeader:
    try:
        raw = _HEADER_DECODER.decode(line)
    except (msgspec.ValidationError, msgspec.DecodeError) as err:
        raise RecordingError(name, 1, f"bad header (expected {{\"format\": \"{FORMAT}\", "
                                      f"\"version\": {VERSION}, \"key\": …}}): {err}") from None
    if raw.format != FORMAT:
        raise RecordingError(name, 1, f"format is {raw.format!r}, not {FORMAT!r}")
    if raw.version != VERSION:
        raise RecordingError(name, 1, f"version {raw.version} is not supported "
                                      f"(this scand reads version {VERSION})")
    return RecordingHeader(key=raw.key, cell=raw.cell, dt=raw.dt, started=raw.started,
                           comment=raw.comment)


class RecordingWriter:
    """Writes a recording line by line to a binary file (each line flushed: a recording that
    is killed keeps every complete line). ``write`` takes the sample's own ``t``."""

    def __init__(self, f: IO[bytes], header: RecordingHeader) -> None:
        self._f = f
        self.samples = 0
        self.payload_bytes = 0
        self._last_t = 0.0
        f.write(encode_header_line(header))
        f.flush()

    def write(self, sample: RecordedSample) -> None:
        """Append one sample (its ``t`` must not go back)."""
        if sample.t < self._last_t:
            raise ValueError(f"t {sample.t:g} s goes back after {self._last_t:g} s")
        self._f.write(encode_sample_line(sample))
        self._f.flush()
        self._last_t = sample.t
        self.samples += 1
        self.payload_bytes += len(sample.payload)


def write_recording(file: str | os.PathLike[str] | IO[bytes], recording: Recording) -> None:
    """Write a whole recording; to a path atomically (a temporary file renamed over it)."""
    data = _encode_all(recording.header, recording.samples)
    if not isinstance(file, str | os.PathLike):
        file.write(data)
        file.flush()
        return
    target = Path(file)
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def _encode_all(header: RecordingHeader, samples: Iterable[RecordedSample]) -> bytes:
    """The whole file's bytes (every sample checked before anything is written)."""
    buf = io.BytesIO()
    writer = RecordingWriter(buf, header)
    for sample in samples:
        writer.write(sample)
    return buf.getvalue()


def replay_offsets(samples: Sequence[RecordedSample], speed: float) -> list[float]:
    """When each sample goes out (s after the replay's start): its ``t`` divided by
    ``speed``; every one at 0 (as fast as possible, in order) for ``speed`` 0."""
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"speed must be a finite factor ≥ 0, got {speed!r}")
    if speed == 0:
        return [0.0] * len(samples)
    return [s.t / speed for s in samples]
