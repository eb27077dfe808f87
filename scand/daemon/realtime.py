"""Real-time scheduling of the daemon's two time-critical threads: the loop and the planner.

The loop thread and the planner's worker thread share one interpreter lock, so they are run
as one real-time pair (docs/daemon.md, "Scheduling"; the figures are in docs/benchmarks.md):

- **SCHED_FIFO** (``priority`` 2–99; 0 leaves the normal scheduler): the loop at
  ``priority``, the planner one below, so the loop preempts a planner step that runs past
  its deadline and issues the next tick's commands on time, while the rest of the machine
  (Zenoh's threads, other processes) no longer preempts either of them. The policy is set
  with ``SCHED_RESET_ON_FORK``: a thread or process that either of them starts later (a
  plan query's worker, a child process) runs under the normal scheduler.
- **one CPU** (``cpu`` ≥ 0; -1 leaves the affinity as it is): both threads on the same CPU,
  so a hand-over of the interpreter lock between them never has to wake another CPU, and
  threads started earlier (Zenoh's, which take samples off the network) keep the others.

Both are requests: where the process may not have them (no ``CAP_SYS_NICE`` and no
``RLIMIT_RTPRIO`` as high, as systemd's ``LimitRTPRIO=`` gives; a CPU that is not there or
not allowed), :func:`promote` changes nothing it was refused and says why in plain words,
and the daemon runs on under the normal scheduler. Linux only; elsewhere every request is
refused with that reason.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

__all__ = ["MAX_PRIORITY", "Promotion", "describe", "promote", "restore"]

MAX_PRIORITY = 99
"""Highest SCHED_FIFO priority Linux has."""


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


def describe(loop: Promotion, planner: Promotion | None) -> str:
    """One phrase for the ``started`` event: how the two threads are scheduled."""
    parts = []
    for who, p in (("loop", loop), ("planner", planner)):
        if p is None:
            continue
        how = f"SCHED_FIFO {p.priority}" if p.priority else "normal scheduling"
        if p.cpu is not None:
            how += f" on CPU {p.cpu}"
        parts.append(f"{who} {how}")
    return ", ".join(parts)


def _why(exc: BaseException) -> str:
    if isinstance(exc, PermissionError):
        return "not permitted"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror.lower()
    return str(exc)


def _cpus(cpus: set[int]) -> str:
    return ", ".join(str(c) for c in sorted(cpus)) or "none"
