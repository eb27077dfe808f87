"""Real-time scheduling of the loop and planner threads (scand.daemon.realtime): what is
granted is applied to the calling thread only and undone by ``restore``; what is refused is
said, and nothing changes."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Callable
from typing import Any

import pytest

from scand.daemon import realtime

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                                reason="Linux scheduling calls")


def in_thread(fn: Callable[[], Any]) -> Any:
    """``fn()`` in a new thread (the test runner's thread keeps its scheduling)."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # handed to the test
            box["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join(10.0)
    if "error" in box:
        raise box["error"]
    return box["value"]


def fifo_permitted() -> bool:
    """Whether a thread of this process may take SCHED_FIFO (tried in a thread, undone)."""
    def probe() -> bool:
        done = realtime.promote(2, -1)
        ok = done.priority == 2
        realtime.restore(done)
        return ok
    return hasattr(os, "SCHED_FIFO") and in_thread(probe)


needs_fifo = pytest.mark.skipif(not fifo_permitted(), reason="SCHED_FIFO not permitted here")


def test_nothing_asked_nothing_changed() -> None:
    def run() -> tuple[realtime.Promotion, Any, Any]:
        before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
        done = realtime.promote(0, -1)
        return done, before, (os.sched_getscheduler(0), os.sched_getaffinity(0))

    done, before, after = in_thread(run)
    assert (done.priority, done.cpu, done.refused) == (0, None, [])
    assert before == after


@pytest.mark.parametrize("priority", [-1, 100])
def test_a_priority_linux_has_not_is_an_error(priority: int) -> None:
    with pytest.raises(ValueError, match="priority must lie in 0–99"):
        realtime.promote(priority, -1)


@linux_only
def test_pinning_applies_to_the_calling_thread_and_is_undone() -> None:
    allowed = os.sched_getaffinity(0)
    cpu = max(allowed)

    def run() -> tuple[set[int], set[int], set[int]]:
        done = realtime.promote(0, cpu)
        assert done.cpu == cpu
        assert not done.refused
        pinned = os.sched_getaffinity(0)
        others: set[int] = set()
        t = threading.Thread(target=lambda: others.update(os.sched_getaffinity(0)))
        t.start()
        t.join()
        realtime.restore(done)
        realtime.restore(done)  # idempotent
        return pinned, others, os.sched_getaffinity(0)

    pinned, started_after, restored = in_thread(run)
    assert pinned == {cpu}
    assert started_after == {cpu}  # a thread it starts inherits the CPU (not the policy)
    assert restored == allowed
    assert os.sched_getaffinity(0) == allowed  # the test's own thread never changed


@linux_only
def test_a_cpu_the_process_may_not_use_is_refused_and_nothing_changes() -> None:
    allowed = os.sched_getaffinity(0)
    cpu = max(allowed) + 1000

    def run() -> tuple[realtime.Promotion, set[int]]:
        return realtime.promote(0, cpu), os.sched_getaffinity(0)

    done, after = in_thread(run)
    assert done.cpu is None
    assert len(done.refused) == 1
    assert done.refused[0].startswith(f"CPU {cpu}: ")
    assert "this process may use CPUs" in done.refused[0]
    assert after == allowed


@needs_fifo
def test_fifo_for_the_thread_normal_for_what_it_starts_and_undone() -> None:
    def run() -> tuple[int, int, int, int]:
        done = realtime.promote(7, -1)
        assert done.priority == 7
        assert not done.refused
        policy, prio = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        child: list[int] = []
        t = threading.Thread(target=lambda: child.append(os.sched_getscheduler(0)))
        t.start()
        t.join()
        realtime.restore(done)
        return policy & ~os.SCHED_RESET_ON_FORK, prio, child[0], os.sched_getscheduler(0)

    policy, prio, child_policy, restored = in_thread(run)
    assert (policy, prio) == (os.SCHED_FIFO, 7)
    assert child_policy == os.SCHED_OTHER  # SCHED_RESET_ON_FORK: a plan worker runs normally
    assert restored == os.SCHED_OTHER


@linux_only
@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0,
                    reason="dropping to an unprivileged user needs root")
def test_refused_without_the_right_says_how_to_grant_it() -> None:
    # an unprivileged user with RLIMIT_RTPRIO 0 (what a unit without LimitRTPRIO= gives)
    code = (
        "import os, resource\n"
        "from scand.daemon import realtime\n"  # imported first: nobody may not read it
        "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
        "os.setgid(65534); os.setuid(65534)\n"
        "before = os.sched_getscheduler(0)\n"
        "done = realtime.promote(30, -1)\n"
        "print(done.priority, os.sched_getscheduler(0) == before)\n"
        "print(done.refused[0])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    assert out[0] == "0 True"
    assert out[1].startswith("SCHED_FIFO 30: not permitted")
    assert "LimitRTPRIO=30" in out[1]


def test_describe_says_what_each_thread_got() -> None:
    loop = realtime.Promotion(priority=30, cpu=1)
    planner = realtime.Promotion(priority=29, cpu=1)
    assert realtime.describe(loop, planner) == ("loop SCHED_FIFO 30 on CPU 1, planner "
                                                "SCHED_FIFO 29 on CPU 1")
    assert realtime.describe(realtime.Promotion(), None) == "loop normal scheduling"
