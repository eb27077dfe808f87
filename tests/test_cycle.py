"""The daemon's one-tick step and the safety governor, as plain calls without any I/O."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scand.cell import default_cell
from scand.daemon.cycle import Cycle
from scand.daemon.governor import govern_arm, govern_table
from scand.patterns import generate, to_locations
from scand.planning.interface import StepContext, StepResult, TableState
from scand.planning.registry import create

CELL = default_cell()
DEG = math.pi / 180.0


def hold_locations(n: int, path: str | None = None):
    return to_locations(generate("hold", steps=n), path_id=path)


def run_ticks(cycle: Cycle, locations, decide, ticks: int, per_tick: int = 1):
    """Feed ``per_tick`` locations a tick (the first tick gets two) and collect outputs."""
    outs, i = [], 0
    for t in range(ticks):
        take = per_tick + (1 if t == 0 else 0)
        outs.append(cycle.step(locations[i:i + take], decide))
        i += take
    return outs


def assert_commands_within_limits(outs) -> None:
    dt = CELL.dt
    prev = None
    for o in outs:
        c = o.commands
        assert abs(c.omega) <= CELL.omega_max * (1 + 1e-9)
        assert abs(c.alpha) <= CELL.alpha_max * (1 + 1e-9)
        if c.q is not None:
            lo, hi = CELL.arm.limits[:, 0], CELL.arm.limits[:, 1]
            assert np.all(c.q >= lo - 1e-12)
            assert np.all(c.q <= hi + 1e-12)
        if prev is not None:
            # The table never changes speed faster than α_max between ticks.
            assert abs(c.omega - prev.omega) <= CELL.alpha_max * dt * (1 + 1e-9)
        prev = c


# --------------------------------------------------------------------------- governor


def test_governor_clamps_acceleration_and_speed() -> None:
    cmd = govern_table(CELL, TableState(0.0, 0.0), 100 * DEG)
    assert cmd.clamped
    assert cmd.alpha == pytest.approx(CELL.alpha_max)
    fast = govern_table(CELL, TableState(0.0, 29.5 * DEG), 20 * DEG)
    assert fast.clamped
    assert fast.state.omega == pytest.approx(CELL.omega_max)
    nan = govern_table(CELL, TableState(0.0, 10 * DEG), float("nan"))
    assert nan.clamped
    assert abs(nan.alpha) <= CELL.alpha_max
    ok = govern_table(CELL, TableState(1.0, 2 * DEG), 3 * DEG)
    assert not ok.clamped
    assert ok.state.theta == pytest.approx(1.0 + 2 * DEG * 0.1 + 0.5 * 3 * DEG * 0.01)


def test_governor_clamps_joints_to_limits_and_speed() -> None:
    prev = np.zeros(6)
    step = CELL.arm.speed_limits * CELL.dt
    far = np.deg2rad([200.0, 0, 0, 0, 0, 0])
    cmd = govern_arm(CELL, far, prev, CELL.dt)
    assert cmd.clamped
    assert cmd.q[0] == pytest.approx(step[0])
    inside = govern_arm(CELL, np.full(6, 0.01), prev, CELL.dt)
    assert not inside.clamped
    held = govern_arm(CELL, np.full(6, np.nan), prev, CELL.dt)
    assert held.clamped
    np.testing.assert_array_equal(held.q, prev)


# --------------------------------------------------------------------------- the tick


def test_whole_path_measured_in_step_with_the_planner() -> None:
    planner = create("ray_shooting", CELL)
    cycle = Cycle(CELL, "ray_shooting", initial=TableState(math.radians(60.0), 0.0))
    cycle.bind_planner(planner)
    locs = hold_locations(30)
    outs = run_ticks(cycle, locs, planner.step, 45)
    assert cycle.measured == 30
    assert cycle.not_measured == 0
    pulses = [o.commands.pulse_seq for o in outs if o.commands.pulse_seq is not None]
    assert pulses == list(range(30))
    # Every pulse tick also commands the arm, for the same tick as the table setpoint.
    for o in outs:
        if o.commands.pulse_seq is not None:
            assert o.commands.q is not None
            assert o.record["seq"] == o.commands.pulse_seq
            assert o.record["tick"] == o.commands.tick
    kinds = [e["kind"] for o in outs for e in o.events]
    assert "path_end" in kinds
    assert "path_done" in kinds
    assert_commands_within_limits(outs)
    # After the path the table brakes to rest.
    assert outs[-1].commands.omega == pytest.approx(0.0, abs=1e-12)


def test_initial_out_of_range_is_a_delayed_move() -> None:
    planner = create("rotate_oor", CELL)
    cycle = Cycle(CELL, "rotate_oor")  # at 0°, where eq. 12's pose is out of range
    cycle.bind_planner(planner)
    outs = run_ticks(cycle, hold_locations(10), planner.step, 60)
    kinds = [e["kind"] for o in outs for e in o.events]
    assert "delay" in kinds
    first_pulse = next(i for i, o in enumerate(outs) if o.commands.pulse_seq == 0)
    assert first_pulse > 5  # the table had to turn before location 0 could be measured
    for o in outs[:first_pulse]:
        assert o.commands.q is None  # the arm waits during the move
    assert cycle.measured == 10
    assert_commands_within_limits(outs)


def test_planner_exception_and_bad_answers_fall_back_for_that_tick_only() -> None:
    calls = {"n": 0}
    good = create("ray_shooting", CELL)

    def flaky(ctx: StepContext) -> StepResult:
        calls["n"] += 1
        if calls["n"] % 5 == 0:
            raise RuntimeError("planner bug")
        if calls["n"] % 7 == 0:
            return StepResult(1e3)  # beyond α_max
        return good.step(ctx)

    cycle = Cycle(CELL, "flaky", initial=TableState(math.radians(60.0), 0.0))
    cycle.bind_planner(good)
    outs = run_ticks(cycle, hold_locations(40), flaky, 60)
    fallback_ticks = sum(o.record["fallback"] for o in outs)
    assert fallback_ticks == cycle.fallbacks
    assert fallback_ticks >= 8
    reasons = [e["reason"] for o in outs for e in o.events if e["kind"] == "fallback"]
    assert any("raised RuntimeError: planner bug" in r for r in reasons)
    assert any("exceeds alpha_max" in r for r in reasons)
    assert cycle.measured == 40
    assert_commands_within_limits(outs)


def test_missed_deadline_is_one_fallback_tick() -> None:
    planner = create("ray_shooting", CELL)
    cycle = Cycle(CELL, "ray_shooting", initial=TableState(math.radians(60.0), 0.0))
    cycle.bind_planner(planner)
    locs = hold_locations(20)
    cycle.step(locs[:2], planner.step)
    cycle.step(locs[2:3], planner.step)
    ctx = cycle.begin(locs[3:4])
    assert ctx is not None
    out = cycle.finish(None, missed=True)
    assert out.record["missed"]
    assert out.record["fallback"]
    assert cycle.misses == 1
    nxt = cycle.step(locs[4:5], planner.step)
    assert not nxt.record["fallback"]


def test_stall_brakes_to_rest_and_holds_then_resumes() -> None:
    planner = create("ray_shooting", CELL)
    cycle = Cycle(CELL, "ray_shooting", initial=TableState(math.radians(60.0), 0.0),
                  stall_ticks=5)
    cycle.bind_planner(planner)
    locs = hold_locations(30)
    outs = run_ticks(cycle, locs[:10], planner.step, 10)
    stalled = [cycle.step([], planner.step) for _ in range(20)]
    assert any(e["kind"] == "stalled" for o in stalled for e in o.events)
    assert all(o.commands.pulse_seq is None for o in stalled)
    assert stalled[-1].commands.omega == pytest.approx(0.0, abs=1e-12)
    resumed = run_ticks(cycle, locs[10:], planner.step, 30)
    assert cycle.measured == 30
    assert_commands_within_limits(outs + stalled + resumed)


def test_a_new_path_starts_cleanly_and_the_cut_one_is_reported() -> None:
    planner = create("ray_shooting", CELL)
    cycle = Cycle(CELL, "ray_shooting", initial=TableState(math.radians(60.0), 0.0))
    cycle.bind_planner(planner)
    first = hold_locations(30, path="a")
    run_ticks(cycle, first[:12], planner.step, 12)
    second = hold_locations(15, path="b")
    outs = run_ticks(cycle, second, planner.step, 30)
    events = [e for o in outs for e in o.events]
    (cut,) = [e for e in events if e["kind"] == "path_cut"]
    assert cut["path"] == "a"  # the path that was cut, not the one that replaced it
    assert cut["reason"].endswith("a new path started")
    assert any(e["kind"] == "path_start" for e in events)
    pulses = [o.commands.pulse_seq for o in outs if o.commands.pulse_seq is not None]
    assert pulses == list(range(15))
    run_ticks(cycle, hold_locations(20, path="c")[:6], planner.step, 6)
    aborted = cycle.abort("the robot link is down")
    assert aborted is not None
    assert (aborted["kind"], aborted["path"]) == ("path_cut", "c")
