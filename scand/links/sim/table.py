"""A simulated rotary-table controller speaking the RS232 frame protocol of the real one.

:class:`TableModel` is the drive, with no I/O: a second-order tracking loop with
saturation, integrated in fixed sub-steps on whatever clock the caller passes. The
table never exceeds its own ``omega_max`` / ``alpha_max``: every sub-step clips the
acceleration to ±α_max and the speed to ±ω_max, and the position integrates the
clipped values exactly (``θ += ω h + a h²/2``).

Tracking law (rad, s) toward the reference extrapolated from the last setpoint
``(t₀, θ_sp, ω_ff, α_ff)``, ``θ_ref = θ_sp + ω_ff τ + α_ff τ²/2``,
``ω_ref = ω_ff + α_ff τ``, ``τ = t − t₀``, with ``e = θ_ref − θ``::

    v = clip(ω_ref + sign(e) · min(K_P |e|, √(α_max |e|)), ±ω_max)   # braking-limited demand
    a = clip(α_ref + (v − ω) / T_V, ±α_max)                            # speed loop

``K_P = 1/(4 T_V)`` makes the small-error loop critically damped (time constant
2 T_V = 0.1 s); ``√(α_max |e|)`` is the speed from which the table can still brake to
the reference at α_max / 2, so large moves arrive without overshoot.

STOP (or a fault, or the setpoint watchdog) decelerates at exactly α_max to rest,
then holds that angle. A new setpoint resumes tracking.

:class:`TableSimulator` serves the model on a pty or TCP
(:class:`~scand.links.sim.pty.SimulatedDevice`), answers every request of
:mod:`scand.links.table_wire`, quantises the encoder like a real one (default 2²⁰
counts per turn) and injects faults: :meth:`~TableSimulator.corrupt_next_checksum`,
:meth:`~TableSimulator.corrupt_checksums` (every reply, until turned off),
:meth:`~TableSimulator.split_next_frame`, :meth:`~TableSimulator.truncate_next_frame`,
:meth:`~TableSimulator.set_fault`, and the shared ``send_garbage`` / ``set_silent`` /
``set_unplugged`` / ``hang_up``. What it was told is kept for the tests:
:attr:`~TableSimulator.setpoints` (every setpoint it accepted, with its arrival time).
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Literal, NamedTuple

from scand.links import table_wire as wire
from scand.links.sim.pty import SimulatedDevice
from scand.links.table_wire import Cmd, NakCode, TableFlags

__all__ = ["Setpoint", "TableModel", "TableSimulator"]

Mode = Literal["hold", "track", "stop"]

T_V = 0.05  # s, time constant of the speed loop
K_P = 1.0 / (4.0 * T_V)  # 1/s, position gain: critically damped with T_V
STEP_S = 1e-3  # s, integration sub-step
MOVING_RAD_S = 1e-6  # rad/s, speed above which the table counts as moving
SETPOINTS_KEPT = 10_000  # setpoints remembered by TableSimulator.setpoints


class Setpoint(NamedTuple):
    """One setpoint the simulator accepted (interface units, as on the wire)."""

    t_s: float  # s, the simulator's clock when it arrived
    tick: int  # the daemon tick it is for
    theta_deg: float  # deg, the commanded angle
    omega_deg_s: float  # deg/s, the speed feed-forward
    alpha_deg_s2: float  # deg/s², the acceleration feed-forward


def _clip(x: float, limit: float) -> float:
    return max(-limit, min(limit, x))


class TableModel:
    """The table drive's dynamics (rad, rad/s, rad/s², s on the caller's clock).

    ``watchdog_s``: while tracking, a setpoint older than this stops the table (as
    STOP would); None disables the watchdog.
    """

    def __init__(
        self,
        omega_max_rad_s: float,
        alpha_max_rad_s2: float,
        *,
        t0_s: float = 0.0,
        theta0_rad: float = 0.0,
        watchdog_s: float | None = 1.0,
    ) -> None:
        if not (omega_max_rad_s > 0 and alpha_max_rad_s2 > 0):
            raise ValueError("omega_max and alpha_max must be > 0")
        self.omega_max = omega_max_rad_s  # rad/s, the drive's speed limit
        self.alpha_max = alpha_max_rad_s2  # rad/s², the drive's acceleration limit
        self.watchdog_s = watchdog_s  # s, setpoint age that stops the table; None: off
        self.t_s = t0_s  # s, time the state below belongs to
        self.theta_rad = theta0_rad  # rad, table angle (unwrapped)
        self.omega_rad_s = 0.0  # rad/s, table speed
        self.alpha_rad_s2 = 0.0  # rad/s², acceleration over the last sub-step
        self.mode: Mode = "hold"
        self.at_limit = False  # the last sub-step saturated speed or acceleration
        self.watchdog_tripped = False  # the current stop is the watchdog's
        self._ref = (t0_s, theta0_rad, 0.0, 0.0)  # t₀ s, θ_sp rad, ω_ff rad/s, α_ff rad/s²

    # ------------------------------------------------------------------ commands

    def setpoint(
        self, t_s: float, theta_rad: float, omega_rad_s: float, alpha_rad_s2: float
    ) -> None:
        """Track ``θ`` with feed-forward ``ω``, ``α`` from ``t_s`` on (clipped to the limits)."""
        self.advance(t_s)
        omega_ff = _clip(omega_rad_s, self.omega_max)
        alpha_ff = _clip(alpha_rad_s2, self.alpha_max)
        self._ref = (self.t_s, theta_rad, omega_ff, alpha_ff)
        self.mode = "track"
        self.watchdog_tripped = False

    def stop(self, t_s: float) -> None:
        """Decelerate at α_max to rest from ``t_s`` on, then hold."""
        self.advance(t_s)
        self._begin_stop()

    @property
    def moving(self) -> bool:
        """True while |ω| > MOVING_RAD_S."""
        return abs(self.omega_rad_s) > MOVING_RAD_S

    def flags(self) -> TableFlags:
        """MOVING, AT_LIMIT, STOPPING and WATCHDOG as they stand now."""
        flags = TableFlags.NONE
        if self.moving:
            flags |= TableFlags.MOVING
        if self.at_limit:
            flags |= TableFlags.AT_LIMIT
        if self.mode == "stop":
            flags |= TableFlags.STOPPING
        if self.watchdog_tripped:
            flags |= TableFlags.WATCHDOG
        return flags

    # ------------------------------------------------------------------ dynamics

    def advance(self, t_s: float) -> None:
        """Integrate up to ``t_s`` (earlier times are ignored: the clock never goes back)."""
        while self.t_s < t_s:
            if self.mode == "hold":  # at rest, holding: nothing changes
                self.t_s = t_s
                self.alpha_rad_s2 = 0.0
                self.at_limit = False
                return
            if self._watchdog_due():
                self.watchdog_tripped = True
                self._begin_stop()
            h = min(STEP_S, t_s - self.t_s)
            if self.mode == "track":
                self._integrate(self._track_accel(), h)
            elif abs(self.omega_rad_s) > self.alpha_max * h:  # braking at α_max
                self.at_limit = True
                self._integrate(-math.copysign(self.alpha_max, self.omega_rad_s), h)
            else:  # comes to rest within this sub-step
                self._integrate(-self.omega_rad_s / h, h)
                self.omega_rad_s = 0.0
                self.mode = "hold"

    def _watchdog_due(self) -> bool:
        return (
            self.mode == "track"
            and self.watchdog_s is not None
            and self.t_s - self._ref[0] >= self.watchdog_s
        )

    def _begin_stop(self) -> None:
        self.mode = "stop" if self.omega_rad_s != 0.0 else "hold"

    def _track_accel(self) -> float:
        t0, theta_sp, omega_ff, alpha_ff = self._ref
        tau = self.t_s - t0
        omega_ref = omega_ff + alpha_ff * tau
        e = theta_sp + omega_ff * tau + 0.5 * alpha_ff * tau * tau - self.theta_rad
        correction = min(K_P * abs(e), math.sqrt(self.alpha_max * abs(e)))
        v_raw = omega_ref + math.copysign(correction, e)
        v = _clip(v_raw, self.omega_max)
        a_raw = alpha_ff + (v - self.omega_rad_s) / T_V
        a = _clip(a_raw, self.alpha_max)
        self.at_limit = v != v_raw or a != a_raw
        return a

    def _integrate(self, a: float, h: float) -> None:
        omega = self.omega_rad_s + a * h
        if abs(omega) > self.omega_max:  # reach ω_max exactly, then coast at it
            omega = math.copysign(self.omega_max, omega)
            a = (omega - self.omega_rad_s) / h
            self.at_limit = True
        self.theta_rad += self.omega_rad_s * h + 0.5 * a * h * h
        self.omega_rad_s = omega
        self.alpha_rad_s2 = a
        self.t_s += h


class TableSimulator(SimulatedDevice):
    """A table controller on a pty or TCP: the frame protocol over a :class:`TableModel`.

    Limits in interface units (deg/s, deg/s²), as in ``[devices.table]``. ``clock``
    (s, monotonic by default) is read at every request, so a test can drive time.
    ``counts_per_turn`` quantises the encoder angle (floor to a count); None reports
    the exact angle.
    """

    def __init__(
        self,
        omega_max_deg_s: float = 40.0,
        alpha_max_deg_s2: float = 30.0,
        *,
        clock: Callable[[], float] = time.monotonic,
        counts_per_turn: int | None = 2**20,
        theta0_deg: float = 0.0,
        watchdog_s: float | None = 1.0,
    ) -> None:
        super().__init__()
        self.clock = clock
        self.counts_per_turn = counts_per_turn
        self.model = TableModel(
            math.radians(omega_max_deg_s),
            math.radians(alpha_max_deg_s2),
            t0_s=clock(),
            theta0_rad=math.radians(theta0_deg),
            watchdog_s=watchdog_s,
        )
        self.framing = wire.FramingStats()  # what the simulator received and dropped
        self._parser = wire.FrameParser(self.framing)
        self.requests: Counter[int] = Counter()  # good frames received, by command byte
        # the last setpoint accepted: tick, θ deg, ω deg/s, α deg/s²
        self.last_setpoint: tuple[int, float, float, float] | None = None
        # every setpoint accepted (the last SETPOINTS_KEPT), in arrival order
        self.setpoints: deque[Setpoint] = deque(maxlen=SETPOINTS_KEPT)
        self.fault = False  # the drive is in fault (setpoints refused)
        self._corrupt_next = False
        self._corrupt_all = False
        self._split_next = False
        self._truncate_next = False

    # ------------------------------------------------------------ fault injection

    def corrupt_next_checksum(self) -> None:
        """The next reply goes out with a wrong CRC."""
        self._corrupt_next = True

    def corrupt_checksums(self, on: bool = True) -> None:
        """While on, every reply goes out with a wrong CRC (a noisy line: the link drops
        each one and its request times out); the requests are still acted on."""
        self._corrupt_all = on

    def split_next_frame(self) -> None:
        """The next reply goes out in two pieces, 5 ms apart (the link must join them)."""
        self._split_next = True

    def truncate_next_frame(self) -> None:
        """The next reply loses its second half (a partial frame; that request times out)."""
        self._truncate_next = True

    def set_fault(self, fault: bool = True) -> None:
        """Put the drive in fault (it brakes to rest and refuses setpoints) or clear it."""
        self.fault = fault
        if fault:
            self.model.stop(self.clock())

    # ------------------------------------------------------------------ serving

    def encoder_deg(self) -> float:
        """The encoder angle (deg) as the controller reports it now: quantised, unwrapped."""
        deg = math.degrees(self.model.theta_rad)
        if self.counts_per_turn is None:
            return deg
        count = 360.0 / self.counts_per_turn
        return math.floor(deg / count) * count

    def flags(self) -> TableFlags:
        """The status flags a reply carries now."""
        return self.model.flags() | (TableFlags.FAULT if self.fault else TableFlags.NONE)

    def data_received(self, data: bytes) -> None:
        """Parse requests and answer each one."""
        for frame in self._parser.feed(data):
            self.requests[frame.cmd] += 1
            self.model.advance(self.clock())
            cmd, payload = self._answer(frame)
            self._reply(cmd, frame.seq, payload)

    def _answer(self, frame: wire.Frame) -> tuple[int, bytes]:
        """(reply command, payload) for one request."""
        try:
            cmd = Cmd(frame.cmd)
        except ValueError:
            return self._nak(frame.cmd, NakCode.UNKNOWN_COMMAND)
        expected = wire.SETPOINT.size if cmd is Cmd.SETPOINT else 0
        if cmd is Cmd.NAK:
            return self._nak(frame.cmd, NakCode.UNKNOWN_COMMAND)
        if len(frame.payload) != expected:
            return self._nak(frame.cmd, NakCode.BAD_LENGTH)
        if cmd is Cmd.PING:
            return wire.reply_cmd(cmd), wire.PING_REPLY.pack(wire.PROTOCOL_VERSION, self.flags())
        if cmd is Cmd.ENCODER:
            omega_deg_s = math.degrees(self.model.omega_rad_s)
            payload = wire.ENCODER_REPLY.pack(self.encoder_deg(), omega_deg_s, self.flags())
            return wire.reply_cmd(cmd), payload
        if cmd is Cmd.STOP:
            self.model.stop(self.clock())
            return wire.reply_cmd(cmd), wire.STOP_REPLY.pack(self.flags())
        return self._setpoint(frame.payload)

    def _setpoint(self, payload: bytes) -> tuple[int, bytes]:
        tick, theta, omega, alpha = wire.SETPOINT.unpack(payload)
        if not all(math.isfinite(v) for v in (theta, omega, alpha)):
            return self._nak(Cmd.SETPOINT, NakCode.BAD_VALUE)
        if self.fault:
            return self._nak(Cmd.SETPOINT, NakCode.FAULT)
        self.last_setpoint = (tick, theta, omega, alpha)
        self.setpoints.append(Setpoint(self.clock(), tick, theta, omega, alpha))
        self.model.setpoint(
            self.clock(), math.radians(theta), math.radians(omega), math.radians(alpha)
        )
        return wire.reply_cmd(Cmd.SETPOINT), wire.SETPOINT_REPLY.pack(tick, self.flags())

    @staticmethod
    def _nak(cmd: int, code: NakCode) -> tuple[int, bytes]:
        return Cmd.NAK, wire.NAK_REPLY.pack(cmd, code)

    def _reply(self, cmd: int, seq: int, payload: bytes) -> None:
        body = wire.frame_body(cmd, seq, payload)
        crc = wire.crc16(body)
        if self._corrupt_next or self._corrupt_all:
            self._corrupt_next = False
            crc ^= 0x0101
        data = bytes((wire.SOF,)) + wire.stuff(body + crc.to_bytes(2, "big"))
        if self._truncate_next:
            self._truncate_next = False
            self.send(data[: len(data) // 2])
        elif self._split_next:
            self._split_next = False
            self.send_split(data, len(data) // 2, 0.005)
        else:
            self.send(data)
