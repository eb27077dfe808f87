"""The laser-probe trigger link: arm, one pulse per location, count back, over RS485/serial.

:class:`ProbeLink` is the interface the daemon uses; :class:`SerialProbeLink` is the
one implementation (a real trigger box, or
:class:`~scand.links.sim.probe.ProbeSimulator` on a pty, byte for byte the same);
:func:`open_probe_link` picks by config. The wire protocol is in
:mod:`scand.links.probe_wire` and ``docs/protocols.md``.

Every pulse gets a compact ack ``P <seq> <count>`` carrying the probe's own count
since ARM, so a pulse the probe did not register shows at the very next ack: the
link compares that count with the pulses it sent, reports a shortfall as a
``"pulses_missing"`` event (once per new missing pulse, and again in the final
tally at DISARM) and returns it in
:class:`PulseResult` and :class:`DisarmResult`. More pulses counted than sent
(noise on the trigger line) is reported as ``"pulses_extra"``.

Timeouts, stale replies, dropped lines and LinkDown behave as in the table link
(:class:`~scand.links.serialio.RequestLink`): one request in flight, each call
bounded by ``timeout_s``, a line with a bad checksum dropped and counted (its
request then times out), ``ERR`` raising :class:`~scand.links.serialio.RejectedError`;
``prepare_pulse`` checks and encodes a pulse for a ``send()`` later, as the table's
``prepare_setpoint``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, overload, runtime_checkable

from scand.config import ProbeLinkConfig
from scand.links import probe_wire as wire
from scand.links.errors import ProtocolError
from scand.links.recorder import FlightRecorder
from scand.links.serialio import (
    EventCallback,
    Request,
    RequestLink,
    RequestStats,
    open_with_simulator,
)

if TYPE_CHECKING:
    from scand.links.sim.probe import ProbeSimulator

__all__ = [
    "EVENT_KINDS",
    "DisarmResult",
    "ProbeCount",
    "ProbeLink",
    "ProbeLinkStats",
    "PulseResult",
    "SerialProbeLink",
    "open_probe_link",
]

EVENT_KINDS = (
    "link_up",
    "link_down",
    "timeout",
    "dropped",
    "stale",
    "nak",
    "pulses_missing",
    "pulses_extra",
)
"""The ``kind`` values the probe link passes to ``on_event(kind, reason)``."""

K = TypeVar("K", bound=wire.Reply)  # the kind of reply a request expects
A = TypeVar("A")  # what a request answers

_MAX_INT = 10**16 - 1  # the protocol's integers have at most 16 digits


@dataclass(frozen=True, slots=True)
class PulseResult:
    """The ack of one pulse, with the link's comparison of counts."""

    seq: int  # the pulse's location seq, echoed
    count: int  # pulses the probe registered since ARM, this one included if it registered
    sent: int  # pulses this link sent since ARM
    rtt_s: float  # s, from writing PULSE to decoding its ack

    @property
    def missing(self) -> int:
        """Pulses sent but not registered (negative: more registered than sent)."""
        return self.sent - self.count


@dataclass(frozen=True, slots=True)
class ProbeCount:
    """The probe's answer to ``COUNT?``."""

    count: int  # pulses registered since ARM
    last_seq: int | None  # seq of the last registered pulse, None before any


@dataclass(frozen=True, slots=True)
class DisarmResult:
    """The final tally of one path."""

    count: int  # pulses the probe registered
    sent: int  # pulses this link sent
    expected: int  # pulses announced at ARM

    @property
    def missing(self) -> int:
        """Pulses sent but not registered (negative: more registered than sent)."""
        return self.sent - self.count

    @property
    def ok(self) -> bool:
        """True when every pulse announced was sent and registered."""
        return self.count == self.sent == self.expected


@dataclass
class ProbeLinkStats(RequestStats, wire.LineStats):
    """Line counters of the replies (garbage, bad checksum …) and the link's own."""


@runtime_checkable
class ProbeLink(Protocol):
    """What the daemon needs from a probe trigger link."""

    recorder: FlightRecorder  # the last lines in and out; dump it when something fails
    stats: ProbeLinkStats  # lines sent, received, dropped (by reason), timeouts, refusals

    @property
    def is_open(self) -> bool:
        """True between a successful :meth:`open` and :meth:`close` or a port failure."""
        ...

    async def open(self) -> None:
        """Open the port and check that the trigger answers (a COUNT?)."""
        ...

    async def arm(self, path_id: str, expected_count: int) -> None:
        """Start a path: reset the counts; ``expected_count`` pulses will follow."""
        ...

    async def pulse(self, seq: int, tick: int) -> PulseResult:
        """Fire one trigger pulse for location ``seq`` at daemon ``tick``."""
        ...

    def prepare_pulse(self, seq: int, tick: int) -> Request[wire.Reply, PulseResult]:
        """:meth:`pulse`'s request, checked and encoded, for ``send()`` later."""
        ...

    async def count(self) -> ProbeCount:
        """The probe's count since ARM and the last registered seq."""
        ...

    async def disarm(self) -> DisarmResult:
        """End the path; the final counts (a mismatch is also reported as an event)."""
        ...

    def close(self) -> None:
        """Close the port; idempotent."""
        ...


class _ReplyFramer:
    """The link's framer: checked lines decoded to replies; drops noted as they arrive."""

    def __init__(self, link: SerialProbeLink) -> None:
        self._link = link
        self._parser = wire.LineParser(link.stats, link._dropped)

    def feed(self, data: bytes) -> list[wire.Reply]:
        replies: list[wire.Reply] = []
        for body in self._parser.feed(data):
            self._link.recorder.record_in(body)
            try:
                replies.append(wire.decode_reply(body))
            except ProtocolError as exc:  # a good checksum around nonsense: unusable
                self._link.stats.bad_lines += 1
                self._link._dropped(str(exc), body.encode("ascii"))
        return replies


class SerialProbeLink(RequestLink[wire.Reply]):
    """The probe trigger link over a pyserial port (see the module docstring).

    ``url`` overrides ``config.url``; ``config.rs485`` asks for kernel RS485 mode
    (a port without it fails :meth:`open` with a LinkError naming the port).
    """

    stats: ProbeLinkStats

    def __init__(
        self,
        config: ProbeLinkConfig,
        url: str | None = None,
        *,
        on_event: EventCallback | None = None,
        recorder: FlightRecorder | None = None,
    ) -> None:
        super().__init__(
            "probe",
            url if url is not None else config.url,
            config.timeout_s,
            ProbeLinkStats(),
            on_event=on_event,
            recorder=recorder,
        )
        self.config = config
        self.path_id: str | None = None  # the armed path, None while disarmed
        self.expected = 0  # pulses announced at ARM
        self.sent = 0  # pulses sent since ARM
        self._missing_reported = 0  # largest shortfall already reported

    async def open(self) -> None:
        """Open the port and ask COUNT?; LinkDown/LinkTimeout/LinkError if that fails."""
        await self._open_checked(
            self.config.baudrate,
            _ReplyFramer(self),
            self.count,
            "probe trigger",
            rs485=self.config.rs485,
        )

    async def arm(self, path_id: str, expected_count: int) -> None:
        """Arm for ``path_id`` (``probe_wire.PATH_ID_RE``); ``expected_count`` pulses follow."""
        if not wire.PATH_ID_RE.match(path_id):
            raise ValueError(f"path id must match {wire.PATH_ID_RE.pattern}, got {path_id!r}")
        _check_int("expected_count", expected_count)
        await self._ask(wire.Arm(path_id, expected_count), "ARM", wire.Ok).send()
        self.path_id, self.expected, self.sent = path_id, expected_count, 0
        self._missing_reported = 0

    def prepare_pulse(self, seq: int, tick: int) -> Request[wire.Reply, PulseResult]:
        """The PULSE of :meth:`pulse`, checked and encoded: ``send()`` it, then await it.

        ValueError here, and nothing on the wire, for a seq or tick outside the protocol's
        integers.
        """
        _check_int("seq", seq)
        _check_int("tick", tick)

        def answer(ack: wire.PulseAck, rtt: float) -> PulseResult:
            result = PulseResult(seq, ack.count, self.sent, rtt)
            self._compare(result.count, f"after the pulse of seq {seq}")
            return result

        return self._ask(
            wire.Pulse(seq, tick),
            "PULSE",
            wire.PulseAck,
            answer,
            lambda r: r.seq == seq,
            on_sent=self._count_sent,
        )

    async def pulse(self, seq: int, tick: int) -> PulseResult:
        """Fire one pulse for location ``seq`` at ``tick``; the ack carries the probe's count.

        The pulse counts as sent once written, whether or not its ack arrives.
        """
        return await self.prepare_pulse(seq, tick).send()

    async def count(self) -> ProbeCount:
        """The probe's count since ARM and its last registered seq."""
        reply = await self._ask(wire.CountQuery(), "COUNT?", wire.CountReply).send()
        return ProbeCount(reply.count, reply.last_seq if reply.last_seq >= 0 else None)

    async def disarm(self) -> DisarmResult:
        """Disarm; return the final counts (and report a mismatch as an event)."""
        reply = await self._ask(wire.Disarm(), "DISARM", wire.DisarmReply).send()
        result = DisarmResult(reply.count, self.sent, self.expected)
        self._compare(result.count, f"at the end of path {self.path_id}", final=True)
        self.path_id = None
        return result

    # ------------------------------------------------------------------ internals

    @overload
    def _ask(self, request: wire.Request, verb: str, kind: type[K]) -> Request[wire.Reply, K]: ...

    @overload
    def _ask(
        self,
        request: wire.Request,
        verb: str,
        kind: type[K],
        answer: Callable[[K, float], A],
        match: Callable[[K], bool] | None = None,
        *,
        on_sent: Callable[[], None] | None = None,
    ) -> Request[wire.Reply, A]: ...

    def _ask(
        self,
        request: wire.Request,
        verb: str,
        kind: type[K],
        answer: Callable[[K, float], Any] | None = None,
        match: Callable[[K], bool] | None = None,
        *,
        on_sent: Callable[[], None] | None = None,
    ) -> Request[wire.Reply, Any]:
        """``request``, answered by a reply of type ``kind`` matching ``match`` (an ``ERR``
        raises); ``answer(reply, rtt)`` makes the answer (else the reply itself)."""

        def accept(reply: wire.Reply) -> bool:
            if isinstance(reply, wire.ErrorReply):
                return reply.verb in (verb, "?")
            return isinstance(reply, kind) and (match is None or match(reply))

        def checked(reply: wire.Reply, rtt: float) -> Any:
            if isinstance(reply, wire.ErrorReply):
                raise self._rejected(verb, reply.code)
            assert isinstance(reply, kind)
            return reply if answer is None else answer(reply, rtt)

        return self._request(
            wire.request_line(request), verb, accept, checked, on_sent=on_sent
        )

    def _count_sent(self) -> None:
        self.sent += 1

    def _compare(self, count: int, when: str, *, final: bool = False) -> None:
        """Report a new shortfall (or an excess) of registered pulses; ``final``: any."""
        missing = self.sent - count
        if missing > 0 and (final or missing > self._missing_reported):
            self._missing_reported = missing
            self._event(
                "pulses_missing",
                f"probe registered {count} of {self.sent} pulses sent {when} "
                f"({missing} missing, path {self.path_id})",
            )
        elif missing < 0:
            self._event(
                "pulses_extra",
                f"probe registered {count} pulses, {-missing} more than the {self.sent} "
                f"sent {when} (path {self.path_id})",
            )


def _check_int(name: str, value: int) -> None:
    if not 0 <= value <= _MAX_INT:
        raise ValueError(f"{name} must lie in 0..{_MAX_INT}, got {value}")


async def open_probe_link(
    config: ProbeLinkConfig, on_event: EventCallback | None = None
) -> tuple[SerialProbeLink, ProbeSimulator | None]:
    """Open the probe link the config names; return ``(link, simulator or None)``.

    ``driver = "serial"``: open ``config.url``. ``driver = "sim"``: start a
    :class:`~scand.links.sim.probe.ProbeSimulator` on a fresh pty and open the
    slave by name through the same serial code (``rs485`` applies: a pty refuses
    it). The link comes back open; a failed open raises and stops the simulator
    again. The caller closes the link, then the simulator.
    """
    simulator: ProbeSimulator | None = None
    url = config.url
    if config.driver == "sim":
        from scand.links.sim.probe import ProbeSimulator  # imported only when chosen

        simulator = ProbeSimulator()
        url = simulator.open_pty()
    return await open_with_simulator(SerialProbeLink(config, url, on_event=on_event), simulator)
