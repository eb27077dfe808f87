"""A robot controller simulator: an asyncio TCP server speaking the controller's bytes.

It models the arm the way the hardware behaves as seen from scand:

- each joint moves toward its latest accepted target at most at its speed limit
  (``arm.speed_limits`` × the target's ``speed_scale``, rad/s), independently, with
  no acceleration limit; positions are integrated exactly between events, on a
  monotonic clock or an injected one (deterministic tests);
- a target applies when it arrives (its ``at`` is kept, not waited for); targets
  with a joint outside ``arm.limits`` (beyond 1e-9 rad of rounding) or a tick not
  after the last accepted one are rejected with ``ack ok=false`` and a reason, and
  the arm keeps its previous target;
- ``hold`` (or its watchdog: nothing heard for ``watchdog_s``, or the session lost)
  makes the arm stop where it is;
- one session at a time: a new ``hello`` takes over and the older session is told
  ``error replaced`` and closed; a major version other than its own is refused
  with ``error version`` and the connection closed.

Fault injection for tests: :meth:`RobotSimulator.drop_connections`,
:meth:`~RobotSimulator.set_silent`, :meth:`~RobotSimulator.set_ack_delay`,
:meth:`~RobotSimulator.refuse_connections`, :meth:`~RobotSimulator.inject_raw`.
What it was told is kept for the tests: :attr:`~RobotSimulator.targets` (every target's
tick and whether it was accepted, with its arrival time) and
:attr:`~RobotSimulator.hold_reasons` (the reason of every ``hold``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import NamedTuple

import structlog

from scand.kinematics import LIMIT_EPS, Arm
from scand.links import robot_wire as wire
from scand.links.errors import ProtocolError
from scand.links.recorder import FlightRecorder

__all__ = ["ReceivedTarget", "RobotSimulator"]

_READ_CHUNK = 65536  # bytes per read
_KEPT = 10_000  # targets and hold reasons remembered


class ReceivedTarget(NamedTuple):
    """One target the simulator received."""

    t_s: float  # s, the simulator's clock when it arrived
    tick: int  # the target's tick
    accepted: bool  # acked ok (False: rejected)


class _Conn:
    """One accepted TCP connection."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.peer = writer.get_extra_info("peername")
        self.framer = wire.LineFramer()

    def abort(self) -> None:
        self.writer.transport.abort()


class RobotSimulator:
    """A simulated robot controller on ``host:port`` (0: a free port, see :meth:`start`).

    ``arm`` gives the joint limits (rad) and speed limits (rad/s); ``q0`` the starting
    joints (rad; default all zero, clamped into the limits). ``clock`` (monotonic s)
    drives the motion; inject one to step time by hand. ``state_period_s`` sends
    unsolicited ``state`` messages at that period (s; None: never). ``watchdog_s``:
    the arm holds after that much silence from the session (s; None: never).
    ``version`` is the protocol version it speaks; ``accept_any_version`` lets it
    talk to any major (to test the other side's check).
    """

    def __init__(
        self,
        arm: Arm,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        q0: Sequence[float] | None = None,
        clock: Callable[[], float] | None = None,
        controller_id: str = "scand-sim",
        version: str = wire.PROTOCOL_VERSION,
        accept_any_version: bool = False,
        state_period_s: float | None = None,
        watchdog_s: float | None = 1.0,
        logger: object = None,
    ) -> None:
        wire.parse_version(version)
        self.arm = arm
        self.host = host
        self._port = port
        self.controller_id = controller_id
        self.version = version
        self.accept_any_version = accept_any_version
        self.state_period_s = state_period_s
        self.watchdog_s = watchdog_s
        self._clock = clock or time.monotonic
        self._log = logger or structlog.get_logger("scand.links.sim.robot")
        self.recorder = FlightRecorder("robot-sim", clock=self._clock)
        self._lo = tuple(float(v) for v in arm.limits[:, 0])
        self._hi = tuple(float(v) for v in arm.limits[:, 1])
        self._vmax = tuple(float(v) for v in arm.speed_limits)
        start = [0.0] * wire.N_JOINTS if q0 is None else [float(v) for v in q0]
        if len(start) != wire.N_JOINTS or not all(map(math.isfinite, start)):
            raise ValueError(f"q0 must be {wire.N_JOINTS} finite joint values (rad), got {q0!r}")
        self._q = [min(max(v, lo), hi) for v, lo, hi in zip(start, self._lo, self._hi, strict=True)]
        self._target = list(self._q)
        self._scale = 1.0  # 1, speed_scale of the current target
        self._t = self._clock()  # s, time the model state refers to
        self._holding = True
        self._heard_s = self._t  # s, last message from the active session
        self._last_tick: int | None = None
        self.last_at_s: float | None = None  # s, scand clock: `at` of the last accepted target
        self._server: asyncio.Server | None = None
        self._conns: set[_Conn] = set()
        self._active: _Conn | None = None
        self._handlers: set[asyncio.Task[None]] = set()
        self._timers: set[asyncio.TimerHandle] = set()
        self._state_task: asyncio.Task[None] | None = None
        self._silent = False
        self._ack_delay_s = 0.0
        self._refusing = False
        self.targets: deque[ReceivedTarget] = deque(maxlen=_KEPT)  # in arrival order
        self.hold_reasons: deque[str] = deque(maxlen=_KEPT)  # of every hold message
        self.counts = {  # messages handled, by kind, since creation
            "connections": 0, "hellos": 0, "targets": 0, "rejected": 0, "holds": 0,
            "heartbeats": 0,
        }

    # ------------------------------------------------------------------ server

    @property
    def port(self) -> int:
        """The TCP port it listens on (after :meth:`start`)."""
        return self._port

    @property
    def connected(self) -> bool:
        """True while a session (hello exchanged) is open."""
        return self._active is not None

    async def start(self) -> int:
        """Start listening; return the port."""
        if self._server is not None:
            raise RuntimeError("RobotSimulator already started")
        await self._listen()
        if self.state_period_s is not None:
            self._state_task = asyncio.create_task(self._state_loop(), name="robot-sim-state")
        return self._port

    async def stop(self) -> None:
        """Stop listening, drop every connection, wait for the handlers. Idempotent."""
        if self._server is not None:
            self._server.close()
            self._server = None
        if self._state_task is not None:
            self._state_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._state_task
            self._state_task = None
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()
        self.drop_connections()
        await asyncio.sleep(0)  # let just-accepted connections start their handler
        self.drop_connections()
        if self._handlers:
            await asyncio.gather(*self._handlers, return_exceptions=True)

    async def _listen(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self._port)
        self._port = self._server.sockets[0].getsockname()[1]

    # ------------------------------------------------------------------ faults

    def drop_connections(self) -> None:
        """Reset every open connection now (the session is lost; the arm holds)."""
        for conn in list(self._conns):
            conn.abort()

    def set_silent(self, silent: bool) -> None:
        """While silent it neither hears nor answers anything (a network black hole);
        connections stay open. Its watchdog still runs, so the arm holds."""
        self._silent = silent

    def set_ack_delay(self, delay_s: float) -> None:
        """Send each ack ``delay_s`` seconds (real time) after its target arrived."""
        if not delay_s >= 0.0:
            raise ValueError(f"ack delay must be >= 0 s, got {delay_s!r}")
        self._ack_delay_s = float(delay_s)

    async def refuse_connections(self, refuse: bool) -> None:
        """Stop listening (connects are refused) or listen again on the same port.

        Open connections are not touched; combine with :meth:`drop_connections`.
        """
        if refuse == self._refusing:
            return
        self._refusing = refuse
        if refuse:
            if self._server is not None:
                self._server.close()
                self._server = None
        else:
            await self._listen()

    def inject_raw(self, data: bytes) -> None:
        """Write ``data`` as is to every open connection (to test the peer's parser)."""
        for conn in list(self._conns):
            if not conn.writer.is_closing():
                self.recorder.record_out(data)
                conn.writer.write(data)

    # ------------------------------------------------------------------ the arm

    def q_rad(self) -> tuple[float, ...]:
        """Actual joints (rad) now."""
        self._advance(self._clock())
        return tuple(self._q)

    @property
    def target_rad(self) -> tuple[float, ...]:
        """The target (rad) the joints move toward (their hold position when holding)."""
        self._advance(self._clock())
        return tuple(self._target)

    @property
    def holding(self) -> bool:
        """True while the arm holds (before the first target, after hold or the watchdog)."""
        self._advance(self._clock())
        return self._holding

    def _advance(self, now: float) -> None:
        """Bring the model to time ``now`` (s), firing the watchdog at its exact time."""
        if (
            self.watchdog_s is not None
            and self._active is not None
            and not self._holding
            and now - self._heard_s > self.watchdog_s
        ):
            self._move_to(self._heard_s + self.watchdog_s)
            self._hold()
        self._move_to(now)

    def _move_to(self, t: float) -> None:
        dt = t - self._t
        if dt <= 0.0:
            return
        for i in range(wire.N_JOINTS):
            err = self._target[i] - self._q[i]
            step = self._vmax[i] * self._scale * dt
            if abs(err) <= step:
                self._q[i] = self._target[i]
            else:
                self._q[i] += math.copysign(step, err)
        self._t = t

    def _hold(self) -> None:
        self._target = list(self._q)
        self._holding = True

    def _q_deg(self) -> wire.Joints:
        self._advance(self._clock())
        return tuple(math.degrees(v) for v in self._q)  # type: ignore[return-value]

    def _check_target(self, msg: wire.Target) -> tuple[list[float] | None, str]:
        """The target in rad clamped into the limits, or None and why it is refused."""
        if self._last_tick is not None and msg.tick <= self._last_tick:
            return None, f"tick {msg.tick} is not after the last accepted tick {self._last_tick}"
        q = []
        for i, (v_deg, lo, hi) in enumerate(zip(msg.q, self._lo, self._hi, strict=True)):
            v = math.radians(v_deg)
            if not lo - LIMIT_EPS <= v <= hi + LIMIT_EPS:
                return None, (
                    f"J{i + 1} target {v_deg:.6g} deg outside its limits "
                    f"[{math.degrees(lo):g}, {math.degrees(hi):g}] deg"
                )
            q.append(min(max(v, lo), hi))
        return q, ""

    # ------------------------------------------------------------------ sessions

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
            task.add_done_callback(self._handlers.discard)
        conn = _Conn(writer)
        self._conns.add(conn)
        self.counts["connections"] += 1
        try:
            while True:
                data = await reader.read(_READ_CHUNK)
                if not data:
                    break
                items = conn.framer.feed(data)
                if self._silent:
                    continue  # heard nothing
                for item in items:
                    self._receive(conn, item)
        except OSError:
            pass  # reset by the peer or by drop_connections()
        except asyncio.CancelledError:
            # The top of its own task, awaited by nobody but stop(): end quietly, or
            # Python 3.11's stream callback logs the cancellation as an error.
            pass
        finally:
            self._conns.discard(conn)
            if conn is self._active:
                self._advance(self._clock())
                self._active = None
                self._hold()  # session lost: stop where it is
            writer.transport.abort()

    def _receive(self, conn: _Conn, item: bytes | ProtocolError) -> None:
        if isinstance(item, ProtocolError):
            self._send(conn, wire.Error(code="protocol", reason=str(item)))
            return
        self.recorder.record_in(item)
        try:
            msg = wire.decode_pc(item)
        except ProtocolError as e:
            self._send(conn, wire.Error(code="protocol", reason=str(e)[:500]))
            return
        if isinstance(msg, wire.Hello):
            self._hello(conn, msg)
            return
        if conn is not self._active:
            self._send(conn, wire.Error(code="not_ready", reason="send hello first"))
            return
        self._advance(self._clock())
        self._heard_s = self._clock()
        if isinstance(msg, wire.Target):
            self._target_msg(conn, msg)
        elif isinstance(msg, wire.Hold):
            self.counts["holds"] += 1
            self.hold_reasons.append(msg.reason)
            self._hold()
            self._send(conn, wire.State(q=self._q_deg(), holding=True))
        else:  # Heartbeat
            self.counts["heartbeats"] += 1
            self._send(conn, wire.Heartbeat(n=msg.n))

    def _hello(self, conn: _Conn, msg: wire.Hello) -> None:
        self.counts["hellos"] += 1
        ours, theirs = wire.parse_version(self.version), wire.parse_version(msg.version)
        if theirs[0] != ours[0] and not self.accept_any_version:
            reason = f"controller speaks protocol {self.version}, got {msg.version}"
            self._send(conn, wire.Error(code="version", reason=reason))
            conn.writer.close()  # flushes the error, then closes
            return
        old = self._active
        if old is not None and old is not conn:
            self._send(old, wire.Error(code="replaced", reason="a new session took over"))
            old.writer.close()
        self._advance(self._clock())
        self._active = conn
        self._heard_s = self._clock()
        self._last_tick = None
        self._hold()
        self._send(conn, wire.ControllerHello(
            version=self.version, controller=self.controller_id, q=self._q_deg()
        ))

    def _target_msg(self, conn: _Conn, msg: wire.Target) -> None:
        self.counts["targets"] += 1
        q, reason = self._check_target(msg)
        if q is not None:
            self._target = q
            self._scale = msg.speed_scale
            self._holding = False
            self._last_tick = msg.tick
            self.last_at_s = msg.at
        else:
            self.counts["rejected"] += 1
        self.targets.append(ReceivedTarget(self._clock(), msg.tick, q is not None))
        if self._ack_delay_s > 0.0:
            loop = asyncio.get_running_loop()
            timer = loop.call_later(self._ack_delay_s, self._ack, conn, msg.tick, reason, q)
            self._timers.add(timer)
        else:
            self._ack(conn, msg.tick, reason, q)

    def _ack(self, conn: _Conn, tick: int, reason: str, q: list[float] | None) -> None:
        if self._timers:  # forget the delayed acks that have fired (this one included)
            now = asyncio.get_running_loop().time()
            self._timers = {t for t in self._timers if not t.cancelled() and t.when() > now}
        self._send(conn, wire.Ack(tick=tick, ok=q is not None, reason=reason, q=self._q_deg()))

    def _send(self, conn: _Conn, msg: wire.ControllerMessage) -> None:
        if self._silent or conn.writer.is_closing():
            return
        line = wire.encode(msg)
        self.recorder.record_out(line[:-1])  # frames are recorded without their "\n"
        conn.writer.write(line)

    async def _state_loop(self) -> None:
        assert self.state_period_s is not None
        while True:
            await asyncio.sleep(self.state_period_s)
            if self._active is not None:
                self._send(self._active, wire.State(q=self._q_deg(), holding=self.holding))
