"""Several cells on one network: one Zenoh router, two daemons, one generator, one CAM station.

A router runs in this process (:func:`scand.daemon.router.serve_router`, eclipse-zenoh's
router mode) on a free loopback port. Two daemons (:func:`run_daemon`, simulated devices)
serve cells ``cell-a`` and ``cell-b`` in client mode, each under its own prefix
``scand/<cell>``, listening nowhere: they reach the others only through the router. Each cell
has its own Δt. Three more client sessions connect to the router:

- one scan-path generator publishing a different built-in pattern, of a different length, to
  each cell's ``toolpath`` key, from the same session;
- a monitor subscribing to ``scand/*/state`` and ``scand/*/events``;
- a CAM station querying ``scand/cell-a/plan`` and ``scand/cell-b/plan``.

The test shows that each daemon runs exactly its own path (bus counters, the probe
simulator's ARM, the path events, the measured steps), that the monitor sees each cell's
records under that cell's key, and that each cell's plan queryable answers with a sound plan
file of its own cell.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import msgspec
import numpy as np
import pytest
import zenoh
from linkutil import wait_until

from scand.cell import Cell
from scand.config import Config, ZenohConfig, loads_config
from scand.daemon.daemon import DaemonSummary, Running, run_daemon
from scand.daemon.demo import RunTrace, demo_config, start_pose
from scand.daemon.router import RouterStats, router_config, serve_router
from scand.daemon.zenoh_config import build_zenoh_config
from scand.daemon.zenoh_config import free_loopback_port as free_port
from scand.patterns import builtin_paths, to_locations
from scand.planning.planfile import decode_plan, verify_plan
from scand.toolpath import Location, encode_location

pytestmark = pytest.mark.slow

T = TypeVar("T")

WAIT_S = 30.0  # s, longest any stage may take before the test fails
LEAD = 3  # locations the generator publishes ahead of each daemon's schedule
PLANNER = "ray_shooting"  # the CAM station's planner


@dataclass(frozen=True)
class CellSpec:
    """One cell of the plant: its id, tick rate, the pattern it scans and the one it plans."""

    cell_id: str
    rate_hz: float  # 1/Δt
    pattern: str  # built-in pattern the generator publishes to it
    steps: int  # locations of that path
    plan_pattern: str  # built-in pattern the CAM station asks it to plan
    plan_steps: int


CELLS = (
    CellSpec("cell-a", 20.0, "zigzag_tilted", 60, "cylindrical", 30),
    CellSpec("cell-b", 25.0, "hold", 45, "zigzag", 24),
)


def client(endpoint: str) -> ZenohConfig:
    """A client session of the plant network: connects to the router, listens nowhere."""
    return ZenohConfig(mode="client", listen=(), connect=(endpoint,))


def cell_config(spec: CellSpec, router: str) -> Config:
    """The default cell renamed ``spec.cell_id`` at ``spec.rate_hz``, a Zenoh client of
    ``router`` listening nowhere (as on a plant network), simulated devices."""
    config = loads_config(f"""
[cell]
id = "{spec.cell_id}"
[zenoh]
mode = "client"
listen = []
connect = ["{router}"]
[daemon]
stall_timeout_s = 0.5
[devices.robot]
heartbeat_s = 0.1
timeout_s = 0.5
reconnect_max_s = 0.5
""", f"test {spec.cell_id}")
    return demo_config(config, rate_hz=spec.rate_hz)


async def in_thread(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a thread of its own, gone before this returns (``zenoh.open``,
    ``Session.get`` and ``close`` block)."""
    with ThreadPoolExecutor(1, thread_name_prefix="test-multicell") as pool:
        return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)


async def open_session(zcfg: ZenohConfig) -> zenoh.Session:
    return await in_thread(zenoh.open, build_zenoh_config(zcfg))


def matching(entity: zenoh.Publisher | zenoh.Querier) -> bool:
    """A remote match (``matching_status`` is an object with ``.matching`` in 1.x)."""
    status: Any = entity.matching_status
    return bool(status.matching)


@dataclass
class CellRun:
    """One cell's daemon and what it published."""

    spec: CellSpec
    config: Config
    cell: Cell
    poses: np.ndarray  # (n, 4, 4) the path the generator sends it, mm in W
    locations: list[Location]
    trace: RunTrace = field(default_factory=RunTrace)
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    ended: asyncio.Event = field(default_factory=asyncio.Event)  # path_done or path_cut
    running: Running | None = None
    bus_stats: Any = None  # the bus's counters at the path's end (before it closes)
    probe_path: str | None = None  # the path id the probe simulator was armed with

    @property
    def path_id(self) -> str:
        return f"{self.spec.cell_id}-{self.spec.pattern}"

    def on_publish(self, kind: str, payload: dict[str, Any]) -> None:
        self.trace.add(kind, payload)
        if kind == "event" and payload.get("kind") in ("path_done", "path_cut"):
            assert self.running is not None
            self.bus_stats = self.running.bus.stats()
            sim = self.running.probe_sim
            if sim is not None:
                self.probe_path = sim.path_id
            self.ended.set()

    def on_ready(self, running: Running) -> None:
        self.running = running
        self.ready.set()

    def daemon(self) -> Any:
        return run_daemon(self.config, sim=True, stop_event=self.stop,
                          robot_q0_rad=start_pose(self.cell, self.poses),
                          on_publish=self.on_publish, on_ready=self.on_ready)


def make_cell(spec: CellSpec, router: str) -> CellRun:
    config = cell_config(spec, router)
    cell = Cell.from_config(config.cell)
    poses = builtin_paths(cell.dt, spec.steps)[spec.pattern]
    run = CellRun(spec, config, cell, poses, [])
    run.locations = to_locations(poses, path_id=run.path_id, dt=cell.dt)
    return run


async def generate(session: zenoh.Session, runs: Sequence[CellRun]) -> dict[str, int]:
    """The scan-path generator: one session, one publisher per cell on ``{prefix}/toolpath``;
    once every publisher matches its daemon, each cell's path goes out one location a sample,
    one every Δt of that cell, ``LEAD`` ahead. Returns the samples put, by cell."""
    pubs = [session.declare_publisher(f"{r.config.key_prefix}/toolpath",
                                      encoding=zenoh.Encoding.APPLICATION_JSON) for r in runs]
    put: dict[str, int] = {}
    try:
        await wait_until(lambda: all(matching(p) for p in pubs), "the daemons' toolpath "
                         "subscribers", WAIT_S, poll_s=0.01)

        async def feed(pub: zenoh.Publisher, run: CellRun) -> None:
            t0, dt = time.perf_counter(), run.cell.dt
            for i, loc in enumerate(run.locations):
                delay = t0 + (i - LEAD) * dt - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                pub.put(encode_location(loc))
                put[run.spec.cell_id] = put.get(run.spec.cell_id, 0) + 1

        async with asyncio.TaskGroup() as tg:  # one failing cancels the other
            for pub, run in zip(pubs, runs, strict=True):
                tg.create_task(feed(pub, run))
    finally:
        for pub in pubs:
            pub.undeclare()
    return put


async def plan_query(session: zenoh.Session, run: CellRun) -> tuple[bytes, np.ndarray]:
    """The CAM station: plan the cell's ``plan_pattern`` on ``{prefix}/plan``; the reply's
    bytes and the poses asked about."""
    spec = run.spec
    poses = builtin_paths(run.cell.dt, spec.plan_steps)[spec.plan_pattern]
    toolpath = [msgspec.to_builtins(loc) for loc in
                to_locations(poses, path_id=f"cam-{spec.cell_id}", dt=run.cell.dt)]
    querier = session.declare_querier(f"{run.config.key_prefix}/plan", timeout=WAIT_S)
    try:
        await wait_until(lambda: matching(querier), f"the plan queryable of {spec.cell_id}",
                         WAIT_S, poll_s=0.01)
        payload = msgspec.json.encode({"planner": PLANNER, "toolpath": toolpath})
        replies = await in_thread(lambda: list(querier.get(
            payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON)))
    finally:
        querier.undeclare()
    assert len(replies) == 1, replies
    reply = replies[0]
    assert reply.ok is not None, msgspec.json.decode(reply.err.payload.to_bytes())
    assert str(reply.ok.encoding) == "application/json"
    assert str(reply.ok.key_expr) == f"{run.config.key_prefix}/plan"
    return reply.ok.payload.to_bytes(), poses


class Monitor:
    """A subscriber of every cell's state records and events: ``(key, payload)`` in order."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[str, dict[str, Any]]] = []

    def __call__(self, sample: zenoh.Sample) -> None:  # on a Zenoh thread
        item = (str(sample.key_expr), msgspec.json.decode(sample.payload.to_bytes()))
        with self.lock:
            self.samples.append(item)

    def on(self, key: str) -> list[dict[str, Any]]:
        with self.lock:
            return [p for k, p in self.samples if k == key]

    def keys(self) -> set[str]:
        with self.lock:
            return {k for k, _ in self.samples}




@dataclass
class Plant:
    """What the plant run gave."""

    runs: list[CellRun]
    summaries: list[DaemonSummary]
    put: dict[str, int]
    plans: dict[str, tuple[bytes, np.ndarray]]
    monitor: Monitor
    router: RouterStats


async def run_plant(specs: Sequence[CellSpec]) -> Plant:
    """The router, the daemons of ``specs``, the monitor, the CAM station and the generator;
    everything stopped and closed on the way out."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_stop, router_up = asyncio.Event(), asyncio.Event()
    router_stats: list[RouterStats] = []

    def router_ready(_session: zenoh.Session, stats: RouterStats) -> None:
        router_stats.append(stats)
        router_up.set()

    router = asyncio.create_task(serve_router(router_config([endpoint]), router_stop,
                                              on_ready=router_ready), name="router")
    runs = [make_cell(spec, endpoint) for spec in specs]
    daemons: list[asyncio.Task[DaemonSummary]] = []
    sessions: list[zenoh.Session] = []
    subs: list[zenoh.Subscriber[None]] = []
    monitor = Monitor()
    try:
        await asyncio.wait_for(router_up.wait(), WAIT_S)
        daemons = [asyncio.create_task(r.daemon(), name=r.spec.cell_id) for r in runs]
        await asyncio.wait_for(asyncio.gather(*(r.ready.wait() for r in runs)), WAIT_S)
        watcher, cam, generator = [await open_session(client(endpoint)) for _ in range(3)]
        sessions += [watcher, cam, generator]
        subs += [watcher.declare_subscriber("scand/*/state", monitor),
                 watcher.declare_subscriber("scand/*/events", monitor)]
        await wait_until(lambda: all(r.running is not None and r.running.bus.has_subscribers(w)
                                     for r in runs for w in ("state", "events")),
                         "the monitor's subscribers", WAIT_S, poll_s=0.01)
        async with asyncio.timeout(WAIT_S), asyncio.TaskGroup() as tg:  # a failure cancels all
            feeding = tg.create_task(generate(generator, runs))
            queries = [tg.create_task(plan_query(cam, r)) for r in runs]
        put, answers = feeding.result(), [q.result() for q in queries]
        await asyncio.wait_for(asyncio.gather(*(r.ended.wait() for r in runs)), WAIT_S)
        for r in runs:
            r.stop.set()
        summaries = list(await asyncio.wait_for(asyncio.gather(*daemons), WAIT_S))
    finally:
        for r in runs:
            r.stop.set()
        await asyncio.gather(*daemons, return_exceptions=True)
        for sub in subs:
            sub.undeclare()
        for session in sessions:
            await in_thread(session.close)
        router_stop.set()
        await asyncio.gather(router, return_exceptions=True)
    await router  # raises what the router raised
    plans = {r.spec.cell_id: a for r, a in zip(runs, answers, strict=True)}
    return Plant(runs, summaries, put, plans, monitor, router_stats[0])


# ------------------------------------------------------------------------ tests


@pytest.mark.usefixtures("no_leaked_threads")
async def test_two_cells_on_one_router_each_run_their_own_path_and_plans() -> None:
    plant = await run_plant(CELLS)
    a, b = plant.runs
    assert a.config.key_prefix == "scand/cell-a"
    assert b.config.key_prefix == "scand/cell-b"
    assert a.cell.dt != b.cell.dt

    # The router carried everything: two daemons and three more sessions, all clients.
    assert plant.router.connected >= 5

    for run, summary in zip(plant.runs, plant.summaries, strict=True):
        n, cell_id, prefix = len(run.locations), run.spec.cell_id, run.config.key_prefix
        assert plant.put[cell_id] == n
        # The bus took exactly this cell's samples, nothing of the other cell's.
        stats = run.bus_stats
        assert stats is not None
        assert (stats.samples, stats.accepted, stats.rejections) == (n, n, 0), stats
        kinds = run.trace.kinds()
        assert "rejected" not in kinds, run.trace.events
        assert "path_cut" not in kinds
        # One path, its own: the path events carry its id, the probe was armed with it.
        starts = [e for e in run.trace.events if e["kind"] == "path_start"]
        assert [e.get("path") for e in starts] == [run.path_id], starts
        assert run.probe_path == run.path_id
        assert summary.path_done
        assert summary.steps == n
        assert summary.measured + summary.not_measured == n, summary
        assert summary.measured >= n // 2, summary
        assert summary.probe_count == summary.measured  # its probe simulator counted them
        seqs = [r["seq"] for r in run.trace.records if r["seq"] is not None]
        assert seqs[-1] == n - 1
        assert set(seqs) <= set(range(n))
        # Its records went out under its own key, exactly as the daemon made them.
        got = plant.monitor.on(f"{prefix}/state")
        assert len(got) >= n
        by_tick = {r["tick"]: r for r in run.trace.records}
        assert all(r == by_tick[r["tick"]] for r in got)
        assert max(r["seq"] for r in got if r["seq"] is not None) == n - 1
        events = plant.monitor.on(f"{prefix}/events")
        assert [e.get("path") for e in events if e["kind"] == "path_start"] == [run.path_id]
        assert any(e["kind"] == "path_done" for e in events)

        # Its plan queryable answered for its own cell with a sound plan file.
        data, poses = plant.plans[cell_id]
        doc = decode_plan(data)
        assert doc.planner == PLANNER
        assert doc.cell["id"] == cell_id
        assert math.isclose(doc.cell["dt"], run.cell.dt)
        assert [s.k for s in doc.steps] == list(range(run.spec.plan_steps))
        assert verify_plan(doc, poses) == []
    assert plant.monitor.keys() == {f"scand/{c}/{w}" for c in ("cell-a", "cell-b")
                                    for w in ("state", "events")}
