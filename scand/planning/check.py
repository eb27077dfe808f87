"""Checking a planner's answer before it is used: the one rule the runner and the daemon share.

An answer is used only if it is a :class:`StepResult` of finite numbers whose motion respects
ω_max and α_max (a normal step by eqs. 34–35, a delayed one by a feasible profile in Δt + delay)
and, where some table angle reaches the next location, lands on an angle that reaches it.
Otherwise the caller uses :func:`scand.planning.fallback.rotate_out_of_range` for that step.
"""

from __future__ import annotations

import math

from scand.cell import Cell
from scand.motion import feasible_duration
from scand.planning.fallback import next_state
from scand.planning.interface import Maps, StepResult, TableState

#: Relative tolerance on the limits (round-off of α·Δt and the like).
LIMIT_RTOL = 1e-9


def resulting_state(cell: Cell, state: TableState, result: StepResult) -> TableState:
    """The table's state at step k+1 after ``result`` from ``state`` at step k."""
    if result.target is not None:
        return TableState(float(result.target.theta), float(result.target.omega))
    return next_state(state, float(result.alpha), cell.dt)


def step_error(cell: Cell, maps: Maps, k: int, state: TableState, result: object) -> str | None:
    """Why ``result`` is not a usable answer for the step from ``k`` to ``k+1``, or None.

    The reason is one line in interface units (deg, deg/s, deg/s², s).
    """
    if not isinstance(result, StepResult):
        return f"answered {type(result).__name__}, not a StepResult"
    try:
        alpha = float(result.alpha)
        delay = float(result.delay)
    except (TypeError, ValueError):
        return "alpha or delay is not a number"
    if not (math.isfinite(alpha) and math.isfinite(delay)):
        return f"alpha {alpha!r} or delay {delay!r} is not finite"
    w_max = cell.omega_max * (1.0 + LIMIT_RTOL)
    if result.target is None:
        if delay != 0.0:
            return f"a delay ({delay:g} s) needs the target state it reaches"
        if abs(alpha) > cell.alpha_max * (1.0 + LIMIT_RTOL):
            return (f"|alpha| = {math.degrees(abs(alpha)):.6g} deg/s² exceeds alpha_max "
                    f"{math.degrees(cell.alpha_max):g}")
        nxt = next_state(state, alpha, cell.dt)
    else:
        try:
            nxt = TableState(float(result.target.theta), float(result.target.omega))
        except (TypeError, ValueError, AttributeError):
            return "the delayed target is not a (theta, omega) state"
        if not (math.isfinite(nxt.theta) and math.isfinite(nxt.omega)):
            return "the delayed target is not finite"
        if abs(nxt.omega) > w_max:
            return (f"|omega| = {math.degrees(abs(nxt.omega)):.6g} deg/s of the delayed target "
                    f"exceeds omega_max {math.degrees(cell.omega_max):g}")
        if alpha != 0.0:
            return "a delayed step has alpha 0 (SPEC section 3)"
        if delay < 0.0:
            return f"negative delay {delay:g} s"
        if not feasible_duration(state.theta, state.omega, nxt.theta, nxt.omega,
                                 cell.omega_max, cell.alpha_max, cell.dt + delay):
            return (f"the delayed move to {math.degrees(nxt.theta):.6g} deg cannot be done in "
                    f"Δt + {delay:g} s within the limits")
    if abs(nxt.omega) > w_max:
        return (f"|omega| = {math.degrees(abs(nxt.omega)):.6g} deg/s exceeds omega_max "
                f"{math.degrees(cell.omega_max):g}")
    j = k + 1
    reachable_somewhere = j < len(maps) and bool(maps.valid_columns(j, j + 1).any())
    if reachable_somewhere and not maps.value_at(nxt.theta, j).valid:
        return f"location {j} is out of range at {math.degrees(nxt.theta):.6g} deg"
    return None
