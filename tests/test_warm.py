"""The arrival path's warm-ups (scand.daemon.warm): they run the real decode and accept on a
scratch cycle, only while the loop waits for a deadline, and never touch the daemon's own
cycle, planner or bus."""

from __future__ import annotations

import asyncio

from looputil import Fallback, MemoryBus

from scand.cell import default_cell
from scand.daemon.bus import Received
from scand.daemon.cycle import Cycle
from scand.daemon.deadline import PlannerRunner
from scand.daemon.loop import Links, Loop, LoopOptions, RealClock, VirtualClock
from scand.daemon.warm import RENEW_AFTER, ArrivalWarmer
from scand.patterns import generate, to_locations

CELL = default_cell()


def test_a_warm_up_decodes_and_accepts_a_location_into_its_scratch_cycle() -> None:
    warmer = ArrivalWarmer(CELL)
    for _ in range(3):
        warmer()
    scratch = warmer.scratch
    assert warmer.calls == 3
    assert len(scratch.assembler) == 3  # the real accept: seqs 0, 1, 2 in order, no gap
    assert scratch.assembler.last_measured == 2
    assert scratch.maps is not None
    assert len(scratch.maps) == 3  # and its map extended, as the daemon's would be
    assert scratch.path_id == "warm-up"


def test_the_scratch_cycle_is_renewed_so_it_stays_small() -> None:
    warmer = ArrivalWarmer(CELL)
    first = warmer.scratch
    for _ in range(RENEW_AFTER + 1):
        warmer()
    assert warmer.scratch is not first
    assert len(warmer.scratch.assembler) == 1
    assert len(first.assembler) == RENEW_AFTER


async def _run(loop: Loop, seconds: float) -> None:
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(seconds, stop.set)
    await asyncio.wait_for(loop.run(stop), seconds + 10.0)


async def test_the_loop_warms_up_while_it_waits_and_its_own_cycle_sees_nothing_of_it(
) -> None:
    cell = default_cell()  # Δt 0.1 s: ~0.1 s of waiting per tick
    runner = PlannerRunner(Fallback(), 0.05)
    cycle = Cycle(cell, "fallback")
    bus = MemoryBus()
    loop = Loop(cycle, runner, bus, Links(), clock=RealClock(),
                options=LoopOptions(warm_every_s=0.01))
    warmer = loop._warmer
    assert warmer is not None
    try:
        await _run(loop, 0.6)
    finally:
        assert runner.close(5.0)
    assert warmer.calls >= 10  # ~0.6 s of waiting at one warm-up per 10 ms
    assert len(cycle.assembler) == 0  # no location reached the daemon's cycle
    assert cycle.maps is None
    assert not any(e.get("kind") == "path_start" for e in bus.events)
    assert runner.asked == 0  # nor its planner


def _loop_with_a_path() -> tuple[Loop, PlannerRunner, Cycle, MemoryBus, int]:
    """A loop on a real clock, warming up every 10 ms, with a 4-location path in its bus;
    and how many locations that path has."""
    cell = default_cell()
    runner = PlannerRunner(Fallback(), 0.05)
    cycle = Cycle(cell, "fallback")
    cycle.bind_planner(runner)  # type: ignore[arg-type]
    bus = MemoryBus()
    locations = to_locations(generate("hold", steps=4, yaw=40.0), path_id="p1", dt=cell.dt)
    bus.inbox.append(Received(list(locations), 0.0, "test/toolpath", "json"))
    loop = Loop(cycle, runner, bus, Links(), clock=RealClock(),
                options=LoopOptions(warm_every_s=0.01))
    return loop, runner, cycle, bus, len(locations)


async def test_a_path_runs_as_before_with_warm_ups_between_its_ticks() -> None:
    loop, runner, cycle, bus, n = _loop_with_a_path()
    try:
        await _run(loop, 0.8)
    finally:
        assert runner.close(5.0)
    assert loop._warmer is not None
    assert loop._warmer.calls > 0
    assert cycle.path_id == "p1"  # the daemon's path, not the scratch one
    assert len(cycle.assembler) == n
    assert any(e.get("kind") == "path_done" for e in bus.events)


def test_no_warm_ups_on_a_virtual_clock_or_when_switched_off() -> None:
    runner = PlannerRunner(Fallback(), None)
    try:
        virtual = Loop(Cycle(CELL, "fallback"), runner, MemoryBus(), Links(),
                       clock=VirtualClock())
        off = Loop(Cycle(CELL, "fallback"), runner, MemoryBus(), Links(), clock=RealClock(),
                   options=LoopOptions(warm_every_s=0.0))
        assert virtual._warmer is None  # a replay's ticks do the same on every run
        assert off._warmer is None
    finally:
        assert runner.close(5.0)


async def test_a_failing_warm_up_stops_the_warm_ups_and_nothing_else() -> None:
    loop, runner, _, bus, _ = _loop_with_a_path()
    calls = 0

    def broken() -> None:
        nonlocal calls
        calls += 1
        raise RuntimeError("warm-up bug")

    loop._warmer = broken  # type: ignore[assignment]
    try:
        await _run(loop, 0.8)
    finally:
        assert runner.close(5.0)
    assert calls == 1  # tried once, then no more
    assert any(e.get("kind") == "path_done" for e in bus.events)  # the path ran all the same
