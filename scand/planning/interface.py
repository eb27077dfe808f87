"""The planner plugin interface: what a planner is told each step and what it answers.

A planner is a class registered under the entry-point group ``scand.planners``. It is built
once per cell (``Planner(cell, options)``), told when a new path starts (``reset``), and asked
once per step (``step``) for the table's acceleration from step k to step k+1. The daemon
asks within a deadline; the offline runner asks for every step of a file. Both then check
the answer (:mod:`scand.planning.check`) and use ``rotate_oor`` where it is invalid.

Units inside: rad, rad/s, rad/s², s. Angles are unwrapped (the table turns without limit).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from scand.cell import Cell

FloatArray = NDArray[np.float64]


class TableState(NamedTuple):
    """The table's state: angle ``theta`` (rad, unwrapped) and speed ``omega`` (rad/s)."""

    theta: float
    omega: float


class MapValue(NamedTuple):
    """The value function at one continuous table angle for one location (exact IK).

    ``f`` (eq. 33 with the obstacle and singularity factors), ``f_joints`` (eq. 10), ``q``
    (rad, the commanded joints, or None where the source has none), ``valid`` (eq. 32).
    """

    f: float
    f_joints: float
    q: FloatArray | None
    valid: bool


@runtime_checkable
class Maps(Protocol):
    """The configuration maps a planner reads: the shared map cache of a (growing) path, or
    a hand-made map in a test. Rows are table angles (``row_to_angle``), columns are steps."""

    @property
    def n_angles(self) -> int:
        """Rows of the map (angles over one turn)."""
        ...

    def __len__(self) -> int:
        """Locations known so far (columns that can be asked for)."""
        ...

    def columns(self, j0: int, j1: int) -> FloatArray:
        """Grayscale map values ``f`` of columns ``j0 .. j1−1``, shape ``(n_angles, j1−j0)``."""
        ...

    def valid_columns(self, j0: int, j1: int) -> NDArray[np.bool_]:
        """Binary map (eq. 32) of columns ``j0 .. j1−1``, shape ``(n_angles, j1−j0)``."""
        ...

    def value_at(self, theta: float, j: int) -> MapValue:
        """The exact value at continuous angle ``theta`` (rad) for location ``j``."""
        ...


@dataclass(frozen=True)
class StepContext:
    """What a planner is told for one step.

    The table is at ``state`` while the probe measures location ``k``; the planner answers
    the motion from step ``k`` to ``k+1``. ``maps`` holds the locations received so far
    (``len(maps)`` of them; the path may still grow), ``path_complete`` says whether the
    last one has arrived. ``deadline_s`` is the time the planner may use (``inf`` offline);
    ``answer_by`` is the instant its answer is needed (s on ``time.perf_counter``'s clock;
    ``inf`` offline). A planner that can improve an answer step by step may stop where it
    is once ``answer_by`` is near (the step was delayed: its thread did not run) and answer
    with the best it has, marked ``StepResult.partial``; past ``answer_by`` an answer is
    discarded and the step counts as a deadline miss.
    """

    cell: Cell
    maps: Maps
    k: int
    state: TableState
    path_complete: bool = True
    deadline_s: float = math.inf
    answer_by: float = math.inf

    @property
    def n_known(self) -> int:
        """Locations received so far."""
        return len(self.maps)


@dataclass(frozen=True)
class StepResult:
    """A planner's answer for the transition from step k to step k+1.

    Normally just ``alpha`` (rad/s²), applied from k to k+1 by eqs. 34–35. A *delayed*
    transition (rotate-when-out-of-range) instead names the state ``target`` the table is in
    at step k+1 and the ``delay`` (s) inserted before it; ``alpha`` is then 0 (SPEC section 3).
    ``partial``: the planner's time ran out before it had searched all it would have, and
    this is the best it had found (see ``StepContext.answer_by``); the answer is used as any
    other, and counted.
    """

    alpha: float
    target: TableState | None = None
    delay: float = 0.0
    partial: bool = False

    @property
    def delayed(self) -> bool:
        """Whether this transition inserts a delay."""
        return self.target is not None


class Planner(Protocol):
    """A planner plugin. Register the class under the entry-point group ``scand.planners``."""

    #: The plugin's name, as ``scand planners`` lists it and ``--planner`` selects it.
    name: ClassVar[str]
    #: One line saying what it does.
    description: ClassVar[str]

    def __init__(self, cell: Cell, options: Mapping[str, Any]) -> None: ...

    def reset(self, state: TableState) -> None:
        """A new path starts with the table at ``state``."""
        ...

    def step(self, ctx: StepContext) -> StepResult:
        """The motion from step ``ctx.k`` to ``ctx.k + 1``."""
        ...


class PlannerError(RuntimeError):
    """A planner could not be found, loaded or built; the message names it."""
