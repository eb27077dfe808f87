"""The planner deadline: misses, late answers, cut-off, errors — and exactly one fallback tick
per missed tick in the loop.

Deterministic: a slow planner blocks on a ``threading.Event`` the test controls (never on
``time.sleep``), and the loop runs on a virtual clock that jumps from deadline to deadline.
No device links here (``Links()``: the cell without devices); the devices are in
``test_daemon.py``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import pytest
from looputil import MemoryBus

from scand.cell import Cell, default_cell
from scand.daemon.bus import Received
from scand.daemon.cycle import Cycle
from scand.daemon.deadline import Answer, PlannerRunner
from scand.daemon.loop import Links, Loop, VirtualClock
from scand.maps import MapCache
from scand.patterns import generate, to_locations
from scand.planning.fallback import rotate_out_of_range
from scand.planning.interface import StepContext, StepResult, TableState

CELL = default_cell()
BUDGET_S = 0.2  # s, the planner's budget in these tests (wide: a loaded machine)
WAIT_S = 5.0  # s, longest wait for a thread before the test fails


class Gate:
    """A planner that answers rotate_oor, but blocks on chosen calls until released."""

    name: ClassVar[str] = "gate"
    description: ClassVar[str] = "test planner that blocks when told"

    def __init__(self, block_calls: set[int] | None = None, *, forever: bool = False) -> None:
        self.block_calls = block_calls or set()
        self.forever = forever
        self.release = threading.Event()
        self.blocked = threading.Event()  # set while a call is blocked
        self.calls = 0
        self.resets = 0
        self.seen: list[StepContext] = []
        self.on_block: Callable[[], None] | None = None

    def reset(self, state: TableState) -> None:
        self.resets += 1

    def step(self, ctx: StepContext) -> StepResult:
        self.calls += 1
        self.seen.append(ctx)
        if self.forever or self.calls in self.block_calls:
            if self.on_block is not None:
                self.on_block()
            self.blocked.set()
            assert self.release.wait(WAIT_S), "the test never released the planner"
            self.blocked.clear()
        return rotate_out_of_range(ctx)


class Raiser(Gate):
    def step(self, ctx: StepContext) -> StepResult:
        self.calls += 1
        raise ValueError("boom")


def _context(n: int = 12, k: int = 0) -> StepContext:
    poses = generate("hold", steps=n, yaw=40.0)
    return StepContext(CELL, MapCache(CELL, poses), k, TableState(0.0, 0.0))


@pytest.fixture
def runners() -> Any:
    made: list[tuple[PlannerRunner, Gate]] = []

    def make(planner: Gate, **kw: Any) -> PlannerRunner:
        runner = PlannerRunner(planner, kw.pop("budget_s", BUDGET_S), **kw)
        made.append((runner, planner))
        return runner

    yield make
    for runner, planner in made:
        planner.release.set()
        assert runner.close(WAIT_S), "planner thread did not end"


async def test_answer_in_time_on_a_mirror_of_the_map(runners: Any) -> None:
    planner = Gate()
    runner = runners(planner)
    ctx = _context()
    answer = await runner.ask(ctx)
    assert isinstance(answer, Answer)
    result, missed, error = answer
    assert isinstance(result, StepResult)
    assert not missed
    assert error is None
    seen = planner.seen[0]
    assert seen.maps is not ctx.maps  # the planner's own copy: no map shared between threads
    assert isinstance(seen.maps, MapCache)
    assert len(seen.maps) == len(ctx.maps)
    np.testing.assert_array_equal(seen.maps.columns(0, 5), ctx.maps.columns(0, 5))
    assert seen.deadline_s == BUDGET_S
    assert (runner.asked, runner.answered, runner.misses) == (1, 1, 0)


async def test_a_slow_step_misses_exactly_the_ticks_it_takes(runners: Any) -> None:
    planner = Gate(block_calls={2})
    runner = runners(planner)
    ctx = _context()
    answers = [await runner.ask(ctx)]  # tick 1: in time
    answers.append(await runner.ask(ctx))  # tick 2: blocks -> the deadline passes
    assert planner.blocked.wait(WAIT_S)
    answers += [await runner.ask(ctx), await runner.ask(ctx)]  # ticks 3, 4: still busy
    assert runner.busy  # the blocked step, not the cancelled ones behind it
    planner.release.set()  # the step took "3 ticks"
    assert await runner.idle(WAIT_S)
    answers.append(await runner.ask(ctx))  # tick 5: in time again
    missed = [a.missed for a in answers]
    assert missed == [False, True, True, True, False]
    assert all(a.answer is None for a in answers[1:4])
    assert all(a.error is None for a in answers)
    # the steps of ticks 3 and 4 waited behind the blocked one and were cancelled unstarted
    assert planner.calls == 3
    assert (runner.misses, runner.busy_misses, runner.late_answers) == (3, 2, 1)
    assert len(planner.seen) == 3
    assert not runner.cut_off


async def test_a_step_that_ran_late_delays_the_next_one_but_costs_no_second_tick(
        runners: Any) -> None:
    """A step that overruns its deadline (a stall of the machine) and ends within the next
    tick's budget: the next tick's step runs right after it and answers in time."""
    planner = Gate(block_calls={1})
    runner = runners(planner)
    first = await runner.ask(_context(k=0))  # blocks past its budget
    assert first.missed
    assert planner.blocked.wait(WAIT_S)
    polls = 0

    def release_soon() -> None:  # the loop's poll while it waits: the late step ends now
        nonlocal polls
        polls += 1
        planner.release.set()

    second = await runner.ask(_context(k=1), release_soon)
    assert polls >= 1
    assert second == Answer(second.answer, False, None)
    assert isinstance(second.answer, StepResult)
    assert [c.k for c in planner.seen] == [0, 1]  # the late step, then this tick's
    assert (runner.misses, runner.busy_misses, runner.answered) == (1, 0, 1)
    assert await runner.idle(WAIT_S)
    assert runner.late_answers == 1  # the first answer came, and was discarded


async def test_a_hung_planner_is_cut_off_and_never_stalls(runners: Any) -> None:
    planner = Gate(forever=True)
    runner = runners(planner, cutoff_after=5)
    ctx = _context()
    answers = [await runner.ask(ctx) for _ in range(5)]
    assert [a.missed for a in answers] == [True] * 5
    assert runner.cut_off
    events = runner.take_events()
    assert [e["kind"] for e in events] == ["cut_off"]
    assert "5 consecutive" in events[0]["reason"]
    t0 = time.perf_counter()
    later = [await runner.ask(ctx) for _ in range(50)]
    assert time.perf_counter() - t0 < BUDGET_S  # cut off: not even asked
    assert all(a.answer is None and not a.missed and a.error and "cut off" in a.error
               for a in later)
    assert planner.calls == 1
    runner.reset(TableState(0.0, 0.0))  # a new path asks the planner again …
    assert not runner.cut_off
    assert [e["kind"] for e in runner.take_events()] == ["planner_restored"]
    again = await runner.ask(ctx)  # … which is still hung: its step never starts
    assert again.missed
    assert planner.calls == 1
    assert runner.consecutive_misses == 1
    assert not runner.close(0.05)  # still computing: left behind, close does not hang
    planner.release.set()  # (the fixture waits for the thread to end)


class Partial(Gate):
    """Answers rotate_oor marked as the best found when its time ran out."""

    def step(self, ctx: StepContext) -> StepResult:
        self.seen.append(ctx)
        return dataclasses.replace(rotate_out_of_range(ctx), partial=True)


async def test_the_step_is_told_when_its_answer_is_needed_and_partial_answers_count(
        runners: Any) -> None:
    planner = Partial()
    runner = runners(planner)
    t0 = time.perf_counter()
    answer = await runner.ask(_context())
    t1 = time.perf_counter()
    assert answer.answer is not None
    assert answer.answer.partial
    assert not answer.missed  # an answer in time, if not the planner's best
    seen = planner.seen[0]
    assert t0 + BUDGET_S <= seen.answer_by <= t1 + BUDGET_S
    assert (runner.answered, runner.partial, runner.misses) == (1, 1, 0)
    offline = runners(Partial(), budget_s=None)
    await offline.ask(_context())
    assert offline.planner.seen[0].answer_by == math.inf


async def test_a_raising_planner_gives_an_error_not_a_miss(runners: Any) -> None:
    planner = Raiser()
    runner = runners(planner, cutoff_after=2)
    ctx = _context()
    for _ in range(4):
        answer = await runner.ask(ctx)
        assert answer == Answer(None, False, "raised ValueError: boom")
    assert runner.errors == 4
    assert runner.misses == 0
    assert not runner.cut_off


def test_runner_rejects_bad_budgets() -> None:
    with pytest.raises(ValueError, match="budget_s"):
        PlannerRunner(Gate(), 0.0)
    with pytest.raises(ValueError, match="cutoff_after"):
        PlannerRunner(Gate(), 0.1, cutoff_after=-1)
    with pytest.raises(ValueError, match="freeze_grace_s"):
        PlannerRunner(Gate(), 0.1, freeze_grace_s=-0.001)


# ------------------------------------------------------------------ a freeze of the machine

FREEZE_S = 0.4  # s, how long the whole test process is stopped (SIGSTOP … SIGCONT)
FREEZE_BUDGET_S = 0.3  # s, the step's budget in these tests: ends inside the freeze


class FreezeWitness(Gate):
    """Answers ``after_s`` after it has seen its own thread stand still for over half
    ``FREEZE_S`` (the process was stopped): a step that the freeze interrupted, needing
    ``after_s`` more once it runs again. ``resumed_at``: when it saw the freeze end."""

    def __init__(self, after_s: float = 0.0) -> None:
        super().__init__()
        self.after_s = after_s
        self.frozen_s = 0.0
        self.resumed_at = math.inf

    def step(self, ctx: StepContext) -> StepResult:
        self.calls += 1
        last = start = time.perf_counter()
        while (now := time.perf_counter()) - start < WAIT_S:
            self.frozen_s = max(self.frozen_s, now - last)
            if self.frozen_s > FREEZE_S / 2:
                self.resumed_at = min(self.resumed_at, now)
                if now - self.resumed_at >= self.after_s:
                    return rotate_out_of_range(ctx)
            last = now
            time.sleep(0.001)
        raise AssertionError("the process was never frozen")


def _freezer() -> Callable[[], None]:
    """A ``poll`` for :meth:`PlannerRunner.ask` that, at its first call (the loop's thread
    waiting for the answer), tells a shell started beforehand to stop this whole process
    for ``FREEZE_S``, as a machine that stops running its virtual CPUs would (a second
    SIGCONT later makes sure the process never stays stopped)."""
    pid = os.getpid()
    script = (f"read go; kill -STOP {pid}; sleep {FREEZE_S}; kill -CONT {pid}; "
              f"sleep 2; kill -CONT {pid}")
    shell = subprocess.Popen(["sh", "-c", script], stdin=subprocess.PIPE,
                             start_new_session=True)
    assert shell.stdin is not None
    stdin = shell.stdin

    def poll() -> None:
        if not stdin.closed:
            stdin.write(b"go\n")
            stdin.close()
    return poll


needs_signals = pytest.mark.skipif(not hasattr(signal, "SIGSTOP") or sys.platform == "win32",
                                   reason="stops the process with POSIX signals")


@needs_signals
async def test_a_planner_frozen_with_the_loop_is_not_charged_for_the_freeze(
        runners: Any) -> None:
    planner = FreezeWitness()
    runner = runners(planner, budget_s=FREEZE_BUDGET_S, freeze_grace_s=1.0)
    t0 = time.perf_counter()
    answer = await runner.ask(_context(), _freezer())
    waited = time.perf_counter() - t0
    assert planner.frozen_s > FREEZE_S / 2  # the freeze happened during the step
    assert answer.answer is not None  # used, not a fallback
    assert not answer.missed
    assert waited > FREEZE_BUDGET_S  # past the budget: the freeze did not count
    assert (runner.answered, runner.after_freeze, runner.misses) == (1, 1, 0)


@needs_signals
async def test_the_freeze_grace_bounds_the_wait_after_the_freeze(runners: Any) -> None:
    # the freeze begins early in the step: much of the budget is left when it ends, and the
    # planner needs 0.15 s more; a grace of 1 s lets it answer, one of 0.05 s does not
    for grace_s, answered in ((1.0, True), (0.05, False)):
        planner = FreezeWitness(after_s=0.15)
        runner = runners(planner, budget_s=FREEZE_BUDGET_S, freeze_grace_s=grace_s)
        answer = await runner.ask(_context(), _freezer())
        ended = time.perf_counter()
        assert planner.resumed_at < ended  # the freeze happened during the step
        assert answer.missed is not answered
        assert (runner.after_freeze, runner.misses) == ((1, 0) if answered else (0, 1))
        if not answered:  # given up 0.05 s after the freeze, not when the answer came
            assert ended - planner.resumed_at < planner.after_s
            assert await runner.idle(WAIT_S)
            assert runner.late_answers == 1


async def test_a_slow_planner_is_not_helped_by_the_freeze_grace(runners: Any) -> None:
    planner = Gate(forever=True)
    runner = runners(planner, budget_s=0.05, freeze_grace_s=1.0)
    polls = 0

    def poll() -> None:
        nonlocal polls
        polls += 1

    t0 = time.perf_counter()
    answer = await runner.ask(_context(), poll)
    waited = time.perf_counter() - t0
    assert answer.missed  # the loop ran throughout: nothing was frozen, nothing extended
    assert polls > 0
    assert waited < 0.05 + 1.0 / 2  # the budget and scheduling noise, never the grace
    assert (runner.after_freeze, runner.misses) == (0, 1)


# ------------------------------------------------------------------ the loop, virtual time


class SteppedClock(VirtualClock):
    """Virtual time; releases the gate's blocked call once time reaches ``release_at``."""

    def __init__(self) -> None:
        super().__init__(100.0)
        self.release_at: float | None = None
        self.gate: Gate | None = None
        self.runner: PlannerRunner | None = None

    async def wait_until(self, t: float, poll: Callable[[], None] | None = None) -> None:
        await super().wait_until(t, poll)
        if self.release_at is not None and self.t >= self.release_at - 1e-9:
            assert self.gate is not None
            assert self.runner is not None
            self.release_at = None
            self.gate.release.set()
            assert await self.runner.idle(WAIT_S)


def _hold_cell(dt: float) -> Cell:
    import msgspec

    from scand.config import default_config

    return Cell.from_config(msgspec.structs.replace(default_config().cell, dt=dt))


async def test_loop_one_fallback_tick_per_missed_tick() -> None:
    dt = 0.05
    cell = _hold_cell(dt)
    gate = Gate(block_calls={6})
    clock = SteppedClock()
    gate.on_block = lambda: setattr(clock, "release_at", clock.t + 3 * dt)  # "3 ticks' worth"
    runner = PlannerRunner(gate, 0.5, name="gate")  # s: wide, only the blocked step misses
    clock.gate, clock.runner = gate, runner
    cycle = Cycle(cell, "gate")
    cycle.bind_planner(runner)  # type: ignore[arg-type]
    bus = MemoryBus()
    locations = to_locations(generate("hold", steps=30, yaw=40.0), path_id="p1", dt=dt)
    bus.inbox.append(Received(list(locations), 100.0, "test/toolpath", "json"))
    stop = asyncio.Event()

    def on_publish(kind: str, payload: dict[str, Any]) -> None:
        if kind == "event" and payload["kind"] == "path_done":
            stop.set()

    loop = Loop(cycle, runner, bus, Links(), clock=clock, on_publish=on_publish)
    try:
        stats = await asyncio.wait_for(loop.run(stop), 30.0)
    finally:
        gate.release.set()
        assert runner.close(WAIT_S)
    states = bus.states
    missed = [r["tick"] for r in states if r["missed"]]
    fallback = [r["tick"] for r in states if r["fallback"]]
    assert len(missed) == 3
    assert missed == list(range(missed[0], missed[0] + 3))
    assert fallback == missed  # exactly one fallback tick per missed tick, nothing else
    assert stats.misses == stats.fallbacks == 3
    assert [e["kind"] for e in bus.events].count("fallback") == 3
    assert cycle.measured == 30
    assert cycle.not_measured == 0
    assert stats.late == 0
    assert stats.skipped == 0
    ticks = [r["tick"] for r in states]
    assert ticks == list(range(1, len(ticks) + 1))  # every tick's record, once, in order
    w_max, a_max = math.degrees(cell.omega_max), math.degrees(cell.alpha_max)
    for r in states:
        assert abs(r["omega"]) <= w_max + 1e-9
        assert abs(r["alpha"]) <= a_max + 1e-6
        assert r["acks"] == {"table": None, "robot": None, "probe": None}  # no devices
    assert states[-1]["omega"] == 0.0  # stopped at rest


async def test_loop_skips_deadlines_it_fell_behind() -> None:
    dt = 0.05
    cell = _hold_cell(dt)
    clock = VirtualClock(0.0)
    runner = PlannerRunner(Gate(), BUDGET_S)
    cycle = Cycle(cell, "gate")
    bus = MemoryBus()
    loop = Loop(cycle, runner, bus, Links(), clock=clock)
    try:
        assert await loop.tick(0.0) == pytest.approx(dt)
        clock.t = dt + 2.5 * dt  # a stall of 2.5 ticks: deadlines 1 and 2 are gone
        nxt = await loop.tick(dt)
        assert nxt == pytest.approx(4 * dt)  # no burst: the next deadline is in the future
        assert loop.stats.skipped == 2
        assert loop.stats.late == 1
        assert loop.stats.jitter_s[-1] == pytest.approx(0.5 * dt)
        late = [e for e in bus.events if e["kind"] == "late"]
        assert len(late) == 1
        assert "2 deadlines skipped" in late[0]["reason"]
    finally:
        await loop._shutdown()
        assert runner.close(WAIT_S)
