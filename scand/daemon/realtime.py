"""Real-time scheduling of the daemon's two time-critical threads (the loop and the planner),
and the CPUs' wake-up latency.

The loop thread and the planner's worker thread share one interpreter lock, so they are run
as one real-time pair (docs/daemon.md, "Scheduling"; the figures are in docs/benchmarks.md):

- **SCHED_FIFO** (``priority`` 2–99; 0 leaves the normal scheduler): the loop at
  ``priority``, the planner one below, so the loop preempts a planner step that runs past
  its deadline and issues the next tick's commands on time, while the rest of the machine
  (Zenoh's threads, other processes) no longer preempts either of them. The policy is set
  with ``SCHED_RESET_ON_FORK``: a thread or process that either of them starts later (a
  plan query's worker, a child process) runs under the normal scheduler.
- **one CPU** (``cpu`` ≥ 0; -1 leaves the affinity as it is): both threads on the same CPU,
  so a hand-over of the interpreter lock between them never has to wake another CPU; and
  every other thread of the process that runs by then (Zenoh's, which take samples off the
  network, and those it starts later) is moved off that CPU onto the others it may use
  (:func:`keep_off`). Left with the whole machine, the kernel wakes a Zenoh thread on the
  CPU it last ran on, often the busy one, where it waits behind the loop or the planner
  (docs/benchmarks.md, "Zenoh's threads off the loop's CPU").

A third request concerns the whole machine: **CPU wake-up latency** (``latency_us`` ≥ 0; -1
leaves the machine's power management as it is), a PM QoS request held on
``/dev/cpu_dma_latency`` for as long as the daemon runs (:func:`hold_wakeup_latency`). The
kernel then keeps every CPU out of idle states that take longer than that to leave (0: idle
CPUs poll instead of halting), so a thread woken by a sample, an answer or a deadline runs
at once instead of after a CPU's (or a virtual CPU's) wake-up. The price is power: idle CPUs
stay awake.

All three are requests: where the process may not have them (no ``CAP_SYS_NICE`` and no
``RLIMIT_RTPRIO`` as high, as systemd's ``LimitRTPRIO=`` gives; a CPU that is not there or
not allowed; no write access to the PM QoS device, which is root's unless a udev rule
grants it), :func:`promote` and :func:`hold_wakeup_latency` change nothing they were refused
and say why in plain words, and the daemon runs on without it. Linux only; elsewhere every
request is refused with that reason.
"""

from __future__ import annotations

import contextlib
import os
import struct
from dataclasses import dataclass, field

from scand.config import MAX_WAKEUP_LATENCY_US

__all__ = ["CPU_LATENCY_DEVICE", "MAX_PRIORITY", "MAX_WAKEUP_LATENCY_US", "KeptOff",
           "Promotion", "WakeupLatency", "describe", "give_back", "hold_wakeup_latency",
           "keep_off", "promote", "restore"]

MAX_PRIORITY = 99
"""Highest SCHED_FIFO priority Linux has."""

CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
"""Linux's PM QoS device for the CPU wake-up latency: a request holds while its file is open."""


@dataclass
class Promotion:
    """What :func:`promote` did to the calling thread, and how to undo it."""

    priority: int = 0  # SCHED_FIFO priority applied (0: none)
    cpu: int | None = None  # the CPU the thread was pinned to (None: not pinned)
    refused: list[str] = field(default_factory=list)  # what was asked and refused, and why
    _policy: tuple[int, int] | None = None  # (policy, priority) before, to restore
    _affinity: set[int] | None = None  # the CPUs before, to restore


def promote(priority: int, cpu: int) -> Promotion:
    """Run the *calling thread* under SCHED_FIFO at ``priority`` (0: leave the policy) and
    on CPU ``cpu`` (-1: leave the affinity). Never raises for a refusal: the returned
    :class:`Promotion` lists each one (``refused``) and holds what :func:`restore` needs."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f"priority must lie in 0–{MAX_PRIORITY}, got {priority}")
    done = Promotion()
    if cpu >= 0:
        if not hasattr(os, "sched_setaffinity"):
            done.refused.append(f"CPU {cpu}: this system has no CPU affinity")
        else:
            before = os.sched_getaffinity(0)
            try:
                os.sched_setaffinity(0, {cpu})
            except (OSError, ValueError) as exc:
                done.refused.append(f"CPU {cpu}: {_why(exc)} (this process may use CPUs "
                                    f"{_cpus(before)})")
            else:
                done.cpu, done._affinity = cpu, before
    if priority > 0:
        if not hasattr(os, "SCHED_FIFO"):
            done.refused.append(f"SCHED_FIFO {priority}: this system has no real-time "
                                "scheduling")
        else:
            before_policy = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                                      os.sched_param(priority))
            except OSError as exc:
                done.refused.append(
                    f"SCHED_FIFO {priority}: {_why(exc)} (grant it with LimitRTPRIO={priority}"
                    " or more in the systemd unit, or CAP_SYS_NICE)")
            else:
                done.priority, done._policy = priority, before_policy
    return done


def restore(done: Promotion) -> None:
    """Undo :func:`promote` on the calling thread (the thread it was made in). Lowering a
    policy and widening an affinity back are always allowed; idempotent."""
    if done._policy is not None:
        policy, prio = done._policy
        os.sched_setscheduler(0, policy, os.sched_param(prio))
        done._policy, done.priority = None, 0
    if done._affinity is not None:
        os.sched_setaffinity(0, done._affinity)
        done._affinity, done.cpu = None, None


@dataclass
class KeptOff:
    """What :func:`keep_off` did to the process's other threads, and how to undo it."""

    cpu: int | None = None  # the CPU they were moved off (None: none was moved)
    refused: list[str] = field(default_factory=list)  # what could not be done, and why
    _before: dict[int, set[int]] = field(default_factory=dict)  # thread id: CPUs before

    @property
    def moved(self) -> int:
        """Threads moved (and not yet given back)."""
        return len(self._before)


def keep_off(cpu: int, keep: set[int], tasks: str = "/proc/self/task") -> KeptOff:
    """Move every thread of this process but those in ``keep`` (native thread ids: the loop's
    and the planner's) off CPU ``cpu``, onto the other CPUs each may use. A thread with no
    other CPU (the process was started on that one CPU alone) stays. Threads the moved ones
    start later inherit their CPUs; those that ``keep``'s threads start inherit ``cpu``.
    Never raises for a refusal; :func:`give_back` undoes it."""
    done = KeptOff()
    if not hasattr(os, "sched_setaffinity"):
        done.refused.append(f"other threads off CPU {cpu}: this system has no CPU affinity")
        return done
    try:
        tids = [int(name) for name in os.listdir(tasks)]
    except OSError as exc:
        done.refused.append(f"other threads off CPU {cpu}: {tasks}: {_why(exc)}")
        return done
    for tid in tids:
        if tid in keep:
            continue
        try:
            before = os.sched_getaffinity(tid)
            if cpu not in before or len(before) < 2:
                continue
            os.sched_setaffinity(tid, before - {cpu})
        except ProcessLookupError:  # it ended meanwhile
            continue
        except OSError as exc:
            done.refused.append(f"thread {tid} off CPU {cpu}: {_why(exc)}")
            continue
        done._before[tid] = before
    if done.moved:
        done.cpu = cpu
    return done


def give_back(done: KeptOff) -> None:
    """Undo :func:`keep_off`: each moved thread still running gets its CPUs back (widening an
    affinity within the process's own is always allowed). Idempotent."""
    for tid, before in done._before.items():
        with contextlib.suppress(OSError):  # ended meanwhile
            os.sched_setaffinity(tid, before)
    done._before.clear()
    done.cpu = None


@dataclass
class WakeupLatency:
    """A PM QoS CPU wake-up latency request (:func:`hold_wakeup_latency`); :meth:`release`
    ends it (closing the file is what ends it, so it also ends with the process)."""

    latency_us: int | None = None  # µs, the latency held (None: none held)
    refused: list[str] = field(default_factory=list)  # what was asked and refused, and why
    _fd: int | None = None

    def release(self) -> None:
        """End the request (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd, self.latency_us = None, None


def hold_wakeup_latency(latency_us: int, device: str = CPU_LATENCY_DEVICE) -> WakeupLatency:
    """Ask the kernel to keep every CPU's wake-up latency at most ``latency_us`` µs (-1: ask
    nothing) until :meth:`WakeupLatency.release`: the value is written to ``device`` as a
    32-bit integer and the file is kept open. Never raises for a refusal (no such device,
    not permitted): the returned request says why in ``refused``."""
    if not -1 <= latency_us <= MAX_WAKEUP_LATENCY_US:
        raise ValueError(f"latency_us must be -1 (none) or 0–{MAX_WAKEUP_LATENCY_US} µs, "
                         f"got {latency_us}")
    held = WakeupLatency()
    if latency_us < 0:
        return held
    what = f"CPU wake-up latency ≤ {latency_us} µs"
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        if isinstance(exc, PermissionError):
            hint = (f" (grant write access to {device} to the service's user, and allow the "
                    "device in the systemd unit)")
        elif isinstance(exc, FileNotFoundError):
            hint = " (this kernel has no PM QoS device)"
        else:
            hint = ""
        held.refused.append(f"{what}: {_why(exc)}{hint}")
        return held
    try:
        os.write(fd, struct.pack("=i", latency_us))
    except OSError as exc:
        os.close(fd)
        held.refused.append(f"{what}: {_why(exc)}")
        return held
    held.latency_us, held._fd = latency_us, fd
    return held


def describe(loop: Promotion, planner: Promotion | None,
             wakeup: WakeupLatency | None = None, kept: KeptOff | None = None) -> str:
    """One phrase for the ``started`` event: how the two threads are scheduled, whether the
    other threads were moved off their CPU, and the wake-up latency held (if any)."""
    parts = []
    for who, p in (("loop", loop), ("planner", planner)):
        if p is None:
            continue
        how = f"SCHED_FIFO {p.priority}" if p.priority else "normal scheduling"
        if p.cpu is not None:
            how += f" on CPU {p.cpu}"
        parts.append(f"{who} {how}")
    if kept is not None and kept.cpu is not None:
        parts.append(f"other threads off CPU {kept.cpu}")
    if wakeup is not None and wakeup.latency_us is not None:
        parts.append(f"CPU wake-up latency ≤ {wakeup.latency_us} µs")
    return ", ".join(parts)


def _why(exc: BaseException) -> str:
    if isinstance(exc, PermissionError):
        return "not permitted"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror.lower()
    return str(exc)


def _cpus(cpus: set[int]) -> str:
    return ", ".join(str(c) for c in sorted(cpus)) or "none"
