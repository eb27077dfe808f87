"""Deterministic replays of a recording through the real daemon, on virtual time.

:func:`replay_through_daemon` runs :func:`~scand.daemon.daemon.run_daemon` with the three
device simulators (``sim=True``), the planner waited for on every tick
(``planner_deadline=False``) and a :class:`ReplayClock`: virtual time that jumps from
deadline to deadline like :class:`~scand.daemon.loop.VirtualClock`, but holds at each one
until the harness has done its part (``before(t)``, awaited in real time):

1. it publishes every recorded sample whose time falls at or before the coming deadline —
   through a real Zenoh session connected to the daemon, with the sample's own encoding and
   payload bytes — and waits until the daemon's bus has admitted each one (``Bus.stats()``:
   ``samples``) and the loop has taken them (``depth`` 0);
2. it waits until the three links have answered their commands (no link task in flight), so
   that every command of a tick reaches its simulator before the next tick;
3. it reads what the simulators received since the last deadline: the table's setpoints, the
   robot's joint targets, the probe's pulses.

So a sample recorded at ``t`` enters the daemon before the first tick due at or after
``start + t`` (``start``: ``lead_ticks`` ticks after the first tick), whatever Zenoh's real
delivery time, and each run of the same recording gives the same ticks, the same planner
questions and the same commands. The run stops (``stop_event``) once every sample is in and
the path is done or cut, or once the daemon has waited ``tail_ticks`` ticks for a location
that will not come (a recording without its end). The links' timeouts are widened
(:func:`replay_config`), so a busy machine slows a replay down instead of failing a link.

The command stream (:attr:`DaemonReplay.stream`) is what the daemon sent to the three links,
tick by tick, as canonical JSON lines (floats in Python's shortest round-trip form), with the
events the daemon published (kind, tick, seq); nothing measured or timed on the wall clock is
in it (encoder angles, the arm's reported joints, acks, jitter, CPU). Its header names the
recording, the planner and Δt.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
import zenoh

from scand.cell import Cell
from scand.config import Config, default_config
from scand.daemon.daemon import DaemonSummary, Running, run_daemon
from scand.daemon.demo import start_pose
from scand.daemon.loop import VirtualClock
from scand.daemon.zenoh_config import free_loopback_port
from scand.links import robot_wire
from scand.links.errors import ProtocolError
from scand.planning.interface import Planner
from scand.replay.format import RecordedSample, Recording
from scand.replay.live import in_thread, matching, open_session, session_config
from scand.toolpath import Location, decode_payload, pose_matrix

__all__ = [
    "LINK_TIMEOUT_S",
    "STREAM_FORMAT",
    "STREAM_VERSION",
    "DaemonReplay",
    "ReplayClock",
    "ReplayError",
    "SentCommands",
    "replay_config",
    "replay_through_daemon",
]

STREAM_FORMAT = "scand-command-stream"
"""The command stream header's ``format``."""

STREAM_VERSION = 1

#: Events left out of the stream: their text or their occurrence depends on the wall clock
#: or the machine (ports, counts of late ticks).
UNCOMPARED_EVENTS = frozenset({"started", "stopped", "late"})

LINK_TIMEOUT_S = 5.0
"""s, the links' timeouts in a replay (:func:`replay_config`)."""

_WAIT_S = 10.0  # s, longest real-time wait for the bus or a link at one deadline
_HOLD_POLL_S = 5e-5  # s, poll interval while holding the loop's thread for the bus
_TOLERANCE_DEG = 1e-9  # deg, records and simulators agree within (rad→deg in two places)


class ReplayError(RuntimeError):
    """A replay through the daemon could not be made deterministic (a sample not admitted, a
    link that does not answer, a run that does not end)."""


class ReplayClock(VirtualClock):
    """:class:`~scand.daemon.loop.VirtualClock` that awaits ``before(t)`` (in real time) at
    each deadline ``t`` (s, virtual) before jumping to it."""

    def __init__(self, before: Callable[[float], Awaitable[None]], t0: float = 0.0) -> None:
        super().__init__(t0)
        self._before = before
        self.deadlines = 0  # deadlines waited for

    async def wait_until(self, t: float, poll: Callable[[], None] | None = None) -> None:
        """Run ``before(t)``, then jump to ``t`` (never back) and yield once."""
        self.deadlines += 1
        await self._before(max(self.t, t))
        await super().wait_until(t, poll)


@dataclass
class SentCommands:
    """What the simulators received (interface units: deg, deg/s, deg/s²)."""

    table: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # tick → θ ω α
    robot: dict[int, list[float]] = field(default_factory=dict)  # tick → q
    probe: list[tuple[int, int]] = field(default_factory=list)  # (seq, tick) pulses
    problems: list[str] = field(default_factory=list)  # frames the tap could not read


@dataclass
class DaemonReplay:
    """One replay through the daemon."""

    stream: list[str]  # the command stream, canonical JSON lines, header first
    records: list[dict[str, Any]]  # the state records published
    events: list[dict[str, Any]]  # the events published
    sent: SentCommands  # what the simulators received
    mismatches: list[str]  # where the records and the simulators disagree
    summary: DaemonSummary
    delivered: int  # samples published to the daemon
    ticks: int  # ticks run
    wall_s: float  # s, real time of the whole run

    def text(self) -> str:
        """The command stream as one text (lines ending in ``\\n``)."""
        return "".join(line + "\n" for line in self.stream)


def replay_config(config: Config | None = None, *, port: int | None = None,
                  link_timeout_s: float = LINK_TIMEOUT_S) -> Config:
    """``config`` (default: the built-in cell) for a replay: the daemon's Zenoh session
    listening on loopback port ``port`` only (default: a free one), scouting off, and the
    links' reply and silence timeouts widened to ``link_timeout_s`` (s).

    On virtual time the harness waits for every answer anyway; a wide timeout keeps a
    machine too busy to pass bytes through a pseudo-terminal within the usual 0.2 s from
    turning into a link failure (and a cut path) in one run and not in the next."""
    config = config if config is not None else default_config()
    zcfg = msgspec.structs.replace(
        config.zenoh, mode="peer", listen=(f"tcp/127.0.0.1:{port or free_loopback_port()}",),
        connect=(), multicast_scouting=False, gossip_scouting=False)
    d = config.devices
    devices = msgspec.structs.replace(
        d,
        table=msgspec.structs.replace(d.table, timeout_s=max(d.table.timeout_s, link_timeout_s)),
        probe=msgspec.structs.replace(d.probe, timeout_s=max(d.probe.timeout_s, link_timeout_s)),
        robot=msgspec.structs.replace(d.robot, timeout_s=max(d.robot.timeout_s, link_timeout_s)),
    )
    return msgspec.structs.replace(config, zenoh=zcfg, devices=devices)


def first_pose(recording: Recording, dt: float) -> np.ndarray | None:
    """The pose ``(4, 4)`` (mm, W) of the recording's first valid location, or None."""
    for sample in recording.samples:
        if sample.kind != "put":
            continue
        for item in decode_payload(sample.payload, sample.encoding, dt=dt):
            if isinstance(item, Location):
                return pose_matrix(item)
    return None


class _SimTap:
    """Reads what the simulators received, at each deadline (the links idle)."""

    def __init__(self, running: Running) -> None:
        self.running = running
        self.sent = SentCommands()
        robot_sim = running.robot_sim
        self._robot_seen = 0 if robot_sim is None else robot_sim.recorder.total
        self._fired: list[tuple[int, int]] | None = None
        self._fired_seen = 0

    def poll(self) -> None:
        r, sent = self.running, self.sent
        if r.table_sim is not None and (sp := r.table_sim.last_setpoint) is not None:
            tick, theta, omega, alpha = sp
            sent.table.setdefault(int(tick), (theta, omega, alpha))
        if r.robot_sim is not None:
            self._poll_robot()
        if r.probe_sim is not None:
            fired = r.probe_sim.fired
            if fired is not self._fired:  # armed again: a new list
                self._fired, self._fired_seen = fired, 0
            sent.probe.extend(fired[self._fired_seen:])
            self._fired_seen = len(fired)

    def _poll_robot(self) -> None:
        robot_sim = self.running.robot_sim
        assert robot_sim is not None
        recorder = robot_sim.recorder
        new = recorder.total - self._robot_seen
        self._robot_seen = recorder.total
        if new <= 0:
            return
        frames = recorder.frames()[-new:]
        if len(frames) < new:
            self.sent.problems.append(f"robot simulator: {new - len(frames)} frames lost")
        for frame in frames:
            if frame.direction != "in":
                continue
            if frame.size > len(frame.data):
                self.sent.problems.append(f"robot simulator: a {frame.size}-byte frame cut")
                continue
            try:
                msg = robot_wire.decode_pc(frame.data)
            except ProtocolError as err:
                self.sent.problems.append(f"robot simulator: {err}")
                continue
            if isinstance(msg, robot_wire.Target):
                self.sent.robot.setdefault(msg.tick, [float(v) for v in msg.q])


class _Feeder:
    """Publishes recorded samples to the daemon through a real Zenoh session and waits until
    its bus has admitted them and the loop has taken them."""

    def __init__(self, config: Config) -> None:
        self.zcfg = session_config(config.zenoh)
        self.key = f"{config.key_prefix}/toolpath"
        self.session: zenoh.Session | None = None
        self.pub: zenoh.Publisher | None = None
        self.put = 0  # samples published

    async def open(self) -> None:
        self.session = await in_thread(open_session, self.zcfg)
        self.pub = self.session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        await _until(lambda: matching(self.pub), "the daemon's toolpath subscriber to match")

    async def deliver(self, samples: Sequence[RecordedSample], running: Running) -> None:
        assert self.pub is not None
        bus = running.bus
        base = bus.stats().samples - self.put  # samples the bus had from elsewhere
        for sample in samples:
            if sample.kind == "delete":
                self.pub.delete()
            elif sample.encoding:
                self.pub.put(sample.payload, encoding=zenoh.Encoding(sample.encoding))
            else:
                self.pub.put(sample.payload)
            self.put += 1
        want = base + self.put
        # Hold the loop's thread (as RealClock does before a deadline) until Zenoh's thread
        # has admitted every sample: the bus's wake-up of the loop then runs after the sample
        # is in its inbox, and the loop's listener takes it at once, every run alike.
        deadline = time.monotonic() + _WAIT_S
        while bus.stats().samples < want:
            if time.monotonic() > deadline:
                raise ReplayError(f"replay: waited {_WAIT_S:g} s for the bus to admit sample "
                                  f"{self.put} ({bus.stats()})")
            time.sleep(_HOLD_POLL_S)
        await _until(lambda: bus.stats().depth == 0,
                     f"the loop to take sample {self.put} from the bus")

    async def close(self) -> None:
        pub, self.pub = self.pub, None
        session, self.session = self.session, None
        if pub is not None:
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        if session is not None:
            await in_thread(session.close)


async def _until(cond: Callable[[], bool], what: str, timeout_s: float = _WAIT_S) -> None:
    """Wait (real time) until ``cond()``; first a few bare turns of the event loop, then
    short sleeps. Raises :class:`ReplayError` naming ``what`` after ``timeout_s``."""
    for _ in range(8):
        if cond():
            return
        await asyncio.sleep(0)
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise ReplayError(f"replay: waited {timeout_s:g} s for {what}")
        await asyncio.sleep(1e-4)


class _Harness:
    def __init__(self, config: Config, recording: Recording, *, lead_ticks: int,
                 tail_ticks: int) -> None:
        self.config = config
        self.dt = config.cell.dt
        self.samples = recording.samples
        self.lead_ticks = lead_ticks
        self.tail_ticks = tail_ticks
        self.stop = asyncio.Event()
        self.running: Running | None = None
        self.tap: _SimTap | None = None
        self.feeder = _Feeder(config)
        self.records: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.start: float | None = None  # s, virtual time of the recording's t = 0
        self.next = 0  # index of the next sample to publish

    def on_ready(self, running: Running) -> None:
        self.running = running
        self.tap = _SimTap(running)

    def on_publish(self, kind: str, payload: dict[str, Any]) -> None:
        (self.records if kind == "state" else self.events).append(payload)

    async def before(self, t: float) -> None:
        running, tap = self.running, self.tap
        if running is None or tap is None:
            raise ReplayError("replay: the daemon ticks before it is ready")
        if self.start is None:
            await self.feeder.open()
            self.start = t + self.lead_ticks * self.dt
        due: list[RecordedSample] = []
        while (self.next < len(self.samples)
               and self.start + self.samples[self.next].t <= t + 1e-9):
            due.append(self.samples[self.next])
            self.next += 1
        if due:
            await self.feeder.deliver(due, running)
        loop = running.loop
        await _until(lambda: loop.links_idle, "the links to answer their commands")
        tap.poll()
        if self.next < len(self.samples) or self.stop.is_set():
            return
        cycle = running.cycle
        if (cycle.maps is not None and cycle.path_done) or cycle.stalled_for > self.tail_ticks:
            self.stop.set()  # every sample in, and the path over, or waiting for more


def _num(x: float) -> float:
    """``x`` with -0.0 written as 0.0 (a sign of zero is no command difference)."""
    return x + 0.0


def _close(a: Sequence[float], b: Sequence[float]) -> bool:
    return len(a) == len(b) and all(abs(x - y) <= _TOLERANCE_DEG for x, y in zip(a, b,
                                                                                strict=True))


def _stream(name: str, config: Config, planner: str, records: list[dict[str, Any]],
            events: list[dict[str, Any]], sent: SentCommands) -> tuple[list[str], list[str]]:
    """The canonical command stream and the record/simulator disagreements."""
    dumps = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False, allow_nan=True).encode
    lines = [dumps({"format": STREAM_FORMAT, "version": STREAM_VERSION, "recording": name,
                    "planner": planner, "dt": config.cell.dt})]
    mismatches = list(sent.problems)
    pulses = {tick: seq for seq, tick in sent.probe}
    if len(pulses) != len(sent.probe):
        mismatches.append("probe: two pulses at one tick")
    for r in records:
        tick = int(r["tick"])
        table = sent.table.get(tick)
        q = sent.robot.get(tick)
        seq = pulses.get(tick)
        if table is None:
            mismatches.append(f"tick {tick}: no table setpoint reached the simulator")
        elif not _close(table[:2], (r["theta"], r["omega"])):
            mismatches.append(f"tick {tick}: table got θ ω {table[:2]}, record says "
                              f"{r['theta']!r} {r['omega']!r}")
        if q is not None and (r["q"] is None or not _close(q, r["q"])):
            mismatches.append(f"tick {tick}: robot got {q}, record says {r['q']}")
        if seq != r["seq"]:
            mismatches.append(f"tick {tick}: probe fired {seq}, record says {r['seq']}")
        lines.append(dumps({
            "tick": tick,
            "theta": None if table is None else _num(table[0]),
            "omega": None if table is None else _num(table[1]),
            "alpha_ff": None if table is None else _num(table[2]),
            "alpha": _num(float(r["alpha"])),
            "q": None if q is None else [_num(v) for v in q],
            "seq": seq,
            "step": r.get("step"),
            "planner": r.get("planner"),
            "fallback": r.get("fallback"),
        }))
    ticks = {int(r["tick"]) for r in records}
    for what, got in (("table", sent.table), ("robot", sent.robot), ("probe", pulses)):
        extra = sorted(set(got) - ticks)
        if extra:
            mismatches.append(f"{what}: commands at ticks without a record: {extra[:5]}")
    for e in events:
        if e.get("kind") in UNCOMPARED_EVENTS:
            continue
        item: dict[str, Any] = {"event": e.get("kind"), "tick": e.get("tick"), "seq": e.get("seq")}
        if e.get("seq_last") is not None:
            item["seq_last"] = e["seq_last"]
        if e.get("link") is not None:
            item["link"] = e["link"]
        lines.append(dumps(item))
    return lines, mismatches


async def replay_through_daemon(
    config: Config,
    recording: Recording,
    *,
    name: str = "recording",
    planner: Planner | None = None,
    lead_ticks: int = 1,
    tail_ticks: int | None = None,
    timeout_s: float = 120.0,
) -> DaemonReplay:
    """Replay ``recording`` through the real daemon of ``config`` with the simulated cell, on
    virtual time, deterministically (see the module docstring).

    ``config``: the cell and daemon (see :func:`replay_config` for the Zenoh endpoint and
    the links' timeouts); ``name`` goes into the stream's header; ``planner``: a planner
    object instead of ``config.daemon.planner``; ``lead_ticks``: ticks the daemon runs
    before the recording's t = 0; ``tail_ticks``: how long (ticks) the daemon may wait for
    a next location once every sample is in (default twice the stall timeout's ticks plus
    10); ``timeout_s`` (s, real time): the longest the whole run may take. The simulated
    arm starts where the first valid location is reached (as the demo's does).
    Raises :class:`ReplayError` when a step cannot be completed in time.
    """
    cell = Cell.from_config(config.cell)
    if tail_ticks is None:
        tail_ticks = 2 * max(1, math.ceil(config.daemon.stall_timeout_s / cell.dt - 1e-9)) + 10
    harness = _Harness(config, recording, lead_ticks=lead_ticks, tail_ticks=tail_ticks)
    pose = first_pose(recording, cell.dt)
    q0 = None if pose is None else start_pose(cell, pose[None])
    clock = ReplayClock(harness.before)
    t0 = time.perf_counter()
    try:
        async with asyncio.timeout(timeout_s):
            summary = await run_daemon(
                config, sim=True, stop_event=harness.stop, clock=clock, planner=planner,
                robot_q0_rad=q0, planner_deadline=False, on_publish=harness.on_publish,
                on_ready=harness.on_ready)
    except TimeoutError:
        raise ReplayError(f"replay: the daemon run did not end within {timeout_s:g} s "
                          f"({harness.next} of {len(recording.samples)} samples in, "
                          f"{clock.deadlines} deadlines)") from None
    finally:
        await harness.feeder.close()
    wall_s = time.perf_counter() - t0
    assert harness.tap is not None
    harness.tap.poll()  # the last tick's commands
    lines, mismatches = _stream(name, config, summary.planner, harness.records, harness.events,
                                harness.tap.sent)
    return DaemonReplay(lines, harness.records, harness.events, harness.tap.sent, mismatches,
                        summary, harness.feeder.put, summary.loop["ticks"], wall_s)
