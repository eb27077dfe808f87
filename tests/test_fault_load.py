"""Load and soak (issue 7, part 5): the daemon's intake under ten publishers, and a long session
on the virtual clock, with every accepted location accounted for and memory bounded.

- Load: the real daemon (``run_daemon``, the three device simulators, Zenoh on loopback) at
  100 Hz with ``rotate_oor``, and ten Zenoh sessions in a child process putting 1000
  locations a second on the one toolpath key for 10 s: one generator running successive
  paths, nine hammering the key with samples the daemon must refuse (the design is in
  ``scand/bench/soak.py``). The full minute is ``scand bench soak --load-seconds 60``.
- Soak: a virtual hour at 10 Hz through ``Loop`` + ``Cycle`` + ``PlannerRunner`` on the
  virtual clock, many paths, two long ones, gaps, rejections, stalls and a cut. The 24-hour
  session is ``scand bench soak --hours 24``.
- The path assembler holds a bounded number of replaced paths (it held every one before: a
  daemon that never takes them grew by each path it ran).

Each run's figures come from the benchmark's own measuring functions, so the suite and the
benchmark measure the same thing. Waits are on conditions with deadlines, inside them.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import structlog

from scand.bench import soak
from scand.bench.soak import Accountant, CountingSink, SessionPlan
from scand.commands.bench import register
from scand.config import default_config
from scand.daemon.bus import Received
from scand.ops.logging import configure_logging
from scand.toolpath import (
    DEFAULT_KEEP_FINISHED,
    PATH_CUT,
    Location,
    PathAssembler,
    Rejection,
)

pytestmark = pytest.mark.fault

LOAD_S = 10.0  # s of hammering in the suite (60 in the benchmark)
LOAD_RATE = 1000.0  # locations/s, all ten publishers
RATE_HZ = 100.0
QUEUE_SIZE = 2000  # items: two seconds of the whole load
RSS_GROWTH_MB = 8.0  # MB, the load's resident-set growth after its warm-up (rings filling)
SOAK_BLOCKS = 15_000  # Python blocks beyond the bounded rings after the soak's warm-up
SOAK_RSS_MB = 4.0  # MB, the soak's resident-set growth after its warm-up


@pytest.fixture
def daemon_log() -> Iterator[CountingSink]:
    """The daemon's log as under journald (JSON, level info), counted and discarded."""
    sink = CountingSink()
    configure_logging("json", level="info", stream=sink)
    yield sink
    structlog.reset_defaults()


@pytest.fixture
def quiet_log() -> Iterator[None]:
    """The daemon's log at level warning, discarded (an hour's info lines cost seconds)."""
    configure_logging("json", level="warning", stream=CountingSink())
    yield
    structlog.reset_defaults()


def _loc(seq: int, path: str | None = "p", **kw: Any) -> Location:
    return Location(seq=seq, xyz=[10.0, -40.0, 50.0], ypr=[0.0, 100.0, 90.0], path=path, **kw)


# ---------------------------------------------------------------------------- load


@pytest.fixture
def no_scand_threads() -> Iterator[None]:
    """Fail a test that leaves a thread of scand's behind (the planner's, the bus's …)."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 5.0
    while (left := {t for t in set(threading.enumerate()) - before
                    if t.name.startswith("scand-")}) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not left, f"threads left running: {sorted(t.name for t in left)}"


@pytest.mark.usefixtures("no_leaked_tasks", "no_scand_threads")
async def test_ten_publishers_at_1000_a_second_lose_no_accepted_location(
        daemon_log: CountingSink) -> None:
    config = soak.load_config(default_config(), rate_hz=RATE_HZ, planner="rotate_oor",
                              queue_size=QUEUE_SIZE)
    f = await soak.measure_load(config, seconds=LOAD_S, rate=LOAD_RATE)
    bus, acct, put = f["bus"], f["accounting"], f["publishers_counts"]

    # the load was held: ten sessions, about 1000 locations a second, the daemon at its rate
    assert len(put["per_publisher"]) == 10
    assert f["rate_held"] >= 0.8 * LOAD_RATE, f
    assert f["ticks"] >= 0.8 * LOAD_S * RATE_HZ
    # every sample put reached the daemon's bus, and none was refused for lack of room
    assert bus["samples"] == put["samples"]
    assert bus["queue_full"] == 0
    assert bus["max_depth"] <= QUEUE_SIZE
    # every item the bus handed over was taken by the loop, and has its outcome: measured,
    # or named by a not_measured / rejected / path_cut event
    assert acct["taken"]["locations"] == bus["accepted"]
    assert acct["taken"]["rejections"] == bus["rejections"]
    assert acct["unaccounted"] == 0, acct["pending"]
    outcomes = acct["outcomes"]
    # the hammering was refused, each element by the event naming its seq (or its sample)
    assert outcomes["rejected"] == put["hammer_elements"]
    assert acct["extra"].get("rejected", 0) == 0  # and no refusal named something else
    # ... without disturbing the generator's paths: each ran to its end (or was cut by a
    # failing link, which the event says), and most of its locations were measured
    assert acct["paths_done"] >= 2
    assert acct["paths_done"] + f["paths_cut"] == f["paths_published"]
    generator = put["generator_locations"]
    assert outcomes["measured"] + outcomes.get("not_measured", 0) \
        + outcomes.get("cut", 0) == generator
    assert outcomes["measured"] >= 0.75 * generator
    # memory: the resident set stayed within a few MB after the warm-up
    assert f["rss_mb"]["growth_after_warmup"] <= RSS_GROWTH_MB, f["rss_mb"]
    assert daemon_log.lines >= outcomes["rejected"]  # every refusal is also a log line


# ---------------------------------------------------------------------------- soak


@pytest.mark.usefixtures("quiet_log", "no_scand_threads")
def test_a_virtual_hour_keeps_memory_flat_and_misses_nothing() -> None:
    plan = soak.soak_plan_for_ci(1.0)
    f = soak.measure_soak(default_config(), plan, rate_hz=10.0, warmup=0.35)
    mem, acct = f["memory"], f["accounting"]

    assert f["virtual_s"] >= 3500.0
    assert f["paths"] >= 15
    assert f["long_paths"] >= 2
    assert f["cuts"] >= 1
    assert f["stalls"] >= 1
    assert f["stuck"] == 0
    assert acct["events"]["stalled"] >= 1  # a pause the daemon had caught up with
    # every location fed is accounted for
    assert acct["taken"]["locations"] + acct["taken"].get("rejections", 0) == f["fed"]
    assert acct["unaccounted"] == 0, acct["pending"]
    assert f["measured"] >= 0.9 * f["steps"]
    # no miss, no late tick, no fallback; each step well within the budget it would have had
    assert (f["misses"], f["late"], f["skipped"], f["fallbacks"]) == (0, 0, 0, 0)
    assert f["planner_step_ms"]["p99"] < f["budget_ms"]
    # memory after the warm-up (the first long path ran in it): Python's heap grows only by
    # the bounded rings' values, and the resident set by no more than a few MB
    assert mem["blocks_growth_beyond_rings"] <= SOAK_BLOCKS, mem
    assert mem["rss_mb_growth"] <= SOAK_RSS_MB, mem


# ---------------------------------------------------------------------------- the parts


def test_the_path_assembler_keeps_a_bounded_number_of_replaced_paths() -> None:
    def run(asm: PathAssembler, paths: int = 40) -> list[Any]:
        cuts = []
        for p in range(paths):
            for k in range(12):
                events = asm.feed(_loc(k, f"p{p}", end=(p % 2 == 0 and k == 11)))
                cuts += [e for e in events if e.kind == PATH_CUT]
        return cuts

    default = PathAssembler(dt=None)
    cuts = run(default)
    assert DEFAULT_KEEP_FINISHED == 1
    assert [s.path_id for s in default.take_finished()] == ["p38"]  # the latest only
    assert default.take_finished() == []
    # the odd paths had no end: each is reported cut by the next, however many are kept
    assert [(e.seq, e.path) for e in cuts] == [(11, f"p{p}") for p in range(1, 39, 2)]

    three = PathAssembler(dt=None, keep_finished=3)
    assert run(three) == cuts
    kept = three.take_finished()
    assert [s.path_id for s in kept] == ["p36", "p37", "p38"]
    assert [s.ended for s in kept] == [True, False, True]
    assert all(len(s.locations) == 12 for s in kept)

    none = PathAssembler(dt=None, keep_finished=0)
    assert run(none) == cuts
    assert none.take_finished() == []

    every = PathAssembler(dt=None, keep_finished=None)
    run(every)
    assert len(every.take_finished()) == 39

    with pytest.raises(ValueError, match="keep_finished"):
        PathAssembler(keep_finished=-1)


def test_the_accountant_finds_a_location_nothing_names() -> None:
    acct = Accountant()
    huge = soak.HAMMER_SEQ0 + 5
    acct.take([Received([_loc(0), _loc(1), _loc(2), _loc(huge, None)], 0.0, "k", "json", 1),
               Received([Rejection(None, None, "bad")], 0.0, "k", "json", 2)])
    assert acct.unaccounted == 5
    acct.event({"kind": "path_start", "path": "p", "seq": 0, "tick": 10})
    acct.record({"tick": 10, "seq": 0, "acks": {"probe": True}})
    acct.event({"kind": "not_measured", "seq": 1, "seq_last": 1, "tick": 11,
                "reason": "out of range at the planned angle"})
    acct.event({"kind": "rejected", "seq": huge, "tick": 11, "reason": "jumps"})
    acct.event({"kind": "rejected", "seq": None, "tick": 11, "reason": "sample 2: bad"})
    assert acct.unaccounted == 1  # seq 2: taken, never measured, named by no event
    assert acct.describe_pending() == "p:2"
    acct.event({"kind": "rejected", "seq": 7, "tick": 12, "path": "p", "reason": "x"})
    assert acct.figures()["extra"] == {"rejected": 1}  # an event naming nothing taken
    acct.event({"kind": "path_cut", "seq": 1, "tick": 12, "reason": "table link down"})
    assert acct.unaccounted == 0
    acct.take([Received([_loc(3)], 0.0, "k", "json", 3)])  # a cut path's later sample ...
    assert acct.unaccounted == 1  # ... needs its own event
    acct.event({"kind": "not_measured", "seq": 3, "tick": 13, "reason": "the path was cut"})
    assert acct.unaccounted == 0
    assert acct.outcomes == {"measured": 1, "not_measured": 2, "rejected": 2, "cut": 1}


def test_the_soak_benchmark_is_registered() -> None:
    parser = argparse.ArgumentParser(prog="scand")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", "soak", "--load-seconds", "60"])
    assert args.func is soak.run
    assert (args.load_seconds, args.hours, args.rate, args.load_rate, args.publishers) == (
        60.0, None, 100.0, 1000.0, 10)
    args = parser.parse_args(["bench", "soak", "--hours", "24"])
    assert (args.hours, args.load_seconds, args.soak_rate) == (24.0, None, 10.0)
    plan = SessionPlan(hours=24.0)
    assert plan.is_long(plan.long_offset)
    assert not plan.is_long(plan.long_offset + 1)
