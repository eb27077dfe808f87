"""Fixtures shared by several test files (none is autouse), and assertion rewriting for the
shared helper modules ``linkutil`` and ``planutil`` (their failures read as the tests' own).

A file asks for a leak check with ``pytestmark = pytest.mark.usefixtures("no_leaks")`` (or
``"no_leaked_tasks"``, ``"no_leaked_threads"``), which runs it before the fixtures its tests
ask for by name, as an autouse fixture in that file would.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import AsyncIterator

import pytest

pytest.register_assert_rewrite("linkutil", "planutil")


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


async def _assert_no_tasks_left() -> None:
    await asyncio.sleep(0)  # let cancelled tasks finish
    current = asyncio.current_task()
    left = [t for t in asyncio.all_tasks() if t is not current and not t.done()]
    assert not left, f"tasks left running: {left}"


@pytest.fixture
async def no_leaked_tasks() -> AsyncIterator[None]:
    """Fail a test that leaves a task running."""
    yield
    await _assert_no_tasks_left()


@pytest.fixture
async def no_leaks() -> AsyncIterator[None]:
    """Fail a test that leaves a task running or a file descriptor open."""
    fds = _open_fds()
    yield
    await _assert_no_tasks_left()
    leaked = _open_fds() - fds
    assert not leaked, f"file descriptors left open: {leaked}"


@pytest.fixture
async def no_leaked_threads() -> AsyncIterator[None]:
    """Fail a test that leaves a task running or a thread alive (Zenoh's callback threads,
    a daemon's workers): threads get ``THREAD_GRACE_S`` to end after the test."""
    before = set(threading.enumerate())
    yield
    await _assert_no_tasks_left()
    deadline = time.monotonic() + THREAD_GRACE_S
    while (extra := set(threading.enumerate()) - before) and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    assert not extra, f"threads left running: {extra}"


THREAD_GRACE_S = 5.0  # s, how long a test's threads may take to end after it
