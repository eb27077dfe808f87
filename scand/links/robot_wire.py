"""Wire protocol of the robot controller link: messages, framing, encoding. No I/O.

Newline-delimited JSON over TCP: one JSON object per line, UTF-8, at most
:data:`MAX_LINE_BYTES` bytes including the ``\\n``. Every object has a ``"type"``
key naming the message. Joint values are in degrees, times in seconds (interface
units, SPEC section 1). The full description with an example exchange is in
``docs/protocols.md``, section "Robot controller (TCP)".

scand → controller: ``hello``, ``target``, ``hold``, ``hb``.
controller → scand: ``hello``, ``ack``, ``state``, ``hb``, ``error``.

Versioning: ``"version": "MAJOR.MINOR"`` in both hellos. Peers talk only when the
majors are equal; a minor bump may add optional fields and message types, so
unknown keys are ignored (unknown message types are protocol errors the receiver
reports and skips).

The decoders raise :class:`~scand.links.errors.ProtocolError` and nothing else, on
any input bytes; the message constructors raise ``ValueError`` for values that must
never go on the wire (NaN, infinities, a joint vector that is not 6 long).
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, cast

import msgspec

from scand.links.errors import ProtocolError

__all__ = [
    "MAX_LINE_BYTES",
    "N_JOINTS",
    "PROTOCOL_VERSION",
    "Ack",
    "ControllerHello",
    "ControllerMessage",
    "Error",
    "Heartbeat",
    "Hello",
    "Hold",
    "LineFramer",
    "PcMessage",
    "State",
    "Target",
    "decode_controller",
    "decode_pc",
    "encode",
    "parse_version",
]

PROTOCOL_VERSION = "1.0"
"""The version this code speaks, ``"MAJOR.MINOR"``."""

MAX_LINE_BYTES = 4096
"""Longest line either side may send, in bytes, the terminating ``\\n`` included."""

N_JOINTS = 6
"""Joints per vector on the wire."""

_VERSION_RE = re.compile(r"^(\d{1,6})\.(\d{1,6})$")

# Field types with the protocol's own bounds, checked by msgspec on decode.
Tick = Annotated[int, msgspec.Meta(ge=0, le=2**53)]  # tick number, counts up from 0
Counter = Annotated[int, msgspec.Meta(ge=0, le=2**53)]  # heartbeat counter
Text = Annotated[str, msgspec.Meta(max_length=512)]  # free text: ids, reasons
Joints = tuple[float, float, float, float, float, float]  # deg, J1..J6


def parse_version(version: str) -> tuple[int, int]:
    """``"MAJOR.MINOR"`` as two ints; ``ProtocolError`` when it is not that form."""
    m = _VERSION_RE.match(version)
    if m is None:
        raise ProtocolError(f"protocol version must be 'MAJOR.MINOR', got {version!r}")
    return int(m[1]), int(m[2])


def _check_joints(name: str, q: tuple[float, ...]) -> None:
    if len(q) != N_JOINTS:
        raise ValueError(f"{name}: expected {N_JOINTS} joint values, got {len(q)}")
    for i, v in enumerate(q):
        if not math.isfinite(v):
            raise ValueError(f"{name}: J{i + 1} is {v!r}, must be finite")


class _Message(msgspec.Struct, frozen=True, kw_only=True, tag_field="type"):
    """Base of every message; ``type`` is the tag."""


# ---------------------------------------------------------------- scand → controller


class Hello(_Message, tag="hello", kw_only=True):
    """scand opens a session; sent first on every (re)connect."""

    version: Text  # "MAJOR.MINOR" spoken by scand
    cell: Text  # cell id (config cell.id)
    client: Text = ""  # free text: software and version

    def __post_init__(self) -> None:
        _post_version(self.version)


class Target(_Message, tag="target", kw_only=True):
    """A joint target: move toward ``q`` (deg) within ``speed_scale`` of the speed limits."""

    tick: Tick  # scand's tick number; acked with the same number
    q: Joints  # deg, joint coordinates J1..J6 (what the controller reads)
    at: float  # s, scand's clock (the state record's t) at which the target applies
    speed_scale: float = 1.0  # 1, fraction in (0, 1] of the joint speed limits allowed

    def __post_init__(self) -> None:
        _check_joints("target.q", self.q)
        if not math.isfinite(self.at):
            raise ValueError(f"target.at is {self.at!r}, must be finite")
        if not 0.0 < self.speed_scale <= 1.0:
            raise ValueError(f"target.speed_scale must lie in (0, 1], got {self.speed_scale!r}")


class Hold(_Message, tag="hold", kw_only=True):
    """Stop where you are (decelerate within the controller's own limits) and stay."""

    reason: Text = ""  # free text, for the controller's log


class Heartbeat(_Message, tag="hb", kw_only=True):
    """Keep-alive. scand sends a counter every heartbeat_s; the controller echoes it."""

    n: Counter  # counter, +1 per heartbeat sent by scand


# ---------------------------------------------------------------- controller → scand


class ControllerHello(_Message, tag="hello", kw_only=True):
    """The controller's answer to ``hello``: its version, its id and where the arm is."""

    version: Text  # "MAJOR.MINOR" spoken by the controller
    controller: Text  # controller id
    q: Joints  # deg, actual joints now

    def __post_init__(self) -> None:
        _post_version(self.version)
        _check_joints("hello.q", self.q)


class Ack(_Message, tag="ack", kw_only=True):
    """Answer to one ``target``: accepted or rejected, and the actual joints when sent."""

    tick: Tick  # the target's tick
    ok: bool  # true: accepted; false: rejected, the arm keeps its previous target
    reason: Text = ""  # why it was rejected; empty when accepted
    q: Joints  # deg, actual joints when the ack was sent

    def __post_init__(self) -> None:
        _check_joints("ack.q", self.q)


class State(_Message, tag="state", kw_only=True):
    """Unsolicited actual joints (periodic, optional; also the answer to ``hold``)."""

    q: Joints  # deg, actual joints
    holding: bool = False  # true while the controller holds (after hold or its watchdog)

    def __post_init__(self) -> None:
        _check_joints("state.q", self.q)


class Error(_Message, tag="error", kw_only=True):
    """The controller refuses something. ``code``: ``version`` (then it closes the
    connection), ``protocol`` (a line it cannot parse), ``not_ready`` (a message
    before ``hello``), ``replaced`` (a newer session took over; then it closes)."""

    code: Text  # machine-readable reason
    reason: Text = ""  # human-readable


def _post_version(version: str) -> None:
    try:
        parse_version(version)
    except ProtocolError as e:
        raise ValueError(str(e)) from None


PcMessage = Hello | Target | Hold | Heartbeat
"""What scand sends."""

ControllerMessage = ControllerHello | Ack | State | Heartbeat | Error
"""What the controller sends."""

_ENCODER = msgspec.json.Encoder()
_PC_DECODER = msgspec.json.Decoder(PcMessage)
_CONTROLLER_DECODER = msgspec.json.Decoder(ControllerMessage)
_DECODE_ERRORS = (msgspec.MsgspecError, ValueError, TypeError, RecursionError, OverflowError)


def encode(message: PcMessage | ControllerMessage) -> bytes:
    """One message as a wire line, ``\\n`` included; ``ValueError`` if it is too long."""
    line = _ENCODER.encode(message) + b"\n"
    if len(line) > MAX_LINE_BYTES:
        name = type(message).__name__
        raise ValueError(f"{name} encodes to {len(line)} bytes > {MAX_LINE_BYTES}")
    return line


def _decode(decoder: msgspec.json.Decoder[Any], line: bytes, who: str) -> Any:
    if len(line) > MAX_LINE_BYTES:
        raise ProtocolError(f"{who} line of {len(line)} bytes exceeds {MAX_LINE_BYTES}")
    try:
        return decoder.decode(line)
    except _DECODE_ERRORS as e:
        raise ProtocolError(f"bad {who} message: {e}") from None


def decode_pc(line: bytes) -> PcMessage:
    """Parse one line sent by scand (without or with its ``\\n``); ``ProtocolError`` if bad."""
    return cast(PcMessage, _decode(_PC_DECODER, line, "scand"))


def decode_controller(line: bytes) -> ControllerMessage:
    """Parse one line sent by the controller; ``ProtocolError`` if bad."""
    return cast(ControllerMessage, _decode(_CONTROLLER_DECODER, line, "controller"))


class LineFramer:
    """Splits a byte stream into lines of at most ``max_line`` bytes (``\\n`` included).

    :meth:`feed` returns, in stream order, each complete line (``bytes`` without the
    ``\\n``; a trailing ``\\r`` is stripped too) or a :class:`ProtocolError` for a line
    that was too long. A too-long line is discarded up to its ``\\n``, so the stream
    resynchronises on the next line. Blank lines are skipped.
    """

    def __init__(self, max_line: int = MAX_LINE_BYTES) -> None:
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = 0  # bytes of an over-long line discarded so far; 0: not discarding

    def feed(self, data: bytes) -> list[bytes | ProtocolError]:
        """Add received bytes; return the lines (and errors) they complete."""
        out: list[bytes | ProtocolError] = []
        self._buf += data
        start = 0
        while True:
            end = self._buf.find(b"\n", start)
            if end < 0:
                break
            if self._discarding:
                out.append(self._too_long(self._discarding + end - start + 1))
                self._discarding = 0
            elif end - start + 1 > self.max_line:
                out.append(self._too_long(end - start + 1))
            else:
                line = bytes(self._buf[start:end]).removesuffix(b"\r")
                if line.strip():
                    out.append(line)
            start = end + 1
        del self._buf[:start]
        if len(self._buf) >= self.max_line:  # no newline within the limit: drop what we have
            self._discarding += len(self._buf)
            self._buf.clear()
        return out

    @property
    def pending(self) -> int:
        """Bytes held of an incomplete line."""
        return len(self._buf)

    def _too_long(self, size: int) -> ProtocolError:
        return ProtocolError(f"line of {size} bytes exceeds {self.max_line}, discarded")
