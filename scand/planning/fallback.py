"""Rotate when out of range (paper, Algorithm 1): the fallback of every planner and the daemon.

The paper's table rests; when the next location is out of range it turns by the smallest
rotation that brings it back in range, and the arm waits for it (a delay, priced by the
trapezoidal profile). As a fallback it must also start from a moving table, so one step is:

1. brake toward rest (``α = clamp(−ω/Δt, ±α_max)``); if the next location is reachable at the
   resulting angle, that is the answer;
2. else the constant acceleration nearest to braking whose next angle is reachable (no delay);
3. else a *delayed* move: to rest at the reachable map angle nearest to where the table would
   stop braking at ``α_max`` (the smallest rotation out of the forbidden area), with the delay
   of the time-optimal profile (:func:`scand.motion.delay_for`).

Where no table angle reaches the next location at all, the table brakes and the step is
unreachable (the arm holds). Radians and seconds throughout.
"""

from __future__ import annotations

import math

import numpy as np

from scand.cell import Cell
from scand.motion import delay_for
from scand.planning.interface import Maps, StepContext, StepResult, TableState
from scand.planning.sampling import nearest_valid_angle, sample_columns

#: Constant accelerations tried (step 2) between −α_max and α_max.
N_ALPHA_CANDIDATES = 81

#: A delayed move takes at least this long (s): a move that fits in Δt by some non-constant
#: profile, but by no constant acceleration, still has to be a delayed step (SPEC section 3).
MIN_DELAY_S = 1e-3


def braking_alpha(omega: float, dt: float, alpha_max: float) -> float:
    """The acceleration (rad/s²) that brings speed ``omega`` (rad/s) toward rest in one step."""
    return min(alpha_max, max(-alpha_max, -omega / dt))


def stop_angle(state: TableState, alpha_max: float) -> float:
    """Where the table comes to rest braking at ``alpha_max`` from ``state`` (rad)."""
    return state.theta + state.omega * abs(state.omega) / (2.0 * alpha_max)


def next_state(state: TableState, alpha: float, dt: float) -> TableState:
    """Eqs. 34–35: the state one step of constant ``alpha`` (rad/s²) later."""
    return TableState(state.theta + state.omega * dt + 0.5 * alpha * dt * dt,
                      state.omega + alpha * dt)


def _in_range_alpha(cell: Cell, maps: Maps, state: TableState, j: int, alpha_b: float
                    ) -> float | None:
    """The constant acceleration nearest ``alpha_b`` whose next angle reaches location ``j``."""
    dt, a_max, w_max = cell.dt, cell.alpha_max, cell.omega_max
    alphas = np.linspace(-a_max, a_max, N_ALPHA_CANDIDATES)
    alphas = alphas[np.argsort(np.abs(alphas - alpha_b), kind="stable")]
    omega = state.omega + alphas * dt
    alphas = alphas[np.abs(omega) <= w_max]
    theta = state.theta + state.omega * dt + 0.5 * alphas * dt * dt
    f_col = maps.columns(j, j + 1)
    v_col = maps.valid_columns(j, j + 1)
    _, ok = sample_columns(f_col, v_col, theta[:, None])
    for alpha, th in zip(alphas[ok[:, 0]], theta[ok[:, 0]], strict=True):
        if maps.value_at(float(th), j).valid:
            return float(alpha)
    return None


def rotate_out_of_range(ctx: StepContext) -> StepResult:
    """Algorithm 1 for the step from ``ctx.k`` to ``ctx.k + 1`` (see the module docstring)."""
    cell, maps, state = ctx.cell, ctx.maps, ctx.state
    j = ctx.k + 1
    alpha_b = braking_alpha(state.omega, cell.dt, cell.alpha_max)
    if j >= len(maps):
        return StepResult(alpha_b)
    valid_col = maps.valid_columns(j, j + 1)[:, 0]
    if not valid_col.any():
        return StepResult(alpha_b)  # no table angle reaches it: the arm holds
    if maps.value_at(next_state(state, alpha_b, cell.dt).theta, j).valid:
        return StepResult(alpha_b)
    alpha = _in_range_alpha(cell, maps, state, j, alpha_b)
    if alpha is not None:
        return StepResult(alpha)
    target, delay = delayed_move(cell, maps, state, j, cell.dt)
    return StepResult(0.0, target=target, delay=delay)


def delayed_move(cell: Cell, maps: Maps, state: TableState, j: int, duration: float
                 ) -> tuple[TableState, float]:
    """The smallest rotation to rest at a map angle that reaches location ``j``, and the delay
    (s) beyond ``duration`` (Δt, or 0 before step 0) the time-optimal profile needs for it.

    Raises ValueError when no map angle reaches location ``j``.
    """
    valid_col = maps.valid_columns(j, j + 1)[:, 0]
    theta = nearest_valid_angle(valid_col, stop_angle(state, cell.alpha_max))
    if theta is None:
        raise ValueError(f"location {j} is reachable at no table angle")
    delay = float(delay_for(state.theta, state.omega, theta, 0.0, duration, cell.omega_max,
                            cell.alpha_max))
    return TableState(theta, 0.0), max(delay, MIN_DELAY_S)


def initial_move(cell: Cell, maps: Maps, initial: TableState) -> tuple[TableState, float]:
    """Step 0's state and delay (s): ``initial`` with no delay when location 0 is reachable
    there (or nowhere), else the delayed smallest rotation into range (SPEC section 3)."""
    if len(maps) == 0:
        raise ValueError("the path has no locations")
    if maps.value_at(initial.theta, 0).valid or not maps.valid_columns(0, 1).any():
        return initial, 0.0
    return delayed_move(cell, maps, initial, 0, 0.0)


def is_finite_state(state: TableState) -> bool:
    """Whether both components of ``state`` are finite numbers."""
    return math.isfinite(state.theta) and math.isfinite(state.omega)
