"""Stand-ins shared by the tests that run a :class:`~scand.daemon.loop.Loop` without Zenoh:
an in-memory bus and the rotate-when-out-of-range planner as a plugin.

A plain module, not a test file: pytest's default ("prepend") import mode puts ``tests/`` on
``sys.path``, so the test files import it as ``from looputil import ...``.
"""

from __future__ import annotations

from typing import Any

from scand.daemon.bus import Received
from scand.planning.fallback import rotate_out_of_range
from scand.planning.interface import StepContext, StepResult, TableState


class MemoryBus:
    """The loop's bus side without Zenoh: samples in, records and events collected."""

    def __init__(self) -> None:
        self.inbox: list[Received] = []
        self.states: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []

    def drain(self) -> list[Received]:
        out, self.inbox = self.inbox, []
        return out

    def publish_state(self, record: Any) -> None:
        self.states.append(record)

    def publish_event(self, event: Any) -> None:
        self.events.append(event)


class Fallback:
    """``rotate_oor`` as a planner plugin."""

    name = "fallback"

    def reset(self, state: TableState) -> None:
        pass

    def step(self, ctx: StepContext) -> StepResult:
        return rotate_out_of_range(ctx)
