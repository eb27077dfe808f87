"""The rotary-table controller link: setpoints out, encoder in, over RS232 frames.

:class:`TableLink` is the interface the daemon uses; :class:`SerialTableLink` is the
one implementation (a real controller, or :class:`~scand.links.sim.table.TableSimulator`
on a pty, byte for byte the same); :func:`open_table_link` picks by config. The
wire protocol is in :mod:`scand.links.table_wire` and ``docs/protocols.md``.

Units: rad, rad/s, rad/s² in this API; deg, deg/s, deg/s² on the wire; times in s.

One request is in flight at a time (the link's turn); each request waits at most
``timeout_s`` in all — for the turn, the write and the reply — then raises
:class:`~scand.links.errors.LinkTimeout`. Replies are matched by sequence number:
a late reply to an earlier, timed-out request is dropped and counted as stale.
Frames with a bad CRC, LEN or escape, cut-short frames and garbage are dropped and
counted by the parser (:class:`TableLinkStats`), noted in the flight recorder and
reported as ``"dropped"`` events; the request they belonged to then times out.
:class:`~scand.links.errors.ProtocolError` is raised only for a reply with a good
CRC that cannot be used (wrong command or payload for the request). A NAK raises
:class:`~scand.links.serialio.RejectedError` with the code's name.

``prepare_setpoint`` and ``prepare_encoder`` check and encode a request without writing it
(a :class:`~scand.links.serialio.Request`): its ``send()`` writes it in that call when the
link is free, so the daemon writes its three commands of a tick back to back.

The link never retries and never reconnects by itself: after
:class:`~scand.links.errors.LinkDown` (port failed or closed) every call raises
LinkDown until :meth:`SerialTableLink.open` succeeds again.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, TypeVar, runtime_checkable

from scand.config import TableLinkConfig
from scand.links import table_wire as wire
from scand.links.errors import ProtocolError
from scand.links.recorder import FlightRecorder
from scand.links.serialio import (
    EventCallback,
    Request,
    RequestLink,
    RequestStats,
    open_with_simulator,
)
from scand.links.table_wire import Cmd, NakCode, TableFlags

if TYPE_CHECKING:
    from scand.links.sim.table import TableSimulator

__all__ = [
    "EVENT_KINDS",
    "Ack",
    "EncoderReading",
    "SerialTableLink",
    "TableFlags",
    "TableLink",
    "TableLinkStats",
    "open_table_link",
]

EVENT_KINDS = ("link_up", "link_down", "timeout", "dropped", "stale", "nak")
"""The ``kind`` values the table link passes to ``on_event(kind, reason)``."""

_TICK_MAX = 2**32 - 1

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Ack:
    """The controller's acknowledgement of one request."""

    seq: int  # the request's sequence number, 0..255
    flags: TableFlags  # controller status when it answered
    rtt_s: float  # s, from writing the request to decoding the reply
    tick: int | None = None  # the setpoint's tick echoed back (None for other requests)


@dataclass(frozen=True, slots=True)
class EncoderReading:
    """One encoder reading, in code units."""

    theta_rad: float  # rad, encoder angle, unwrapped (the table turns without limit)
    omega_rad_s: float  # rad/s, table speed
    flags: TableFlags  # controller status
    t_s: float  # s, loop clock at the estimated sampling instant (mid round trip)
    age_s: float  # s, age of the reading when encoder() returned it (half the round trip)

    def age_at(self, now_s: float) -> float:
        """Age (s) of the reading at loop time ``now_s``."""
        return now_s - self.t_s


@dataclass
class TableLinkStats(RequestStats, wire.FramingStats):
    """Framing counters of the replies (garbage, bad CRC …) and the link's own."""


@runtime_checkable
class TableLink(Protocol):
    """What the daemon needs from a rotary-table link (rad, rad/s, rad/s², s)."""

    recorder: FlightRecorder  # the last frames in and out; dump it when something fails
    stats: TableLinkStats  # frames sent, received, dropped (by reason), timeouts, NAKs

    @property
    def is_open(self) -> bool:
        """True between a successful :meth:`open` and :meth:`close` or a port failure."""
        ...

    async def open(self) -> None:
        """Open the port and check that the controller answers (a PING)."""
        ...

    async def setpoint(
        self, tick: int, theta_rad: float, omega_rad_s: float, alpha_rad_s2: float
    ) -> Ack:
        """Command the angle for ``tick``, with speed and acceleration feed-forward."""
        ...

    async def encoder(self) -> EncoderReading:
        """Read the encoder angle, speed and status."""
        ...

    def prepare_setpoint(
        self, tick: int, theta_rad: float, omega_rad_s: float, alpha_rad_s2: float
    ) -> Request[wire.Frame, Ack]:
        """:meth:`setpoint`'s request, checked and encoded, for ``send()`` later."""
        ...

    def prepare_encoder(self) -> Request[wire.Frame, EncoderReading]:
        """:meth:`encoder`'s request, encoded, for ``send()`` later."""
        ...

    async def stop(self) -> Ack:
        """Decelerate to rest within the hardware α_max (acked at once, not at rest)."""
        ...

    def close(self) -> None:
        """Close the port; idempotent."""
        ...


class _ReplyFramer:
    """The link's framer: the wire parser, recording frames and drops as they arrive."""

    def __init__(self, link: SerialTableLink) -> None:
        self._recorder = link.recorder
        self._parser = wire.FrameParser(link.stats, link._dropped)

    def feed(self, data: bytes) -> list[wire.Frame]:
        frames = self._parser.feed(data)
        for frame in frames:
            self._recorder.record_in(frame.raw)
        return frames


class SerialTableLink(RequestLink[wire.Frame]):
    """The table link over a pyserial port (see the module docstring).

    ``url`` overrides ``config.url``; ``on_event(kind, reason)`` gets
    :data:`EVENT_KINDS`; ``recorder`` keeps the last frames (one is made if omitted).
    """

    stats: TableLinkStats

    def __init__(
        self,
        config: TableLinkConfig,
        url: str | None = None,
        *,
        on_event: EventCallback | None = None,
        recorder: FlightRecorder | None = None,
    ) -> None:
        super().__init__(
            "table",
            url if url is not None else config.url,
            config.timeout_s,
            TableLinkStats(),
            on_event=on_event,
            recorder=recorder,
        )
        self.config = config
        self.protocol_version: int | None = None  # reported by the controller's PING reply
        self._seq = 0

    async def open(self) -> None:
        """Open the port and PING the controller; LinkDown/LinkTimeout/ProtocolError if not."""
        await self._open_checked(
            self.config.baudrate, _ReplyFramer(self), self.ping, "table controller"
        )

    async def ping(self) -> Ack:
        """Check the controller answers; ProtocolError if it speaks another version."""

        def answer(frame: wire.Frame, rtt: float) -> Ack:
            version, flags = wire.unpack(wire.PING_REPLY, frame.payload, "PING reply")
            if version != wire.PROTOCOL_VERSION:
                raise ProtocolError(
                    f"table {self.url}: controller speaks protocol {version}, "
                    f"this link {wire.PROTOCOL_VERSION}"
                )
            self.protocol_version = int(version)
            return Ack(frame.seq, TableFlags(flags), rtt)

        return await self._table_request(Cmd.PING, b"", answer).send()

    def prepare_setpoint(
        self, tick: int, theta_rad: float, omega_rad_s: float, alpha_rad_s2: float
    ) -> Request[wire.Frame, Ack]:
        """The SETPOINT of :meth:`setpoint`, checked and encoded: ``send()`` it, await it.

        ValueError here, and nothing on the wire, for a tick outside 0..2³²−1 or a value
        that is not finite.
        """
        values = (theta_rad, omega_rad_s, alpha_rad_s2)
        if not 0 <= tick <= _TICK_MAX:
            raise ValueError(f"tick must lie in 0..{_TICK_MAX}, got {tick}")
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"setpoint values must be finite, got {values}")
        payload = wire.SETPOINT.pack(tick, *(math.degrees(v) for v in values))

        def answer(frame: wire.Frame, rtt: float) -> Ack:
            echoed, flags = wire.unpack(wire.SETPOINT_REPLY, frame.payload, "SETPOINT reply")
            if echoed != tick:
                why = f"SETPOINT reply echoes tick {echoed}, sent {tick}"
                raise ProtocolError(f"table {self.url}: {why}")
            return Ack(frame.seq, TableFlags(flags), rtt, int(echoed))

        return self._table_request(Cmd.SETPOINT, payload, answer)

    async def setpoint(
        self, tick: int, theta_rad: float, omega_rad_s: float, alpha_rad_s2: float
    ) -> Ack:
        """Command the angle (rad, unwrapped) for ``tick`` with ω (rad/s), α (rad/s²) feed-forward.

        The controller clips the feed-forward to its own limits and tracks within them.
        ValueError for a tick outside 0..2³²−1 or a value that is not finite.
        """
        return await self.prepare_setpoint(tick, theta_rad, omega_rad_s, alpha_rad_s2).send()

    def prepare_encoder(self) -> Request[wire.Frame, EncoderReading]:
        """The ENCODER request of :meth:`encoder`, encoded: ``send()`` it, await it."""

        def answer(frame: wire.Frame, rtt: float) -> EncoderReading:
            received_s = asyncio.get_running_loop().time()
            theta, omega, flags = wire.unpack(
                wire.ENCODER_REPLY, frame.payload, "ENCODER reply"
            )
            return EncoderReading(
                theta_rad=math.radians(theta),
                omega_rad_s=math.radians(omega),
                flags=TableFlags(flags),
                t_s=received_s - rtt / 2,
                age_s=rtt / 2,
            )

        return self._table_request(Cmd.ENCODER, b"", answer)

    async def encoder(self) -> EncoderReading:
        """Read the encoder: angle (rad, unwrapped), speed (rad/s), flags, timing."""
        return await self.prepare_encoder().send()

    async def stop(self) -> Ack:
        """Have the table decelerate to rest at the hardware α_max; acked at once.

        Poll :meth:`encoder` for the end of the motion (MOVING clears). A later
        :meth:`setpoint` resumes tracking.
        """

        def answer(frame: wire.Frame, rtt: float) -> Ack:
            (flags,) = wire.unpack(wire.STOP_REPLY, frame.payload, "STOP reply")
            return Ack(frame.seq, TableFlags(flags), rtt)

        return await self._table_request(Cmd.STOP, b"", answer).send()

    def _table_request(
        self, cmd: Cmd, payload: bytes, answer: Callable[[wire.Frame, float], T]
    ) -> Request[wire.Frame, T]:
        """One request (matched by seq) whose reply ``answer(frame, rtt)`` decodes once
        it is known to be the command's own reply (a NAK raises RejectedError)."""
        seq = self._seq
        self._seq = (seq + 1) & 0xFF

        def checked(frame: wire.Frame, rtt: float) -> T:
            if frame.cmd == wire.reply_cmd(cmd):
                return answer(frame, rtt)
            if frame.cmd == Cmd.NAK:
                _, code = wire.unpack(wire.NAK_REPLY, frame.payload, "NAK")
                try:
                    name = NakCode(code).name
                except ValueError:
                    name = f"code {code}"
                raise self._rejected(cmd.name, name)
            raise ProtocolError(
                f"table {self.url}: reply 0x{frame.cmd:02X} to {cmd.name}, "
                f"expected 0x{wire.reply_cmd(cmd):02X} or NAK"
            )

        return self._request(
            wire.encode_frame(cmd, seq, payload),
            f"{cmd.name} seq {seq}",
            lambda f: f.seq == seq,
            checked,
        )


async def open_table_link(
    config: TableLinkConfig, on_event: EventCallback | None = None
) -> tuple[SerialTableLink, TableSimulator | None]:
    """Open the table link the config names; return ``(link, simulator or None)``.

    ``driver = "serial"``: open ``config.url``. ``driver = "sim"``: start a
    :class:`~scand.links.sim.table.TableSimulator` with the hardware limits
    ``config.omega_max`` / ``config.alpha_max`` on a fresh pty and open the slave by
    name through the same serial code. The link comes back open (the controller
    answered a PING); a failed open raises and stops the simulator again. The caller
    closes the link, then the simulator.
    """
    simulator: TableSimulator | None = None
    url = config.url
    if config.driver == "sim":
        from scand.links.sim.table import TableSimulator  # imported only when chosen

        simulator = TableSimulator(config.omega_max, config.alpha_max)
        url = simulator.open_pty()
    return await open_with_simulator(SerialTableLink(config, url, on_event=on_event), simulator)
