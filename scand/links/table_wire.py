"""Wire protocol of the rotary-table controller (RS232): frames, CRC, payloads. No I/O.

One frame, byte for byte (the full description with an example is in
``docs/protocols.md``, section "Rotary table (RS232)")::

    0x7E | LEN | CMD | SEQ | PAYLOAD (LEN − 2 bytes) | CRC16 (2 bytes, high byte first)

- ``0x7E`` starts a frame and appears nowhere else: every later byte equal to
  ``0x7E`` or ``0x7D`` goes on the wire as ``0x7D, byte ^ 0x20`` (HDLC-style
  stuffing). A receiver therefore resynchronises at the next ``0x7E`` whatever
  garbage came before, and a frame cut short is abandoned when the next one starts.
- ``LEN`` (u8) counts ``CMD + SEQ + PAYLOAD`` before stuffing: 2 … ``2 + MAX_PAYLOAD``.
- ``SEQ`` (u8) numbers requests, wrapping 255 → 0; a reply carries its request's.
- ``CRC16`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
  xor; check value 0x29B1 over ``b"123456789"``) over ``LEN … PAYLOAD`` before
  stuffing. Python computes it as ``binascii.crc_hqx(data, 0xFFFF)``.
- Multi-byte fields are big-endian; angles are float64 deg, speeds float64 deg/s,
  accelerations float64 deg/s² (interface units).

Requests and their replies (reply command = request | 0x80; any request may instead
get ``NAK``)::

    PING     0x01  —                                   → 0x81  version u8, flags u8
    SETPOINT 0x02  tick u32, θ f64, ω f64, α f64       → 0x82  tick u32, flags u8
    ENCODER  0x03  —                                   → 0x83  θ f64, ω f64, flags u8
    STOP     0x04  —                                   → 0x84  flags u8
    NAK                                                  0xFF  request cmd u8, code u8

:class:`FrameParser` never raises: frames it cannot use are counted in
:class:`FramingStats` and reported to an optional ``on_drop(reason, raw)`` callback.
The payload decoders raise :class:`~scand.links.errors.ProtocolError` only.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import NamedTuple

from scand.links.errors import ProtocolError

__all__ = [
    "ENCODER_REPLY",
    "ESC",
    "MAX_PAYLOAD",
    "NAK_REPLY",
    "PING_REPLY",
    "PROTOCOL_VERSION",
    "SETPOINT",
    "SETPOINT_REPLY",
    "SOF",
    "STOP_REPLY",
    "Cmd",
    "Frame",
    "FrameParser",
    "FramingStats",
    "NakCode",
    "TableFlags",
    "crc16",
    "encode_frame",
    "frame_body",
    "reply_cmd",
    "stuff",
    "unpack",
]

SOF = 0x7E
"""Start of frame; never appears inside a frame."""

ESC = 0x7D
"""Escape: the next byte is sent xor 0x20."""

_ESC_XOR = 0x20
_STUFFED = {SOF: bytes((ESC, SOF ^ _ESC_XOR)), ESC: bytes((ESC, ESC ^ _ESC_XOR))}
_STUFF_TABLE = tuple(_STUFFED.get(b, bytes((b,))) for b in range(256))

MAX_PAYLOAD = 64
"""Longest payload in bytes; LEN is at most MAX_PAYLOAD + 2."""

PROTOCOL_VERSION = 1
"""Protocol version a controller reports in its PING reply."""

_CRC_INIT = 0xFFFF


class Cmd(IntEnum):
    """Request commands; the reply to ``c`` has command ``c | 0x80``, a refusal ``NAK``."""

    PING = 0x01
    SETPOINT = 0x02
    ENCODER = 0x03
    STOP = 0x04
    NAK = 0xFF


def reply_cmd(cmd: Cmd) -> int:
    """The command byte of a positive reply to ``cmd``."""
    return int(cmd) | 0x80


class TableFlags(IntFlag):
    """Status flags in every reply."""

    NONE = 0
    MOVING = 0x01  # |ω| > 0: the table turns
    FAULT = 0x02  # the drive is in fault; setpoints are refused (NAK FAULT), STOP is accepted
    AT_LIMIT = 0x04  # tracking saturates at the hardware ω_max or α_max
    STOPPING = 0x08  # decelerating to rest after STOP or the watchdog
    WATCHDOG = 0x10  # the last stop was the setpoint watchdog's (cleared by a setpoint)


class NakCode(IntEnum):
    """Why a request was refused (second payload byte of a NAK)."""

    BAD_LENGTH = 1  # the payload length does not fit the command
    UNKNOWN_COMMAND = 2  # the command byte is not a request this controller knows
    BAD_VALUE = 3  # a value is not finite
    FAULT = 4  # the drive is in fault and refuses setpoints


# Payload layouts (big-endian): requests and replies.
SETPOINT = struct.Struct(">Iddd")  # tick, θ deg, ω deg/s, α deg/s²
PING_REPLY = struct.Struct(">BB")  # protocol version, flags
SETPOINT_REPLY = struct.Struct(">IB")  # tick echoed, flags
ENCODER_REPLY = struct.Struct(">ddB")  # θ deg (encoder), ω deg/s, flags
STOP_REPLY = struct.Struct(">B")  # flags
NAK_REPLY = struct.Struct(">BB")  # refused request cmd, NakCode


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection)."""
    return binascii.crc_hqx(data, _CRC_INIT)


def frame_body(cmd: int, seq: int, payload: bytes = b"") -> bytes:
    """``LEN CMD SEQ PAYLOAD`` of one frame, before its CRC and before stuffing."""
    if not 0 <= cmd <= 0xFF or not 0 <= seq <= 0xFF:
        raise ValueError(f"cmd and seq are bytes, got cmd={cmd} seq={seq}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return bytes((len(payload) + 2, cmd, seq)) + payload


def stuff(data: bytes) -> bytes:
    """``data`` with every 0x7E and 0x7D escaped as 0x7D, byte ^ 0x20."""
    return b"".join(_STUFF_TABLE[b] for b in data)


def encode_frame(cmd: int, seq: int, payload: bytes = b"") -> bytes:
    """The wire bytes of one frame: start byte, then LEN CMD SEQ PAYLOAD CRC stuffed."""
    body = frame_body(cmd, seq, payload)
    return bytes((SOF,)) + stuff(body + crc16(body).to_bytes(2, "big"))


def unpack(layout: struct.Struct, payload: bytes, what: str) -> tuple[int | float, ...]:
    """``payload`` decoded by ``layout``; ProtocolError when its length does not fit."""
    if len(payload) != layout.size:
        raise ProtocolError(f"{what}: payload of {len(payload)} bytes, expected {layout.size}")
    values = layout.unpack(payload)
    if any(isinstance(v, float) and not math.isfinite(v) for v in values):
        raise ProtocolError(f"{what}: non-finite value in {values}")
    return values


class Frame(NamedTuple):
    """One decoded frame."""

    cmd: int  # command byte
    seq: int  # sequence number, 0..255
    payload: bytes  # payload, unstuffed
    raw: bytes  # the frame's wire bytes, start byte included (for the flight recorder)


@dataclass
class FramingStats:
    """What a :class:`FrameParser` received and dropped, counted since creation."""

    frames_in: int = 0  # frames decoded with a good CRC
    garbage_bytes: int = 0  # bytes outside any frame (before a start byte)
    bad_crc: int = 0  # complete frames whose CRC did not match
    bad_length: int = 0  # frames whose LEN byte is out of range
    bad_escape: int = 0  # frames with an escape byte not followed by 0x5E or 0x5D
    partial_frames: int = 0  # frames cut short by the next start byte

    @property
    def dropped_frames(self) -> int:
        """Frames dropped for any reason (garbage bytes not included)."""
        return self.bad_crc + self.bad_length + self.bad_escape + self.partial_frames


DropCallback = Callable[[str, bytes], None]
"""``on_drop(reason, raw)``: a dropped frame or run of garbage, with its wire bytes."""


class FrameParser:
    """Splits a byte stream into :class:`Frame` objects; resynchronises on every ``0x7E``.

    :meth:`feed` never raises. Garbage between frames, frames with a bad LEN, a bad
    escape or a bad CRC, and frames cut short by the next start byte are dropped,
    counted in :attr:`stats` and passed to ``on_drop``.
    """

    def __init__(self, stats: FramingStats | None = None, on_drop: DropCallback | None = None):
        self.stats = stats if stats is not None else FramingStats()
        self._on_drop = on_drop
        self._in_frame = False
        self._escaped = False
        self._raw = bytearray()  # wire bytes of the frame (or garbage run) so far
        self._body = bytearray()  # unstuffed LEN CMD SEQ PAYLOAD CRC so far

    @property
    def pending(self) -> int:
        """Wire bytes held of an unfinished frame or garbage run."""
        return len(self._raw)

    def feed(self, data: bytes) -> list[Frame]:
        """Add received bytes; return the frames they complete, in stream order."""
        out: list[Frame] = []
        for b in data:
            if b == SOF:
                if self._in_frame:
                    self._drop("partial frame")
                    self.stats.partial_frames += 1
                else:
                    self._flush_garbage()
                self._start()
                continue
            self._raw.append(b)
            if not self._in_frame:
                continue
            if self._escaped:
                self._escaped = False
                if b not in (SOF ^ _ESC_XOR, ESC ^ _ESC_XOR):
                    self._drop(f"bad escape 0x7D 0x{b:02X}")
                    self.stats.bad_escape += 1
                    continue
                b ^= _ESC_XOR
            elif b == ESC:
                self._escaped = True
                continue
            self._body.append(b)
            if (frame := self._frame_done()) is not None:
                out.append(frame)
        self._flush_garbage()
        return out

    def _start(self) -> None:
        self._in_frame = True
        self._escaped = False
        self._raw = bytearray((SOF,))
        self._body.clear()

    def _frame_done(self) -> Frame | None:
        """The frame, when the body just became complete and good; drops a bad one."""
        body = self._body
        length = body[0]
        if len(body) == 1:
            if not 2 <= length <= MAX_PAYLOAD + 2:
                self._drop(f"bad length {length}")
                self.stats.bad_length += 1
            return None
        if len(body) < length + 3:  # LEN byte + LEN bytes + 2 CRC bytes
            return None
        if crc16(bytes(body)) != 0:  # the CRC over data + its own big-endian CRC is 0
            got = int.from_bytes(body[-2:], "big")
            self._drop(f"bad CRC 0x{got:04X}, expected 0x{crc16(bytes(body[:-2])):04X}")
            self.stats.bad_crc += 1
            return None
        frame = Frame(body[1], body[2], bytes(body[3:-2]), bytes(self._raw))
        self.stats.frames_in += 1
        self._reset()
        return frame

    def _drop(self, reason: str) -> None:
        raw = bytes(self._raw)
        self._reset()
        if self._on_drop is not None:
            self._on_drop(reason, raw)

    def _flush_garbage(self) -> None:
        if self._in_frame or not self._raw:
            return
        self.stats.garbage_bytes += len(self._raw)
        self._drop(f"{len(self._raw)} garbage bytes")

    def _reset(self) -> None:
        self._in_frame = False
        self._escaped = False
        self._raw = bytearray()
        self._body.clear()
