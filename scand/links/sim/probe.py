"""A simulated laser-probe trigger speaking the checksummed line protocol of the real one.

It counts the pulses it registers since ARM and answers every request of
:mod:`scand.links.probe_wire`. Fault injection: :meth:`ProbeSimulator.drop_next`
(the next pulses are acked but not registered, as when the probe misses a trigger
edge: the ack's count shows it; :attr:`~ProbeSimulator.missed` lists their seqs),
:meth:`ProbeSimulator.corrupt_next_checksum`, and the shared ``send_garbage`` /
``set_silent`` / ``set_unplugged`` / ``hang_up`` of
:class:`~scand.links.sim.pty.SimulatedDevice`.

A request line with a bad checksum is answered ``ERR CHECKSUM ?``; one it cannot
parse ``ERR SYNTAX <verb>`` or ``ERR UNKNOWN <verb>``; a pulse while disarmed
``ERR NOTARMED PULSE``.
"""

from __future__ import annotations

from scand.links import probe_wire as wire
from scand.links.errors import ProtocolError
from scand.links.sim.pty import SimulatedDevice

__all__ = ["ProbeSimulator"]

_KNOWN_VERBS = ("ARM", "PULSE", "COUNT?", "DISARM")


class ProbeSimulator(SimulatedDevice):
    """A probe trigger on a pty or TCP; see the module docstring."""

    def __init__(self) -> None:
        super().__init__()
        self.lines = wire.LineStats()  # what the simulator received and dropped
        self._parser = wire.LineParser(self.lines, self._bad_line)
        self.armed = False
        self.path_id: str | None = None  # the path armed last
        self.expected = 0  # pulses announced at ARM
        self.count = 0  # pulses registered since ARM
        self.last_seq = -1  # seq of the last registered pulse, -1 before any
        self.fired: list[tuple[int, int]] = []  # (seq, tick) of every pulse fired since ARM
        self.missed: list[int] = []  # seqs of the pulses fired but not registered since ARM
        self._drops = 0  # pulses still to miss
        self._corrupt_next = False

    # ------------------------------------------------------------ fault injection

    def drop_next(self, n: int = 1) -> None:
        """The next ``n`` pulses are fired and acked but not registered (not counted; their
        seqs go to :attr:`missed`). An ``ARM`` cancels the drops still pending."""
        if n < 0:
            raise ValueError(f"n must be ≥ 0, got {n}")
        self._drops += n

    def corrupt_next_checksum(self) -> None:
        """The next reply goes out with a wrong checksum."""
        self._corrupt_next = True

    # ------------------------------------------------------------------ serving

    def data_received(self, data: bytes) -> None:
        """Parse request lines and answer each one."""
        for body in self._parser.feed(data):
            self._reply(self._answer(body))

    def _bad_line(self, reason: str, raw: bytes) -> None:
        if reason.startswith("bad checksum"):
            self._reply(wire.ErrorReply("CHECKSUM", "?"))

    def _answer(self, body: str) -> wire.Reply:
        verb = body.split(" ", 1)[0]
        try:
            request = wire.decode_request(body)
        except ProtocolError:
            known = verb in _KNOWN_VERBS
            return wire.ErrorReply("SYNTAX" if known else "UNKNOWN", verb if known else "?")
        match request:
            case wire.Arm(path_id, expected):
                self.armed, self.path_id, self.expected = True, path_id, expected
                self.count, self.last_seq, self._drops = 0, -1, 0
                self.fired, self.missed = [], []
                return wire.Ok()
            case wire.Pulse(seq, tick):
                if not self.armed:
                    return wire.ErrorReply("NOTARMED", "PULSE")
                self.fired.append((seq, tick))
                if self._drops:
                    self._drops -= 1
                    self.missed.append(seq)
                else:
                    self.count += 1
                    self.last_seq = seq
                return wire.PulseAck(seq, self.count)
            case wire.CountQuery():
                return wire.CountReply(self.count, self.last_seq)
            case wire.Disarm():
                self.armed = False
                return wire.DisarmReply(self.count)
        raise AssertionError(f"unhandled request {request!r}")  # pragma: no cover

    def _reply(self, reply: wire.Reply) -> None:
        line = wire.reply_line(reply)
        if self._corrupt_next:
            self._corrupt_next = False
            line = line[:-3] + (b"00" if line[-3:-1] != b"00" else b"FF") + b"\n"
        self.send(line)
