"""Where a thread's time went (``scand.bench.threadtime``) and the bench's use of it: the
classification on hand-made readings, the real counters of this thread while it sleeps and
while it computes, and ``scand bench loop``'s hook on a real runner whose planner sleeps
past its budget."""

from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace

import pytest
from looputil import MemoryBus

from scand.bench import loop as bench_loop
from scand.bench import threadtime
from scand.bench.threadtime import Stretch, ThreadTimes, stretch
from scand.bench.witness import Stall
from scand.cell import default_cell
from scand.daemon.cycle import Cycle
from scand.daemon.deadline import PlannerRunner
from scand.daemon.loop import Links, Loop, RealClock
from scand.planning.interface import StepContext, StepResult, TableState

pytestmark = pytest.mark.skipif(not threadtime.available(),
                                reason="needs Linux's per-thread scheduler counters")


def test_a_stretch_splits_its_wall_time_and_names_the_largest_share() -> None:
    a = ThreadTimes(10.0, 1.0, 0.5, 3)
    ran = stretch(a, ThreadTimes(10.010, 1.008, 0.501, 3))
    assert (ran.ran_s, ran.waited_s) == pytest.approx((0.008, 0.001))
    assert ran.unaccounted_s == pytest.approx(0.001)
    assert ran.cause == "ran"
    waited = stretch(a, ThreadTimes(10.010, 1.001, 0.508, 3))
    assert waited.cause == "waited"
    slept = stretch(a, ThreadTimes(10.010, 1.001, 0.501, 4))  # it switched voluntarily
    assert (slept.slept_s, slept.unaccounted_s) == pytest.approx((0.008, 0.0))
    assert slept.cause == "slept"
    lost = stretch(a, ThreadTimes(10.010, 1.001, 0.501, 3))  # off every CPU, no sleep
    assert (lost.slept_s, lost.unaccounted_s) == pytest.approx((0.0, 0.008))
    assert lost.cause == "unaccounted"
    # counters read a little apart from the clock never make a share negative
    assert stretch(a, ThreadTimes(10.001, 1.002, 0.500, 3)).unaccounted_s == 0.0


def test_this_threads_counters_see_it_sleep_and_compute() -> None:
    clock = threadtime.ThreadClock()
    try:
        before = clock.read()
        time.sleep(0.03)
        asleep = stretch(before, clock.read())
        before = clock.read()
        end = time.perf_counter() + 0.03
        while time.perf_counter() < end:
            pass
        busy = stretch(before, clock.read())
    finally:
        clock.close()
        clock.close()  # idempotent
    assert asleep.wall_s >= 0.03
    assert asleep.slept_s >= 0.02
    assert asleep.ran_s < 0.01
    assert asleep.cause == "slept"
    assert busy.wall_s >= 0.03
    assert busy.ran_s > 0.005  # whatever else the machine runs meanwhile
    assert busy.slept_s < busy.wall_s


def test_the_causes_are_counted_over_all_and_clear_of_the_witnessed_stalls() -> None:
    def st(cause: str) -> Stretch:
        shares = {"ran": 0.0, "waited": 0.0, "slept": 0.0, "unaccounted": 0.0, cause: 0.002}
        return Stretch(0.002, shares["ran"], shares["waited"], shares["slept"],
                       shares["unaccounted"])

    intervals = [(1.0, 1.002), (2.0, 2.002), (3.0, 3.002), (9.0, 9.002), (4.0, 4.002)]
    stretches = [st("unaccounted"), st("waited"), st("unaccounted"), st("ran"), None]
    stalls = [Stall(0, 0.999, 0.01)]  # overlaps the first interval only
    got = bench_loop._causes(intervals, stretches, stalls, 0.0, 5.0)  # (9, 9.002) outside
    assert got["n"] == 3  # the one without counters is not counted
    assert got["by_cause"] == {"ran": 0, "waited": 1, "slept": 0, "unaccounted": 2}
    assert got["clear_by_cause"] == {"ran": 0, "waited": 1, "slept": 0, "unaccounted": 1}
    assert got["ms"]["unaccounted"] == pytest.approx(4.0)
    rows = bench_loop._thread_rows({"threads": {"spread": got}}, "spread", "label", True)
    assert rows == [("label", "3, mostly: 0 ran, 1 waited for a CPU, 0 slept, 2 unaccounted; "
                     "clear of machine stalls: 0 ran, 1 waited for a CPU, 0 slept, "
                     "1 unaccounted", "", "")]
    assert bench_loop._thread_rows({}, "spread", "label", True) == []  # older figures


class _Sleeper:
    name = "sleeper"

    def reset(self, state: TableState) -> None:
        pass

    def step(self, ctx: StepContext) -> StepResult:
        time.sleep(0.05)  # far past the budget
        return StepResult(0.0)


async def test_the_bench_notes_a_planner_step_past_its_budget_and_where_its_thread_was(
) -> None:
    cell = default_cell()
    planner = _Sleeper()
    runner = PlannerRunner(planner, 0.01, isolate_maps=False)
    loop = Loop(Cycle(cell, "sleeper"), runner, MemoryBus(), Links(), clock=RealClock())
    try:
        outliers = bench_loop._hook_outliers(SimpleNamespace(loop=loop, runner=runner))
        ctx = StepContext(cell=cell, maps=None, k=0,  # type: ignore[arg-type]
                          state=TableState(0.0, 0.0))
        answer = await runner.ask(ctx)
        assert answer.missed
        assert await runner.idle(5.0)
    finally:
        assert runner.close(5.0)
    await asyncio.sleep(0)
    assert len(outliers.clocks) == 1  # the planner's thread read its counters
    outliers.close()
    assert outliers.clocks == []
    assert len(outliers.intervals["miss"]) == 1
    (t0, t1), = outliers.intervals["slow_step"]
    assert t1 - t0 >= 0.05
    (where,) = outliers.stretches["slow_step"]
    assert where.cause == "slept"  # the planner's thread slept; it did not compute
    assert where.slept_s >= 0.04
