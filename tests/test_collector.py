"""The loop's garbage collector (scand.daemon.loop._Collector): young generations only when
their cost fits in the tick's time left, and never put off for good."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest

from scand.daemon.loop import _Collector


@pytest.fixture
def collector() -> Iterator[_Collector]:
    was_enabled = gc.isenabled()
    gc.enable()
    col = _Collector.take_over()
    assert col is not None
    assert not gc.isenabled()  # the loop runs it now
    try:
        yield col
    finally:
        col.give_back()
        if not was_enabled:
            gc.disable()


def make_young_objects() -> list[list[int]]:
    """Enough new container objects to make generation 0 due."""
    gc.collect()
    junk = [[i] for i in range(gc.get_threshold()[0] + 100)]
    assert gc.get_count()[0] >= gc.get_threshold()[0]
    return junk


def test_a_due_collection_waits_while_it_does_not_fit(collector: _Collector) -> None:
    junk = make_young_objects()
    collector.spare_time(idle=False, left_s=0.0)
    assert gc.get_count()[0] >= gc.get_threshold()[0]  # not collected: no time left
    collector.spare_time(idle=False, left_s=1.0)
    assert gc.get_count()[0] < gc.get_threshold()[0]  # collected
    del junk


def test_a_collection_put_off_runs_within_a_few_short_ticks(collector: _Collector) -> None:
    junk = make_young_objects()
    ticks = 0
    while gc.get_count()[0] >= gc.get_threshold()[0]:
        ticks += 1
        assert ticks < 100, "the collection was put off for good"
        collector.spare_time(idle=False, left_s=1e-4)  # much less than it is guessed to cost
    assert ticks > 1  # it did wait first
    del junk


def test_taking_over_leaves_a_disabled_collector_alone() -> None:
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        assert _Collector.take_over() is None
        assert not gc.isenabled()
    finally:
        if was_enabled:
            gc.enable()


def test_a_tick_that_never_has_the_time_still_collects(collector: _Collector) -> None:
    junk = make_young_objects()
    ticks = 0
    while gc.get_count()[0] >= gc.get_threshold()[0]:
        ticks += 1
        assert ticks <= _Collector.MAX_SKIPS + 1, "the collection was put off for good"
        collector.spare_time(idle=False, left_s=-1e-3)  # Δt shorter than the reserve
    assert ticks == _Collector.MAX_SKIPS + 1
    del junk
