"""The stall witness of ``scand bench loop`` (scand.bench.witness): a stretch in which a
CPU ran nothing of it is seen, with when and how long; nothing else is."""

from __future__ import annotations

import os
import signal
import time

import pytest

from scand.bench.loop import _attribute
from scand.bench.witness import GAP_S, Stall, StallWitness, overlapping

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                                reason="Linux affinity calls")


def test_a_stopped_witness_sees_the_stall_when_and_as_long_as_it_was() -> None:
    cpu = min(os.sched_getaffinity(0))
    witness = StallWitness([cpu])
    witness.start()
    assert witness.running
    try:
        time.sleep(0.05)
        (_, child), = witness._children
        t0 = time.monotonic()
        os.kill(child.pid, signal.SIGSTOP)  # as if the host stopped running that CPU
        time.sleep(0.2)
        os.kill(child.pid, signal.SIGCONT)
        t1 = time.monotonic()
        time.sleep(0.05)
    finally:
        stalls = witness.stop()
    assert not witness.running
    long = [s for s in stalls if s.duration_s > 0.1]
    assert len(long) == 1, stalls
    (stall,) = long
    assert stall.cpu == cpu
    assert 0.15 < stall.duration_s < (t1 - t0) + 0.05
    assert stall in overlapping(stalls, t0, t1)
    assert all(s.duration_s > GAP_S for s in stalls)


def test_overlapping_and_attribution() -> None:
    stalls = [Stall(0, 10.0, 0.005), Stall(1, 20.0, 0.050)]
    assert overlapping(stalls, 9.0, 10.001) == stalls[:1]
    assert overlapping(stalls, 10.006, 19.999) == []
    assert overlapping(stalls, 20.01, 21.0) == stalls[1:]
    # three events in the window [5, 25], one outside it; two overlap a stall
    events = [(9.99, 10.002), (15.0, 15.01), (20.02, 20.03), (30.0, 30.01)]
    assert _attribute(events, stalls, 5.0, 25.0) == {"n": 3, "in_stalls": 2}
