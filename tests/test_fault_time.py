"""Time faults through the real daemon: planners that raise, answer NaN or too much, or sleep
for ten ticks; the process stalled by a CPU hog; the wall clock stepped.

Each run is the real daemon (``run_daemon`` with the three simulators over a pseudo-terminal
and loopback TCP, a Zenoh generator on loopback) on a 50-location hold path. For each case:
the loop goes on, falls back tick by tick (one fallback tick per bad tick, nothing else),
every command stays inside ω_max and α_max, and every location is measured or reported not
measured. No fixed sleeps decide anything: a slow planner is held by an event the test sets
once the loop has reported the ticks it expects.

The deadline is real (0.7 of a 40 ms tick), so a machine busy elsewhere may make an ordinary
step miss it. Such a miss is one fallback tick of its own, reported as a missed deadline: the
tests tell it apart from the fault they inject instead of assuming it never happens.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, ClassVar

import pytest
from test_daemon import STEPS, Scan, done, hold_path, limits_ok, make_config, publish

from scand.daemon.demo import start_pose
from scand.patterns import generate
from scand.planning.fallback import rotate_out_of_range
from scand.planning.interface import StepContext, StepResult, TableState

pytestmark = pytest.mark.fault

HOLD_Q0 = generate("hold", steps=1, yaw=40.0)
#: s, the CPU hog's stall: under the table link's 0.2 s timeout (a longer stall is a link
#: failure: the path is cut, as in tests/test_fault_links.py)
HOG_S = 0.15
WAIT_S = 20.0  # s, longest a held planner may wait for the test


class Faulty:
    """rotate_oor, but every fifth step answers ``bad(ctx)`` (or raises what it raises)."""

    name: ClassVar[str] = "faulty"
    description: ClassVar[str] = "a test planner with bad answers"

    def __init__(self, bad: Any) -> None:
        self.bad = bad
        self.calls = 0
        self.bad_seqs: list[int] = []  # the seq each bad answer was for

    def reset(self, state: TableState) -> None:
        pass

    def step(self, ctx: StepContext) -> StepResult:
        self.calls += 1
        if self.calls % 5 == 0:
            self.bad_seqs.append(ctx.k + 1)
            return self.bad(ctx)
        return rotate_out_of_range(ctx)


def _raise(ctx: StepContext) -> StepResult:
    raise RuntimeError("planner bug")


def _nan(ctx: StepContext) -> StepResult:
    return StepResult(math.nan)


def _too_much(ctx: StepContext) -> StepResult:
    return StepResult(ctx.cell.alpha_max * 3.0)


async def _scan_with(planner: Any, scan: Scan | None = None) -> tuple[Scan, Any]:
    scan = scan or Scan(make_config(), stop_when=done)
    path = hold_path("time", scan.cell.dt)
    summary = await scan.run(lambda g: publish(g, path), planner=planner,
                             robot_q0_rad=start_pose(scan.cell, HOLD_Q0))
    return scan, summary


@pytest.mark.parametrize(("bad", "why"), [
    (_raise, "raised RuntimeError: planner bug"),
    (_nan, "not finite"),
    (_too_much, "exceeds alpha_max"),
], ids=["raises", "nan", "beyond_alpha_max"])
async def test_a_bad_answer_is_one_fallback_tick_and_the_commands_stay_in_limits(
        bad: Any, why: str) -> None:
    planner = Faulty(bad)
    scan, summary = await _scan_with(planner)
    records = scan.trace.records
    fallbacks = [r for r in records if r["fallback"]]
    events = [e for e in scan.trace.events if e["kind"] == "fallback"]
    assert len(events) == len(fallbacks)  # each fallback tick reported once
    bad = [e for e in events if not e["missed"]]
    missed = [e for e in events if e["missed"]]
    assert all(why in e["reason"] and "rotate_oor for this tick" in e["reason"]
               for e in bad), events
    assert all("deadline missed" in e["reason"] for e in missed), events
    assert len(missed) == sum(r["missed"] for r in records)
    # one fallback tick per bad answer, nothing else: a bad answer is either refused in its
    # own tick, or (on a machine too slow for the deadline) came late and its tick missed
    bad_seqs = [e["seq"] for e in bad]
    assert len(bad_seqs) >= 3
    assert bad_seqs == sorted(set(bad_seqs))
    assert set(bad_seqs) <= set(planner.bad_seqs) <= set(bad_seqs) | {e["seq"] for e in missed}
    limits_ok(scan.cell, records)
    assert summary.path_done
    assert summary.measured + summary.not_measured == STEPS


class Sleeper:
    """rotate_oor whose tenth step blocks until the test releases it."""

    name: ClassVar[str] = "sleeper"
    description: ClassVar[str] = "a test planner that sleeps once"

    def __init__(self) -> None:
        self.calls = 0
        self.release = threading.Event()
        self.blocked = threading.Event()

    def reset(self, state: TableState) -> None:
        pass

    def step(self, ctx: StepContext) -> StepResult:
        self.calls += 1
        if self.calls == 10:
            self.blocked.set()
            assert self.release.wait(WAIT_S), "the test never released the planner"
        return rotate_out_of_range(ctx)


async def test_a_planner_asleep_for_ten_ticks_gives_ten_fallback_ticks() -> None:
    planner = Sleeper()
    scan = Scan(make_config(), stop_when=done)
    missed: list[int] = []

    def count(kind: str, payload: dict[str, Any]) -> None:
        running = scan.running
        if kind != "state" or running is None or missed:
            return
        runner = running.runner
        if runner.consecutive_misses == 10:  # ten ticks' worth of sleep: wake it, let it finish
            missed.append(payload["tick"])
            planner.release.set()
            deadline = time.monotonic() + WAIT_S
            while runner.busy and time.monotonic() < deadline:
                time.sleep(1e-4)

    scan.hooks.append(count)
    try:
        _, summary = await _scan_with(planner, scan)
    finally:
        planner.release.set()
    records = scan.trace.records
    missed_ticks = [r["tick"] for r in records if r["missed"]]
    # the sleep: ten missed ticks in a row, released at the tenth (a machine busy elsewhere
    # may add a lone miss of an ordinary step: that one is not a run of ten)
    assert [len(run) for run in _runs(missed_ticks) if len(run) > 2] == [10]
    assert [r["tick"] for r in records if r["fallback"]] == missed_ticks  # one each, no more
    assert summary.loop["misses"] == len(missed_ticks)
    assert summary.cut_offs == 0  # 10 < cutoff_after
    limits_ok(scan.cell, records)
    assert summary.path_done
    assert summary.measured + summary.not_measured == STEPS


def _runs(ticks: list[int]) -> list[list[int]]:
    """``ticks`` (increasing) split into runs of consecutive ticks."""
    runs: list[list[int]] = []
    for t in ticks:
        if runs and t == runs[-1][-1] + 1:
            runs[-1].append(t)
        else:
            runs.append([t])
    return runs


async def test_a_cpu_hog_stalls_the_loop_which_skips_reports_and_goes_on() -> None:
    scan = Scan(make_config(), stop_when=done)
    hogged: list[float] = []

    def hog() -> None:  # pure Python: holds the interpreter for HOG_S in one stretch
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < HOG_S:
            sum(range(2000))
        hogged.append(time.perf_counter() - t0)

    def start_hog(kind: str, payload: dict[str, Any]) -> None:
        if kind == "state" and payload["seq"] == 10 and not hogged:
            hogged.append(0.0)
            hog()  # in the loop's own thread: the process stalls for HOG_S

    scan.hooks.append(start_hog)
    _, summary = await _scan_with(Faulty(rotate_out_of_range), scan)
    assert hogged[-1] >= HOG_S
    late = [e for e in scan.trace.events if e["kind"] == "late"]
    assert late, "the stall was not reported"
    assert any(e["skipped"] >= 2 for e in late), late  # 0.15 s at 25 Hz: 2–3 deadlines
    assert summary.loop["skipped"] >= 2
    records = scan.trace.records
    ticks = [r["tick"] for r in records]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # no tick lost, no burst
    limits_ok(scan.cell, records)
    assert summary.path_done
    assert summary.measured + summary.not_measured == STEPS


async def test_a_stepped_wall_clock_does_not_move_the_loop(
        monkeypatch: pytest.MonkeyPatch) -> None:
    scan = Scan(make_config(), stop_when=done)
    real_time = time.time
    stepped: list[float] = []

    def step_clock(kind: str, payload: dict[str, Any]) -> None:
        if kind == "state" and payload["seq"] == 10 and not stepped:
            stepped.append(3600.0)  # the wall clock jumps an hour ahead (NTP, an operator)
            monkeypatch.setattr(time, "time", lambda: real_time() + 3600.0)

    scan.hooks.append(step_clock)
    _, summary = await _scan_with(Faulty(rotate_out_of_range), scan)
    assert stepped
    # the loop runs on a monotonic clock: an hour's step would skip 90 000 deadlines at
    # 25 Hz; a machine busy elsewhere may make it skip a few, never a second's worth
    second = round(1.0 / scan.cell.dt)
    assert summary.loop["skipped"] < second
    assert not any(e["kind"] == "late" and e["skipped"] >= second for e in scan.trace.events)
    limits_ok(scan.cell, scan.trace.records)
    assert summary.path_done
    assert summary.measured + summary.not_measured == STEPS
