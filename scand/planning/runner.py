"""The offline runner: a planner over a whole path, step by step, as the daemon would run it.

``plan_path`` asks the planner for every step with the same :class:`StepContext` the daemon
builds, checks each answer with :func:`scand.planning.check.step_error` and uses
``rotate_out_of_range`` where it is invalid (or raises). It then fixes what the arm is
commanded at every step: the exact IK at the planned angle (``Maps.value_at``), kept
continuous over whole turns of J4 and J6 (SPEC section 3), with ``f_joints`` and ``f`` at that
commanded ``q``. Radians inside; :class:`Plan` converts to interface units.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell
from scand.cost import PathCost, path_cost
from scand.kinematics import nearest_turn
from scand.planning.check import resulting_state, step_error
from scand.planning.fallback import initial_move, rotate_out_of_range
from scand.planning.interface import Maps, Planner, StepContext, StepResult, TableState

FloatArray = NDArray[np.float64]

#: The table at rest at 0: the default initial state.
REST = TableState(0.0, 0.0)


@dataclass(frozen=True)
class PlanStep:
    """One step of a plan (radians inside).

    The table is at ``theta`` (rad) with ``omega`` (rad/s) when the probe measures location
    ``k``; ``alpha`` (rad/s²) applies from k to k+1; ``delay`` (s) is the wait inserted
    before step k. ``q`` (rad) is the commanded arm, ``f_joints`` and ``f`` the value function
    there; ``reachable`` is false only where no table angle reaches the location (the arm
    holds). ``fallback`` says ``rotate_oor`` made the transition into this step because the
    planner's answer was invalid (``reason``); ``compute_s`` is the planner's time for it.
    """

    k: int
    theta: float
    omega: float
    alpha: float
    delay: float
    q: FloatArray | None
    f_joints: float
    f: float
    reachable: bool
    fallback: bool = False
    reason: str | None = None
    compute_s: float = 0.0


@dataclass
class Plan:
    """A planned path: its steps, the planner that made it, its cost and timing."""

    planner: str
    cell: Cell
    initial: TableState
    steps: list[PlanStep] = field(default_factory=list)
    plan_s: float = 0.0

    def array(self, name: str) -> FloatArray:
        """One per-step field as an array (internal units)."""
        return np.array([getattr(s, name) for s in self.steps], dtype=float)

    @property
    def cost(self) -> PathCost:
        """The path cost of eqs. 36–39 in interface units (deg, deg/s, deg/s², s)."""
        return path_cost(
            np.rad2deg(self.array("theta")),
            np.rad2deg(self.array("omega")),
            np.rad2deg(self.array("alpha")),
            self.array("f"),
            self.array("delay"),
            self.cell.weights,
        )

    @property
    def fallbacks(self) -> int:
        """Transitions made by the fallback because the planner's answer was invalid."""
        return sum(s.fallback for s in self.steps)

    @property
    def unreachable(self) -> list[int]:
        """Steps whose location no table angle reaches."""
        return [s.k for s in self.steps if not s.reachable]

    def step_times(self) -> FloatArray:
        """The planner's compute time (s) of each transition (steps 1 … n−1)."""
        return np.array([s.compute_s for s in self.steps[1:]], dtype=float)


def _commanded(cell: Cell, value_q: FloatArray | None, q_prev: FloatArray | None
               ) -> FloatArray | None:
    """The joints to command: the IK solution, on the turn of J4/J6 nearest the previous."""
    if value_q is None:
        return None
    q = np.asarray(value_q, dtype=float)
    return q if q_prev is None else nearest_turn(q, q_prev, cell.arm)


def _joint_value(cell: Cell, q: FloatArray) -> float:
    """Eq. 10 at joint coordinates ``q`` (rad)."""
    from scand.maps import value_joints

    return float(value_joints(q, cell.arm.limits, cell.exponents))


def _make_step(cell: Cell, maps: Maps, k: int, state: TableState, alpha: float, delay: float,
               q_prev: FloatArray | None, **extra: object) -> PlanStep:
    """Step ``k`` at ``state``: the exact value there and the commanded joints."""
    value = maps.value_at(state.theta, k)
    if not value.valid:
        held = q_prev
        f_joints = 0.0 if held is None else _joint_value(cell, held)
        return PlanStep(k, state.theta, state.omega, alpha, delay, held, f_joints, 0.0, False,
                        **extra)
    q = _commanded(cell, value.q, q_prev)
    f_joints, f = value.f_joints, value.f
    if q is not None and value.q is not None and not np.array_equal(q, value.q):
        # Another turn of J4/J6: eq. 10 changes with it; the pose's other factors do not.
        other = value.f / value.f_joints if value.f_joints > 0.0 else 0.0
        f_joints = _joint_value(cell, q)
        f = f_joints * other
    return PlanStep(k, state.theta, state.omega, alpha, delay, q, f_joints, f, True, **extra)


def plan_path(
    cell: Cell,
    maps: Maps,
    planner: Planner,
    initial: TableState = REST,
    *,
    name: str | None = None,
    on_step: Callable[[PlanStep], None] | None = None,
) -> Plan:
    """Plan every location of ``maps`` with ``planner`` from the table state ``initial``.

    Each transition is the planner's answer where :func:`step_error` accepts it, else the
    fallback's (an exception in the planner counts as an invalid answer). ``on_step`` is
    called with every step once its ``alpha`` is known (after the next transition).
    """
    n = len(maps)
    if n == 0:
        raise ValueError("plan_path: the path has no locations")
    if not (math.isfinite(initial.theta) and math.isfinite(initial.omega)):
        raise ValueError("plan_path: the initial state must be finite")
    if abs(initial.omega) > cell.omega_max * (1.0 + 1e-9):
        raise ValueError(
            f"plan_path: initial speed {math.degrees(initial.omega):g} deg/s exceeds "
            f"omega_max {math.degrees(cell.omega_max):g} deg/s"
        )
    t_start = time.perf_counter()
    plan = Plan(name or getattr(planner, "name", type(planner).__name__), cell, initial)
    planner.reset(initial)
    state, delay0 = initial_move(cell, maps, initial)
    plan.steps.append(_make_step(cell, maps, 0, state, 0.0, delay0, None))
    for k in range(n - 1):
        ctx = StepContext(cell, maps, k, state, path_complete=True)
        t0 = time.perf_counter()
        try:
            result: object = planner.step(ctx)
            reason = step_error(cell, maps, k, state, result)
        except Exception as exc:  # a plugin's bug must not stop the plan
            reason = f"raised {type(exc).__name__}: {exc}"
        compute_s = time.perf_counter() - t0
        if reason is not None:
            result = rotate_out_of_range(ctx)
        assert isinstance(result, StepResult)
        nxt = resulting_state(cell, state, result)
        # The transition's α belongs to step k; a delayed one has α 0.
        prev = plan.steps[k]
        plan.steps[k] = PlanStep(prev.k, prev.theta, prev.omega, float(result.alpha), prev.delay,
                                 prev.q, prev.f_joints, prev.f, prev.reachable, prev.fallback,
                                 prev.reason, prev.compute_s)
        if on_step:
            on_step(plan.steps[k])
        plan.steps.append(_make_step(cell, maps, k + 1, nxt, 0.0, float(result.delay), prev.q,
                                     fallback=reason is not None, reason=reason,
                                     compute_s=compute_s))
        state = nxt
    plan.plan_s = time.perf_counter() - t_start
    if on_step:
        on_step(plan.steps[-1])
    return plan
