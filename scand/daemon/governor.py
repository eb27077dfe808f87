"""The safety governor: whatever a planner answered, the commands that leave scand respect
ω_max, α_max and the arm's joint and joint-speed limits (SPEC section 7).

It sits between the planning step and the links. Every clamp is reported, so the state record
and the events say when the governor had to step in. Radians and seconds.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.planning.interface import TableState

FloatArray = NDArray[np.float64]


class TableCommand(NamedTuple):
    """The table's state one tick later and the acceleration that gets it there."""

    state: TableState
    alpha: float
    clamped: bool


class ArmCommand(NamedTuple):
    """The joint target (rad) and whether the governor changed it."""

    q: FloatArray
    clamped: bool


def govern_table(cell: Cell, state: TableState, alpha: float) -> TableCommand:
    """One step of eqs. 34–35 from ``state`` with ``alpha`` clamped to ±α_max and further
    limited so the next speed stays within ±ω_max. A non-finite α becomes braking."""
    dt, a_max, w_max = cell.dt, cell.alpha_max, cell.omega_max
    a = alpha if math.isfinite(alpha) else -state.omega / dt
    clamped = a != alpha
    if abs(a) > a_max:
        a, clamped = math.copysign(a_max, a), True
    omega = state.omega + a * dt
    if abs(omega) > w_max:
        a_lim = (math.copysign(w_max, omega) - state.omega) / dt
        a, clamped = max(-a_max, min(a_max, a_lim)), True
        omega = state.omega + a * dt
    theta = state.theta + state.omega * dt + 0.5 * a * dt * dt
    return TableCommand(TableState(theta, omega), a, clamped)


def govern_arm(cell: Cell, q_target: FloatArray, q_prev: FloatArray | None, dt: float
               ) -> ArmCommand:
    """Clamp a joint target (rad) into the joint limits and, given the previous command, to
    at most ``speed_limit·dt`` per joint away from it."""
    q = np.asarray(q_target, dtype=float).copy()
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        if q_prev is None:
            raise ValueError("govern_arm: no finite joint target and nothing to hold")
        return ArmCommand(np.asarray(q_prev, dtype=float).copy(), True)
    lo, hi = cell.arm.limits[:, 0], cell.arm.limits[:, 1]
    limited = np.clip(q, lo, hi)
    if q_prev is not None:
        step = cell.arm.speed_limits * dt
        prev = np.asarray(q_prev, dtype=float)
        limited = np.clip(limited, prev - step, prev + step)
    return ArmCommand(limited, bool(np.any(limited != q)))
