"""The fault suite, device links: the real daemon while its robot, table and probe links fail.

Each scenario is one run of :func:`~scand.daemon.daemon.run_daemon` with the device
simulators — the robot controller on loopback TCP, the table and the probe on raw ptys (one
scenario serves the table on a ``socket://`` port instead, to hang it up and see it reopened)
— and a scan-path generator on a Zenoh session of its own. The path turns the workpiece
location steadily, so the planner (``local_maxima``) keeps the table moving and every fault
hits a table in motion. A scenario injects one fault through the simulators' fault-injection
API (holding it for a set time where the fault is an outage), waits on conditions, never on a
guessed delay, and keeps what the user saw (records and events), what the links received (the
simulators' own logs) and how the simulated table really moved (its model sampled every few
milliseconds). A scenario whose links fail before its fault is injected (a machine too loaded
for the real-time loop) is run again, at most ATTEMPTS times; a failed check never is.

The tests then check: the events (kind, link, a reason naming the cause); that the commanded
table motion stays inside ω_max and α_max (``|Δω| ≤ α_max·Δt`` per tick, but at a
``table_found``, where it starts from the table's real state) and brakes to rest,
and so do the setpoints the table received; that the real table comes to rest; and that every
location scand accepted was measured or reported not measured. The scenarios run once per
module (a fixture each, on a fresh event loop); docs/reliability.md ("Device links") lists the
cases and names the tests.
"""

from __future__ import annotations

import asyncio
import gc
import math
import re
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from typing import Any

import numpy as np
import pytest

from scand.cell import Cell
from scand.config import Config, TableLinkConfig, loads_config
from scand.daemon.daemon import DaemonSummary, Running, run_daemon
from scand.daemon.demo import RunTrace, ScanGenerator, client_zenoh_config, demo_config, start_pose
from scand.daemon.zenoh_config import free_loopback_port as _free_port
from scand.links.errors import LinkDown, LinkTimeout
from scand.links.sim.probe import ProbeSimulator
from scand.links.sim.robot import ReceivedTarget, RobotSimulator
from scand.links.sim.table import K_P as TABLE_K_P
from scand.links.sim.table import T_V as TABLE_T_V
from scand.links.sim.table import Setpoint, TableSimulator
from scand.links.table import open_table_link
from scand.links.table_wire import Cmd, TableFlags
from scand.patterns import generate, to_locations

pytestmark = pytest.mark.fault

RATE_HZ = 25.0  # ticks per second of these runs
STEPS = 60  # locations of a scenario's first path
SHORT_STEPS = 40  # locations of the path of a scenario that runs it to its end
TURN_DEG_S = 20.0  # deg/s, how fast the path's location turns about the table axis
WAIT_S = 20.0  # s, longest any one wait may take before the scenario fails
SAMPLE_S = 0.005  # s, period of the real table's samples
REST_DEG_S = 0.01  # deg/s, a real table slower than this is at rest (its loop settles slowly)
ROBOT_TIMEOUT_S = 0.3  # s, [devices.robot] timeout_s of these runs
RECONNECT_MAX_S = 0.4  # s, [devices.robot] reconnect_max_s of these runs
TABLE_TIMEOUT_S = 0.2  # s, [devices.table] timeout_s (the default)
TABLE_WATCHDOG_S = 1.0  # s, the table simulator's setpoint watchdog


# ------------------------------------------------------------------------------ the set-up


def make_config(*, table_url: str | None = None) -> Config:
    """The default cell at RATE_HZ with local_maxima, Zenoh on a free loopback port, quick
    robot timeouts; the table a ``serial`` link to ``table_url`` when given."""
    table = "" if table_url is None else f'driver = "serial"\nurl = "{table_url}"\n'
    config = loads_config(f"""
[zenoh]
listen = ["tcp/127.0.0.1:{_free_port()}"]
[daemon]
stall_timeout_s = 0.5
[devices.robot]
heartbeat_s = 0.1
timeout_s = {ROBOT_TIMEOUT_S}
reconnect_max_s = {RECONNECT_MAX_S}
[devices.table]
timeout_s = {TABLE_TIMEOUT_S}
{table}""", "fault-links")
    return demo_config(config, rate_hz=RATE_HZ, planner="local_maxima")


def turning_poses(cell: Cell, steps: int = STEPS) -> np.ndarray:
    """Eq. 12's pose turning about the table axis at TURN_DEG_S from yaw 40° (reachable at
    θ = 0): the planner follows it with the table."""
    return np.concatenate([generate("hold", steps=1, yaw=40.0 + TURN_DEG_S * k * cell.dt)
                           for k in range(steps)])


@dataclass(frozen=True)
class Sample:
    """The simulated table's real state at one instant (interface units)."""

    t_s: float  # s, the simulator's clock
    theta_deg: float
    omega_deg_s: float
    flags: TableFlags


@dataclass
class Outcome:
    """What one scenario did: everything the tests read."""

    cell: Cell
    config: Config
    summary: DaemonSummary
    trace: RunTrace
    event_times: list[float]  # s, time.monotonic() when each event of trace.events came
    published: dict[str, int]  # path id → locations the generator put
    samples: list[Sample]  # the real table, every SAMPLE_S (and whenever a script looked)
    setpoints: list[Setpoint]  # every setpoint the table simulator accepted
    targets: list[ReceivedTarget]  # every target the robot simulator received
    hold_reasons: list[str]  # the reason of every hold the robot simulator received
    probe_fired: list[tuple[int, int]]  # (seq, tick) of the pulses fired since the last ARM
    probe_missed: list[int]  # seqs fired but not registered since the last ARM
    table_stats: dict[str, int]  # the table link's counters at the end
    notes: dict[str, Any] = field(default_factory=dict)  # the scenario's own marks
    leaked: list[str] = field(default_factory=list)  # tasks and threads left behind

    def events(self, kind: str, link: str | None = None) -> list[dict[str, Any]]:
        """The events of ``kind`` (of ``link``), in order."""
        return [e for e in self.trace.events
                if e["kind"] == kind and (link is None or e.get("link") == link)]

    def first(self, kind: str, link: str | None = None) -> dict[str, Any]:
        """The first event of ``kind`` (of ``link``); fails when there is none."""
        found = self.events(kind, link)
        assert found, f"no {kind} event{f' of the {link} link' if link else ''}: " \
                      f"{self.trace.kinds()}"
        return found[0]

    def time_of(self, event: dict[str, Any]) -> float:
        """When ``event`` was published (s, time.monotonic())."""
        return self.event_times[next(i for i, e in enumerate(self.trace.events) if e is event)]

    def records(self, first_tick: int = 0, end_tick: float = math.inf) -> list[dict[str, Any]]:
        """The state records of ticks ``first_tick ≤ tick < end_tick``."""
        return [r for r in self.trace.records if first_tick <= r["tick"] < end_tick]

    def path_start_tick(self, path_id: str) -> int:
        """The tick of ``path_id``'s path_start event."""
        return next(int(e["tick"]) for e in self.events("path_start") if e.get("path") == path_id)


Script = Callable[["Scenario"], Coroutine[Any, Any, None]]
"""A scenario's fault script: it publishes, injects, waits and sets the stop condition."""

class DisturbedRunError(Exception):
    """A link failed before the scenario injected its fault."""


class Scenario:
    """One daemon run with a generator, a table sampler and a fault script (see the module
    docstring). ``table_sim``: the test's own table simulator (the config names its URL)."""

    def __init__(self, config: Config, *, table_sim: TableSimulator | None = None) -> None:
        self.config = config
        self.cell = Cell.from_config(config.cell)
        self.dt = self.cell.dt
        self.poses = turning_poses(self.cell)
        self.trace = RunTrace()
        self.event_times: list[float] = []
        self.stop = asyncio.Event()
        self.running: Running | None = None
        self.published: dict[str, int] = {}
        self.samples: list[Sample] = []
        self.notes: dict[str, Any] = {}
        self._own_table = table_sim
        self._stop_when: Callable[[], bool] = lambda: False
        self._daemon: asyncio.Task[DaemonSummary] | None = None
        self._generator: ScanGenerator | None = None
        self._background: list[asyncio.Task[None]] = []

    # -- the parts ----------------------------------------------------------------------------

    @property
    def table_sim(self) -> TableSimulator:
        sim = self._own_table if self._own_table is not None else (
            self.running.table_sim if self.running is not None else None)
        assert sim is not None
        return sim

    @property
    def robot_sim(self) -> RobotSimulator:
        assert self.running is not None
        assert self.running.robot_sim is not None
        return self.running.robot_sim

    @property
    def probe_sim(self) -> ProbeSimulator:
        assert self.running is not None
        assert self.running.probe_sim is not None
        return self.running.probe_sim

    def table_now(self) -> Sample:
        """The real table now (the model brought to the simulator's clock); kept in
        :attr:`samples` with the sampler's own."""
        sim = self.table_sim
        sim.model.advance(sim.clock())
        m = sim.model
        sample = Sample(m.t_s, math.degrees(m.theta_rad), math.degrees(m.omega_rad_s),
                        sim.flags())
        self.samples.append(sample)
        return sample

    # -- what the user sees -------------------------------------------------------------------

    def kinds(self) -> list[str]:
        return self.trace.kinds()

    def count(self, kind: str, link: str | None = None) -> int:
        return sum(1 for e in self.trace.events
                   if e["kind"] == kind and (link is None or e.get("link") == link))

    def measured_up_to(self, seq: int) -> bool:
        """A location with seq ≥ ``seq`` has been measured (its record published)."""
        return any(r["seq"] is not None and r["seq"] >= seq for r in self.trace.records)

    async def until_seq(self, seq: int) -> None:
        """Wait until location ``seq`` is measured, the moment to inject the fault. Raises
        :class:`DisturbedRunError` when a link failed before any fault was injected (the machine is
        too loaded for a real-time loop: the scenario is run again)."""
        def disturbed() -> list[dict[str, Any]]:
            return [e for e in self.trace.events
                    if e["kind"] in ("link_down", "timeout", "path_cut")]

        await self.until(lambda: self.measured_up_to(seq) or disturbed(), f"seq {seq} measured")
        if found := disturbed():
            raise DisturbedRunError(f"before the fault: {found}")

    def at_rest_for(self, ticks: int) -> bool:
        """The last ``ticks`` records command the table at rest."""
        last = self.trace.records[-ticks:]
        return len(last) == ticks and all(r["omega"] == 0.0 for r in last)

    def mark(self, name: str) -> None:
        """Note when something was done: ``notes[name] = (time.monotonic(), last tick)``."""
        tick = self.trace.records[-1]["tick"] if self.trace.records else 0
        self.notes[name] = (time.monotonic(), tick)

    async def until(self, cond: Callable[[], object], what: str,
                    timeout_s: float = WAIT_S) -> None:
        """Wait (polling every ms) until ``cond()`` holds; fail naming ``what`` after
        ``timeout_s``, or at once when the daemon ended."""
        deadline = time.monotonic() + timeout_s
        while not cond():
            if self._daemon is not None and self._daemon.done():
                self._daemon.result()  # its exception, if it raised
                pytest.fail(f"the daemon ended while waiting for {what}")
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}; "
                            f"events {self.kinds()}")
            await asyncio.sleep(0.001)

    async def publish(self, path_id: str, poses: np.ndarray) -> None:
        """Put the path on Zenoh, one location per Δt, LEAD ahead (the demo's generator)."""
        generator = self._generator
        assert generator is not None
        generator.locations = to_locations(poses, path_id=path_id, dt=self.dt)
        generator.published = 0
        try:
            await generator.run()
        finally:
            self.published[path_id] = generator.published

    def spawn(self, coro: Awaitable[None]) -> asyncio.Task[None]:
        """Run ``coro`` beside the script (a path being published); cancelled at the end."""
        async def job() -> None:
            await coro

        task = asyncio.create_task(job(), name="fault-links-background")
        self._background.append(task)
        return task

    def stop_when(self, cond: Callable[[], bool]) -> None:
        """Stop the daemon as soon as ``cond()`` holds (checked at every record and event)."""
        self._stop_when = cond
        if cond():
            self.stop.set()

    # -- running ------------------------------------------------------------------------------

    def _on_publish(self, kind: str, payload: dict[str, Any]) -> None:
        self.trace.add(kind, payload)
        if kind == "event":
            self.event_times.append(time.monotonic())
        if self._stop_when():
            self.stop.set()

    def _on_ready(self, running: Running) -> None:
        self.running = running

    async def _sample(self) -> None:
        while True:
            self.table_now()
            await asyncio.sleep(SAMPLE_S)

    async def run(self, script: Script) -> Outcome:
        """Start the daemon and the generator, run ``script`` and stop the daemon when the
        condition the script set with :meth:`stop_when` holds."""
        q0 = start_pose(self.cell, self.poses[:1])
        self._daemon = asyncio.create_task(run_daemon(
            self.config, sim=self._own_table is None, stop_event=self.stop,
            on_publish=self._on_publish, on_ready=self._on_ready, robot_q0_rad=q0),
            name="fault-links-daemon")
        daemon = self._daemon
        generator = ScanGenerator(client_zenoh_config(self.config.zenoh),
                                  self.config.key_prefix, [], self.dt)
        self._generator = generator
        helpers: list[asyncio.Task[None]] = []
        try:
            await self.until(lambda: self.running is not None, "the daemon to start")
            await generator.open()
            await generator.wait_matching()
            helpers.append(asyncio.create_task(self._sample(), name="fault-links-sampler"))
            acting = asyncio.create_task(script(self), name="fault-links-script")
            helpers.append(acting)
            await self.until(lambda: self.stop.is_set() or acting.done(), "the scenario's end")
            if acting.done():
                acting.result()  # a failed check inside the script fails here
            await self.until(self.stop.is_set, "the scenario's stop condition")
            summary = await asyncio.wait_for(daemon, WAIT_S)
        finally:
            self.stop.set()
            for task in (*helpers, *self._background):
                task.cancel()
            await asyncio.gather(*helpers, *self._background, return_exceptions=True)
            if not daemon.done():
                await asyncio.wait_for(asyncio.gather(daemon, return_exceptions=True), WAIT_S)
            await generator.close()
            if self._own_table is not None:
                await self._own_table.aclose()
        running = self.running
        assert running is not None
        table, robot, probe = self.table_sim, running.robot_sim, running.probe_sim
        assert robot is not None
        assert probe is not None
        stats = getattr(running.links.table, "stats", None)
        return Outcome(
            cell=self.cell, config=self.config, summary=summary, trace=self.trace,
            event_times=self.event_times, published=dict(self.published),
            samples=list(self.samples), setpoints=list(table.setpoints),
            targets=list(robot.targets), hold_reasons=list(robot.hold_reasons),
            probe_fired=list(probe.fired), probe_missed=list(probe.missed),
            table_stats={} if stats is None else asdict(stats), notes=dict(self.notes))


ATTEMPTS = 3  # runs of a scenario disturbed before its fault (a loaded machine) before failing


def run_scenario(script: Script, *,
                 tcp_table: bool = False) -> Outcome:
    """Run one scenario (again, up to ATTEMPTS times, while a link fails before the fault is
    injected: only that, never a failed check, is retried). ``tcp_table``: the test serves its
    own table simulator on a ``socket://`` port and the daemon opens it as a ``serial`` link
    (the robot and the probe stay simulated by the daemon)."""
    why: list[str] = []
    for _ in range(ATTEMPTS):
        try:
            return _run_once(script, tcp_table=tcp_table)
        except DisturbedRunError as exc:
            why.append(str(exc))
    pytest.fail(f"every run was disturbed before its fault (machine overloaded?): {why}")


def _run_once(script: Script, *, tcp_table: bool) -> Outcome:
    """One run on a fresh event loop; the tasks and threads it leaves behind go to
    ``leaked``."""
    threads = set(threading.enumerate())
    left: list[str] = []

    async def main() -> Outcome:
        sim = None
        if tcp_table:
            hw = TableLinkConfig()
            sim = TableSimulator(hw.omega_max, hw.alpha_max)
        config = make_config(table_url=None if sim is None else await sim.serve_tcp())
        outcome = await Scenario(config, table_sim=sim).run(script)
        await asyncio.sleep(0)
        me = asyncio.current_task()
        left.extend(repr(t) for t in asyncio.all_tasks() if t is not me and not t.done())
        return outcome

    # run_daemon collects the whole heap (gc.collect, then gc.freeze) after its links are up,
    # blocking the event loop meanwhile: in a test process holding a suite's objects that
    # took 0.2-0.5 s, past the robot link's 0.3 s timeout here. Freezing the process's heap
    # first leaves that collection only the daemon's own objects, as in a `scand run`.
    gc.collect()
    gc.freeze()
    try:
        outcome = asyncio.run(main())
    finally:
        gc.unfreeze()
    deadline = time.monotonic() + 2.0
    while (extra := set(threading.enumerate()) - threads) and time.monotonic() < deadline:
        time.sleep(0.02)  # Zenoh's and the executors' threads end shortly after close
    outcome.leaked = [*left, *(f"thread {t.name}" for t in extra)]
    return outcome


# ------------------------------------------------------------------------------ the checks


def check_commands(out: Outcome) -> None:
    """Every commanded table state (the records) inside ω_max, and |Δω| ≤ α_max·Δt from
    each tick to the next: what scand commands never leaves the cell's limits. The one
    exception: the tick after a failed table link answered again, whose command starts from
    where the table really is (the ``table_found`` event says where, and where scand had
    it)."""
    w_max = math.degrees(out.cell.omega_max)
    a_step = math.degrees(out.cell.alpha_max) * out.cell.dt
    records = out.trace.records
    assert records
    anchored = {e["tick"] + 1 for e in out.trace.events if e["kind"] == "table_found"}
    for a, b in pairwise(records):
        assert b["tick"] == a["tick"] + 1, (a["tick"], b["tick"])
        assert abs(b["omega"]) <= w_max * (1 + 1e-9), b
        if b["tick"] in anchored:
            continue
        assert abs(b["omega"] - a["omega"]) <= a_step * (1 + 1e-6) + 1e-9, (a, b)


def check_setpoints(out: Outcome) -> None:
    """What the table received: every setpoint inside ω_max and α_max, and between two
    received setpoints ``g`` ticks apart ``|Δω| ≤ α_max·Δt·g``."""
    w_max = math.degrees(out.cell.omega_max)
    a_max = math.degrees(out.cell.alpha_max)
    sps = out.setpoints
    assert sps
    for sp in sps:
        assert abs(sp.omega_deg_s) <= w_max * (1 + 1e-9), sp
        assert abs(sp.alpha_deg_s2) <= a_max * (1 + 1e-6), sp
    for a, b in pairwise(sps):
        gap = b.tick - a.tick
        assert gap >= 1, (a, b)
        assert abs(b.omega_deg_s - a.omega_deg_s) <= a_max * out.cell.dt * gap * (1 + 1e-6) \
            + 1e-9, (a, b)


def check_brakes_to_rest(out: Outcome, cut: dict[str, Any], end_tick: float = math.inf) -> None:
    """From the cut on (until ``end_tick``): the table commanded to rest within α_max as fast
    as it can (|ω|/(α_max·Δt) ticks, plus the tick in flight), then held at rest; the arm
    holds (no joint target goes out) and no pulse goes out. Where the table was found
    elsewhere (a ``table_found`` event: its command then starts from the table's real state),
    the braking is counted again from there."""
    records = out.records(cut["tick"], end_tick)
    assert len(records) >= 3, records
    a_step = math.degrees(out.cell.alpha_max) * out.cell.dt
    anchored = {e["tick"] + 1 for e in out.trace.events if e["kind"] == "table_found"}
    start = max((i for i, r in enumerate(records) if r["tick"] in anchored), default=0)
    rest = next((i for i, r in enumerate(records) if i >= start and r["omega"] == 0.0), None)
    assert rest is not None, f"never at rest after the cut: {[r['omega'] for r in records]}"
    w0 = abs(records[start]["omega"])
    assert rest - start <= math.ceil(w0 / a_step - 1e-9) + 2, [r["omega"] for r in records]
    assert all(r["omega"] == 0.0 for r in records[rest:])
    after = records[1:]  # the cut's own tick may still measure the location planned for it
    assert all(r["seq"] is None for r in after), [r["seq"] for r in after]
    assert all(r["acks"]["robot"] is None for r in after), [r["acks"] for r in after]


def check_accounting(out: Outcome, path_id: str, *, cut_counts: bool = True) -> set[int]:
    """Every location of ``path_id`` the generator put was measured (its probe pulse went
    out: a record with its seq) or reported not measured (an event naming it), and none whose
    pulse was acknowledged is reported; with ``cut_counts``, a ``path_cut`` event at step k
    reports every later location. Returns the measured seqs (pulsed, not reported)."""
    events = out.trace.events
    start = next(i for i, e in enumerate(events)
                 if e["kind"] == "path_start" and e.get("path") == path_id)
    end = next((i for i, e in enumerate(events) if i > start and e["kind"] == "path_start"),
               len(events))
    start_tick = events[start]["tick"]
    end_tick = events[end]["tick"] if end < len(events) else math.inf
    records = out.records(start_tick, end_tick)
    pulsed = [r["seq"] for r in records if r["seq"] is not None]
    assert len(pulsed) == len(set(pulsed)), f"a location pulsed twice: {pulsed}"
    acked = {r["seq"] for r in records if r["seq"] is not None and r["acks"]["probe"]}
    reported: set[int] = set()
    for e in events[start:end]:
        if e["kind"] in ("not_measured", "rejected") and isinstance(e.get("seq"), int):
            last = e.get("seq_last")
            reported.update(range(e["seq"], (last if isinstance(last, int) else e["seq"]) + 1))
    unregistered = {e["seq"] for e in events[start:end] if e["kind"] == "not_measured"
                    and "did not register" in e.get("reason", "")}  # acked, not counted
    assert not acked & reported - unregistered, (
        f"acknowledged and reported not measured: {acked & reported - unregistered}")
    measured = set(pulsed) - reported
    accepted = set(range(out.published[path_id]))
    covered = measured | reported
    cuts = [e for e in events[start:end] if e["kind"] == "path_cut"]
    if cut_counts and cuts:
        covered |= {s for s in accepted if s > cuts[0]["seq"]}
    missing = sorted(accepted - covered)
    assert not missing, f"{path_id}: locations neither measured nor reported: {missing}"
    return measured


def check_real_table_rests(out: Outcome, after_s: float, before_s: float) -> Sample:
    """The real table inside its hardware limits all along, and at rest at some sample between
    ``after_s`` and ``before_s`` (s, the simulator's clock: ``time.monotonic``); that sample."""
    hw = out.config.devices.table
    for s in out.samples:
        assert abs(s.omega_deg_s) <= hw.omega_max * (1 + 1e-9), s
    for a, b in pairwise(out.samples):
        if b.t_s - a.t_s > 1e-4:
            assert abs(b.omega_deg_s - a.omega_deg_s) / (b.t_s - a.t_s) <= hw.alpha_max * 1.001
    resting = [s for s in out.samples
               if after_s <= s.t_s <= before_s and abs(s.omega_deg_s) < REST_DEG_S]
    assert resting, f"the real table never rested between {after_s:.3f} and {before_s:.3f} s"
    return resting[0]


def check_no_leaks(out: Outcome) -> None:
    assert not out.leaked, f"left running: {out.leaked}"


def _backoffs(out: Outcome) -> list[float]:
    """The delays (s) the robot link's reconnect events announced, in order."""
    delays = []
    for e in out.events("reconnect", "robot"):
        m = re.fullmatch(r"attempt (\d+) in ([0-9.e+-]+) s", e["reason"])
        assert m, e
        delays.append(float(m.group(2)))
    return delays


# ------------------------------------------------------------------------------ robot: dropped

REFUSE_S = 0.9  # s, how long the controller refuses connections after the drop


async def _robot_dropped(sc: Scenario) -> None:
    """Path "first": at seq 30 the controller resets the session and refuses connections for
    REFUSE_S; once the link is back, path "second" (20 locations)."""
    first = sc.spawn(sc.publish("first", sc.poses))
    await sc.until_seq(30)
    sim = sc.robot_sim
    await sim.refuse_connections(True)
    sim.drop_connections()
    sc.mark("drop")
    await sc.until(lambda: not sim.connected, "the simulator to see the session lost")
    sc.notes["holding_after_drop"] = sim.holding
    await asyncio.sleep(REFUSE_S)  # the fault's duration, not a wait for an outcome
    await sim.refuse_connections(False)
    sc.mark("listening")
    await sc.until(lambda: sc.count("link_up", "robot") >= 1, "the robot link back up")
    await first
    sc.stop_when(lambda: "path_done" in sc.kinds() or sc.count("path_cut") >= 2)
    await sc.publish("second", sc.poses[:20])


@pytest.fixture(scope="module")
def robot_dropped() -> Outcome:
    return run_scenario(_robot_dropped)


def test_robot_drop_is_link_down_naming_the_reset_and_cuts_the_path(
        robot_dropped: Outcome) -> None:
    out = robot_dropped
    check_no_leaks(out)
    down = out.first("link_down", "robot")
    assert re.search(r"reset|closed", down["reason"]), down
    cut = out.first("path_cut")
    assert cut["reason"].endswith(f"robot link down: {down['reason']}"), cut
    assert out.trace.events.index(down) < out.trace.events.index(cut)
    assert out.time_of(down) - out.notes["drop"][0] < ROBOT_TIMEOUT_S  # seen at once
    # the config offers no "resume": the rest of the first path is not run
    assert not any(r["seq"] is not None for r in out.records(cut["tick"] + 1,
                                                             out.path_start_tick("second")))


def test_robot_drop_reconnects_with_bounded_doubling_backoff(robot_dropped: Outcome) -> None:
    out = robot_dropped
    delays = _backoffs(out)
    # refused for 0.9 s: attempts after 0.1, 0.3, 0.7 s fail, the one after 1.1 s succeeds
    assert len(delays) >= 4, delays
    assert delays == [min(RECONNECT_MAX_S, 0.1 * 2**i) for i in range(len(delays))]
    up = out.first("link_up", "robot")
    assert "connected to 127.0.0.1" in up["reason"]
    waited = out.time_of(up) - out.notes["drop"][0]
    assert sum(delays[:-1]) < waited < sum(delays) + 0.5, (waited, delays)
    assert out.time_of(up) > out.notes["listening"][0]


def test_robot_drop_brakes_the_table_within_alpha_max_and_the_arm_holds(
        robot_dropped: Outcome) -> None:
    out = robot_dropped
    cut = out.first("path_cut")
    second = out.path_start_tick("second")
    check_commands(out)
    check_setpoints(out)
    check_brakes_to_rest(out, cut, second)
    # the controller held by itself when it lost the session; no target reached it until the
    # second path (a hold could not be sent: the link was down)
    assert out.notes["holding_after_drop"] is True
    assert not [t for t in out.targets if cut["tick"] < t.tick < second]
    assert all(t.accepted for t in out.targets)
    second_event = next(e for e in out.events("path_start") if e.get("path") == "second")
    check_real_table_rests(out, out.notes["drop"][0], out.time_of(second_event))


def test_robot_drop_then_the_next_path_runs_in_full(robot_dropped: Outcome) -> None:
    out = robot_dropped
    assert out.summary.path_done
    first = check_accounting(out, "first")
    second = check_accounting(out, "second")
    cut = out.first("path_cut")
    assert first == set(range(cut["seq"] + 1))
    assert out.events("probe_count")[0]["count"] == len(first)  # the probe counted each pulse
    assert len(second) >= 15, second  # the arm may need a tick or two to reach the new path
    assert sorted(s for s, _ in out.probe_fired) == sorted(second)
    assert len(out.events("link_down")) == 1  # the reconnected link stayed up
    acked = [r["acks"]["robot"] and r["acks"]["table"]
             for r in out.records(out.path_start_tick("second")) if r["seq"] is not None]
    assert sum(acked) >= 0.9 * len(acked), acked  # (a loaded machine may miss one in time)


def test_robot_drop_reports_every_location_of_the_cut_path_not_measured(
        robot_dropped: Outcome) -> None:
    check_accounting(robot_dropped, "first", cut_counts=False)


# ------------------------------------------------------------------------------ robot: silent

SILENT_S = 0.8  # s, how long the controller stays silent


async def _robot_silent(sc: Scenario) -> None:
    """At seq 25 the controller goes silent (connected, no acks, no heartbeats) for
    SILENT_S; the run stops once the link is back and the table rests."""
    sc.spawn(sc.publish("first", sc.poses))
    await sc.until_seq(25)
    sim = sc.robot_sim
    targets_before = len(sim.targets)
    sim.set_silent(True)
    sc.mark("silent")
    await sc.until(lambda: sc.count("link_down", "robot"), "the robot link down")
    await sc.until(lambda: sim.holding, "the controller's watchdog to hold the arm", 1.0)
    sc.notes["targets_while_silent"] = len(sim.targets) - targets_before
    await asyncio.sleep(max(0.0, sc.notes["silent"][0] + SILENT_S - time.monotonic()))
    sim.set_silent(False)
    sc.mark("talking")
    await sc.until(lambda: sc.count("link_up", "robot"), "the robot link back up")
    await sc.until(lambda: sc.at_rest_for(3), "the table commanded at rest")
    await sc.until(lambda: abs(sc.table_now().omega_deg_s) < REST_DEG_S, "the real table at rest",
                   2.0)
    sc.notes["table_at_end"] = sc.table_now()
    sc.stop.set()


@pytest.fixture(scope="module")
def robot_silent() -> Outcome:
    return run_scenario(_robot_silent)


def test_a_silent_robot_is_link_down_after_its_timeout(robot_silent: Outcome) -> None:
    out = robot_silent
    check_no_leaks(out)
    down = out.first("link_down", "robot")
    assert "nothing heard from the controller" in down["reason"], down
    assert f"timeout {ROBOT_TIMEOUT_S:g} s" in down["reason"], down
    after = out.time_of(down) - out.notes["silent"][0]
    assert ROBOT_TIMEOUT_S - 0.11 <= after <= ROBOT_TIMEOUT_S + 0.2, after  # - one heartbeat
    cut = out.first("path_cut")
    assert "robot link down: nothing heard from the controller" in cut["reason"], cut
    assert out.trace.events.index(down) < out.trace.events.index(cut)
    # while silent the link retried (each attempt's hello unanswered), then came back
    up = out.first("link_up", "robot")
    assert len(_backoffs(out)) >= 2
    assert out.time_of(up) > out.notes["talking"][0]
    assert all(d <= RECONNECT_MAX_S for d in _backoffs(out))


def test_a_silent_robot_holds_the_arm_and_the_table_brakes_to_rest(
        robot_silent: Outcome) -> None:
    out = robot_silent
    check_commands(out)
    check_setpoints(out)
    cut = out.first("path_cut")
    check_brakes_to_rest(out, cut)
    assert out.notes["targets_while_silent"] == 0  # a silent controller hears nothing
    assert abs(out.notes["table_at_end"].omega_deg_s) < REST_DEG_S
    # the robot's acks went missing from the silence on: the records say so
    silent_tick = out.notes["silent"][1]
    acked = [r["acks"]["robot"] for r in out.records(silent_tick + 2, cut["tick"])
             if r["acks"]["robot"] is not None]
    assert acked
    assert not any(acked), acked
    check_accounting(out, "first")


# ------------------------------------------------------------------------------ table: noise

GARBAGE = b"\x00\xffjunk\x7e\x40zz"  # 6 bytes outside any frame, then a false start


async def _table_noise(sc: Scenario) -> None:
    """From seq 10: five bursts of garbage, each followed by a reply (which ends the false
    start), then a reply split in two; the path (SHORT_STEPS) runs to its end."""
    sc.spawn(sc.publish("first", sc.poses[:SHORT_STEPS]))
    sc.stop_when(lambda: "path_done" in sc.kinds() or "path_cut" in sc.kinds())
    await sc.until_seq(10)
    sim = sc.table_sim
    def replied_since(n: int) -> Callable[[], bool]:
        return lambda: sim.requests.total() > n

    for _ in range(5):
        answered = sim.requests.total()
        sim.send_garbage(GARBAGE)
        await sc.until(replied_since(answered), "a reply after the garbage")
    sent = sim.requests.total()
    sim.split_next_frame()
    await sc.until(lambda: sim.requests.total() > sent + 2, "the split reply and the next")


@pytest.fixture(scope="module")
def table_noise() -> Outcome:
    return run_scenario(_table_noise)


def test_table_line_noise_is_dropped_reported_and_the_scan_completes(
        table_noise: Outcome) -> None:
    out = table_noise
    check_no_leaks(out)
    dropped = out.events("dropped", "table")
    reasons = [e["reason"] for e in dropped]
    assert reasons.count("table: dropped 6 garbage bytes") == 5, reasons
    assert reasons.count("table: dropped partial frame") == 5, reasons  # the false starts
    assert out.table_stats["garbage_bytes"] == 30
    assert out.table_stats["partial_frames"] == 5
    assert out.table_stats["timeouts"] == 0
    for kind in ("timeout", "link_down", "path_cut"):
        assert not out.events(kind), out.events(kind)
    assert out.summary.path_done
    measured = check_accounting(out, "first")
    assert len(measured) + len(out.events("not_measured")) == SHORT_STEPS
    assert not [e for e in out.events("not_measured") if "probe" in e["reason"]]
    check_commands(out)
    check_setpoints(out)
    assert out.records()[-1]["omega"] == 0.0


# ------------------------------------------------------------------------------ table: lost

TABLE_FAULTS = ("bad_checksums", "partial_frame", "silent")


async def _table_lost(sc: Scenario, fault: str) -> None:
    """At seq 8 (the table speeding up) the table's replies go bad: a burst of bad CRCs for
    0.3 s, one reply cut short, or 0.5 s without replies. The run stops once the link is back
    and the table rests."""
    sc.spawn(sc.publish("first", sc.poses))
    await sc.until_seq(8)
    sim = sc.table_sim
    sc.mark("fault")
    if fault == "bad_checksums":
        sim.corrupt_checksums(True)
        await asyncio.sleep(0.3)  # the fault's duration
        sim.corrupt_checksums(False)
    elif fault == "partial_frame":
        sim.truncate_next_frame()
    else:
        sim.set_silent(True)
        await asyncio.sleep(0.5)  # the fault's duration
        sim.set_silent(False)
    sc.mark("fault_over")
    await sc.until(lambda: sc.count("link_up", "table"), "the table link back up")
    await sc.until(lambda: sc.at_rest_for(3), "the table commanded at rest")
    await sc.until(lambda: abs(sc.table_now().omega_deg_s) < REST_DEG_S, "the real table at rest",
                   2.0)
    sc.mark("rest")
    sc.stop.set()


@pytest.fixture(scope="module", params=TABLE_FAULTS)
def table_lost(request: pytest.FixtureRequest) -> tuple[str, Outcome]:
    fault = str(request.param)
    return fault, run_scenario(lambda sc: _table_lost(sc, fault))


def test_a_lost_table_reply_is_reported_and_cuts_the_path(table_lost: tuple[str, Outcome]) -> None:
    fault, out = table_lost
    check_no_leaks(out)
    timeout = out.first("timeout", "table")
    assert re.fullmatch(rf"no reply to (SETPOINT|ENCODER) seq \d+ within {TABLE_TIMEOUT_S:g} s",
                        timeout["reason"]), timeout
    drops = [e["reason"] for e in out.events("dropped", "table")]
    if fault == "bad_checksums":
        assert drops
        assert all(re.fullmatch(r"table: dropped bad CRC 0x[0-9A-F]{4}, expected "
                                r"0x[0-9A-F]{4}", d) for d in drops), drops
    elif fault == "partial_frame":
        assert drops == ["table: dropped partial frame"], drops
    else:
        assert drops == [], drops
    down = out.first("link_down", "table")
    assert down["reason"].endswith(timeout["reason"]), (down, timeout)
    cut = out.first("path_cut")
    assert f"table link down: {down['reason']}" in cut["reason"], cut
    events = out.trace.events
    assert events.index(timeout) <= events.index(down) < events.index(cut)
    up = out.first("link_up", "table")
    assert up["reason"] == "table link answers again"
    assert events.index(cut) < events.index(up)
    assert out.time_of(up) >= out.notes["fault_over"][0]
    unanswered = [r["acks"]["table"] for r in out.records(out.notes["fault"][1], up["tick"])]
    assert unanswered.count(False) >= TABLE_TIMEOUT_S / out.cell.dt - 1, unanswered
    assert len(out.events("link_down")) == 1  # up again for good
    assert all(r["acks"]["table"] for r in out.records()[-3:])
    # the arm was told to hold, naming the cause
    assert any(h.startswith("path cut") and "table link down" in h for h in out.hold_reasons)
    check_accounting(out, "first")


def test_a_lost_table_reply_brakes_the_table_within_alpha_max(
        table_lost: tuple[str, Outcome]) -> None:
    _, out = table_lost
    cut = out.first("path_cut")
    assert abs(out.records(cut["tick"], cut["tick"] + 1)[0]["omega"]) > 1.0  # it was moving
    check_commands(out)
    check_setpoints(out)
    check_brakes_to_rest(out, cut)
    check_real_table_rests(out, out.notes["fault"][0], out.notes["rest"][0])
    assert out.setpoints[-1].omega_deg_s == 0.0
    # the table received no setpoint of the ticks while the lane waited for the lost reply
    down = out.first("link_down", "table")
    received = {sp.tick for sp in out.setpoints}
    assert not received >= set(range(down["tick"] - 3, down["tick"]))


# ------------------------------------------------------------------------------ table: unplugged

UNPLUGGED_S = 2.5  # s, how long the table's cable is pulled: past its watchdog and braking


async def _table_unplugged(sc: Scenario) -> None:
    """At seq 8 the table's cable is pulled for UNPLUGGED_S: no setpoint reaches it, so its
    own watchdog must stop it. The run stops once the link is back and the table rests."""
    sc.spawn(sc.publish("first", sc.poses))
    await sc.until_seq(8)
    sim = sc.table_sim
    sim.set_unplugged(True)
    sc.notes["pulled"] = sc.table_now()
    sc.notes["last_setpoint"] = sim.setpoints[-1]
    sc.mark("fault")
    await sc.until(lambda: bool(sim.flags() & TableFlags.WATCHDOG), "the table's watchdog",
                   TABLE_WATCHDOG_S + 0.5)
    await sc.until(lambda: abs(sc.table_now().omega_deg_s) < REST_DEG_S,
                   "the table's watchdog to stop it", UNPLUGGED_S)
    sc.notes["stopped_by_watchdog"] = sc.table_now()
    await asyncio.sleep(max(0.0, sc.notes["fault"][0] + UNPLUGGED_S - time.monotonic()))
    sc.notes["replugged"] = sc.table_now()
    sim.set_unplugged(False)
    sc.mark("fault_over")
    await sc.until(lambda: sc.count("link_up", "table"), "the table link back up")
    await sc.until(lambda: sc.at_rest_for(3), "the table commanded at rest")
    await sc.until(lambda: abs(sc.table_now().omega_deg_s) < REST_DEG_S, "the real table at rest",
                   3.0)
    sc.stop.set()


@pytest.fixture(scope="module")
def table_unplugged() -> Outcome:
    return run_scenario(_table_unplugged)


def test_a_pulled_table_cable_is_link_down_and_the_table_watchdog_stops_it(
        table_unplugged: Outcome) -> None:
    out = table_unplugged
    check_no_leaks(out)
    timeouts = out.events("timeout", "table")
    assert len(timeouts) >= 3, timeouts  # one a timeout_s all the while
    assert all("no reply to" in e["reason"] for e in timeouts)
    down = out.first("link_down", "table")
    cut = out.first("path_cut")
    assert f"table link down: {down['reason']}" in cut["reason"]
    up = out.first("link_up", "table")
    assert out.time_of(up) >= out.notes["fault_over"][0]
    check_commands(out)
    check_setpoints(out)
    check_brakes_to_rest(out, cut)
    check_accounting(out, "first")
    # nothing reached the table while unplugged; its watchdog stopped it, within its hardware
    # limits, before the cable came back
    t_pull, t_back = out.notes["pulled"].t_s, out.notes["replugged"].t_s
    assert not [sp for sp in out.setpoints if t_pull < sp.t_s < t_back]
    stopped = out.notes["stopped_by_watchdog"]
    assert stopped.flags & TableFlags.WATCHDOG
    assert t_pull + TABLE_WATCHDOG_S <= stopped.t_s < t_back
    check_real_table_rests(out, t_pull + TABLE_WATCHDOG_S, t_back)
    assert out.setpoints[-1].omega_deg_s == 0.0
    assert any("table link down" in h for h in out.hold_reasons)  # the arm was told to hold


def catch_up_bound_deg_s(pulled: Sample, last: Setpoint, alpha_max_deg_s2: float) -> float:
    """deg/s, the fastest a drive that tracks the ``last`` setpoint it got (angle, speed
    feed-forward, no acceleration feed-forward) may turn after ``pulled``: the speed it had
    then, or the setpoint's speed plus the position loop's catch-up (``K_P``) of the lag it
    had: the lag at the pull, and what it adds while the table is still slower than the
    setpoint's speed (the speed loop's time constant ``T_V``, at most α_max). A drive that
    extrapolated an acceleration, or a setpoint that reached it after the pull, goes faster."""
    w_ff = last.omega_deg_s
    lag = last.theta_deg + w_ff * (pulled.t_s - last.t_s) - pulled.theta_deg  # deg, ahead
    way = math.copysign(1.0, w_ff if w_ff != 0.0 else lag)
    behind = max(0.0, way * (w_ff - pulled.omega_deg_s))  # deg/s still to gain
    lag_max = max(0.0, way * lag) + behind * (TABLE_T_V + behind / (2.0 * alpha_max_deg_s2))
    return max(abs(pulled.omega_deg_s), abs(w_ff) + TABLE_K_P * lag_max)


def test_a_pulled_table_cable_does_not_speed_the_table_up(table_unplugged: Outcome) -> None:
    out = table_unplugged
    pulled, last = out.notes["pulled"], out.notes["last_setpoint"]
    assert last.alpha_deg_s2 == 0.0  # speed feed-forward only: nothing to extrapolate
    during = [s for s in out.samples if pulled.t_s <= s.t_s <= out.notes["replugged"].t_s]
    fastest = max(abs(s.omega_deg_s) for s in during)
    bound = catch_up_bound_deg_s(pulled, last, out.config.devices.table.alpha_max)
    assert fastest <= bound + 0.05, (fastest, bound, pulled, last)


def test_a_table_link_back_up_starts_from_where_the_table_is(table_unplugged: Outcome) -> None:
    """The table's watchdog stopped it while unplugged, away from where scand commanded it:
    once it answers, scand reads its encoder before any setpoint, says so, and plans on from
    there (no move back to the old command)."""
    out = table_unplugged
    back = out.notes["replugged"]
    after = [sp for sp in out.setpoints if sp.t_s > back.t_s]
    assert after
    assert abs(after[0].theta_deg - back.theta_deg) < 0.5, (after[0], back)
    found = out.first("table_found")
    assert abs(found["theta"] - back.theta_deg) < 0.5, (found, back)
    assert found["reason"].startswith("the table is at "), found
    up = out.first("link_up", "table")
    assert found["tick"] >= up["tick"]
    records = out.records(found["tick"] + 1, math.inf)
    assert records
    assert abs(records[0]["theta"] - back.theta_deg) < 0.5, (records[0], back)
    unknown = [r for r in out.records() if r["tick"] <= found["tick"]
               and r["acks"]["table"] is False]
    assert unknown  # the ticks that read the encoder instead sent no setpoint


# ------------------------------------------------------------------------------ table: hang-up


async def _table_hung_up(sc: Scenario) -> None:
    """The table served on ``socket://``: at seq 8 the server hangs up; the daemon reopens the
    port. The run stops once the link is back and the table rests."""
    sc.spawn(sc.publish("first", sc.poses))
    await sc.until_seq(8)
    sc.table_sim.hang_up()
    sc.mark("fault")
    await sc.until(lambda: sc.count("link_up", "table"), "the table link reopened")
    await sc.until(lambda: sc.at_rest_for(3), "the table commanded at rest")
    await sc.until(lambda: abs(sc.table_now().omega_deg_s) < REST_DEG_S, "the real table at rest",
                   2.0)
    sc.mark("rest")
    sc.stop.set()


@pytest.fixture(scope="module")
def table_hung_up() -> Outcome:
    return run_scenario(_table_hung_up, tcp_table=True)


def test_a_table_port_that_hangs_up_is_link_down_and_reopened(table_hung_up: Outcome) -> None:
    out = table_hung_up
    check_no_leaks(out)
    url = out.config.devices.table.url
    assert url.startswith("socket://127.0.0.1:")
    down = out.first("link_down", "table")
    assert down["reason"].startswith(f"table {url}: port failed"), down
    assert out.time_of(down) - out.notes["fault"][0] < 0.1  # seen at once
    cut = out.first("path_cut")
    assert f"table link down: {down['reason']}" in cut["reason"]
    up = out.first("link_up", "table")
    assert up["reason"] == f"table controller on {url} answers"  # the port opened again
    assert 0.1 <= out.time_of(up) - out.time_of(down) < 1.0  # the first back-off: 0.1 s
    assert not out.events("timeout", "table")
    check_commands(out)
    check_setpoints(out)
    check_brakes_to_rest(out, cut)
    check_real_table_rests(out, out.notes["fault"][0], out.notes["rest"][0])
    check_accounting(out, "first")
    assert len(out.events("link_down")) == 1  # up again for good
    assert all(r["acks"]["table"] for r in out.records()[-3:])
    assert any("table link down" in h for h in out.hold_reasons)


# ------------------------------------------------------------------------------ probe

LOST_PULSES = 3


async def _probe_loses_pulses(sc: Scenario) -> None:
    """From seq 10 the probe misses LOST_PULSES trigger edges (fired and acked, not
    registered); the path (SHORT_STEPS) runs to its end."""
    sc.spawn(sc.publish("first", sc.poses[:SHORT_STEPS]))
    sc.stop_when(lambda: "probe_count" in sc.kinds())
    await sc.until_seq(10)
    sc.probe_sim.drop_next(LOST_PULSES)


@pytest.fixture(scope="module")
def probe_lost() -> Outcome:
    return run_scenario(_probe_loses_pulses)


def test_probe_pulses_lost_are_reported_at_once_and_in_the_tally(probe_lost: Outcome) -> None:
    out = probe_lost
    check_no_leaks(out)
    assert out.summary.path_done
    fired = [s for s, _ in out.probe_fired]
    missed = out.probe_missed
    assert len(missed) == LOST_PULSES
    i = fired.index(missed[0])
    assert missed == fired[i:i + LOST_PULSES]  # the next pulses after the fault
    # every pulse sent reached the probe; those it did not register are not measured
    assert sorted(set(fired) - set(missed)) == sorted(check_accounting(out, "first"))
    sent = len(fired)
    # one event per newly missing pulse, at its own ack, then again in the final tally
    missing = out.events("pulses_missing", "probe")
    for k, (seq, event) in enumerate(zip(missed, missing, strict=False), start=1):
        assert f"after the pulse of seq {seq} ({k} missing, path first)" in event["reason"], event
    assert len(missing) == LOST_PULSES + 1, missing
    assert f"of {sent} pulses sent at the end of path first ({LOST_PULSES} missing" \
        in missing[-1]["reason"]
    tally = out.first("probe_count")
    assert tally["count"] == sent - LOST_PULSES
    assert tally["sent"] == sent
    assert tally["reason"] == f"probe registered {sent - LOST_PULSES} of {sent} pulses sent"
    assert out.summary.probe_count == sent - LOST_PULSES
    for kind in ("link_down", "path_cut", "timeout"):
        assert not out.events(kind)
    check_commands(out)
    assert out.records()[-1]["omega"] == 0.0


def test_probe_pulses_lost_count_as_not_measured(probe_lost: Outcome) -> None:
    out = probe_lost
    reported = {e["seq"] for e in out.events("not_measured")}
    assert set(out.probe_missed) <= reported
    assert out.summary.measured == len(out.probe_fired) - LOST_PULSES


# ------------------------------------------------------------------------------ the fault API


@pytest.mark.usefixtures("no_leaks")
async def test_hang_up_on_a_pty_is_a_device_gone_for_good() -> None:
    """``hang_up()`` on a pty: the port fails (``link_down``), and reopening finds no device."""
    events: list[tuple[str, str]] = []
    link, sim = await open_table_link(TableLinkConfig(), lambda k, r: events.append((k, r)))
    assert sim is not None
    try:
        await link.ping()
        sim.hang_up()
        assert sim.hang_ups == 1
        deadline = time.monotonic() + 2.0
        while link.is_open:
            assert time.monotonic() < deadline, "the link did not notice the hang-up"
            await asyncio.sleep(0.001)
        assert [k for k, _ in events].count("link_down") == 1, events
        with pytest.raises(LinkDown):
            await link.ping()
        with pytest.raises(LinkDown, match="cannot open the port"):
            await link.open()
    finally:
        link.close()
        sim.close()


@pytest.mark.usefixtures("no_leaks")
async def test_unplugged_loses_bytes_both_ways_and_acts_on_nothing() -> None:
    """``set_unplugged(True)``: a request times out and is not acted on; back on, it works."""
    link, sim = await open_table_link(TableLinkConfig(timeout_s=0.05))
    assert sim is not None
    try:
        sim.set_unplugged(True)
        with pytest.raises(LinkTimeout):
            await link.setpoint(1, 0.1, 0.0, 0.0)
        sim.send_garbage(b"lost")
        assert sim.requests[Cmd.SETPOINT] == 0
        assert not sim.setpoints
        sim.set_unplugged(False)
        await link.setpoint(2, 0.1, 0.0, 0.0)
        assert [sp.tick for sp in sim.setpoints] == [2]
        assert link.stats.garbage_bytes == 0  # the garbage was lost on the cable too
    finally:
        link.close()
        sim.close()
