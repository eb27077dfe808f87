"""The wiring: config → cell, planner, cycle, links, bus → the loop, until told to stop.

:func:`run_daemon` builds everything from a :class:`~scand.config.Config`, in this order,
closing what it opened (in reverse) whatever happens:

1. the :class:`~scand.cell.Cell` and the planner (``registry.create`` with the config's
   options for ``daemon.planner``; a test may pass its own);
2. the Zenoh :class:`~scand.daemon.bus.Bus` under ``Config.key_prefix``, with the plan
   queryable served by :func:`plan_handler`;
3. the three links through their factories (the driver each config section names;
   ``sim=True`` makes all three simulators) — each comes back connected or raises;
4. the :class:`~scand.daemon.cycle.Cycle`, starting from the table's encoder angle at rest and
   the arm's reported joints, and the :class:`~scand.daemon.deadline.PlannerRunner` with the
   budget ``deadline_fraction · Δt``;
5. the :class:`~scand.daemon.loop.Loop`, run until ``stop_event`` is set; it then cuts the
   path, brakes the table to rest within α_max, holds the arm, stops the table and disarms
   the probe.

Then the links are closed, then the simulators, then the bus. Signals are the caller's
business (``scand run`` sets ``stop_event`` on SIGTERM and SIGINT).

At start the daemon reports what the devices tell of the previous run (:class:`StartFindings`):
the ``started`` event carries the table's angle as found (``theta_found``, where the first
tick starts, at rest), its speed and status flags at the first encoder read, the probe's
count and last seq since its last ``ARM``, and ``unclean_stop``: the table controller's
watchdog had stopped the table, or it was still tracking a setpoint nobody sent any more,
so the previous run ended without a clean stop (killed, crashed, stalled, or its table link
cut). Then the probe's last seq is the last location measured of the path that was cut, and
a ``previous_run`` event repeats the report right after the next ``path_start`` (for a
generator that subscribed after the start). scand keeps no state on disk: the devices are
the record.

Under systemd (``NOTIFY_SOCKET`` set, :mod:`scand.ops.sdnotify`) the daemon says
``READY=1`` once the bus is open and the links are up, just before the first tick; the loop
pings ``WATCHDOG=1`` while its ticks run on time and updates ``STATUS=`` at most once a
second; ``STOPPING=1`` goes out when the stop is seen, before the table brakes.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import inspect
import math
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import msgspec
import numpy as np
import structlog

from scand.cell import Cell
from scand.config import Config, DevicesConfig
from scand.daemon import realtime
from scand.daemon.bus import Bus, PlanRequest
from scand.daemon.cycle import Cycle
from scand.daemon.deadline import PlannerRunner
from scand.daemon.loop import LinkEventQueue, Links, Loop, LoopClock, LoopOptions
from scand.links.errors import LinkError
from scand.links.probe import open_probe_link
from scand.links.robot import open_robot_link
from scand.links.table import TableFlags, open_table_link
from scand.ops.sdnotify import Heartbeat, Notifier
from scand.planning.interface import Planner, PlannerError, TableState

if TYPE_CHECKING:
    from collections.abc import Sequence

    from scand.links.probe import ProbeCount, SerialProbeLink
    from scand.links.robot import TcpRobotLink
    from scand.links.sim.probe import ProbeSimulator
    from scand.links.sim.robot import RobotSimulator
    from scand.links.sim.table import TableSimulator
    from scand.links.table import SerialTableLink

__all__ = ["DaemonSummary", "Running", "StartFindings", "plan_handler", "run_daemon",
           "sim_devices"]

#: Python's thread switch interval while the daemon runs (s): a planner thread computing in
#: pure Python holds the GIL for at most this long before the loop thread gets it back.
SWITCH_INTERVAL_S = 5e-4

#: Share of Δt a path's first planner step may take (its planner builds its tables then):
#: the commands it gives go out at the next deadline all the same; only the tick's spare
#: time shrinks.
FIRST_STEP_FRACTION = 0.8

#: Share of Δt by which a planner step's wait is extended, at most, for stretches in which
#: the loop's thread did not run while it waited (a freeze of the machine: the planner was
#: frozen too; :mod:`scand.daemon.deadline`): the loop keeps the rest of its share.
FREEZE_GRACE_FRACTION = 0.1

_START_REST_S = 5.0  # s, longest wait for a table found moving at start to come to rest


@dataclass
class _Devices:
    """The links and simulators opened so far; :meth:`close` closes the links, then the
    simulators, each guarded so that the others still close."""

    table: SerialTableLink | None = None
    robot: TcpRobotLink | None = None
    probe: SerialProbeLink | None = None
    table_sim: TableSimulator | None = None
    robot_sim: RobotSimulator | None = None
    probe_sim: ProbeSimulator | None = None

    async def close(self) -> None:
        log = structlog.get_logger("scand.daemon")

        async def guarded(what: str, close: Callable[[], object]) -> None:
            try:
                result = close()
                if inspect.isawaitable(result):
                    await result
            except Exception:  # every close runs, whatever one of them does
                log.exception("closing failed", what=what)

        if self.probe is not None:
            await guarded("probe link", self.probe.close)
        if self.robot is not None:
            await guarded("robot link", self.robot.close)
        if self.table is not None:
            await guarded("table link", self.table.close)
        if self.probe_sim is not None:
            await guarded("probe simulator", self.probe_sim.close)
        if self.robot_sim is not None:
            await guarded("robot simulator", self.robot_sim.stop)
        if self.table_sim is not None:
            await guarded("table simulator", self.table_sim.close)


@dataclass
class Running:
    """Everything a running daemon is made of (for :func:`run_daemon`'s ``on_ready``)."""

    config: Config
    cell: Cell
    cycle: Cycle
    runner: PlannerRunner
    loop: Loop
    bus: Bus
    links: Links
    robot_sim: RobotSimulator | None = None
    table_sim: TableSimulator | None = None
    probe_sim: ProbeSimulator | None = None


@dataclass
class DaemonSummary:
    """What a daemon run did (interface units: deg, deg/s, deg/s², s, ms)."""

    planner: str  # the configured planner
    wall_s: float  # s, from the first tick to the end
    cpu_s: float  # s, CPU time of the whole process over the same span
    loop: dict[str, Any]  # LoopStats.summary(): ticks, late, skipped, misses, jitter ms …
    steps: int  # steps run (locations whose tick came)
    measured: int  # of those, measured (their probe pulse went out)
    not_measured: int  # of those, not measured (out of range, arm clamped, rejected, pulse lost)
    late_answers: int  # planner answers that came after their deadline (discarded)
    partial_answers: int  # answers in time that were the planner's best when time ran out
    after_freeze_answers: int  # answers waited for past the budget for a freeze of the loop
    cut_offs: int  # times the planner was cut off
    events: Counter[str] = field(default_factory=Counter)  # events published, by kind
    path_done: bool = False  # the last path ended normally (not cut)
    probe_count: int | None = None  # pulses the probe simulator registered (sim only)
    table_theta_deg: float | None = None  # deg, the table simulator's encoder at the end
    last_theta_deg: float | None = None  # deg, the last commanded table angle

    @property
    def cpu_percent(self) -> float:
        """CPU time over wall time, in percent of one core."""
        return 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0


def sim_devices(devices: DevicesConfig) -> DevicesConfig:
    """``devices`` with all three drivers set to ``"sim"`` (a robot simulator on loopback,
    on a free port unless the section already chose the simulator; no RS485 on a pty)."""
    robot = devices.robot
    if robot.driver != "sim":
        robot = msgspec.structs.replace(robot, driver="sim", host="127.0.0.1", port=0)
    return msgspec.structs.replace(
        devices,
        robot=robot,
        table=msgspec.structs.replace(devices.table, driver="sim"),
        probe=msgspec.structs.replace(devices.probe, driver="sim", rs485=False),
    )


def plan_handler(config: Config, cell: Cell) -> Callable[[PlanRequest], bytes]:
    """The ``{prefix}/plan`` handler: plan a toolpath offline with a registered planner
    (:func:`~scand.planning.runner.plan_path`) and return the plan file's bytes. Raises
    ``ValueError`` (the bus replies "refused") for an unknown planner or a bad initial state.
    Runs in the bus's plan worker thread."""
    from scand.maps import MapCache
    from scand.planning import registry
    from scand.planning.planfile import encode_plan
    from scand.planning.runner import plan_path
    from scand.toolpath import poses_array

    def handle(request: PlanRequest) -> bytes:
        if abs(request.omega0) > math.degrees(cell.omega_max):
            raise ValueError(f"omega0 {request.omega0:g} deg/s exceeds omega_max "
                             f"{math.degrees(cell.omega_max):g} deg/s")
        try:  # only registered names: nothing else is ever imported
            planner = registry.create(request.planner, cell,
                                      config.planner_options(request.planner))
        except PlannerError as exc:
            raise ValueError(str(exc)) from None
        maps = MapCache(cell, poses_array(request.toolpath))
        initial = TableState(math.radians(request.theta0), math.radians(request.omega0))
        plan = plan_path(cell, maps, planner, initial, name=request.planner)
        return encode_plan(plan)

    return handle


@dataclass(frozen=True)
class StartFindings:
    """What the devices told at start of where things are and how the previous run ended."""

    theta_rad: float  # rad, the table's encoder angle once at rest: where the first tick starts
    omega_rad_s: float  # rad/s, the table's speed at the first encoder read
    flags: TableFlags  # the table controller's status at the first encoder read
    probe: ProbeCount | None  # the probe's count and last seq since its last ARM (None: unread)

    @property
    def watchdog_stopped(self) -> bool:
        """The table controller's own watchdog had stopped the table (setpoints had ceased
        without a STOP)."""
        return bool(self.flags & TableFlags.WATCHDOG)

    @property
    def still_tracking(self) -> bool:
        """The table was moving on a setpoint nobody sends any more (not braking on a STOP)."""
        return abs(self.omega_rad_s) > 1e-6 and not self.flags & TableFlags.STOPPING

    @property
    def unclean_stop(self) -> bool:
        """The previous run ended without a clean stop (a clean stop ends with the table at
        rest or braking on a STOP, and its watchdog untripped)."""
        return self.watchdog_stopped or self.still_tracking

    def fields(self) -> dict[str, Any]:
        """The ``started`` / ``previous_run`` event fields (deg, deg/s)."""
        probe = self.probe
        return {
            "theta_found": math.degrees(self.theta_rad),
            "omega_found": math.degrees(self.omega_rad_s),
            "table_flags": [f.name for f in TableFlags if f and f in self.flags],
            "unclean_stop": self.unclean_stop,
            "probe_count": None if probe is None else probe.count,
            "probe_last_seq": None if probe is None else probe.last_seq,
        }

    def describe(self) -> str:
        """The findings in words, for the events' ``reason``."""
        text = f"table found at {math.degrees(self.theta_rad):.3f} deg"
        if abs(self.omega_rad_s) > 1e-6:
            text += f" (moving at {math.degrees(self.omega_rad_s):.3f} deg/s: stopped it first)"
        if self.unclean_stop:
            why = ("its controller's watchdog had stopped it" if self.watchdog_stopped
                   else "it was still tracking the last setpoint")
            text += (f"; the previous run ended without a clean stop ({why}: scand was "
                     "killed, crashed or stalled, or its table link was cut)")
        if self.probe is not None:
            last = "none" if self.probe.last_seq is None else str(self.probe.last_seq)
            text += (f"; the probe registered {self.probe.count} pulses since its last ARM, "
                     f"the last at seq {last}")
            if self.unclean_stop:
                text += " (the last location measured of the path that was cut)"
        return text


async def _table_at_rest(table: SerialTableLink) -> tuple[float, float, TableFlags]:
    """``(θ rad once at rest, ω rad/s and flags at the first read)``: the table's encoder,
    stopping it first if it moves."""
    reading = await table.encoder()
    omega, flags = reading.omega_rad_s, reading.flags
    if abs(reading.omega_rad_s) > 1e-6:
        await table.stop()
        async with asyncio.timeout(_START_REST_S):
            while abs(reading.omega_rad_s) > 1e-6:
                await asyncio.sleep(0.05)
                reading = await table.encoder()
    return reading.theta_rad, omega, flags


async def _probe_count(probe: SerialProbeLink) -> ProbeCount | None:
    """The probe's count since its last ARM, or None when it does not answer that."""
    try:
        return await probe.count()
    except LinkError:
        return None


async def run_daemon(
    config: Config,
    *,
    sim: bool,
    stop_event: asyncio.Event,
    clock: LoopClock | None = None,
    planner: Planner | None = None,
    cutoff_after: int | None = None,
    robot_q0_rad: Sequence[float] | None = None,
    loop_options: LoopOptions | None = None,
    on_publish: Callable[[str, dict[str, Any]], None] | None = None,
    on_ready: Callable[[Running], None] | None = None,
    notifier: Notifier | None = None,
    planner_deadline: bool = True,
) -> DaemonSummary:
    """Run the daemon of ``config`` until ``stop_event`` is set (see the module docstring).

    ``sim``: all three links are simulators (whatever the config's drivers). ``clock``: the
    loop's clock (default :class:`~scand.daemon.loop.RealClock`). ``planner``: use this
    planner object instead of ``registry.create(config.daemon.planner, …)`` (tests).
    ``cutoff_after``: consecutive misses that cut the planner off for the path (default:
    ``daemon.cutoff_after`` of the config).
    ``robot_q0_rad``: where a simulated arm starts (rad; default all zero). ``on_publish``
    sees every record and event the loop publishes; ``on_ready(running)`` is called once
    everything is up, just before the first tick. ``notifier``: where the systemd
    notifications go (default ``Notifier.from_env()``: a no-op outside systemd).
    ``planner_deadline``: False waits for every planner answer (no misses: a replay on a
    virtual clock, which must give the same commands on every run).

    Raises :class:`~scand.planning.interface.PlannerError` (unknown or broken planner),
    :class:`~scand.config.ConfigError` or :class:`~scand.daemon.bus.BusError` (Zenoh does not
    open) and :class:`~scand.links.errors.LinkError` (a device does not answer at start).
    """
    from scand.planning import registry

    log = structlog.get_logger("scand.daemon")
    cell = Cell.from_config(config.cell)
    name = config.daemon.planner
    if planner is None:
        planner = registry.create(name, cell, config.planner_options(name))
    else:
        name = str(getattr(planner, "name", name))
    devices = sim_devices(config.devices) if sim else config.devices
    events: Counter[str] = Counter()
    link_events = LinkEventQueue()
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    async with contextlib.AsyncExitStack() as stack:
        stack.callback(sys.setswitchinterval, switch_interval)
        if notifier is None:
            notifier = Notifier.from_env()
            stack.callback(notifier.close)
        # The heap is frozen once the links are up (gc.freeze, below: a full collection
        # while the loop runs then walks only what was made since); the collection that
        # precedes it is made here, before any link has a timeout running (it can take
        # tenths of a second in a process with a big heap).
        gc.collect()
        bus = Bus(config.zenoh, config.key_prefix, dt=cell.dt,
                  queue_size=config.daemon.queue_size)
        stack.push_async_callback(bus.close)
        await bus.open()
        bus.set_plan_handler(plan_handler(config, cell))

        devs = _Devices()
        stack.push_async_callback(devs.close)  # links first, then the simulators
        devs.table, devs.table_sim = await open_table_link(devices.table,
                                                           link_events.callback("table"))
        devs.robot, devs.robot_sim = await open_robot_link(
            devices.robot, cell.arm, link_events.callback("robot"), cell_id=config.cell.id,
            q0_rad=robot_q0_rad)
        devs.probe, devs.probe_sim = await open_probe_link(devices.probe,
                                                           link_events.callback("probe"))
        table, robot, probe = devs.table, devs.robot, devs.probe
        table_sim, robot_sim, probe_sim = devs.table_sim, devs.robot_sim, devs.probe_sim
        link_events.drain()  # the links' own "link_up" at opening: the start event says it

        theta0, omega_found, flags_found = await _table_at_rest(table)
        findings = StartFindings(theta0, omega_found, flags_found, await _probe_count(probe))
        if findings.unclean_stop:
            log.warning("previous run ended without a clean stop", **findings.fields())
        stall_ticks = max(1, math.ceil(config.daemon.stall_timeout_s / cell.dt - 1e-9))
        cycle = Cycle(cell, name, stall_ticks=stall_ticks, initial=TableState(theta0, 0.0))
        if (actual := robot.actual_q()) is not None:
            cycle.q_cmd = np.array(actual.q_rad, dtype=float)
        budget_s = config.daemon.deadline_fraction * cell.dt if planner_deadline else None
        runner = PlannerRunner(planner, budget_s, first_budget_s=FIRST_STEP_FRACTION * cell.dt,
                               freeze_grace_s=FREEZE_GRACE_FRACTION * cell.dt,
                               cutoff_after=(config.daemon.cutoff_after if cutoff_after is None
                                             else cutoff_after), name=name)
        stack.callback(runner.close)
        cycle.bind_planner(cast(Planner, runner))  # resets go through the worker thread

        previous_run = [findings] if findings.unclean_stop else []  # said once more

        def publish(kind: str, payload: dict[str, Any]) -> None:
            if kind == "event":
                events[str(payload.get("kind"))] += 1
            if on_publish is not None:
                on_publish(kind, payload)
            if kind == "event" and payload.get("kind") == "path_start" and previous_run:
                found = previous_run.pop()  # after the first path_start: once, not nested
                loop.publish_event({"kind": "previous_run", "path": payload.get("path"),
                                    "reason": f"before this start: {found.describe()}",
                                    **found.fields()})

        links = Links(table=table, robot=robot, probe=probe)
        heartbeat = Heartbeat(notifier, period_s=cell.dt,
                              status=lambda: _service_status(loop)) if notifier.enabled else None
        loop = Loop(cycle, runner, bus, links, link_events=link_events, clock=clock,
                    options=loop_options, on_publish=publish, heartbeat=heartbeat)
        # the loop and the planner as a real-time pair (scand.daemon.realtime): Zenoh's
        # threads, started with the bus, keep the normal scheduler and, when the pair has a
        # CPU, are moved off it
        dcfg = config.daemon
        rt_loop = realtime.promote(dcfg.realtime_priority, dcfg.cpu)
        stack.callback(realtime.restore, rt_loop)
        rt_planner = runner.promote(max(0, dcfg.realtime_priority - 1), dcfg.cpu)
        kept = realtime.KeptOff()
        if rt_loop.cpu is not None:
            pair = {threading.get_native_id(), runner.thread_id or -1}
            kept = realtime.keep_off(rt_loop.cpu, pair)
            stack.callback(realtime.give_back, kept)
        wakeup = realtime.hold_wakeup_latency(dcfg.wakeup_latency_us)
        stack.callback(wakeup.release)
        refused = "; ".join(rt_loop.refused + [f"planner: {why}" for why in rt_planner.refused]
                            + kept.refused + wakeup.refused)
        scheduling = realtime.describe(rt_loop, rt_planner, wakeup, kept)
        if refused:
            log.warning("scheduling requests refused: running on without them",
                        refused=refused)
            scheduling += f" (refused: {refused})"
        loop.publish_event({"kind": "started", "reason": _start_reason(
            name, cell, devices, table, robot, probe, findings) + f"; {scheduling}",
            "scheduling": scheduling, **findings.fields()})
        if on_ready is not None:
            on_ready(Running(config, cell, cycle, runner, loop, bus, links, robot_sim,
                             table_sim, probe_sim))
        if heartbeat is not None:
            heartbeat.ready(f"running: planner {name}, Δt {cell.dt * 1e3:g} ms")
        gc.freeze()  # collected before the links opened (below): nothing to wait for now
        stack.callback(gc.unfreeze)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        try:
            stats = await loop.run(stop_event)
        finally:
            wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
        loop.publish_event({"kind": "stopped", "reason": (
            f"stop requested: {stats.ticks} ticks, {cycle.measured - stats.pulses_lost} measured, "
            f"{cycle.not_measured + stats.pulses_lost} not measured, {stats.fallbacks} fallbacks, "
            f"{stats.misses} misses, {stats.late} late ticks")})
        summary = DaemonSummary(
            planner=name, wall_s=wall_s, cpu_s=cpu_s, loop=stats.summary(),
            steps=cycle.k + 1, measured=cycle.measured - stats.pulses_lost,
            not_measured=cycle.not_measured + stats.pulses_lost,
            late_answers=runner.late_answers, partial_answers=runner.partial,
            after_freeze_answers=runner.after_freeze,
            cut_offs=runner.cut_offs, events=events,
            path_done=loop.last_path_end == "done",
            probe_count=None if probe_sim is None else probe_sim.count,
            table_theta_deg=None if table_sim is None else table_sim.encoder_deg(),
            last_theta_deg=math.degrees(cycle.table.theta),
        )
        log.info("scand stopped", ticks=stats.ticks, cpu_percent=round(summary.cpu_percent, 1))
    return summary


def _service_status(loop: Loop) -> str:
    """The live ``STATUS=`` line: the path and its seq, misses, fallbacks, late ticks, links
    down."""
    cycle, st = loop.cycle, loop.stats
    if cycle.path_done:
        where = "idle, waiting for a toolpath"
    else:
        seq = "-" if cycle.k < 0 else str(cycle.k)
        where = f"path {cycle.assembler.path_id or '-'} seq {seq}/{cycle.assembler.last_seq}"
    text = f"{where}; {st.misses} misses, {st.fallbacks} fallbacks, {st.late} late ticks"
    down = [n for n, up in loop.up.items() if not up and getattr(loop.links, n) is not None]
    return f"{text}; link down: {', '.join(down)}" if down else text


def _start_reason(name: str, cell: Cell, devices: DevicesConfig, table: SerialTableLink,
                  robot: TcpRobotLink, probe: SerialProbeLink, findings: StartFindings) -> str:
    return (f"scand running: planner {name}, Δt {cell.dt * 1e3:g} ms; table {devices.table.driver} "
            f"{table.url}; robot {devices.robot.driver} {robot.host}:{robot.port}; probe "
            f"{devices.probe.driver} {probe.url}; {findings.describe()}")

