"""Where a thread's wall time went: on a CPU, waiting for one, asleep, or none of these.

Linux keeps per-thread scheduler counters: ``/proc/thread-self/schedstat`` has the ns the
thread ran on a CPU and the ns it was runnable but waited for one; ``status`` counts its
voluntary context switches (it slept: blocked on a lock — the interpreter's too — or on
I/O). Over a stretch of wall time, what is neither running nor waiting is time off every
CPU: asleep if the thread switched voluntarily meanwhile, else *unaccounted* — time the
kernel charged to nobody's run time: the host not running the virtual CPU (steal) or the
kernel's interrupt work, both invisible to the thread. ``scand bench loop`` reads these
around each tick's writes and each planner step to say why an outlier took long.

A :class:`ThreadClock` reads the thread that opened it (its files are that thread's,
whichever thread reads them later); opening and reading cost a few µs.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Literal

__all__ = ["CAUSES", "Cause", "Stretch", "ThreadClock", "ThreadTimes", "available", "stretch"]

Cause = Literal["ran", "waited", "slept", "unaccounted"]
CAUSES: tuple[Cause, ...] = ("ran", "waited", "slept", "unaccounted")
"""What a stretch's wall time went to: on a CPU, runnable and waiting for a CPU, asleep,
and off every CPU without sleeping (the host's or the kernel's interrupts)."""

_SCHEDSTAT = "/proc/thread-self/schedstat"
_STATUS = "/proc/thread-self/status"
_VOLUNTARY = b"\nvoluntary_ctxt_switches:"


def available() -> bool:
    """Whether this kernel has the per-thread counters (Linux with schedstats)."""
    return os.path.exists(_SCHEDSTAT) and os.path.exists(_STATUS)


@dataclass(frozen=True, slots=True)
class ThreadTimes:
    """One reading of a thread's counters."""

    t_s: float  # s, time.perf_counter() when read
    run_s: float  # s, on a CPU since the thread started
    wait_s: float  # s, runnable but waiting for a CPU since the thread started
    voluntary: int  # voluntary context switches since the thread started


@dataclass(frozen=True, slots=True)
class Stretch:
    """Where the wall time between two readings went (s)."""

    wall_s: float
    ran_s: float
    waited_s: float
    slept_s: float  # off every CPU, and the thread switched voluntarily meanwhile
    unaccounted_s: float  # off every CPU without sleeping: the host's, or interrupts'

    @property
    def cause(self) -> Cause:
        """The largest share of the wall time."""
        shares = (self.ran_s, self.waited_s, self.slept_s, self.unaccounted_s)
        return CAUSES[shares.index(max(shares))]


def stretch(a: ThreadTimes, b: ThreadTimes) -> Stretch:
    """The stretch from reading ``a`` to reading ``b`` of the same thread.

    The time off every CPU is all sleep when the thread switched voluntarily at all in it
    (the counters cannot split it), else all unaccounted.
    """
    wall = b.t_s - a.t_s
    ran = b.run_s - a.run_s
    waited = b.wait_s - a.wait_s
    off = max(0.0, wall - ran - waited)
    slept = b.voluntary > a.voluntary
    return Stretch(wall, ran, waited, off if slept else 0.0, 0.0 if slept else off)


class ThreadClock:
    """Reads the counters of the thread that made it (OSError where there are none)."""

    def __init__(self) -> None:
        self._sched = os.open(_SCHEDSTAT, os.O_RDONLY)
        try:
            self._status = os.open(_STATUS, os.O_RDONLY)
        except OSError:
            os.close(self._sched)
            raise

    def read(self) -> ThreadTimes:
        """The thread's counters now."""
        t = time.perf_counter()
        run_ns, wait_ns, _ = os.pread(self._sched, 128, 0).split()
        status = os.pread(self._status, 8192, 0)
        at = status.index(_VOLUNTARY) + len(_VOLUNTARY)
        voluntary = int(status[at:status.index(b"\n", at)])
        return ThreadTimes(t, int(run_ns) * 1e-9, int(wait_ns) * 1e-9, voluntary)

    def close(self) -> None:
        """Close its files; idempotent."""
        for fd in (self._sched, self._status):
            if fd >= 0:
                os.close(fd)
        self._sched = self._status = -1
