"""``rotate_oor``: rotate when out of range (paper, Algorithm 1).

The table rests (or brakes toward rest) and turns only when the next location is out of range,
by the smallest rotation back into range, while the arm waits. Its paths touch the forbidden
areas (paper, Fig. 7); it is the fallback of every other planner and of the daemon.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from scand.cell import Cell
from scand.planning.fallback import rotate_out_of_range
from scand.planning.interface import StepContext, StepResult, TableState


class RotateOutOfRange:
    """Algorithm 1 as a planner plugin; it takes no options."""

    name: ClassVar[str] = "rotate_oor"
    description: ClassVar[str] = (
        "rotate when out of range (Algorithm 1): rest, and turn by the smallest rotation "
        "into range when the next location is out of reach; the fallback of all planners"
    )

    def __init__(self, cell: Cell, options: Mapping[str, Any] | None = None) -> None:
        unknown = sorted(set(options or {}))
        if unknown:
            raise ValueError(f"planner rotate_oor: unknown option(s) {', '.join(unknown)}")
        self.cell = cell

    def reset(self, state: TableState) -> None:
        """Nothing to remember between paths."""

    def step(self, ctx: StepContext) -> StepResult:
        """Brake toward rest while in range; the smallest rotation into range otherwise."""
        return rotate_out_of_range(ctx)
