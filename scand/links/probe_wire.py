"""Wire protocol of the laser-probe trigger (RS485 / serial): checksummed ASCII lines. No I/O.

One line (full description in ``docs/protocols.md``, section "Probe trigger")::

    $<body>*<XX>\\n

``body`` is printable ASCII (0x20–0x7E) without ``$`` or ``*``, at most
:data:`MAX_BODY` characters; ``XX`` is the XOR of every byte of ``body`` in two
upper-case hex digits (NMEA 0183 style); a ``\\r`` before the ``\\n`` is tolerated.
``$`` starts a line wherever it appears, so a receiver resynchronises on the next
``$`` after garbage, and a line cut short is abandoned when the next one starts.

scand → probe trigger, and the answers::

    ARM <path-id> <expected-count>   → OK
    PULSE <seq> <tick>               → P <seq> <count>       (one compact ack per pulse)
    COUNT?                           → COUNT <count> <last-seq>
    DISARM                           → OK <count>
    anything refused                 → ERR <code> <verb>     (verb "?" when unreadable)

``count`` is the number of trigger pulses the probe registered since ARM;
``last-seq`` the seq of the last one (-1 before any). ``path-id`` matches
:data:`PATH_ID_RE`. Error codes: :data:`ERROR_CODES`.

:class:`LineParser` never raises: lines it cannot use are counted in
:class:`LineStats` and reported to ``on_drop(reason, raw)``. The decoders raise
:class:`~scand.links.errors.ProtocolError` only.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import reduce
from operator import xor
from typing import NamedTuple

from scand.links.errors import ProtocolError

__all__ = [
    "ERROR_CODES",
    "MAX_BODY",
    "MAX_LINE",
    "PATH_ID_RE",
    "Arm",
    "CountQuery",
    "CountReply",
    "Disarm",
    "DisarmReply",
    "ErrorReply",
    "LineParser",
    "LineStats",
    "Ok",
    "Pulse",
    "PulseAck",
    "Reply",
    "Request",
    "checksum",
    "decode_reply",
    "decode_request",
    "encode_line",
    "reply_line",
    "request_line",
]

MAX_BODY = 72
"""Longest body in characters (a whole line is at most MAX_BODY + 5 bytes)."""

PATH_ID_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,32}$")
"""What a path id may be: 1–32 of A-Z a-z 0-9 _ . : -."""

ERROR_CODES = ("CHECKSUM", "SYNTAX", "UNKNOWN", "NOTARMED")
"""``ERR`` codes: bad checksum, malformed arguments, unknown verb, pulse while disarmed."""

MAX_LINE = MAX_BODY + 6
"""Longest line in bytes: '$', body, '*XX', an optional '\\r', '\\n'."""

_DOLLAR, _LF = 0x24, 0x0A
# body: 1 … MAX_BODY printable ASCII characters except '$' (0x24) and '*' (0x2A); then *XX
_LINE_RE = re.compile(rb"^([\x20-\x23\x25-\x29\x2b-\x7e]{1,%d})\*([0-9A-Fa-f]{2})$" % MAX_BODY)
_INT_RE = re.compile(r"^-?[0-9]{1,16}$")


def checksum(body: bytes) -> int:
    """XOR of every byte of ``body``."""
    return reduce(xor, body, 0)


def encode_line(body: str) -> bytes:
    """``$body*XX\\n``; ValueError for a body that cannot go on the wire."""
    if not 1 <= len(body) <= MAX_BODY or not all(" " <= c <= "~" for c in body):
        raise ValueError(f"line body must be 1..{MAX_BODY} printable ASCII chars, got {body!r}")
    if "$" in body or "*" in body:
        raise ValueError(f"line body must not contain '$' or '*', got {body!r}")
    raw = body.encode("ascii")
    return b"$%s*%02X\n" % (raw, checksum(raw))


# ------------------------------------------------------------------- messages


class Arm(NamedTuple):
    """``ARM <path-id> <expected-count>``: start counting pulses for one path."""

    path_id: str
    expected: int  # pulses the path will send


class Pulse(NamedTuple):
    """``PULSE <seq> <tick>``: fire one trigger pulse now."""

    seq: int  # toolpath location seq the pulse measures
    tick: int  # daemon tick it is sent at


class CountQuery(NamedTuple):
    """``COUNT?``: how many pulses since ARM."""


class Disarm(NamedTuple):
    """``DISARM``: stop counting; the answer carries the final count."""


Request = Arm | Pulse | CountQuery | Disarm


class Ok(NamedTuple):
    """``OK``: the answer to ARM."""


class PulseAck(NamedTuple):
    """``P <seq> <count>``: a pulse was fired; the probe has counted ``count`` since ARM."""

    seq: int
    count: int


class CountReply(NamedTuple):
    """``COUNT <count> <last-seq>``."""

    count: int
    last_seq: int  # -1 before any pulse


class DisarmReply(NamedTuple):
    """``OK <count>``: disarmed with ``count`` pulses counted."""

    count: int


class ErrorReply(NamedTuple):
    """``ERR <code> <verb>``: the request ``verb`` was refused for ``code``."""

    code: str
    verb: str  # the refused request's verb, "?" when it could not be read


Reply = Ok | PulseAck | CountReply | DisarmReply | ErrorReply


def request_line(request: Request) -> bytes:
    """The wire line of a request."""
    match request:
        case Arm(path_id, expected):
            return encode_line(f"ARM {path_id} {expected}")
        case Pulse(seq, tick):
            return encode_line(f"PULSE {seq} {tick}")
        case CountQuery():
            return encode_line("COUNT?")
        case Disarm():
            return encode_line("DISARM")
    raise TypeError(f"not a probe request: {request!r}")


def reply_line(reply: Reply) -> bytes:
    """The wire line of a reply."""
    match reply:
        case Ok():
            return encode_line("OK")
        case PulseAck(seq, count):
            return encode_line(f"P {seq} {count}")
        case CountReply(count, last_seq):
            return encode_line(f"COUNT {count} {last_seq}")
        case DisarmReply(count):
            return encode_line(f"OK {count}")
        case ErrorReply(code, verb):
            return encode_line(f"ERR {code} {verb}")
    raise TypeError(f"not a probe reply: {reply!r}")


def _ints(words: list[str], n: int, what: str, lo: int) -> list[int]:
    if len(words) != n or not all(_INT_RE.match(w) for w in words):
        raise ProtocolError(f"{what}: expected {n} integer(s), got {' '.join(words)!r}")
    values = [int(w) for w in words]
    if any(v < lo for v in values):
        raise ProtocolError(f"{what}: values must be ≥ {lo}, got {values}")
    return values


def decode_request(body: str) -> Request:
    """A request body (checksum already checked); ProtocolError when malformed."""
    verb, *args = body.split(" ")
    if verb == "ARM":
        if len(args) != 2 or not PATH_ID_RE.match(args[0]):
            raise ProtocolError(f"ARM: expected '<path-id> <expected-count>', got {body!r}")
        return Arm(args[0], _ints(args[1:], 1, "ARM", 0)[0])
    if verb == "PULSE":
        seq, tick = _ints(args, 2, "PULSE", 0)
        return Pulse(seq, tick)
    if verb in ("COUNT?", "DISARM"):
        if args:
            raise ProtocolError(f"{verb}: takes no arguments, got {body!r}")
        return CountQuery() if verb == "COUNT?" else Disarm()
    raise ProtocolError(f"unknown request verb {verb!r}")


def decode_reply(body: str) -> Reply:
    """A reply body (checksum already checked); ProtocolError when malformed."""
    verb, *args = body.split(" ")
    if verb == "OK":
        return DisarmReply(_ints(args, 1, "OK", 0)[0]) if args else Ok()
    if verb == "P":
        seq, count = _ints(args, 2, "P", 0)
        return PulseAck(seq, count)
    if verb == "COUNT":
        count, last_seq = _ints(args, 2, "COUNT", -1)
        if count < 0:
            raise ProtocolError(f"COUNT: count must be ≥ 0, got {count}")
        return CountReply(count, last_seq)
    if verb == "ERR" and len(args) == 2:
        return ErrorReply(args[0], args[1])
    raise ProtocolError(f"unknown reply {body!r}")


# -------------------------------------------------------------------- framing


@dataclass
class LineStats:
    """What a :class:`LineParser` received and dropped, counted since creation."""

    lines_in: int = 0  # lines with a good checksum
    garbage_bytes: int = 0  # bytes outside any line (before a '$')
    bad_checksum: int = 0  # lines whose checksum did not match
    bad_lines: int = 0  # lines without '*XX', with bytes outside 0x20–0x7E, or too long
    partial_lines: int = 0  # lines cut short by the next '$'

    @property
    def dropped_lines(self) -> int:
        """Lines dropped for any reason (garbage bytes not included)."""
        return self.bad_checksum + self.bad_lines + self.partial_lines


DropCallback = Callable[[str, bytes], None]
"""``on_drop(reason, raw)``: a dropped line or run of garbage, with its wire bytes."""


class LineParser:
    """Splits a byte stream into checked line bodies (``str``); resynchronises on ``$``.

    :meth:`feed` never raises; what it drops is counted in :attr:`stats` and passed
    to ``on_drop``.
    """

    def __init__(self, stats: LineStats | None = None, on_drop: DropCallback | None = None):
        self.stats = stats if stats is not None else LineStats()
        self._on_drop = on_drop
        self._in_line = False
        self._raw = bytearray()  # the line (from '$') or garbage run so far

    @property
    def pending(self) -> int:
        """Bytes held of an unfinished line."""
        return len(self._raw)

    def feed(self, data: bytes) -> list[str]:
        """Add received bytes; return the bodies of the good lines they complete."""
        out: list[str] = []
        for b in data:
            if b == _DOLLAR:
                if self._in_line:
                    self.stats.partial_lines += 1
                    self._drop("partial line")
                else:
                    self._flush_garbage()
                self._in_line = True
                self._raw = bytearray((b,))
            elif not self._in_line:
                self._raw.append(b)
            elif b == _LF:
                self._raw.append(b)
                if (body := self._line_done()) is not None:
                    out.append(body)
            else:
                self._raw.append(b)
                if len(self._raw) >= MAX_LINE:  # and still no '\n'
                    self.stats.bad_lines += 1
                    self._drop(f"line longer than {MAX_LINE} bytes")
        self._flush_garbage()
        return out

    def _line_done(self) -> str | None:
        line = bytes(self._raw[1:-1]).removesuffix(b"\r")
        m = _LINE_RE.match(line)
        if m is None:
            self.stats.bad_lines += 1
            self._drop("malformed line")
            return None
        body, given = m[1], int(m[2], 16)
        if checksum(body) != given:
            self.stats.bad_checksum += 1
            self._drop(f"bad checksum *{given:02X}, expected *{checksum(body):02X}")
            return None
        self.stats.lines_in += 1
        self._in_line = False
        self._raw = bytearray()
        return body.decode("ascii")

    def _drop(self, reason: str) -> None:
        raw = bytes(self._raw)
        self._in_line = False
        self._raw = bytearray()
        if self._on_drop is not None:
            self._on_drop(reason, raw)

    def _flush_garbage(self) -> None:
        if self._in_line or not self._raw:
            return
        self.stats.garbage_bytes += len(self._raw)
        self._drop(f"{len(self._raw)} garbage bytes")
