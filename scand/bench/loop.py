"""``scand bench loop``: the daemon's fixed-rate loop, run for real.

Targets (issue "the daemon loop"): at 100 Hz with ``ray_shooting`` (p = 70, ≥ 15
accelerations) over 10 000 ticks: no deadline miss, tick start jitter p99 < 1 ms, the three
commands of a tick (table, robot, probe) issued within 1 ms of each other; at 10 Hz the
daemon uses < 15 % of one core; a location put on Zenoh is in the planner's window within
1 ms (median; p99 < 3 ms).

Each part is one run of the real daemon (:func:`~scand.daemon.daemon.run_daemon`) with the
three device simulators and a real Zenoh scan-path generator on a second session, as the
demo sets them up (:mod:`scand.daemon.demo`), on a long built-in pattern (``steps`` = the
ticks measured, plus a margin, so the path lasts the whole measurement). The generator puts
one location a Δt, three ahead, each at a random phase of its Δt slot (``--phase fixed``:
the demo's fixed schedule, which locks onto one phase of the tick), from a child process as a
real generator would (``--generator inline``: on the daemon's event loop, as in the demo,
where a put can only come while that loop runs, so never while the loop is busy: an
optimistic measure of put → accepted). The measured window
starts at the path's ``path_start`` (after the generator's session opened and matched) and
is ``ticks`` ticks long. The figures are read from the loop's own :class:`LoopStats` (its
jitter and command-spread rings, its counters) and the planner runner's counters; the CPU
share is ``time.process_time()`` (and ``getrusage``) over wall time across the window.

Machine stalls: a stall witness (:mod:`scand.bench.witness`; ``--no-witness`` to leave it
out) runs one tiny process per CPU at SCHED_FIFO 90 where permitted, noting every stretch of
more than about 2 ms in which that CPU ran nothing of it: the machine's own stalls (a virtual CPU
the host did not run, or a CPU busy elsewhere), which stop every thread on that CPU. Each
late tick, each tick whose commands spread over more than 1 ms and each miss is counted with
how many of them overlap such a stall; put → accepted is also given over the locations
whose put-to-accept interval overlapped no stall, with how many took over the 3 ms target
and how many of those did overlap one.

Zenoh latency: the generator stamps each put (``time.monotonic``, the bus's clock); the
daemon's side is observed through :func:`run_daemon`'s ``on_ready`` hook, with the running
parts left as they are but for three thin wrappers on instance attributes: the bus's
``_admit`` (the sample is in the bus's inbox, on Zenoh's thread), the bus's ``drain`` (which
also gives each sample's ``Received.t_received``, the Zenoh thread's stamp) and the cycle's
``_feed`` (the location is accepted into the path and its map: the planner's next step sees
it). The loop takes samples as they arrive (the bus's listener, and the clock's poll while it
holds the thread before a deadline), so put → accepted is the issue's "in the planner's
window"; "queued → accepted" is the loop's own share of it.

The daemon, the simulators and (with ``--generator inline``) the generator run in this
process; by default the generator is a child process free to use any core. By default
(``--pin threads``, since session 8: the deployment docs/deployment.md recommends) only the
daemon's loop and planner threads are pinned, to one CPU (``daemon.cpu``: ``--cpu``, default
the last this process may use), and the process's other threads (Zenoh's, the simulators'
none: they run on the event loop) are kept off it. ``--pin process`` (the default until
session 7) pins the whole process to one CPU (``--cpu``, default the first it may use): the
simulators, its Zenoh sessions and the planner's thread share that CPU with the loop.
Either way the CPU figure counts the simulators too, an upper bound for the daemon alone,
under the scheduling the shipped configuration asks for (``--realtime-priority``, default
``DEFAULT_REALTIME_PRIORITY``: normal scheduling); with ``--realtime-priority N`` the loop
and planner threads run under SCHED_FIFO (:mod:`scand.daemon.realtime`; where that is
refused the figures are those of normal scheduling and the first line says so).
``--pin none`` pins nothing.
``--wakeup-latency-us N`` has the daemon hold a PM QoS request that keeps the machine's
CPUs out of idle states slower than N µs to leave (``daemon.wakeup_latency_us``; 0 as
shipped: idle CPUs poll; -1 asks nothing).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import random
import resource
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np

from scand.bench.timing import machine_line, pin_to_one_core, write_json
from scand.daemon.zenoh_config import free_loopback_port

NAME = "loop"
HELP = ("the daemon's loop with simulated devices and a Zenoh generator: deadline misses, "
        "start jitter, command spread, CPU at 10 Hz, Zenoh put → planner latency")

DEFAULT_TICKS = 10_000
DEFAULT_RATE_HZ = 100.0
DEFAULT_CPU_RATE_HZ = 10.0
DEFAULT_CPU_SECONDS = 20.0
DEFAULT_PATTERN = "cylindrical"
DEFAULT_REALTIME_PRIORITY = 0  # as etc/scand.toml ships it: normal scheduling
DEFAULT_WAKEUP_LATENCY_US = 0  # as etc/scand.toml ships it: idle CPUs poll
_STEP_MARGIN = 20  # locations beyond the ticks measured (a tick advances at most one step)
_RING_MARGIN = 100_000  # ring room for the ticks before the path starts and after it ends

#: Targets of the issue (ms, %).
TARGETS = {"misses": 0, "jitter_p99_ms": 1.0, "spread_max_ms": 1.0, "cpu_percent": 15.0,
           "zenoh_p50_ms": 1.0, "zenoh_p99_ms": 3.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ticks", type=int, default=DEFAULT_TICKS,
                        help=f"ticks measured at --rate (default {DEFAULT_TICKS}: 100 s at "
                             "100 Hz; 2000 for a quicker run)")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                        help=f"tick rate of the loop part, Hz (default {DEFAULT_RATE_HZ:g})")
    parser.add_argument("--cpu-seconds", type=float, default=DEFAULT_CPU_SECONDS,
                        help=f"length of the CPU part, s (default {DEFAULT_CPU_SECONDS:g}; "
                             "0 skips it)")
    parser.add_argument("--cpu-rate", type=float, default=DEFAULT_CPU_RATE_HZ,
                        help=f"tick rate of the CPU part, Hz (default {DEFAULT_CPU_RATE_HZ:g})")
    parser.add_argument("--planner", default="ray_shooting",
                        help="planner plugin (default ray_shooting, with the config's options)")
    parser.add_argument("--pattern", default=DEFAULT_PATTERN,
                        help=f"built-in scan pattern (default {DEFAULT_PATTERN})")
    parser.add_argument("--generator", choices=("inline", "process"), default="process",
                        help="where the scan-path generator runs: in a child process, free "
                             "to use any core, as a real generator is (default: its puts "
                             "come whatever the daemon is doing), or on the daemon's event "
                             "loop as in the demo (its puts then only come while the "
                             "daemon's event loop runs, never while the loop is busy)")
    parser.add_argument("--phase", choices=("random", "fixed"), default="random",
                        help="when the generator puts each location: at a random phase of "
                             "its Δt slot (default: a generator with a clock of its own), or "
                             "at the demo's fixed schedule (one phase of the tick only)")
    parser.add_argument("--pin", choices=("threads", "process", "none"), default="threads",
                        help="threads (default, as docs/deployment.md recommends): only the "
                             "daemon's loop and planner threads on --cpu (daemon.cpu), the "
                             "process's other threads kept off it; process: the whole "
                             "process on --cpu; none: no pinning")
    parser.add_argument("--realtime-priority", type=int, default=DEFAULT_REALTIME_PRIORITY,
                        help="daemon.realtime_priority: SCHED_FIFO priority of the loop (the "
                             f"planner one below; default {DEFAULT_REALTIME_PRIORITY}, as "
                             "etc/scand.toml ships; 0: normal scheduling)")
    parser.add_argument("--wakeup-latency-us", type=int, default=DEFAULT_WAKEUP_LATENCY_US,
                        help="daemon.wakeup_latency_us: the CPU wake-up latency the daemon "
                             "asks the kernel for while it runs (µs; 0: idle CPUs poll; "
                             f"default {DEFAULT_WAKEUP_LATENCY_US}, as etc/scand.toml ships; "
                             "-1: power management left as it is)")
    parser.add_argument("--no-witness", dest="witness", action="store_false",
                        help="do not run the stall witness (scand.bench.witness: one tiny "
                             "process per CPU noting when the machine ran nothing of it)")
    parser.add_argument("--config", default=None,
                        help="cell configuration (TOML); Zenoh listens on a free loopback port "
                             "whatever it says")


# ---------------------------------------------------------------------------- measuring


def bench_config(config: Any, rate_hz: float, planner: str, *, cpu: int = -1,
                 realtime_priority: int = 0,
                 wakeup_latency_us: int = DEFAULT_WAKEUP_LATENCY_US) -> Any:
    """``config`` at ``rate_hz`` with ``planner``, Zenoh listening on a free loopback port,
    the loop and planner threads on ``cpu`` (-1: any) at SCHED_FIFO ``realtime_priority``
    (0: normal scheduling), the CPUs' wake-up latency held at ``wakeup_latency_us`` (µs; -1:
    not asked)."""
    from scand.daemon.demo import demo_config

    config = demo_config(config, rate_hz=rate_hz, planner=planner)
    zenoh = msgspec.structs.replace(config.zenoh, listen=(f"tcp/127.0.0.1:{free_loopback_port()}",),
                                    connect=())
    daemon = msgspec.structs.replace(config.daemon, cpu=cpu,
                                     realtime_priority=realtime_priority,
                                     wakeup_latency_us=wakeup_latency_us)
    return msgspec.structs.replace(config, zenoh=zenoh, daemon=daemon)


def _ms(values: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """p50, p99, max (ms) and the count of ``values`` (s)."""
    a = np.asarray(values, dtype=float) * 1e3
    if not a.size:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}


def _planner_info(planner: object) -> dict[str, Any]:
    options = getattr(planner, "options", None)
    accelerations = getattr(planner, "accelerations", None)
    return {"name": str(getattr(planner, "name", type(planner).__name__)),
            "lookahead": getattr(options, "lookahead", None),
            "accelerations": None if accelerations is None else len(accelerations)}


def _steal_s() -> float | None:
    """CPU time (s, all CPUs) the hypervisor gave to others so far (Linux ``/proc/stat``'s
    steal), or None where there is none to read."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class _Window:
    """The measured window: what the loop and the process had counted at its two ends."""

    COUNTERS = ("ticks", "late", "skipped", "misses", "fallbacks", "cut_off_ticks",
                "pulses_lost")

    def __init__(self) -> None:
        self.start: dict[str, Any] | None = None
        self.end: dict[str, Any] | None = None

    @staticmethod
    def snapshot(running: Any) -> dict[str, Any]:
        stats, runner = running.loop.stats, running.runner
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return {
            **{name: getattr(stats, name) for name in _Window.COUNTERS},
            "jitter_i": len(stats.jitter_s), "spread_i": len(stats.spread_s),
            "work_i": len(stats.work_s), "issued_i": len(stats.issued_after_s),
            "asked": runner.asked, "answered": runner.answered, "partial": runner.partial,
            "after_freeze": runner.after_freeze,
            "busy_misses": runner.busy_misses, "late_answers": runner.late_answers,
            "cut_offs": runner.cut_offs,
            "compute_i": len(runner.compute_s),
            "step": running.cycle.k,
            "wall": time.perf_counter(), "mono": time.monotonic(),
            "cpu": time.process_time(), "utime": ru.ru_utime, "stime": ru.ru_stime,
            "steal": _steal_s(),
            "jitter": None, "spread": None, "work": None, "issued": None, "compute": None,
        }

    def close(self, running: Any) -> None:
        """Take the end snapshot, with the rings' values inside the window."""
        end = self.snapshot(running)
        start = self.start
        assert start is not None
        stats = running.loop.stats
        for ring, key in ((stats.jitter_s, "jitter"), (stats.spread_s, "spread"),
                          (stats.work_s, "work"), (stats.issued_after_s, "issued")):
            if ring.maxlen is not None and len(ring) >= ring.maxlen:
                raise RuntimeError(f"the loop's {key} ring wrapped: give it more samples")
            end[key] = list(ring)[start[f"{key}_i"]:end[f"{key}_i"]]
        compute = running.runner.compute_s
        if compute.maxlen is not None and len(compute) >= compute.maxlen:  # wrapped: the last
            n = min(len(compute), end["asked"] - start["asked"])
            end["compute"] = list(compute)[len(compute) - n:]
        else:
            end["compute"] = list(compute)[start["compute_i"]:]
        self.end = end


def _stamped_generator(*args: Any, random_phase: bool = True, **kw: Any) -> Any:
    """A :class:`~scand.daemon.demo.ScanGenerator` (built with ``args``, ``kw``) whose
    ``run`` also stamps each put: ``sent[seq]`` = ``time.monotonic()`` just before it.

    ``random_phase``: location i goes out at ``t0 + (i − lead + u_i)·Δt``, ``u_i`` uniform
    in [0, 1) (seeded): still in order, one a Δt, ``lead`` ahead, but at a random phase of
    the daemon's tick, as a generator with its own clock would be, so that the figures
    sample the whole tick rather than the one phase a fixed schedule locks onto. Otherwise
    ``u_i = 0``: the demo's schedule. (The class is made here so that ``scand`` starts
    without importing Zenoh.)"""
    from scand.daemon.demo import ScanGenerator
    from scand.toolpath import encode_location

    class StampedGenerator(ScanGenerator):
        sent: dict[int, float]

        async def run(self) -> None:
            """:meth:`ScanGenerator.run` at random phases, stamping each put."""
            assert self._pub is not None
            self.sent = {}
            rng = random.Random(0)
            spread = 1.0 if random_phase else 0.0
            t0 = time.perf_counter()
            for i, loc in enumerate(self.locations):
                due = t0 + (i - self.lead + spread * rng.random()) * self.dt
                delay = due - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                payload = encode_location(loc)
                self.sent[loc.seq] = time.monotonic()
                self._pub.put(payload)
                self.published += 1

    return StampedGenerator(*args, **kw)


class _ProcessGenerator:
    """The same stamped generator in a child process (``--generator process``), free to run
    on any core: its puts are then independent of this process's event loop, GIL and pinned
    core, as a real generator's are.
    Its stamps (``time.monotonic``: CLOCK_MONOTONIC, the same clock in both processes) come
    back on its stdout when it is told to stop."""

    def __init__(self, zcfg: Any, prefix: str, locations: Sequence[Any], dt: float, *,
                 random_phase: bool = True) -> None:
        self.spec = msgspec.json.encode({"zenoh": zcfg, "prefix": prefix, "dt": dt,
                                         "random_phase": random_phase,
                                         "locations": list(locations)})
        self.sent: dict[int, float] = {}
        self.published = 0
        self._proc: asyncio.subprocess.Process | None = None

    async def open(self) -> None:
        from scand.bench.child import start_child

        self._proc = await start_child("scand.bench.loop", "generator_child")
        assert self._proc.stdin is not None
        assert self._proc.stdout is not None
        self._proc.stdin.write(self.spec + b"\n")
        await self._proc.stdin.drain()
        line = await self._proc.stdout.readline()  # "matched" once the subscriber matched
        if line.strip() != b"matched":
            await self.close()
            raise RuntimeError("the generator process did not start")

    async def wait_matching(self) -> None:
        """Done by :meth:`open` (the child says so)."""

    async def run(self) -> None:
        """The child publishes on its own; this waits until it is stopped."""
        await asyncio.Event().wait()

    async def close(self) -> None:
        """Stop the child and collect its stamps. Idempotent."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        assert proc.stdin is not None
        assert proc.stdout is not None
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            proc.stdin.write(b"stop\n")
            await proc.stdin.drain()
            proc.stdin.close()
        try:
            out = await asyncio.wait_for(proc.stdout.read(), 30.0)
        except TimeoutError:
            proc.kill()
            out = b""
        await proc.wait()
        if out.strip():
            sent = msgspec.json.decode(out.strip().splitlines()[-1], type=dict[int, float])
            self.sent, self.published = sent, len(sent)


def generator_child() -> None:
    """The child of :class:`_ProcessGenerator`: read its spec (one JSON line on stdin),
    publish, and on ``stop`` (or EOF) print ``{seq: put time}`` as one JSON line."""
    from scand.config import ZenohConfig
    from scand.toolpath import Location

    spec_type = msgspec.defstruct("Spec", [("zenoh", ZenohConfig), ("prefix", str),
                                           ("dt", float), ("random_phase", bool),
                                           ("locations", list[Location])])

    from scand.ops.logging import configure_logging

    configure_logging("console", level="error")  # stdout carries the answers
    if hasattr(os, "sched_setaffinity"):  # off the daemon's pinned core, as if elsewhere
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    spec = msgspec.json.decode(sys.stdin.buffer.readline(), type=spec_type)

    async def main() -> None:
        gen = _stamped_generator(spec.zenoh, spec.prefix, spec.locations, spec.dt,
                                 random_phase=spec.random_phase)
        try:
            await gen.open()
            await gen.wait_matching()
            print("matched", flush=True)
            task = asyncio.create_task(gen.run())
            await asyncio.get_running_loop().run_in_executor(None, sys.stdin.buffer.readline)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        finally:
            await gen.close()
        sys.stdout.write(msgspec.json.encode(getattr(gen, "sent", {})).decode() + "\n")
        sys.stdout.flush()

    asyncio.run(main())


def _hook_arrivals(running: Any) -> dict[str, dict[int, float]]:
    """Wrap the bus's ``_admit`` and ``drain`` and the cycle's ``_feed`` (instance
    attributes, the classes untouched) to stamp, per location seq: ``received`` (Zenoh's
    thread, ``Received.t_received``), ``queued`` (admitted into the bus's inbox, Zenoh's
    thread), ``accepted`` (fed into the cycle's path and map: the planner's next step sees
    it)."""
    from scand.toolpath import Location

    stamps: dict[str, dict[int, float]] = {"received": {}, "queued": {}, "accepted": {}}
    bus, cycle = running.bus, running.cycle
    admit, drain, feed = bus._admit, bus.drain, cycle._feed
    queued, received, accepted = stamps["queued"], stamps["received"], stamps["accepted"]

    def seqs(items: Sequence[Any]) -> list[int]:
        return [item.seq for item in items if isinstance(item, Location)]

    def stamped_admit(r: Any) -> None:
        admit(r)
        now = time.monotonic()
        for seq in seqs(r.items):
            queued.setdefault(seq, now)

    def stamped_drain() -> list[Any]:
        out = drain()
        for r in out:
            for seq in seqs(r.items):
                received.setdefault(seq, r.t_received)
        return out

    def stamped_feed(items: Any, *args: Any) -> None:
        items = list(items)
        feed(items, *args)
        now = time.monotonic()
        for seq in seqs(items):
            accepted.setdefault(seq, now)

    bus._admit = stamped_admit
    bus.drain = stamped_drain
    cycle._feed = stamped_feed
    return stamps


@dataclass
class _Outliers:
    """What :func:`_hook_outliers` notes: ``(t0, t1)`` intervals (s, ``time.perf_counter``:
    CLOCK_MONOTONIC on Linux, as the stall witness's) per kind, and for the kinds a thread's
    counters were read around (``"spread"``, ``"slow_step"``), where that thread's time went
    (:class:`~scand.bench.threadtime.Stretch`, one per interval, in the same order)."""

    intervals: dict[str, list[tuple[float, float]]]
    stretches: dict[str, list[Any]]
    clocks: list[Any]  # the threads' ThreadClocks, closed by close()

    def close(self) -> None:
        """Close the threads' counter files (once the daemon's threads are done)."""
        for clock in self.clocks:
            clock.close()
        self.clocks.clear()


def _hook_outliers(running: Any) -> _Outliers:
    """Wrap the loop's ``_account_lateness`` and ``_issue``, the runner's ``_missed`` and
    ``ask`` and the planner's ``step`` (instance attributes, the classes untouched) to note
    when each late tick, each tick whose commands spread over more than the target, each
    miss, each answer waited for past its budget for a freeze of the loop and each planner
    step that ran past its budget happened: intervals in which whatever made it must have
    happened. Around each tick's issue (the loop's thread) and each planner step (the
    planner's), the thread's scheduler counters are read where the kernel has them
    (:mod:`scand.bench.threadtime`: a few µs a reading), for the spreads and the slow steps."""
    from scand.bench import threadtime

    loop, runner = running.loop, running.runner
    dt, late_after = loop.dt, loop.options.late_after_s
    spread_max = TARGETS["spread_max_ms"] * 1e-3
    out: dict[str, list[tuple[float, float]]] = {
        "late": [], "spread": [], "miss": [], "after_freeze": [], "slow_step": []}
    stretches: dict[str, list[Any]] = {"spread": [], "slow_step": []}
    account, issue_now, missed = loop._account_lateness, loop._issue, runner._missed
    ask, step = runner.ask, runner.planner.step
    counters = threadtime.available()
    clocks = threading.local()  # one ThreadClock per thread: its files are its own
    opened: list[Any] = []

    def read() -> Any:
        if not counters:
            return None
        clock = getattr(clocks, "clock", None)
        if clock is None:
            clock = clocks.clock = threadtime.ThreadClock()
            opened.append(clock)
        return clock.read()

    def noted_lateness(start: float, due: float) -> float:
        if start - due > late_after:  # the previous tick's work, or this wake-up
            out["late"].append((due - dt, start))
        return account(start, due)

    def noted_issue(due: float) -> Any:
        before = read()
        issue = issue_now(due)
        began = None if issue is None else issue.writes_began_s  # as LoopStats.spread_s
        issued = [] if issue is None else [v.issued_s for v in issue.sent.values()
                                           if v is not None and v.issued_s is not None]
        if len(issued) > 1 and began is not None and max(issued) - began > spread_max:
            out["spread"].append((began, max(issued)))
            after = read()
            stretches["spread"].append(
                None if before is None else threadtime.stretch(before, after))
        return issue

    def noted_miss(ctx: Any, why: str) -> Any:
        now = time.perf_counter()
        budget = runner.budget_s or 0.0
        out["miss"].append((now - (dt if "still computing" in why else budget), now))
        return missed(ctx, why)

    async def noted_ask(ctx: Any, poll: Any = None) -> Any:
        t0, before = time.perf_counter(), runner.after_freeze
        answer = await ask(ctx, poll)
        if runner.after_freeze > before:
            out["after_freeze"].append((t0, time.perf_counter()))
        return answer

    def noted_step(ctx: Any) -> Any:  # the planner's thread
        before, t0 = read(), time.perf_counter()
        try:
            return step(ctx)
        finally:
            t1 = time.perf_counter()
            if math.isfinite(ctx.deadline_s) and t1 - t0 > ctx.deadline_s:
                after = read()
                out["slow_step"].append((t0, t1))
                stretches["slow_step"].append(
                    None if before is None else threadtime.stretch(before, after))

    loop._account_lateness = noted_lateness
    loop._issue = noted_issue
    runner._missed = noted_miss
    runner.ask = noted_ask
    runner.planner.step = noted_step
    return _Outliers(out, stretches, opened)


def _causes(intervals: Sequence[tuple[float, float]], stretches: Sequence[Any],
            stalls: Sequence[Any], t0: float, t1: float) -> dict[str, Any]:
    """Of the ``intervals`` inside [``t0``, ``t1``] with their thread's ``stretches``: how
    many each cause (:data:`~scand.bench.threadtime.CAUSES`) took most of, over all and over
    those clear of the witness's stalls, and the ms each cause took in all."""
    from scand.bench.threadtime import CAUSES
    from scand.bench.witness import overlapping

    every = dict.fromkeys(CAUSES, 0)
    clear = dict.fromkeys(CAUSES, 0)
    ms = dict.fromkeys(CAUSES, 0.0)
    read = 0
    for (a, b), st in zip(intervals, stretches, strict=True):
        if st is None or not t0 <= b <= t1:
            continue
        read += 1
        every[st.cause] += 1
        if not overlapping(stalls, a, b):
            clear[st.cause] += 1
        for cause, s in zip(CAUSES, (st.ran_s, st.waited_s, st.slept_s, st.unaccounted_s),
                            strict=True):
            ms[cause] += s * 1e3
    return {"n": read, "by_cause": every, "clear_by_cause": clear, "ms": ms}


def _attribute(intervals: Sequence[tuple[float, float]], stalls: Sequence[Any],
               t0: float, t1: float) -> dict[str, int]:
    """Of ``intervals`` inside the window [``t0``, ``t1``]: how many, and how many overlap a
    stall the witness saw."""
    from scand.bench.witness import overlapping

    inside = [(a, b) for a, b in intervals if t0 <= b <= t1]
    return {"n": len(inside),
            "in_stalls": sum(1 for a, b in inside if overlapping(stalls, a, b))}


def _latencies(sent: dict[int, float], stamps: dict[str, dict[int, float]], t0: float,
               t1: float) -> tuple[dict[str, Any], list[tuple[float, float]]]:
    """put → received / queued / accepted (ms) of the locations put in ``[t0, t1]``, and
    each one's (put, accepted) instants (s, monotonic), for :func:`_clear_of_stalls`."""
    seqs = [s for s, t in sent.items() if t0 <= t <= t1
            and all(s in stamps[k] for k in ("received", "queued", "accepted"))]
    out: dict[str, Any] = {}
    for key in ("received", "queued", "accepted"):
        out[key] = _ms([stamps[key][s] - sent[s] for s in seqs])
    out["wait_for_tick"] = _ms([stamps["accepted"][s] - stamps["queued"][s] for s in seqs])
    return out, [(sent[s], stamps["accepted"][s]) for s in seqs]


def _clear_of_stalls(puts: Sequence[tuple[float, float]], stalls: Sequence[Any],
                     over_s: float) -> dict[str, Any]:
    """Of the locations' (put, accepted) intervals ``puts`` (s, monotonic): put → accepted
    (ms) of those that overlap no stall the witness saw, how many did overlap one, and of
    those that took over ``over_s``, how many and how many of them overlapped one."""
    from scand.bench.witness import overlapping

    clear: list[float] = []
    over = over_in_stalls = 0
    for a, b in puts:
        hit = bool(overlapping(stalls, a, b))
        if not hit:
            clear.append(b - a)
        if b - a > over_s:
            over += 1
            over_in_stalls += hit
    return {"clear_ms": _ms(clear), "in_stalls": len(puts) - len(clear),
            "over": over, "over_in_stalls": over_in_stalls}


async def measure_run(config: Any, *, ticks: int, pattern: str = DEFAULT_PATTERN,
                      poses: np.ndarray | None = None, generator_process: bool = False,
                      random_phase: bool = True,
                      timeout_s: float | None = None) -> dict[str, Any]:
    """Run the daemon of ``config`` (its Δt, planner, Zenoh endpoint) with the simulators and
    a Zenoh generator publishing the built-in ``pattern`` (``ticks`` + 20 locations; or
    ``poses``, ``(n, 4, 4)``, instead) for ``ticks`` ticks from the path's start; return the
    figures of that window (ms, %, counts). ``generator_process``: the generator runs in a
    child process (:class:`_ProcessGenerator`) instead of on this event loop;
    ``random_phase``: its puts fall at random phases of the tick (else at the demo's fixed
    schedule; see :func:`_stamped_generator`). Raises
    ``RuntimeError`` when the path never started (a timeout)."""
    from scand.cell import Cell
    from scand.daemon.daemon import run_daemon
    from scand.daemon.demo import client_zenoh_config, drive, start_pose
    from scand.daemon.loop import LoopOptions
    from scand.patterns import builtin_paths, to_locations
    from scand.planning import registry

    if ticks < 1:
        raise ValueError(f"ticks must be ≥ 1, got {ticks}")
    cell = Cell.from_config(config.cell)
    if poses is None:
        paths = builtin_paths(cell.dt, ticks + _STEP_MARGIN)
        if pattern not in paths:
            raise ValueError(f"unknown pattern {pattern!r}; choose from {', '.join(paths)}")
        poses = paths[pattern]
    else:
        pattern = "given poses"
    locations = to_locations(poses, path_id="bench-loop", dt=cell.dt)
    name = config.daemon.planner
    planner = registry.create(name, cell, config.planner_options(name))
    if timeout_s is None:
        timeout_s = 3.0 * max(ticks, len(locations)) * cell.dt + 30.0
    make = _ProcessGenerator if generator_process else _stamped_generator
    generator = make(client_zenoh_config(config.zenoh), config.key_prefix, locations, cell.dt,
                     random_phase=random_phase)
    stop, ready = asyncio.Event(), asyncio.Event()
    window = _Window()
    miss_at: list[int] = []  # the missed ticks, counted from the path's start
    first_tick = [0]
    events: dict[str, int] = {}  # events in the window, by kind
    notes: list[str] = []  # the window's link_down and path_cut events
    box: dict[str, Any] = {"running": None, "stamps": None, "ended": None, "timed_out": False,
                           "scheduling": None, "outliers": None}

    def on_ready(running: Any) -> None:
        box["running"] = running
        box["stamps"] = _hook_arrivals(running)
        box["outliers"] = _hook_outliers(running)
        ready.set()

    def on_publish(kind: str, payload: dict[str, Any]) -> None:
        if kind == "event" and payload.get("kind") == "started":
            box["scheduling"] = payload.get("scheduling")
        running = box["running"]
        if running is None or window.end is not None:
            return
        if kind == "event":
            what = payload.get("kind")
            if window.start is not None:
                events[str(what)] = events.get(str(what), 0) + 1
                if what in ("link_down", "path_cut") and len(notes) < 20:
                    notes.append(f"tick {payload.get('tick')}: {what}: {payload.get('reason')}")
            if what == "path_start" and window.start is None:
                window.start = _Window.snapshot(running)
                first_tick[0] = running.cycle.tick
            elif what in ("path_done", "path_cut") and window.start is not None:
                box["ended"] = what
                window.close(running)
                stop.set()
        elif kind == "state" and window.start is not None:
            if payload.get("missed"):
                miss_at.append(int(payload["tick"]) - first_tick[0])
            if running.loop.stats.ticks - window.start["ticks"] >= ticks:
                window.close(running)
                stop.set()

    summary, timed_out = await drive(
        run_daemon(config, sim=True, stop_event=stop, planner=planner,
                   robot_q0_rad=start_pose(cell, poses),
                   loop_options=LoopOptions(samples=ticks + _RING_MARGIN),
                   on_publish=on_publish, on_ready=on_ready),
        generator, ready, stop, timeout_s, name="scand-bench")
    box["timed_out"] = timed_out
    if box["outliers"] is not None:
        box["outliers"].close()
    start, end = window.start, window.end
    if start is None or end is None:
        raise RuntimeError(f"the scan never ran a whole window (timed out: {box['timed_out']}; "
                           f"{summary.loop['ticks']} ticks, events {dict(summary.events)})")

    def delta(key: str) -> Any:
        return end[key] - start[key]

    wall = delta("wall")
    sent = getattr(generator, "sent", {})
    zenoh_ms, puts = _latencies(sent, box["stamps"], start["mono"], end["mono"])
    return {
        "rate_hz": 1.0 / cell.dt,
        "planner": _planner_info(planner),
        "budget_ms": config.daemon.deadline_fraction * cell.dt * 1e3,
        "pattern": pattern,
        "generator": "process" if generator_process else "inline",
        "phase": "random" if random_phase else "fixed",
        "scheduling": box["scheduling"] or "scheduling not reported",
        "locations": len(locations),
        "ticks": delta("ticks"),
        "complete": delta("ticks") >= ticks and not box["timed_out"],
        "ended": box["ended"],
        "events": events,
        "notes": notes,
        "steps": delta("step"),
        "planner_asked": delta("asked"),
        "misses": delta("misses"),
        "busy_misses": delta("busy_misses"),
        "partial_answers": delta("partial"),
        "after_freeze_answers": delta("after_freeze"),
        "late_answers": delta("late_answers"),
        "missed_ticks": miss_at,
        "late": delta("late"),
        "skipped": delta("skipped"),
        "fallbacks": delta("fallbacks"),
        "cut_offs": delta("cut_offs"),
        "cut_off_ticks": delta("cut_off_ticks"),
        "pulses_lost": delta("pulses_lost"),
        "jitter_ms": _ms(end["jitter"]),
        "spread_ms": _ms(end["spread"]),
        "issued_after_ms": _ms(end["issued"]),
        "work_ms": _ms(end["work"]),
        "planner_step_ms": _ms(end["compute"]),
        "cpu": {"wall_s": wall, "cpu_s": delta("cpu"), "user_s": delta("utime"),
                "sys_s": delta("stime"),
                "steal_s": None if start["steal"] is None or end["steal"] is None
                else delta("steal"),
                "percent": 100.0 * delta("cpu") / wall if wall > 0 else math.nan},
        "zenoh_ms": zenoh_ms,
        "window_s": (start["wall"], end["wall"]),  # perf_counter
        "outliers": box["outliers"],  # attributed to the witness's stalls by measure()
        "puts": puts,  # (put, accepted), likewise
    }


def measure(config_path: str | None, *, ticks: int, rate_hz: float, cpu_seconds: float,
            cpu_rate_hz: float, planner: str, pattern: str,
            generator_process: bool = False, random_phase: bool = True, cpu: int = -1,
            realtime_priority: int = 0, wakeup_latency_us: int = DEFAULT_WAKEUP_LATENCY_US,
            witness: Any = None) -> dict[str, Any]:
    """Both parts: the loop at ``rate_hz`` for ``ticks`` ticks, then the CPU part at
    ``cpu_rate_hz`` for ``cpu_seconds`` (skipped at 0); the daemon's threads on ``cpu`` at
    ``realtime_priority`` (:func:`bench_config`). ``witness``: a started
    :class:`~scand.bench.witness.StallWitness`, stopped here; each part's late ticks, wide
    spreads and misses are then counted with how many fell in a machine stall it saw."""
    from scand.config import load_config

    base = load_config(config_path)
    figures: dict[str, Any] = {"machine": machine_line(), "targets": TARGETS}
    sched = {"cpu": cpu, "realtime_priority": realtime_priority,
             "wakeup_latency_us": wakeup_latency_us}
    loop_cfg = bench_config(base, rate_hz, planner, **sched)
    kw = {"pattern": pattern, "generator_process": generator_process,
          "random_phase": random_phase}
    figures["loop"] = asyncio.run(measure_run(loop_cfg, ticks=ticks, **kw))
    if cpu_seconds > 0:
        cpu_cfg = bench_config(base, cpu_rate_hz, planner, **sched)
        cpu_ticks = max(1, round(cpu_seconds * cpu_rate_hz))
        figures["cpu_run"] = asyncio.run(measure_run(cpu_cfg, ticks=cpu_ticks, **kw))
    stalls = None
    if witness is not None:
        stalls = witness.stop()
        figures["witness"] = {"fifo": witness.fifo, "cpus": witness.cpus}
    for key in ("loop", "cpu_run"):
        part = figures.get(key)
        if part is None:
            continue
        outliers = part.pop("outliers")  # the raw intervals stay out of the figures
        puts = part.pop("puts")
        t0, t1 = part["window_s"]
        if outliers is not None:
            part["threads"] = {
                what: _causes(outliers.intervals[what], st, stalls or (), t0, t1)
                for what, st in outliers.stretches.items()}
        if stalls is None or outliers is None:
            continue
        part["zenoh_ms"]["accepted_stalls"] = _clear_of_stalls(
            puts, stalls, TARGETS["zenoh_p99_ms"] * 1e-3)
        seen = [st for st in stalls if t0 <= st.t <= t1]
        part["stalls"] = {
            "n": len(seen),
            "max_ms": max((st.duration_s for st in seen), default=0.0) * 1e3,
            "total_ms": sum(st.duration_s for st in seen) * 1e3,
            **{what: _attribute(iv, stalls, t0, t1)
               for what, iv in outliers.intervals.items()}}
    return figures


# ---------------------------------------------------------------------------- printing


def _f(value: float | None, fmt: str = ".3f") -> str:
    return "-" if value is None else format(value, fmt)


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


_CAUSE_NAMES = {"ran": "ran", "waited": "waited for a CPU", "slept": "slept",
                "unaccounted": "unaccounted"}


def _thread_rows(part: dict[str, Any], what: str, label: str, witnessed: bool
                 ) -> list[tuple[str, str, str, str]]:
    """The row saying where a thread's time went in the ``what`` outliers (none before
    session 9's figures, or where the kernel has no per-thread counters)."""
    c = part.get("threads", {}).get(what)
    if not c or not c["n"]:
        return []

    def counts(by: dict[str, int]) -> str:
        return ", ".join(f"{by[k]} {_CAUSE_NAMES[k]}" for k in _CAUSE_NAMES)

    value = f"{c['n']}, mostly: {counts(c['by_cause'])}"
    if witnessed:
        value += f"; clear of machine stalls: {counts(c['clear_by_cause'])}"
    return [(label, value, "", "")]


def _rows(figures: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(figure, value, target, verdict) rows of the table."""
    t = figures["targets"]
    lp = figures["loop"]
    hz = f"{lp['rate_hz']:g} Hz"
    j, s, ia = lp["jitter_ms"], lp["spread_ms"], lp["issued_after_ms"]
    pj = lp["planner_step_ms"]
    st = lp.get("stalls")

    def seen(what: str) -> str:
        a = None if st is None else st.get(what)
        if a is None:
            return ""
        return f" ({a['in_stalls']} of {a['n']} in machine stalls)"

    rows = [
        (f"deadline misses ({hz}; {lp['busy_misses']} of them: an earlier step still running)",
         f"{lp['misses']} of {lp['planner_asked']} asks{seen('miss')}; "
         f"{lp['partial_answers']} answered partial",
         "0",
         _verdict(lp["misses"] <= t["misses"])),
        (f"  answers waited for past the budget, the loop frozen meanwhile ({hz})",
         f"{lp.get('after_freeze_answers', 0)}{seen('after_freeze')}", "", ""),
        # the jitter's tail, counted: the issue's target is the jitter's p99 (below)
        (f"late ticks (> 1 ms) / skipped deadlines ({hz})",
         f"{lp['late']} / {lp['skipped']}{seen('late')}", "", ""),
        (f"tick start jitter p50 / p99 / max ({hz}, {j['n']} ticks)",
         f"{_f(j['p50'])} / {_f(j['p99'])} / {_f(j['max'])} ms", "p99 < 1 ms",
         _verdict(j["p99"] is not None and j["p99"] < t["jitter_p99_ms"])),
        (f"command spread p50 / p99 / max ({hz}, {s['n']} ticks with ≥ 2 commands)",
         f"{_f(s['p50'])} / {_f(s['p99'])} / {_f(s['max'])} ms"
         + ("" if st is None else f"; {st['spread']['n']} over 1 ms, "
            f"{st['spread']['in_stalls']} of them in machine stalls"), "within 1 ms",
         _verdict(s["max"] is not None and s["max"] <= t["spread_max_ms"])),
        *_thread_rows(lp, "spread", "  where the loop's thread was in those ticks' writes",
                      st is not None),
        (f"last command issued after the deadline p50 / p99 / max ({hz}, {ia['n']} ticks)",
         f"{_f(ia['p50'])} / {_f(ia['p99'])} / {_f(ia['max'])} ms", "", ""),
        (f"planner step p50 / p99 / max ({hz}, {pj['n']} steps)",
         f"{_f(pj['p50'])} / {_f(pj['p99'])} / {_f(pj['max'])} ms",
         f"budget {lp['budget_ms']:g} ms", ""),
        *_thread_rows(lp, "slow_step", f"  planner steps past their budget ({hz}), where "
                      "the planner's thread was", st is not None),
        (f"tick work p50 / p99 / max ({hz}, the planner's wait included)",
         f"{_f(lp['work_ms']['p50'])} / {_f(lp['work_ms']['p99'])} / "
         f"{_f(lp['work_ms']['max'])} ms", "", ""),
    ]
    if st is not None:
        from scand.bench.witness import GAP_S, SLEEP_S

        w = figures["witness"]
        rows.append((f"machine stalls of over {(GAP_S - SLEEP_S) * 1e3:g} ms seen by the "
                     f"witness ({hz} part; "
                     f"{'SCHED_FIFO 90' if w['fifo'] else 'normal scheduling'}, CPUs "
                     f"{', '.join(map(str, w['cpus']))})",
                     f"{st['n']}, max {st['max_ms']:.1f} ms, {st['total_ms']:.0f} ms in all",
                     "", ""))
    parts = [lp] + ([figures["cpu_run"]] if "cpu_run" in figures else [])
    for part in parts:
        z, phz = part["zenoh_ms"], f"{part['rate_hz']:g} Hz"
        for key, label in (("received", "Zenoh put → daemon's subscriber callback"),
                           ("queued", "Zenoh put → in the bus's inbox"),
                           ("accepted", "Zenoh put → accepted into the cycle's path"),
                           ("wait_for_tick", "  of which: inbox → accepted by the loop")):
            v = z[key]
            target, verdict = "", ""
            if key == "accepted":
                target = "p50 < 1, p99 < 3 ms"
                verdict = _verdict(v["p50"] is not None and v["p50"] < t["zenoh_p50_ms"]
                                   and v["p99"] < t["zenoh_p99_ms"])
            rows.append((f"{label} p50 / p99 / max ({phz}, {v['n']} locations)",
                         f"{_f(v['p50'])} / {_f(v['p99'])} / {_f(v['max'])} ms", target,
                         verdict))
            if key == "accepted" and "accepted_stalls" in z:
                a = z["accepted_stalls"]
                c = a["clear_ms"]
                limit = f"{t['zenoh_p99_ms']:g} ms"
                rows.append((f"  the same, clear of machine stalls ({c['n']} locations; "
                             f"{a['in_stalls']} overlapped one)",
                             f"{_f(c['p50'])} / {_f(c['p99'])} / {_f(c['max'])} ms; "
                             f"{a['over']} over {limit}, {a['over_in_stalls']} of them in "
                             "machine stalls", "", ""))
    if "cpu_run" in figures:
        c = figures["cpu_run"]
        cpu = c["cpu"]
        rows.append((f"CPU at {c['rate_hz']:g} Hz over {cpu['wall_s']:.1f} s "
                     f"(user {cpu['user_s']:.2f} s, sys {cpu['sys_s']:.2f} s)",
                     f"{cpu['percent']:.1f} % of one core", "< 15 %",
                     _verdict(cpu["percent"] < t["cpu_percent"])))
        cj = c["jitter_ms"]
        rows.append((f"  same run ({c['rate_hz']:g} Hz): misses, late ticks, jitter p99, "
                     "spread max",
                     f"{c['misses']}, {c['late']}, {_f(cj['p99'])} ms, "
                     f"{_f(c['spread_ms']['max'])} ms", "", ""))
    return rows


def run(args: argparse.Namespace) -> int:
    from scand.ops.logging import configure_logging

    if args.ticks < 1:
        raise SystemExit("scand: --ticks must be ≥ 1")
    configure_logging("console", level="error")  # the table tells
    witness = None
    if args.witness:
        from scand.bench.witness import StallWitness

        witness = StallWitness()  # every CPU this process may use, before any pinning
        witness.start()
        if not witness.running:  # no affinity calls here: nothing to witness with
            witness = None
    cpu = None
    threads_cpu = -1
    if args.pin == "process":
        cpu = pin_to_one_core(args.cpu)
    elif args.pin == "threads" and hasattr(os, "sched_getaffinity"):
        threads_cpu = max(os.sched_getaffinity(0)) if args.cpu is None else args.cpu
    try:
        figures = measure(args.config, ticks=args.ticks, rate_hz=args.rate,
                          cpu_seconds=args.cpu_seconds, cpu_rate_hz=args.cpu_rate,
                          planner=args.planner, pattern=args.pattern,
                          generator_process=args.generator == "process",
                          random_phase=args.phase == "random", cpu=threads_cpu,
                          realtime_priority=args.realtime_priority,
                          wakeup_latency_us=args.wakeup_latency_us, witness=witness)
    finally:
        if witness is not None and witness.running:  # measure() failed before stopping it
            witness.stop()
    figures["cpu"] = cpu
    figures["pin"] = args.pin
    lp = figures["loop"]
    p = lp["planner"]
    if cpu is not None:
        where = f"the process pinned to CPU {cpu}"
    elif threads_cpu >= 0:
        where = f"the loop and planner threads pinned to CPU {threads_cpu}"
    else:
        where = "nothing pinned"
    where += f"; {lp['scheduling']}"
    print(f"scand bench loop — {figures['machine']}, {where}")
    print(f"planner {p['name']} (p = {p['lookahead']}, {p['accelerations']} accelerations, "
          f"budget {lp['budget_ms']:g} ms); pattern {lp['pattern']} with {lp['locations']} "
          f"locations, put at {lp['phase']} phases by the generator ({lp['generator']}); "
          f"{lp['ticks']} ticks measured from the path's start, "
          f"{lp['steps']} steps advanced, {lp['fallbacks']} fallbacks (of which "
          f"{lp['cut_off_ticks']} ticks cut off, {lp['cut_offs']}×); machine steal time "
          f"{_f(lp['cpu']['steal_s'], '.2f')} s over {lp['cpu']['wall_s']:.1f} s")
    if lp["generator"] == "process":
        print("the three simulators and the planner's thread run in this process (on one core "
              "when pinned), the generator in a child process free to use any core: the CPU "
              "figure counts the simulators, not the generator")
    else:
        print("the three simulators, the generator and its Zenoh session run in this process "
              "(the simulators and the generator on the loop's thread): the CPU figure is an "
              "upper bound for the daemon")
    rows = _rows(figures)
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    head = ("figure", "value", "target", "")
    print(f"{head[0]:<{widths[0]}}  {head[1]:<{widths[1]}}  {head[2]:<{widths[2]}}")
    for r in rows:
        print(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:<{widths[2]}}  {r[3]}".rstrip())
    for name, part in (("loop", lp), ("cpu run", figures.get("cpu_run"))):
        if part is not None and not part["complete"]:
            print(f"note: the {name} ended early ({part['ended'] or 'timed out'}) after "
                  f"{part['ticks']} ticks")
        for note in [] if part is None else part["notes"]:
            print(f"note ({name}): {note}")
    write_json(args.json, figures)
    return 0

