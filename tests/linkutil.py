"""Helpers shared by the link tests (robot, table, probe) and the bus tests.

A plain module, not a test file: pytest's default ("prepend") import mode puts ``tests/`` on
``sys.path``, so the test files import it as ``from linkutil import ...``. The leak-check
fixtures are in ``conftest.py``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import pytest

WAIT_S = 2.0  # s, longest any condition may take before the test fails (files may pass more)


class ManualClock:
    """A monotonic clock (s) that moves only when told."""

    def __init__(self, t_s: float = 1000.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s


class Events:
    """Collects ``on_event(kind, reason)`` calls."""

    def __init__(self) -> None:
        self.items: list[tuple[str, str]] = []

    def __call__(self, kind: str, reason: str) -> None:
        self.items.append((kind, reason))

    def kinds(self) -> list[str]:
        return [k for k, _ in self.items]

    def count(self, kind: str) -> int:
        return self.kinds().count(kind)


async def wait_until(
    cond: Callable[[], object], what: str, timeout_s: float = WAIT_S, *, poll_s: float = 0.001
) -> None:
    """Wait (yielding to the loop every ``poll_s``) until ``cond()`` holds; fail naming
    ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(poll_s)
