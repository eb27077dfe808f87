"""``scand bench loop``'s measuring function, briefly: the real daemon with the simulators and
a Zenoh generator for 50 ticks at 50 Hz. Checks the figures' keys and that their values are
sane (not how fast anything is: the timings are the benchmark's business)."""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import pytest

from scand.bench import loop as bench_loop
from scand.bench import threadtime
from scand.cli import main
from scand.commands.bench import register
from scand.config import load_config
from scand.patterns import generate

pytestmark = pytest.mark.usefixtures("no_leaked_tasks")

TICKS = 50
RATE_HZ = 50.0


def _finite(x: object) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


async def test_measure_run_returns_the_figures() -> None:
    config = bench_loop.bench_config(load_config(None), RATE_HZ, "ray_shooting")
    # Eq. 12's pose turned 40° about the table axis: reachable at θ = 0, so the scan runs
    # from its first tick (no initial move) and every tick has commands to spread.
    poses = generate("hold", steps=TICKS + 30, yaw=40.0)
    f = await bench_loop.measure_run(config, ticks=TICKS, poses=poses, timeout_s=30.0)

    assert f["rate_hz"] == pytest.approx(RATE_HZ)
    assert f["planner"]["name"] == "ray_shooting"
    assert f["planner"]["lookahead"] == 70
    assert f["planner"]["accelerations"] >= 15
    assert f["budget_ms"] == pytest.approx(config.daemon.deadline_fraction * 1e3 / RATE_HZ)
    assert f["complete"]
    assert f["ticks"] == TICKS
    assert 0 < f["steps"] <= TICKS
    for key in ("misses", "busy_misses", "partial_answers", "late", "skipped", "fallbacks",
                "cut_offs", "cut_off_ticks", "pulses_lost"):
        assert isinstance(f[key], int), key
        assert f[key] >= 0, key
    assert f["busy_misses"] <= f["misses"]
    assert f["partial_answers"] + f["misses"] <= f["planner_asked"]
    assert len(f["missed_ticks"]) <= f["misses"]

    for key, n in (("jitter_ms", TICKS), ("work_ms", TICKS)):
        s = f[key]
        assert s["n"] == n, key
        assert all(_finite(s[q]) for q in ("p50", "p99", "max")), key
        assert s["p50"] <= s["p99"] <= s["max"], key
    assert f["jitter_ms"]["p50"] >= -0.01  # a tick never starts before its deadline
    spread = f["spread_ms"]
    assert 0 < spread["n"] <= TICKS
    assert 0.0 <= spread["p50"] <= spread["p99"] <= spread["max"] < 1e3
    issued = f["issued_after_ms"]  # the tick's last command: never before its deadline,
    assert issued["n"] >= spread["n"]  # and after its first one
    assert 0.0 <= issued["p50"] <= issued["p99"] <= issued["max"] < 1e3
    assert issued["max"] >= spread["max"]
    assert f["planner_step_ms"]["n"] > 0

    cpu = f["cpu"]
    assert 0.9 * TICKS / RATE_HZ <= cpu["wall_s"] < 30.0  # ticks on deadlines: never sooner
    assert 0.0 < cpu["percent"] < 100.0 * 64
    assert cpu["user_s"] >= 0.0
    assert cpu["sys_s"] >= 0.0

    z = f["zenoh_ms"]
    assert set(z) == {"received", "queued", "accepted", "wait_for_tick"}
    n = z["accepted"]["n"]
    assert n > 0
    assert all(z[k]["n"] == n for k in z)
    # Each location is received, then queued on the loop, then accepted at a tick.
    assert 0.0 <= z["received"]["p50"] <= z["queued"]["p50"] <= z["accepted"]["p50"]
    assert z["accepted"]["max"] < 1e3  # within a second, however loaded the machine


async def test_measure_run_with_the_generator_in_a_child_process() -> None:
    """``--generator process``: the run ends when its ticks are done although the child
    publishes until told to stop (it used to wait for the child for ever), and the child's
    put stamps come back for the latencies."""
    config = bench_loop.bench_config(load_config(None), RATE_HZ, "ray_shooting")
    poses = generate("hold", steps=TICKS + 30, yaw=40.0)
    f = await bench_loop.measure_run(config, ticks=TICKS, poses=poses, timeout_s=60.0,
                                     generator_process=True)
    assert f["generator"] == "process"
    assert f["complete"]
    assert f["ticks"] == TICKS
    z = f["zenoh_ms"]["accepted"]
    assert z["n"] > 0
    assert 0.0 <= z["p50"] <= z["max"] < 1e3


def test_bench_loop_is_registered() -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", "loop", "--ticks", "2000", "--cpu-seconds", "5"])
    assert args.func is bench_loop.run
    assert (args.ticks, args.cpu_seconds, args.rate, args.cpu_rate) == (2000, 5.0, 100.0, 10.0)
    assert args.planner == "ray_shooting"
    assert (args.pin, args.realtime_priority) == ("threads", bench_loop.DEFAULT_REALTIME_PRIORITY)
    assert args.generator == "process"  # puts from outside, as a real generator's come


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                    reason="the stall witness needs Linux affinity calls")
def test_the_benchmark_counts_outliers_with_the_stalls_the_witness_saw(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "loop.json"
    assert main(["bench", "loop", "--ticks", "40", "--rate", "50", "--cpu-seconds", "0",
                 "--pin", "none", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "machine stalls of over 2 ms seen by the witness" in printed
    figures = json.loads(out.read_text())
    loop = figures["loop"]
    stalls = loop["stalls"]
    assert stalls["n"] >= 0
    assert stalls["max_ms"] >= 0.0
    assert stalls["total_ms"] >= stalls["max_ms"]
    for what, counted in (("miss", loop["misses"]), ("late", loop["late"])):
        assert 0 <= stalls[what]["in_stalls"] <= stalls[what]["n"] <= counted, what
    assert 0 <= stalls["spread"]["in_stalls"] <= stalls["spread"]["n"]
    assert 0 <= stalls["slow_step"]["in_stalls"] <= stalls["slow_step"]["n"]
    threads = loop["threads"]  # where the loop's / planner's thread was in those
    assert set(threads) == {"spread", "slow_step"}
    for what, c in threads.items():
        if threadtime.available():  # each one read
            assert c["n"] == stalls[what]["n"], what
        assert sum(c["by_cause"].values()) == c["n"], what
        assert all(0 <= c["clear_by_cause"][k] <= n for k, n in c["by_cause"].items()), what
    assert "outliers" not in loop  # the raw intervals stay out of the JSON
    assert "puts" not in loop
    assert figures["witness"]["cpus"]
    assert "the same, clear of machine stalls" in printed
    put = loop["zenoh_ms"]["accepted_stalls"]
    assert put["clear_ms"]["n"] + put["in_stalls"] == loop["zenoh_ms"]["accepted"]["n"]
    assert 0 <= put["over_in_stalls"] <= put["over"] <= loop["zenoh_ms"]["accepted"]["n"]


def test_latencies_clear_of_stalls_leave_out_exactly_the_puts_a_stall_overlaps() -> None:
    from scand.bench.witness import Stall

    stalls = [Stall(0, 10.0, 0.005), Stall(1, 20.0, 0.010)]  # [10, 10.005], [20, 20.010]
    puts = [(9.9990, 9.9995),    # ends before the first stall: clear
            (9.9990, 10.0060),   # spans it, 7 ms: in a stall, over 3 ms
            (10.0040, 10.0045),  # starts inside it: in a stall
            (15.0, 15.004),      # 4 ms, no stall: clear, over 3 ms
            (20.0100, 20.0102),  # starts as the second ends: touching counts
            (20.0101, 20.0103)]  # just after it: clear
    got = bench_loop._clear_of_stalls(puts, stalls, 3e-3)
    assert got["in_stalls"] == 3
    assert (got["over"], got["over_in_stalls"]) == (2, 1)
    clear = got["clear_ms"]
    assert clear["n"] == 3
    assert clear["max"] == pytest.approx(4.0)
    assert bench_loop._clear_of_stalls(puts, [], 3e-3)["clear_ms"]["n"] == len(puts)
