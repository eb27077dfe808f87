"""The robot controller link: a TCP session carrying joint targets, acks and heartbeats.

:class:`RobotLink` is the interface the daemon uses; :class:`TcpRobotLink` is the
one implementation (it talks to a real controller or to
:class:`~scand.links.sim.robot.RobotSimulator`, byte for byte the same);
:func:`open_robot_link` picks by config. The wire protocol is in
:mod:`scand.links.robot_wire` and ``docs/protocols.md``.

Units: joints are rad in this API and deg on the wire; times are s.

Life of a link::

    connect() ── hello ⇄ hello ──▶ up ── EOF / reset / silence ≥ timeout_s ──▶ down
        ▲                                                                       │
        └──── back-off 0.1, 0.2, 0.4 … ≤ reconnect_max_s s, hello again ◀───────┘

While up, a heartbeat goes out every ``heartbeat_s``; any line from the controller
counts as heard. Targets are never queued across a reconnect: while down,
:meth:`TcpRobotLink.send_target` raises :class:`~scand.links.errors.LinkDown`.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

import structlog

from scand.config import RobotLinkConfig
from scand.kinematics import LIMIT_EPS, Arm
from scand.links import heldwrite
from scand.links import robot_wire as wire
from scand.links.errors import LinkDown, LinkError, LinkTimeout, ProtocolError
from scand.links.recorder import FlightRecorder

if TYPE_CHECKING:
    from scand.links.sim.robot import RobotSimulator

__all__ = [
    "EVENT_KINDS",
    "Ack",
    "ActualQ",
    "EventCallback",
    "PreparedTarget",
    "RobotLink",
    "TcpRobotLink",
    "check_target",
    "open_robot_link",
]

EVENT_KINDS = ("link_down", "link_up", "reconnect", "protocol_error")
"""The ``kind`` values a link passes to its ``on_event`` callback."""

EventCallback = Callable[[str, str], None]
"""``on_event(kind, reason)``: kind one of :data:`EVENT_KINDS`, reason human-readable."""

Clock = Callable[[], float]
"""Monotonic seconds."""

Sleep = Callable[[float], Awaitable[None]]
"""``await sleep(s)``: wait ``s`` seconds."""

RECONNECT_BASE_S = 0.1
"""First reconnect delay (s); each failed attempt doubles it, up to reconnect_max_s."""

_ACKS_KEPT = 256  # acks (and send times) remembered by tick
_MAX_WRITE_BUFFER = 64 * 1024  # bytes unsent to the controller before the link counts as stuck
_READ_CHUNK = 65536  # bytes per read
_DUMP_EVERY_S = 10.0  # s, least interval between recorder dumps for protocol errors


@dataclass(frozen=True, slots=True)
class Ack:
    """The controller's answer to one target, in code units."""

    tick: int  # the target's tick
    ok: bool  # accepted (True) or rejected (False)
    reason: str  # why it was rejected ("" when accepted)
    q_actual_rad: tuple[float, ...]  # rad, J1..J6, actual joints when the controller acked
    received_s: float  # s, link clock when the ack arrived
    rtt_s: float | None  # s, from sending the target to its ack (None: not sent by this link)


class ActualQ(NamedTuple):
    """The last joints the controller reported (hello, ack or state)."""

    q_rad: tuple[float, ...]  # rad, J1..J6
    age_s: float  # s, how long ago it arrived


@runtime_checkable
class RobotLink(Protocol):
    """What the daemon needs from a robot controller link.

    Joints in rad; ``at_s`` on the daemon's clock (the state record's ``t``). Events
    go to the ``on_event(kind, reason)`` callback given at construction.
    """

    @property
    def connected(self) -> bool:
        """True while a session is up (hello exchanged, not yet down)."""
        ...

    async def connect(self) -> None:
        """Open the session (one attempt) and keep it up from then on, reconnecting."""
        ...

    async def send_target(
        self, tick: int, q_rad: Sequence[float], at_s: float, *, speed_scale: float = 1.0
    ) -> None:
        """Write one joint target; its ack arrives later (:meth:`ack_for`)."""
        ...

    def prepare_target(
        self, tick: int, q_rad: Sequence[float], at_s: float, *, speed_scale: float = 1.0
    ) -> PreparedTarget:
        """:meth:`send_target`'s line, checked and encoded, for ``send()`` later."""
        ...

    def latest_ack(self) -> Ack | None:
        """The most recent ack received, or None."""
        ...

    def ack_for(self, tick: int) -> Ack | None:
        """The ack of ``tick`` if it arrived (and is among the recent ones), else None."""
        ...

    def actual_q(self) -> ActualQ | None:
        """The last reported joints (rad) and their age (s), or None before any."""
        ...

    async def hold(self, reason: str = "") -> None:
        """Tell the controller to stop where it is."""
        ...

    async def close(self) -> None:
        """End the session and stop reconnecting; idempotent."""
        ...


class PreparedTarget:
    """One joint target, checked and encoded (:meth:`RobotLink.prepare_target`).

    :meth:`send` hands its line to the socket — LinkDown while the link is down — so a
    caller can write several commands back to back with nothing else between them.
    """

    __slots__ = ("_line", "_write", "tick")

    def __init__(self, tick: int, line: bytes, write: Callable[[int, bytes], None]) -> None:
        self.tick = tick  # the target's tick
        self._line = line  # the encoded line, "\n" included
        self._write = write

    def send(self) -> None:
        """Write the target now; its ack arrives later (``ack_for(tick)``)."""
        self._write(self.tick, self._line)


def check_target(arm: Arm, q_rad: Sequence[float]) -> tuple[float, ...]:
    """``q_rad`` as a 6-tuple inside ``arm.limits``, or ``ValueError`` saying why not.

    A value beyond a limit by at most ``LIMIT_EPS`` (rad, rounding) is clamped onto it;
    anything else outside, a NaN or infinity, or a length other than 6 is refused.
    """
    q = tuple(float(v) for v in q_rad)
    if len(q) != wire.N_JOINTS:
        raise ValueError(f"target: expected {wire.N_JOINTS} joints, got {len(q)}")
    out = []
    for i, (v, (lo, hi)) in enumerate(zip(q, arm.limits.tolist(), strict=True)):
        if not math.isfinite(v):
            raise ValueError(f"target: J{i + 1} is {v!r}, must be finite")
        if not lo - LIMIT_EPS <= v <= hi + LIMIT_EPS:
            raise ValueError(
                f"target: J{i + 1} = {math.degrees(v):.6g} deg outside its limits "
                f"[{math.degrees(lo):g}, {math.degrees(hi):g}] deg"
            )
        out.append(min(max(v, lo), hi))
    return tuple(out)


class _Session:
    """One TCP connection after a successful hello exchange."""

    def __init__(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        framer: wire.LineFramer,
        hello: wire.ControllerHello,
    ) -> None:
        self.reader = reader
        self.writer = writer
        self.framer = framer
        self.hello = hello
        self.started_loop_s = 0.0  # s, event-loop clock when the session came up
        sock = writer.get_extra_info("socket")
        fd = -1 if sock is None else sock.fileno()
        # the socket's descriptor for heldwrite.send, where that may be used; else None
        self._fd: int | None = fd if heldwrite.usable(fd) else None

    def write(self, data: bytes) -> None:
        """Hand ``data`` to the connection. With nothing queued before it, it is sent at
        once holding the interpreter lock (:mod:`scand.links.heldwrite`: no other thread
        slips in between a tick's writes); what the kernel did not take, or everything
        where that cannot be used or the send failed, goes through the transport, which
        queues it, or reports the failure as the connection's loss."""
        transport = self.writer.transport
        if (self._fd is not None and not transport.is_closing()  # the descriptor still ours
                and transport.get_write_buffer_size() == 0):
            try:
                n = heldwrite.send(self._fd, data)
            except OSError:
                n = 0
            if n == len(data):
                return
            data = data[n:]
        self.writer.write(data)

    def abort(self) -> None:
        """Drop the connection now, without waiting for unsent bytes."""
        self.writer.transport.abort()


class TcpRobotLink:
    """:class:`RobotLink` over TCP (asyncio streams), newline-delimited JSON.

    ``config`` gives host, port, heartbeat_s, timeout_s and reconnect_max_s; ``host`` and
    ``port`` override it (the simulator's port). ``arm`` gives the joint limits every
    target is checked against before it may go on the wire. ``on_event(kind, reason)``
    receives the events of :data:`EVENT_KINDS` (exceptions it raises are logged and
    swallowed). ``clock`` (monotonic s) stamps acks, ages and the recorder; heartbeats
    and the silence watchdog run on the event loop's clock. ``sleep`` waits out the
    reconnect back-offs (inject it to test them);
    ``jitter`` in [0, 1) shortens each back-off by a random fraction up to itself,
    drawn from ``rng``. ``cell_id`` and ``client`` go in the hello.
    """

    def __init__(
        self,
        config: RobotLinkConfig,
        *,
        arm: Arm,
        host: str | None = None,
        port: int | None = None,
        on_event: EventCallback | None = None,
        clock: Clock | None = None,
        sleep: Sleep | None = None,
        jitter: float = 0.0,
        rng: random.Random | None = None,
        cell_id: str = "cell1",
        client: str = "scand",
        recorder: FlightRecorder | None = None,
        logger: Any = None,
    ) -> None:
        if not 0.0 <= jitter < 1.0:
            raise ValueError(f"jitter must lie in [0, 1), got {jitter!r}")
        self.config = config
        self.arm = arm
        self.host = host if host is not None else config.host
        self.port = port if port is not None else config.port
        self.cell_id = cell_id
        self.client = client
        self._on_event = on_event
        self._clock = clock or time.monotonic
        self._sleep = sleep or asyncio.sleep
        self._jitter = jitter
        self._rng = rng or random.Random()
        self.recorder = recorder or FlightRecorder("robot", clock=self._clock)
        self._log = logger or structlog.get_logger("scand.links.robot")
        self._session: _Session | None = None
        self._supervisor: asyncio.Task[None] | None = None
        self._closed = False
        self._last_heard_loop_s = 0.0  # s, event-loop clock: last line from the controller
        self._hb_n = 0
        self._last_dump_s: float | None = None  # s, when a protocol error last dumped frames
        self._attempt = 0  # failed reconnect attempts since the last lasting session
        self._acks: OrderedDict[int, Ack] = OrderedDict()
        self._sent_s: OrderedDict[int, float] = OrderedDict()
        self._latest_ack: Ack | None = None
        self._actual: tuple[tuple[float, ...], float] | None = None  # (q rad, received s)
        self.controller_id: str | None = None  # from the controller's last hello
        self.controller_version: str | None = None

    # ------------------------------------------------------------------ public API

    @property
    def connected(self) -> bool:
        """True while a session is up (hello exchanged, not yet down)."""
        return self._session is not None

    async def connect(self) -> None:
        """Open the session: connect, send hello, wait for the controller's hello.

        One attempt, bounded by timeout_s. Raises :class:`LinkDown` (refused,
        unreachable, closed during hello), :class:`LinkTimeout` (no hello within
        timeout_s) or :class:`ProtocolError` (mismatching major version, garbage);
        on success reports ``link_up`` and from then on keeps the link up by itself,
        reconnecting after every failure until :meth:`close`.
        """
        if self._closed:
            raise LinkDown("robot link is closed")
        if self._supervisor is not None:
            raise RuntimeError("TcpRobotLink.connect() called twice")
        session = await self._open()
        if self._closed:  # close() ran while we were connecting
            session.abort()
            raise LinkDown("robot link closed while connecting")
        self._up(session)
        self._supervisor = asyncio.create_task(self._supervise(session), name="robot-link")

    def prepare_target(
        self, tick: int, q_rad: Sequence[float], at_s: float, *, speed_scale: float = 1.0
    ) -> PreparedTarget:
        """Target ``tick`` (joints ``q_rad`` in rad, applying at ``at_s`` s on scand's clock),
        checked and encoded; its ``send()`` writes it.

        ``ValueError`` here — and nothing on the wire — for a NaN, a length other than 6, a
        joint outside ``arm.limits`` or ``speed_scale`` outside (0, 1].
        """
        if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
            raise ValueError(f"target: tick must be an int >= 0, got {tick!r}")
        q = check_target(self.arm, q_rad)
        # Target's own checks refuse a non-finite at_s and a speed_scale outside (0, 1].
        msg = wire.Target(tick=tick, q=_deg(q), at=float(at_s), speed_scale=float(speed_scale))
        return PreparedTarget(tick, wire.encode(msg), self._send_target)

    async def send_target(
        self, tick: int, q_rad: Sequence[float], at_s: float, *, speed_scale: float = 1.0
    ) -> None:
        """Write target ``tick``: joints ``q_rad`` (rad) applying at ``at_s`` (s, scand clock).

        Returns once the line is handed to the socket; the ack arrives later
        (:meth:`ack_for`). ``ValueError`` — and nothing on the wire — for a NaN, a
        length other than 6, a joint outside ``arm.limits`` or ``speed_scale`` outside
        (0, 1]; :class:`LinkDown` while the link is down.
        """
        self.prepare_target(tick, q_rad, at_s, speed_scale=speed_scale).send()

    def _send_target(self, tick: int, line: bytes) -> None:
        self._write_line(line)
        self._sent_s[tick] = self._clock()
        _trim(self._sent_s)

    def latest_ack(self) -> Ack | None:
        """The most recent ack received, or None."""
        return self._latest_ack

    def ack_for(self, tick: int) -> Ack | None:
        """The ack of ``tick``, if it arrived and is among the last 256, else None."""
        return self._acks.get(tick)

    def actual_q(self) -> ActualQ | None:
        """The last joints the controller reported (rad) and their age (s), or None."""
        if self._actual is None:
            return None
        q, t = self._actual
        return ActualQ(q, self._clock() - t)

    async def hold(self, reason: str = "") -> None:
        """Send ``hold``: the controller stops where it is; :class:`LinkDown` if down.

        A controller also holds by itself when it loses the session (its watchdog), so
        a hold that cannot be sent is not lost: the arm stops either way.
        """
        self._write(wire.Hold(reason=reason))

    async def close(self) -> None:
        """End the session and stop reconnecting. Idempotent; reports no event."""
        self._closed = True
        task, self._supervisor = self._supervisor, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        session, self._session = self._session, None
        if session is not None:
            await _close_writer(session.writer)

    # ------------------------------------------------------------------ sessions

    async def _open(self) -> _Session:
        """One connection attempt with the hello exchange, within timeout_s."""
        timeout_s = self.config.timeout_s
        where = f"{self.host}:{self.port}"
        try:
            async with asyncio.timeout(timeout_s):
                reader, writer = await asyncio.open_connection(self.host, self.port)
        except TimeoutError:
            raise LinkTimeout(f"connect to {where}: no answer within {timeout_s:g} s") from None
        except OSError as e:
            raise LinkDown(f"connect to {where}: {e.strerror or e}") from None
        framer = wire.LineFramer()
        try:
            line = wire.encode(wire.Hello(
                version=wire.PROTOCOL_VERSION, cell=self.cell_id, client=self.client
            ))
            writer.write(line)
            self.recorder.record_out(line[:-1])  # frames are recorded without their "\n"
            async with asyncio.timeout(timeout_s):
                hello = await self._await_hello(reader, framer, where)
        except TimeoutError:
            writer.transport.abort()
            raise LinkTimeout(f"{where}: no hello from the controller within {timeout_s:g} s") \
                from None
        except BaseException:
            writer.transport.abort()
            raise
        return _Session(reader, writer, framer, hello)

    async def _await_hello(
        self, reader: asyncio.StreamReader, framer: wire.LineFramer, where: str
    ) -> wire.ControllerHello:
        """Read lines until the controller's hello; check its major version."""
        while True:
            data = await _read(reader, where)
            for item in framer.feed(data):
                if isinstance(item, ProtocolError):
                    self._protocol_error(str(item))
                    continue
                self.recorder.record_in(item)
                msg = self._decode(item)
                if isinstance(msg, wire.ControllerHello):
                    self._check_version(msg.version, where)
                    return msg
                if isinstance(msg, wire.Error):
                    if msg.code == "version":
                        raise ProtocolError(
                            f"{where}: controller refuses protocol {wire.PROTOCOL_VERSION}: "
                            f"{msg.reason}"
                        )
                    self._protocol_error(f"controller error {msg.code}: {msg.reason}")
                elif msg is not None:
                    self._protocol_error(f"controller sent {type(msg).__name__} before hello")

    def _check_version(self, version: str, where: str) -> None:
        ours = wire.parse_version(wire.PROTOCOL_VERSION)
        theirs = wire.parse_version(version)
        if theirs[0] != ours[0]:
            raise ProtocolError(
                f"{where}: controller speaks protocol {version}, scand speaks "
                f"{wire.PROTOCOL_VERSION}: major versions differ, refusing to talk"
            )

    def _up(self, session: _Session) -> None:
        now = self._clock()
        session.started_loop_s = self._last_heard_loop_s = asyncio.get_running_loop().time()
        self._session = session
        hello = session.hello
        self.controller_id = hello.controller
        self.controller_version = hello.version
        self._actual = (_rad(hello.q), now)
        reason = (
            f"connected to {self.host}:{self.port}, controller {hello.controller!r}, "
            f"protocol {hello.version}"
        )
        self.recorder.note(f"link up: {reason}")
        self._log.info("robot link up", host=self.host, port=self.port,
                       controller=hello.controller, version=hello.version)
        self._emit("link_up", reason)

    async def _supervise(self, session: _Session) -> None:
        """Serve the session; when it ends, report and reconnect with back-off; forever."""
        while True:
            reason = await self._serve(session)
            self._session = None
            session.abort()
            lasted_s = asyncio.get_running_loop().time() - session.started_loop_s
            if lasted_s >= self.config.reconnect_max_s:
                self._attempt = 0  # a lasting session resets the back-off; flapping does not
            self.recorder.note(f"link down: {reason}")
            self._log.warning("robot link down", reason=reason, frames=self.recorder.lines())
            self._emit("link_down", reason)
            session = await self._reconnect()
            self._up(session)

    async def _reconnect(self) -> _Session:
        """Try until a session opens, waiting the back-off before each attempt."""
        while True:
            delay_s = self.backoff_s(self._attempt)
            self._attempt += 1
            self._emit("reconnect", f"attempt {self._attempt} in {delay_s:.3g} s")
            await self._sleep(delay_s)
            try:
                return await self._open()
            except (LinkError, OSError) as e:
                self.recorder.note(f"reconnect attempt {self._attempt} failed: {e}")
                self._log.info("robot reconnect failed", attempt=self._attempt, reason=str(e))
                if isinstance(e, ProtocolError):
                    self._emit("protocol_error", str(e))
            except Exception:  # a bug: log it and keep trying, the daemon must not lose the arm
                self._log.exception("robot reconnect attempt crashed", attempt=self._attempt)

    def backoff_s(self, attempt: int) -> float:
        """Delay (s) before reconnect attempt ``attempt`` (0-based): 0.1·2^attempt s capped
        at reconnect_max_s, shortened by up to ``jitter`` of itself."""
        cap_s = self.config.reconnect_max_s
        delay_s = min(cap_s, RECONNECT_BASE_S * 2.0 ** min(attempt, 60))
        if self._jitter:
            delay_s *= 1.0 - self._jitter * self._rng.random()
        return delay_s

    async def _serve(self, session: _Session) -> str:
        """Run the reader and the keep-alive until either ends; return why the link is down."""
        tasks = [
            asyncio.create_task(self._read_loop(session), name="robot-link-read"),
            asyncio.create_task(self._keepalive(session), name="robot-link-keepalive"),
        ]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        error = next(iter(done)).exception()
        if isinstance(error, LinkError):
            return str(error)
        if error is not None:  # a bug: report it as the reason, keep the daemon alive
            self._log.error("robot link task failed", exc_info=error)
            return f"internal error: {error!r}"
        return "session ended"

    async def _read_loop(self, session: _Session) -> None:
        where = f"{self.host}:{self.port}"
        while True:
            data = await _read(session.reader, where)
            for item in session.framer.feed(data):
                self._last_heard_loop_s = asyncio.get_running_loop().time()
                if isinstance(item, ProtocolError):
                    self._protocol_error(str(item))
                    continue
                self.recorder.record_in(item)
                msg = self._decode(item)
                if msg is not None:
                    self._handle(msg, where)

    def _handle(self, msg: wire.ControllerMessage, where: str) -> None:
        now = self._clock()
        if isinstance(msg, wire.Ack):
            q = _rad(msg.q)
            sent = self._sent_s.pop(msg.tick, None)
            ack = Ack(msg.tick, msg.ok, msg.reason, q, now, None if sent is None else now - sent)
            self._acks[msg.tick] = ack
            _trim(self._acks)
            self._latest_ack = ack
            self._actual = (q, now)
        elif isinstance(msg, wire.State):
            self._actual = (_rad(msg.q), now)
        elif isinstance(msg, wire.Heartbeat):
            pass  # heard: that is all a heartbeat says
        elif isinstance(msg, wire.Error):
            if msg.code in ("version", "replaced"):
                raise LinkDown(f"{where}: controller error {msg.code}: {msg.reason}")
            self._protocol_error(f"controller error {msg.code}: {msg.reason}")
        else:  # a second hello
            self._protocol_error("controller sent hello in the middle of a session")

    async def _keepalive(self, session: _Session) -> None:
        """Heartbeat every heartbeat_s; raise LinkTimeout after timeout_s of silence.

        Runs on the event loop's clock (real time), whatever ``clock`` was injected:
        the wake time is computed, not slept in fixed steps.
        """
        loop = asyncio.get_running_loop()
        period_s, timeout_s = self.config.heartbeat_s, self.config.timeout_s
        next_hb_s = loop.time()
        while True:
            now = loop.time()
            silent_s = now - self._last_heard_loop_s
            if silent_s >= timeout_s:
                raise LinkTimeout(f"nothing heard from the controller for {silent_s:.3g} s "
                                  f"(timeout {timeout_s:g} s)")
            if now >= next_hb_s:
                self._hb_n += 1
                self._write(wire.Heartbeat(n=self._hb_n), session)
                next_hb_s = max(next_hb_s + period_s, now)  # late ticks do not pile up
            wake_s = min(next_hb_s, self._last_heard_loop_s + timeout_s)
            await asyncio.sleep(max(wake_s - loop.time(), 0.0))

    # ------------------------------------------------------------------ helpers

    def _write(self, msg: wire.PcMessage, session: _Session | None = None) -> None:
        self._write_line(wire.encode(msg), session)

    def _write_line(self, line: bytes, session: _Session | None = None) -> None:
        """Hand one encoded line (with its ``\n``) to the session's socket."""
        session = session or self._session
        if session is None or session.writer.is_closing():
            raise LinkDown(f"robot link to {self.host}:{self.port} is down")
        session.write(line)
        self.recorder.record_out(line[:-1])  # frames are recorded without their "\n"
        if session.writer.transport.get_write_buffer_size() > _MAX_WRITE_BUFFER:
            session.abort()  # the reader sees the reset and reports link_down
            raise LinkDown("controller does not read: write buffer full, connection dropped")

    def _decode(self, line: bytes) -> wire.ControllerMessage | None:
        try:
            return wire.decode_controller(line)
        except ProtocolError as e:
            self._protocol_error(str(e))
            return None

    def _protocol_error(self, reason: str) -> None:
        self.recorder.note(f"protocol error: {reason}")
        now = self._clock()
        if self._last_dump_s is None or now - self._last_dump_s >= _DUMP_EVERY_S:
            self._last_dump_s = now  # a peer that spews garbage must not flood the log
            self._log.warning("robot protocol error", reason=reason, frames=self.recorder.lines())
        else:
            self._log.warning("robot protocol error", reason=reason)
        self._emit("protocol_error", reason)

    def _emit(self, kind: str, reason: str) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(kind, reason)
        except Exception:  # a broken callback must not take the link down
            self._log.exception("robot link on_event callback failed", kind=kind)


async def open_robot_link(
    config: RobotLinkConfig,
    arm: Arm,
    on_event: EventCallback | None = None,
    *,
    cell_id: str = "cell1",
    q0_rad: Sequence[float] | None = None,
    **link_options: Any,
) -> tuple[TcpRobotLink, RobotSimulator | None]:
    """Open the robot link the config names; return ``(link, simulator or None)``.

    ``driver = "tcp"``: connect to ``config.host:config.port``. ``driver = "sim"``:
    start a :class:`~scand.links.sim.robot.RobotSimulator` of ``arm`` on
    ``config.host`` (port ``config.port``, 0 = any free one), starting at ``q0_rad``,
    and connect to it through the same TCP code. The link comes back connected; a
    failed first connect raises (the simulator is stopped again). The caller closes
    the link, then stops the simulator. ``link_options`` go to :class:`TcpRobotLink`.
    """
    simulator: RobotSimulator | None = None
    port = config.port
    if config.driver == "sim":
        from scand.links.sim.robot import RobotSimulator  # imported only when chosen

        simulator = RobotSimulator(
            arm, host=config.host, port=config.port, q0=q0_rad, watchdog_s=config.timeout_s
        )
        port = await simulator.start()
    link = TcpRobotLink(
        config, arm=arm, port=port, on_event=on_event, cell_id=cell_id, **link_options
    )
    try:
        await link.connect()
    except BaseException:
        await link.close()
        if simulator is not None:
            await simulator.stop()
        raise
    return link, simulator


# ---------------------------------------------------------------------- helpers


def _deg(q_rad: Sequence[float]) -> wire.Joints:
    return tuple(math.degrees(v) for v in q_rad)  # type: ignore[return-value]


def _rad(q_deg: Sequence[float]) -> tuple[float, ...]:
    return tuple(math.radians(v) for v in q_deg)


def _trim(d: OrderedDict[int, Any]) -> None:
    while len(d) > _ACKS_KEPT:
        d.popitem(last=False)


async def _read(reader: asyncio.StreamReader, where: str) -> bytes:
    """The next bytes from the controller; LinkDown on EOF or a socket error."""
    try:
        data = await reader.read(_READ_CHUNK)
    except OSError as e:
        raise LinkDown(f"{where}: {e.strerror or e}") from None
    if not data:
        raise LinkDown(f"{where}: the controller closed the connection")
    return data


async def _close_writer(writer: asyncio.StreamWriter) -> None:
    writer.close()
    with contextlib.suppress(OSError, TimeoutError):
        async with asyncio.timeout(1.0):
            await writer.wait_closed()
