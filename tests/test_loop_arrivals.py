"""Samples taken as they arrive, map columns computed ahead, the planner waited for blocking.

The loop takes samples into the cycle when the bus says they arrived (its listener) and while
its clock holds the thread before a deadline (the clock's poll), not once a tick; it computes
the coming columns of the path's map between ticks and hands them to the planner's mirror,
so a planner's step reads them without computing them. Virtual time and an in-memory bus
here; the real Zenoh bus's inbox is tested at the end against a real session.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar

from looputil import MemoryBus
from test_bus import WAIT_S, bus_pair, loc, toolpath_publisher

from scand.cell import Cell
from scand.daemon.bus import Received
from scand.daemon.cycle import Cycle
from scand.daemon.deadline import PlannerRunner
from scand.daemon.loop import Links, Loop, LoopOptions, RealClock, VirtualClock
from scand.maps import MapCache
from scand.patterns import generate, to_locations
from scand.planning.fallback import rotate_out_of_range
from scand.planning.interface import StepContext, StepResult, TableState
from scand.toolpath import encode_payload


def _cell(dt: float = 0.05) -> Cell:
    import msgspec

    from scand.config import default_config

    return Cell.from_config(msgspec.structs.replace(default_config().cell, dt=dt))


class ListeningBus(MemoryBus):
    """The loop's side of the bus in memory, with the real bus's listener: ``arrive`` puts
    samples in the inbox and calls the listener on the next turn of the event loop (as the
    real bus's ``call_soon_threadsafe`` wake-up does)."""

    def __init__(self) -> None:
        super().__init__()
        self.listener: Callable[[], None] | None = None

    def set_listener(self, listener: Callable[[], None] | None) -> None:
        self.listener = listener

    def arrive(self, received: Received) -> None:
        self.inbox.append(received)
        if self.listener is not None:
            asyncio.get_running_loop().call_soon(self.listener)


class ColumnReader:
    """A planner that reads the next 20 columns of its map and records how many grid cells
    its map had to compute for that (0: they were handed over computed)."""

    name: ClassVar[str] = "reader"
    description: ClassVar[str] = "test planner reading columns ahead"

    def __init__(self) -> None:
        self.computed: list[int] = []
        self.maps_seen: list[object] = []

    def reset(self, state: TableState) -> None:
        pass

    def step(self, ctx: StepContext) -> StepResult:
        maps = ctx.maps
        assert isinstance(maps, MapCache)
        before = maps.cells_computed
        maps.columns(ctx.k + 1, min(len(maps), ctx.k + 21))
        self.computed.append(maps.cells_computed - before)
        self.maps_seen.append(maps)
        return rotate_out_of_range(ctx)


async def test_a_sample_arriving_between_ticks_is_in_the_path_before_the_next_tick() -> None:
    cell = _cell()
    clock = VirtualClock(0.0)
    runner = PlannerRunner(ColumnReader(), 1.0)
    cycle = Cycle(cell, "reader")
    cycle.bind_planner(runner)  # type: ignore[arg-type]
    bus = ListeningBus()
    loop = Loop(cycle, runner, bus, Links(), clock=clock)
    assert bus.listener is not None  # the loop listens to the bus
    locations = to_locations(generate("hold", steps=6, yaw=40.0), path_id="p1", dt=cell.dt)
    try:
        await loop.tick(0.0)
        bus.arrive(Received(list(locations[:4]), 0.0, "test/toolpath", "json"))
        await asyncio.sleep(0)  # one turn of the event loop, no tick
        assert cycle.maps is not None
        assert len(cycle.maps) == 4
        assert bus.inbox == []
        assert cycle.tick == 1  # no tick ran meanwhile
        await loop.tick(cell.dt)
        kinds = [e["kind"] for e in bus.events]
        assert "path_start" in kinds  # its events came with the next tick's
    finally:
        await loop._shutdown()
        assert runner.close(WAIT_S)


async def test_the_planner_finds_the_coming_columns_computed() -> None:
    cell = _cell()
    planner = ColumnReader()
    runner = PlannerRunner(planner, 1.0, name="reader")
    cycle = Cycle(cell, "reader")
    cycle.bind_planner(runner)  # type: ignore[arg-type]
    bus = ListeningBus()
    locations = to_locations(generate("hold", steps=60, yaw=40.0), path_id="p1", dt=cell.dt)
    bus.inbox.append(Received(list(locations), 0.0, "test/toolpath", "json"))
    stop = asyncio.Event()

    def on_publish(kind: str, payload: dict[str, Any]) -> None:
        if kind == "event" and payload["kind"] == "path_done":
            stop.set()

    loop = Loop(cycle, runner, bus, Links(), clock=VirtualClock(0.0), on_publish=on_publish,
                options=LoopOptions(prefetch_ahead=64))
    try:
        await asyncio.wait_for(loop.run(stop), 30.0)
    finally:
        assert runner.close(WAIT_S)
    assert len(planner.computed) >= 50
    assert planner.computed == [0] * len(planner.computed)  # never computed inside a step
    assert all(m is not cycle.maps for m in planner.maps_seen)  # its own mirror
    assert cycle.measured == 60


async def _steps_computing(ask_prefetch: int) -> list[int]:
    """Grid cells the planner's mirror computed in each step of a path whose locations
    arrive one a tick, each just before the tick (after the last prefetch)."""
    cell = _cell()
    planner = ColumnReader()
    runner = PlannerRunner(planner, 1.0, name="reader")
    cycle = Cycle(cell, "reader")
    cycle.bind_planner(runner)  # type: ignore[arg-type]
    loop = Loop(cycle, runner, ListeningBus(), Links(), clock=VirtualClock(0.0),
                options=LoopOptions(ask_prefetch=ask_prefetch))
    locations = to_locations(generate("hold", steps=24, yaw=40.0), path_id="p1", dt=cell.dt)
    try:
        cycle.accept(locations[:3])
        due = 0.0
        for location in locations[3:]:
            cycle.accept([location])
            await loop.tick(due)
            due += cell.dt
    finally:
        await loop._shutdown()
        assert runner.close(WAIT_S)
    return planner.computed


async def test_columns_that_arrived_since_the_last_prefetch_are_computed_before_the_ask() -> None:
    with_it = await _steps_computing(ask_prefetch=4)
    without = await _steps_computing(ask_prefetch=0)
    assert len(with_it) >= 15
    assert with_it == [0] * len(with_it)  # every column ready when the step reads it
    assert sum(c > 0 for c in without) >= 10  # else the newest one is computed in the step


class ArrivalAtEachWait(RealClock):
    """The real clock, with one more location arriving on the bus as the loop starts each
    wait for its next deadline (after the tick's own prefetch: only the loop's idle time
    can compute its column before the next tick)."""

    def __init__(self, bus: ListeningBus, locations: list[Any]) -> None:
        super().__init__()
        self.bus = bus
        self.locations = locations

    async def wait_until(self, t: float, poll: Callable[[], None] | None = None) -> None:
        if self.locations:
            self.bus.arrive(Received([self.locations.pop(0)], 0.0, "test/toolpath", "json"))
        await super().wait_until(t, poll)


async def test_a_location_arriving_while_the_loop_waits_has_its_column_computed_then() -> None:
    """The columns of a location that arrives while the loop waits for its next deadline
    are computed in that idle time, not by the next step (nor before its ask: none are
    computed there in this test, ``ask_prefetch=0``)."""
    cell = _cell(dt=0.1)
    planner = ColumnReader()
    runner = PlannerRunner(planner, 0.7 * cell.dt, name="reader")
    cycle = Cycle(cell, "reader")
    cycle.bind_planner(runner)  # type: ignore[arg-type]
    bus = ListeningBus()
    locations = to_locations(generate("hold", steps=24, yaw=40.0), path_id="p1", dt=cell.dt)
    stop = asyncio.Event()

    def on_publish(kind: str, payload: dict[str, Any]) -> None:
        if kind == "event" and payload["kind"] == "path_done":
            stop.set()

    clock = ArrivalAtEachWait(bus, list(locations[3:]))
    loop = Loop(cycle, runner, bus, Links(), clock=clock, on_publish=on_publish,
                options=LoopOptions(ask_prefetch=0))
    cycle.accept(locations[:3])
    try:
        await asyncio.wait_for(loop.run(stop), 30.0)
    finally:
        assert runner.close(WAIT_S)
    assert cycle.measured == 24
    assert len(planner.computed) >= 20
    assert planner.computed == [0] * len(planner.computed)  # every column ready in time


async def test_far_columns_wait_for_a_whole_batch() -> None:
    cell = _cell()
    runner = PlannerRunner(ColumnReader(), 1.0)
    cycle = Cycle(cell, "reader")
    bus = ListeningBus()
    options = LoopOptions(prefetch_ahead=512, prefetch_urgent=10, prefetch_batch=8)
    loop = Loop(cycle, runner, bus, Links(), clock=VirtualClock(0.0), options=options)
    locations = to_locations(generate("hold", steps=40, yaw=40.0), path_id="p1", dt=cell.dt)
    try:
        cycle.accept(locations[:15])
        maps = cycle.maps
        assert maps is not None
        await loop._prefetch(1.0)
        assert maps.first_missing(0, 15) == 15  # within reach (0 … 9) and 10 … 14: all
        cycle.accept(locations[15:20])  # 5 far columns: fewer than a batch
        await loop._prefetch(1.0)
        assert maps.first_missing(0, 20) == 15
        cycle.accept(locations[20:23])  # now 8 are missing: one batch
        await loop._prefetch(1.0)
        assert maps.first_missing(0, 23) == 23
    finally:
        await loop._shutdown()
        assert runner.close(WAIT_S)


async def test_samples_arriving_while_stopping_are_reported_not_run() -> None:
    cell = _cell()
    runner = PlannerRunner(ColumnReader(), 1.0)
    cycle = Cycle(cell, "reader")
    bus = ListeningBus()
    loop = Loop(cycle, runner, bus, Links(), clock=VirtualClock(0.0))
    locations = to_locations(generate("hold", steps=3, yaw=40.0), path_id="p1", dt=cell.dt)
    try:
        loop._begin_stop()
        bus.arrive(Received(list(locations), 0.0, "test/toolpath", "json"))
        await asyncio.sleep(0)
    finally:
        await loop._shutdown()
        assert runner.close(WAIT_S)
    assert cycle.maps is None  # nothing started
    rejected = [e for e in bus.events if e["kind"] == "rejected"]
    assert len(rejected) == 1
    assert rejected[0]["seq"] == 0
    assert rejected[0]["seq_last"] == 2
    assert "stopping" in rejected[0]["reason"]


# ------------------------------------------------------------------ waiting for the planner


class Released:
    """A planner whose steps block until ``release`` is set; with ``once_each``, every step
    waits for a release of its own (``release`` is cleared as the step passes)."""

    name: ClassVar[str] = "released"
    description: ClassVar[str] = "test planner blocked until released"

    def __init__(self, *, once_each: bool = False) -> None:
        self.release = threading.Event()
        self.once_each = once_each

    def reset(self, state: TableState) -> None:
        pass

    def step(self, ctx: StepContext) -> StepResult:
        assert self.release.wait(WAIT_S), "never released"
        if self.once_each:
            self.release.clear()
        return rotate_out_of_range(ctx)


def _context(cell: Cell) -> StepContext:
    return StepContext(cell, MapCache(cell, generate("hold", steps=8, yaw=40.0)), 0,
                       TableState(0.0, 0.0))


async def test_the_wait_for_an_answer_polls_the_caller() -> None:
    cell = _cell()
    planner = Released()
    runner = PlannerRunner(planner, WAIT_S, name="released")
    polls = 0

    def poll() -> None:
        nonlocal polls
        polls += 1
        if polls == 3:
            planner.release.set()

    try:
        answer = await runner.ask(_context(cell), poll)
    finally:
        planner.release.set()
        assert runner.close(WAIT_S)
    assert not answer.missed
    assert answer.error is None
    assert answer.answer is not None
    assert polls >= 3  # polled while waiting, and answered once released


async def test_no_deadline_waits_for_every_answer() -> None:
    cell = _cell()
    planner = Released()
    runner = PlannerRunner(planner, None, name="released")
    timer = threading.Timer(0.3, planner.release.set)  # longer than any tick's budget
    timer.start()
    try:
        answer = await runner.ask(_context(cell))
    finally:
        planner.release.set()
        timer.join()
        assert runner.close(WAIT_S)
    assert not answer.missed
    assert answer.answer is not None
    assert runner.misses == 0


def test_the_real_clock_polls_while_it_holds_the_thread() -> None:
    clock = RealClock(early_s=15e-3, spin_s=2e-4, poll_s=2e-4)
    polls = 0

    def poll() -> None:
        nonlocal polls
        polls += 1

    async def main() -> float:
        t = clock.now() + 20e-3
        await clock.wait_until(t, poll)
        return clock.now() - t

    late = asyncio.run(main())
    assert late >= 0.0  # never early
    assert polls >= 5  # 15 ms held in slices of 0.2 ms: polled all along


# ------------------------------------------------------------------ the real bus's inbox


async def test_drain_sees_an_admitted_sample_without_a_turn_of_the_event_loop() -> None:
    async with bus_pair() as (bus, other):
        woken = 0

        def listener() -> None:
            nonlocal woken
            woken += 1

        bus.set_listener(listener)
        pub = await toolpath_publisher(other)
        pub.put(encode_payload([loc(0), loc(1)], "json"), encoding="application/json")
        deadline = time.monotonic() + WAIT_S
        while bus.stats().samples < 1:  # blocking: the event loop does not turn
            assert time.monotonic() < deadline, "the sample never reached the bus"
            time.sleep(0.001)
        got = bus.drain()
        assert [i.seq for r in got for i in r.items] == [0, 1]
        assert bus.stats().depth == 0
        assert woken == 0  # the wake-up is still queued on the event loop …
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        assert woken == 1  # … and comes once it turns
        pub.undeclare()
        bus.set_listener(None)


async def test_a_paths_first_step_has_the_longer_budget() -> None:
    cell = _cell()
    planner = Released(once_each=True)
    runner = PlannerRunner(planner, 0.005, first_budget_s=WAIT_S, name="blocking")
    ctx = _context(cell)

    def release_after(n: int) -> Callable[[], None]:
        polls = 0

        def poll() -> None:  # polls come at least POLL_S (0.5 ms) apart: n polls ≥ n/2 ms
            nonlocal polls
            polls += 1
            if polls == n:
                planner.release.set()
        return poll

    try:
        first = await runner.ask(ctx, release_after(20))  # ≥ 10 ms: over 5, within first
        assert not first.missed
        assert first.answer is not None
        second = await runner.ask(ctx, release_after(20))  # the same wait, now a miss
        assert second.missed
        planner.release.set()
        assert await runner.idle(WAIT_S)
        runner.reset(TableState(0.0, 0.0))  # a new path: the longer budget again
        third = await runner.ask(ctx, release_after(20))
        assert not third.missed
    finally:
        planner.release.set()
        assert runner.close(WAIT_S)
