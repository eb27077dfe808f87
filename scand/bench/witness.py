"""A witness of machine stalls: per CPU, a tiny process that sleeps 2 ms at a time and notes
every wake-up that came much later.

A benchmark of a real-time loop on a shared machine needs to tell its own late ticks from
the machine's: a virtual CPU the host does not run, or a CPU busy with something other
than this process, stops every thread on it. The witness runs one child process per CPU,
pinned to it, at SCHED_FIFO 90 where that is permitted (above anything scand asks for, so
scand's threads never delay it; else at the normal scheduler, which the figures say), each
sleeping ``SLEEP_S`` at a time (a select on its stdin, which also tells it to stop) and
noting each wake-up more than ``GAP_S`` after the previous one: that CPU ran nothing of the
witness for that long. The children cost a few hundred short wake-ups a second per CPU,
well under 1 % of a CPU; they preempt whatever runs there, so the benchmark's own figures
are measured with them (``--no-witness`` to compare).

Times are ``time.monotonic`` (CLOCK_MONOTONIC, the base of ``time.perf_counter`` on Linux
too, so they compare with the loop's clock). Linux only: elsewhere :meth:`StallWitness.start`
does nothing and the witness sees no stall.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["GAP_S", "SLEEP_S", "Stall", "StallWitness", "overlapping"]

SLEEP_S = 2e-3
"""s, one sleep of a witness child."""

GAP_S = 4e-3
"""s, a wake-up later than this after the previous one is a stall (the sleep included): a
stretch of more than about 2 ms in which the CPU ran nothing of the witness."""

_CHILD = r"""
import json, os, sys, time
cpu, sleep_s, gap_s = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
os.sched_setaffinity(0, {cpu})
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
    fifo = True
except OSError:
    fifo = False
print(json.dumps({"ready": True, "fifo": fifo}), flush=True)
import selectors
sel = selectors.DefaultSelector()
sel.register(sys.stdin, selectors.EVENT_READ)
gaps = []
t = time.monotonic()
while True:
    if sel.select(sleep_s):  # stdin readable: asked to stop (or the parent is gone)
        break
    now = time.monotonic()
    if now - t > gap_s:
        gaps.append((t, now - t))
    t = now
print(json.dumps({"gaps": gaps}), flush=True)
"""


@dataclass(frozen=True)
class Stall:
    """A stretch of time one CPU ran nothing of the witness: from ``t`` (s, monotonic) for
    ``duration_s`` (s), on ``cpu``."""

    cpu: int
    t: float
    duration_s: float

    @property
    def end(self) -> float:
        return self.t + self.duration_s


class StallWitness:
    """The witness children (see the module docstring). ``start()``, run the benchmark,
    ``stop()`` → the stalls seen; ``fifo`` says whether every child got SCHED_FIFO."""

    def __init__(self, cpus: Sequence[int] | None = None) -> None:
        if cpus is None:
            cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        self.cpus = list(cpus)
        self.fifo = False
        self._children: list[tuple[int, subprocess.Popen[str]]] = []

    @property
    def running(self) -> bool:
        return bool(self._children)

    def start(self) -> None:
        """Start one child per CPU; return once each is watching."""
        if not hasattr(os, "sched_setaffinity"):
            return
        fifo = True
        for cpu in self.cpus:
            child = subprocess.Popen(
                [sys.executable, "-c", _CHILD, str(cpu), repr(SLEEP_S), repr(GAP_S)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            self._children.append((cpu, child))
            assert child.stdout is not None
            hello = json.loads(child.stdout.readline() or "{}")
            if not hello.get("ready"):
                self.stop()
                raise RuntimeError(f"the stall witness on CPU {cpu} did not start")
            fifo = fifo and bool(hello.get("fifo"))
        self.fifo = fifo

    def stop(self) -> list[Stall]:
        """Stop the children; the stalls they saw, in time order."""
        stalls: list[Stall] = []
        for cpu, child in self._children:
            try:
                out, _ = child.communicate("stop\n", timeout=10.0)
            except subprocess.TimeoutExpired:
                child.kill()
                child.communicate()
                continue
            lines = out.strip().splitlines()
            if lines:
                for t, d in json.loads(lines[-1]).get("gaps", []):
                    stalls.append(Stall(cpu, float(t), float(d)))
        self._children = []
        return sorted(stalls, key=lambda s: s.t)


def overlapping(stalls: Sequence[Stall], t0: float, t1: float) -> list[Stall]:
    """The stalls that overlap the interval [``t0``, ``t1``] (s, monotonic)."""
    return [s for s in stalls if s.t <= t1 and s.end >= t0]
