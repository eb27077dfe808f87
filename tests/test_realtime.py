"""Real-time scheduling of the loop and planner threads (scand.daemon.realtime): what is
granted is applied to the calling thread only and undone by ``restore``; what is refused is
said, and nothing changes."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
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


def run_as_nobody(as_root: str, as_nobody: str) -> list[str]:
    """The lines a fresh interpreter prints that runs ``as_root`` (Python, with ``os``
    imported), then drops to the unprivileged user and group 65534 and runs ``as_nobody``
    (``realtime`` imported, before the drop: that user may not read the source)."""
    code = ("import os\n"
            "from scand.daemon import realtime\n"
            f"{as_root}"
            "os.setgid(65534); os.setuid(65534)\n"
            f"{as_nobody}")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, check=True).stdout.splitlines()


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
    out = run_as_nobody(
        "import resource\n"
        "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n",
        "before = os.sched_getscheduler(0)\n"
        "done = realtime.promote(30, -1)\n"
        "print(done.priority, os.sched_getscheduler(0) == before)\n"
        "print(done.refused[0])\n")
    assert out[0] == "0 True"
    assert out[1].startswith("SCHED_FIFO 30: not permitted")
    assert "LimitRTPRIO=30" in out[1]


@linux_only
@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two CPUs")
def test_keep_off_moves_every_other_thread_off_the_cpu_and_gives_them_back() -> None:
    allowed = os.sched_getaffinity(0)
    cpu = max(allowed)
    release = threading.Event()
    started: list[int] = []

    def bystander() -> None:  # a thread started before, as Zenoh's are
        started.append(threading.get_native_id())
        release.wait(10.0)

    t = threading.Thread(target=bystander)
    t.start()
    while not started:
        release.wait(0.001)
    try:
        def run() -> tuple[realtime.KeptOff, set[int], set[int], set[int], set[int], str]:
            kept = realtime.keep_off(cpu, {threading.get_native_id()})
            moved, own, runner = (os.sched_getaffinity(started[0]), os.sched_getaffinity(0),
                                  os.sched_getaffinity(threading.main_thread().native_id or 0))
            said = realtime.describe(realtime.Promotion(cpu=cpu), None, None, kept)
            realtime.give_back(kept)
            realtime.give_back(kept)  # idempotent
            return kept, moved, own, runner, os.sched_getaffinity(started[0]), said

        kept, moved, own, runner, after, said = in_thread(run)
        assert not kept.refused
        assert moved == allowed - {cpu}  # the bystander went to the other CPUs
        assert runner == allowed - {cpu}  # so did the test runner's thread
        assert own == allowed  # the caller's thread (in keep) was left as it was
        assert said == f"loop normal scheduling on CPU {cpu}, other threads off CPU {cpu}"
        assert after == allowed  # given back
        assert os.sched_getaffinity(0) == allowed
        assert (kept.cpu, kept.moved) == (None, 0)
    finally:
        release.set()
        t.join()


@linux_only
def test_keep_off_leaves_a_thread_that_has_only_that_cpu() -> None:
    cpu = max(os.sched_getaffinity(0))

    def run() -> tuple[realtime.KeptOff, set[int]]:
        before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {cpu})
        try:
            kept = realtime.keep_off(cpu, set())  # this thread too, but it has no other CPU
            mine = os.sched_getaffinity(0)
            realtime.give_back(kept)
            return kept, mine
        finally:
            os.sched_setaffinity(0, before)

    kept, mine = in_thread(run)
    assert mine == {cpu}
    assert not kept.refused


def test_keep_off_without_the_task_list_is_a_refusal(tmp_path: Path) -> None:
    kept = realtime.keep_off(0, set(), tasks=str(tmp_path / "absent"))
    assert (kept.cpu, kept.moved) == (None, 0)
    assert len(kept.refused) == 1
    assert "other threads off CPU 0" in kept.refused[0]


def test_describe_says_what_each_thread_got() -> None:
    loop = realtime.Promotion(priority=30, cpu=1)
    planner = realtime.Promotion(priority=29, cpu=1)
    assert realtime.describe(loop, planner) == ("loop SCHED_FIFO 30 on CPU 1, planner "
                                                "SCHED_FIFO 29 on CPU 1")
    assert realtime.describe(realtime.Promotion(), None) == "loop normal scheduling"
    kept = realtime.KeptOff(cpu=1)  # describe reads the CPU they were moved off
    assert realtime.describe(loop, planner, None, kept) == (
        "loop SCHED_FIFO 30 on CPU 1, planner SCHED_FIFO 29 on CPU 1, other threads off CPU 1")


# ------------------------------------------------------------------ CPU wake-up latency

DEVICE = realtime.CPU_LATENCY_DEVICE


def pm_qos_writable() -> bool:
    """Whether this process may hold a PM QoS request (tried: a container's device rules
    refuse what the file's mode bits allow; an open request is the default value, harmless)."""
    try:
        os.close(os.open(DEVICE, os.O_WRONLY))
    except OSError:
        return False
    return True


def others_may_not_write() -> bool:
    """Whether the PM QoS device is root's alone, as Linux makes it (0600)."""
    try:
        st = os.stat(DEVICE)
    except OSError:
        return False
    return st.st_uid == 0 and not st.st_mode & 0o022


has_pm_qos = pytest.mark.skipif(not pm_qos_writable(),
                                reason=f"{DEVICE} missing or not writable here")


def read_target_us() -> int:
    """The kernel's current CPU wake-up latency target (µs): the strictest request held."""
    fd = os.open(DEVICE, os.O_RDONLY)
    try:
        return int(struct.unpack("=i", os.read(fd, 4))[0])
    finally:
        os.close(fd)


def test_a_wakeup_latency_request_is_written_and_held_until_released(tmp_path: Path) -> None:
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    held = realtime.hold_wakeup_latency(25, str(device))
    assert (held.latency_us, held.refused) == (25, [])
    assert device.read_bytes() == struct.pack("=i", 25)  # the kernel's binary form
    fd = held._fd
    assert fd is not None
    os.fstat(fd)  # still open: the request holds
    held.release()
    held.release()  # idempotent
    assert held.latency_us is None
    with pytest.raises(OSError, match="Bad file descriptor"):  # closed: the request ended
        os.fstat(fd)


def test_no_wakeup_latency_asked_touches_nothing(tmp_path: Path) -> None:
    held = realtime.hold_wakeup_latency(-1, str(tmp_path / "absent"))
    assert (held.latency_us, held.refused) == (None, [])
    assert not (tmp_path / "absent").exists()


def test_a_missing_pm_qos_device_is_a_refusal_not_an_error(tmp_path: Path) -> None:
    held = realtime.hold_wakeup_latency(0, str(tmp_path / "absent"))
    assert held.latency_us is None
    assert held.refused == ["CPU wake-up latency ≤ 0 µs: no such file or directory (this "
                            "kernel has no PM QoS device)"]


def test_a_device_that_cannot_be_written_is_a_refusal_naming_why(tmp_path: Path) -> None:
    held = realtime.hold_wakeup_latency(5, str(tmp_path))  # a directory, not a device
    assert held.latency_us is None
    assert held.refused == ["CPU wake-up latency ≤ 5 µs: is a directory"]


@pytest.mark.parametrize("latency_us", [-2, realtime.MAX_WAKEUP_LATENCY_US + 1])
def test_a_wakeup_latency_out_of_range_is_an_error(latency_us: int) -> None:
    with pytest.raises(ValueError, match="latency_us must be -1"):
        realtime.hold_wakeup_latency(latency_us)


@has_pm_qos
def test_the_kernel_keeps_the_strictest_request_while_it_is_held() -> None:
    before = read_target_us()
    held = realtime.hold_wakeup_latency(0)
    try:
        assert held.latency_us == 0
        assert read_target_us() == 0
    finally:
        held.release()
    assert read_target_us() == before


@linux_only
@pytest.mark.skipif(not others_may_not_write() or not hasattr(os, "geteuid")
                    or os.geteuid() != 0,
                    reason="needs root (to drop to an unprivileged user) and a device only root "
                           "may write")
def test_a_wakeup_latency_refused_for_the_user_says_how_to_grant_it() -> None:
    out = run_as_nobody("", "held = realtime.hold_wakeup_latency(0)\n"
                            "print(held.latency_us)\n"
                            "print(held.refused[0])\n")
    assert out[0] == "None"
    assert out[1].startswith("CPU wake-up latency ≤ 0 µs: not permitted (grant write access")


def test_describe_names_the_wakeup_latency_held() -> None:
    held = realtime.WakeupLatency(latency_us=0)
    assert realtime.describe(realtime.Promotion(), None, held) == (
        "loop normal scheduling, CPU wake-up latency ≤ 0 µs")
    assert realtime.describe(realtime.Promotion(), None, realtime.WakeupLatency()) == (
        "loop normal scheduling")
