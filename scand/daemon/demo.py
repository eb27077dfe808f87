"""The demo behind ``scand run --sim``: the daemon, three simulators and a scan-path generator.

:func:`run_demo` starts :func:`~scand.daemon.daemon.run_daemon` with the three device
simulators, and beside it a :class:`ScanGenerator`: a second, real Zenoh session on loopback
that publishes a built-in scan pattern (:func:`scand.patterns.builtin_paths`) to
``{prefix}/toolpath`` — JSON, one location per Δt, a few locations ahead of the daemon, after
waiting for the daemon's subscriber to match. While it runs, one terminal line is rewritten in
place (tick, seq, θ, planner, fallbacks, misses; plain lines once a second when stdout is not
a terminal). When the path is done (or cut) the daemon is stopped; a summary is printed
(locations measured / not measured, delays, fallbacks, misses, max |ω|, max |α|, jitter p99,
CPU) and a picture of the run's path over its configuration map is written
(:func:`scand.pictures.map_figure` with the commanded θ, ω, α as a
:class:`~scand.pictures.PlanTrace`).

The simulated arm starts where the first location is reached (as a robot program would put
it before a scan), so the first location is measured too.

The demo passes (:attr:`DemoResult.completed`) when the path is done and every location was
either measured or reported not measured.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO, TypeVar

import msgspec
import numpy as np
import zenoh

from scand.cell import Cell
from scand.config import Config, ZenohConfig
from scand.daemon.daemon import DaemonSummary, Running, run_daemon
from scand.daemon.zenoh_config import build_zenoh_config
from scand.planning.interface import Planner, TableState
from scand.toolpath import Location, encode_location

__all__ = [
    "DEFAULT_PATTERN",
    "DEFAULT_STEPS",
    "DemoResult",
    "RunTrace",
    "ScanGenerator",
    "client_zenoh_config",
    "demo_config",
    "run_demo",
    "start_pose",
]

T = TypeVar("T")

DEFAULT_PATTERN = "cylindrical"
DEFAULT_STEPS = 200
DEFAULT_PICTURE = "scand-run.png"
LEAD = 3  # locations the generator publishes ahead of the daemon's schedule
_MATCH_TIMEOUT_S = 10.0  # s, longest wait for the daemon's subscriber
_REFRESH_S = 0.1  # s, progress line refresh on a terminal
_PLAIN_EVERY_S = 1.0  # s, progress line interval when not a terminal


def demo_config(config: Config, *, rate_hz: float | None = None,
                planner: str | None = None) -> Config:
    """``config`` with Δt = 1/``rate_hz`` and ``daemon.planner`` = ``planner`` when given."""
    cell, daemon = config.cell, config.daemon
    if rate_hz is not None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"--rate must be a positive number of Hz, got {rate_hz:g}")
        cell = msgspec.structs.replace(cell, dt=1.0 / rate_hz)
    if planner is not None:
        daemon = msgspec.structs.replace(daemon, planner=planner)
    return msgspec.structs.replace(config, cell=cell, daemon=daemon)


def client_zenoh_config(zcfg: ZenohConfig) -> ZenohConfig:
    """A peer that connects to where the daemon listens (and where it connects), listening
    nowhere itself, scouting off."""
    endpoints = tuple(dict.fromkeys((*zcfg.listen, *zcfg.connect)))
    return msgspec.structs.replace(zcfg, mode="peer", listen=(), connect=endpoints,
                                   multicast_scouting=False, gossip_scouting=False)


def start_pose(cell: Cell, poses: np.ndarray, theta0: float = 0.0) -> list[float] | None:
    """The joints (rad) that reach location 0 where the table will be for it (the table at
    ``theta0`` rad, or the angle it turns to first), or None where none does."""
    from scand.maps import MapCache
    from scand.planning.fallback import initial_move

    maps = MapCache(cell, poses[:1])
    state, _ = initial_move(cell, maps, TableState(theta0, 0.0))
    value = maps.value_at(state.theta, 0)
    return None if not value.valid or value.q is None else [float(v) for v in value.q]


def _matching(pub: zenoh.Publisher) -> bool:
    """Whether some subscriber matches ``pub`` now (``matching_status`` is an object with a
    ``matching`` flag in zenoh-python 1.x, whatever its type stubs say)."""
    status: Any = pub.matching_status
    return bool(getattr(status, "matching", status))


async def _in_thread(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a thread of its own, ended before this returns (no pool left over)."""
    with ThreadPoolExecutor(1, thread_name_prefix="scand-demo-zenoh") as pool:
        return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)


class ScanGenerator:
    """A scan-path generator: its own Zenoh session publishing ``locations`` to
    ``{prefix}/toolpath``, one every ``dt`` s, ``lead`` locations ahead, JSON encoded."""

    def __init__(self, zcfg: ZenohConfig, prefix: str, locations: Sequence[Location],
                 dt: float, *, lead: int = LEAD) -> None:
        self.zcfg = zcfg
        self.key = f"{prefix}/toolpath"
        self.locations = list(locations)
        self.dt = dt  # s
        self.lead = lead
        self.published = 0  # locations put so far
        self._session: zenoh.Session | None = None
        self._pub: zenoh.Publisher | None = None

    @property
    def session(self) -> zenoh.Session | None:
        """The generator's Zenoh session while open (to subscribe to state and events)."""
        return self._session

    async def open(self) -> None:
        """Open the session (in a worker thread: ``zenoh.open`` blocks) and the publisher."""
        config = build_zenoh_config(self.zcfg)
        self._session = await _in_thread(zenoh.open, config)
        self._pub = self._session.declare_publisher(
            self.key, encoding=zenoh.Encoding.APPLICATION_JSON)

    async def wait_matching(self, timeout_s: float = _MATCH_TIMEOUT_S) -> None:
        """Wait until the daemon's subscriber matches (a put before that reaches nobody)."""
        assert self._pub is not None
        try:
            async with asyncio.timeout(timeout_s):
                while not _matching(self._pub):
                    await asyncio.sleep(0.01)
        except TimeoutError:
            raise TimeoutError(f"no subscriber of {self.key} matched within {timeout_s:g} s "
                               f"(connecting to {', '.join(self.zcfg.connect)})") from None

    async def run(self) -> None:
        """Publish every location on an absolute schedule: location i at ``t0 + (i − lead)·dt``."""
        assert self._pub is not None
        t0 = time.perf_counter()
        for i, loc in enumerate(self.locations):
            delay = t0 + (i - self.lead) * self.dt - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            self._pub.put(encode_location(loc))
            self.published += 1

    async def close(self) -> None:
        """Undeclare the publisher and close the session. Idempotent."""
        pub, self._pub = self._pub, None
        session, self._session = self._session, None
        if pub is not None:
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        if session is not None:
            await _in_thread(session.close)


@dataclass
class RunTrace:
    """The state records and events of a run, and what they add up to (interface units)."""

    records: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)

    def add(self, kind: str, payload: dict[str, Any]) -> None:
        """``on_publish`` of :func:`run_daemon`."""
        (self.records if kind == "state" else self.events).append(payload)

    def kinds(self) -> list[str]:
        """The event kinds, in order."""
        return [str(e.get("kind")) for e in self.events]

    def arrivals(self) -> list[dict[str, Any]]:
        """The record of the tick each step was reached at, in step order (the last path)."""
        out: list[dict[str, Any]] = []
        last = -1
        for r in self.records:
            step = r.get("step", -1)
            if step == 0 and last != 0:
                out = []  # a (new) path: its step 0
            if step is not None and step >= 0 and step != last:
                out.append(r)
            last = step
        return out

    def trace(self, cell: Cell, reachable: np.ndarray, label: str) -> Any:
        """The run's path as a :class:`~scand.pictures.PlanTrace`, one entry per step: θ
        and ω when the step was measured, α from it to the next (0 before a delayed step and
        after the last), the delay the cycle reported before it."""
        from scand.pictures import PlanTrace

        arr = self.arrivals()
        n = len(arr)
        ticks = np.array([r["tick"] for r in arr], dtype=float)
        alpha = np.array([r["alpha"] for r in arr], dtype=float)
        if n:
            alpha[-1] = 0.0
            alpha[:-1][np.diff(ticks) > 1.0] = 0.0
        delays: dict[int, float] = {}
        for e in self.events:
            if e.get("kind") == "delay" and isinstance(e.get("seq"), int):
                delays[e["seq"]] = float(e.get("delay_s", 0.0))  # the last path's win
        return PlanTrace(
            theta=np.array([r["theta"] for r in arr], dtype=float),
            omega=np.array([r["omega"] for r in arr], dtype=float),
            alpha=alpha, delay=np.array([delays.get(k, 0.0) for k in range(n)]),
            reachable=reachable[:n],
            omega_max=math.degrees(cell.omega_max), alpha_max=math.degrees(cell.alpha_max),
            dt=cell.dt, label=label,
        )


@dataclass
class DemoResult:
    """What a demo run did."""

    summary: DaemonSummary
    trace: RunTrace
    locations: int  # locations in the path
    published: int  # locations the generator put
    completed: bool  # path done, every location measured or reported not measured
    picture: Path | None  # where the picture went (None: not written)
    timed_out: bool = False

    def exit_code(self) -> int:
        """0 when the scan completed, else 1."""
        return 0 if self.completed else 1


class _Progress:
    """The one-line live progress display."""

    def __init__(self, out: TextIO) -> None:
        self.out = out
        isatty = getattr(out, "isatty", None)
        self.tty = bool(callable(isatty) and isatty())
        self.fallbacks = 0
        self.misses = 0
        self._last = -math.inf
        self._shown = False

    def record(self, r: dict[str, Any]) -> None:
        self.fallbacks += bool(r.get("fallback"))
        self.misses += bool(r.get("missed"))
        now = time.monotonic()
        if now - self._last < (_REFRESH_S if self.tty else _PLAIN_EVERY_S):
            return
        self._last = now
        seq = "-" if r.get("seq") is None else str(r["seq"])
        line = (f"tick {r['tick']:6d}  seq {seq:>5}  θ {r['theta']:9.2f}°  "
                f"{r['planner']:<12}  fallbacks {self.fallbacks:4d}  misses {self.misses:4d}")
        if self.tty:
            self.out.write("\r" + line + "\x1b[K")
            self._shown = True
        else:
            self.out.write(line + "\n")
        self.out.flush()

    def end(self) -> None:
        if self._shown:
            self.out.write("\n")
            self.out.flush()


async def drive(daemon_run: Any, generator: ScanGenerator, ready: asyncio.Event,
                stop: asyncio.Event, timeout_s: float, *, name: str) -> tuple[DaemonSummary, bool]:
    """Run the daemon coroutine ``daemon_run`` with ``generator`` publishing its path once
    ``ready`` is set, and a watchdog that sets ``stop`` after ``timeout_s`` (s).

    Returns ``(summary, timed_out)``. Every task is cancelled and the generator closed on the
    way out; a failure of the generator stops the daemon and is raised.
    """
    timed_out = False

    async def feed() -> None:
        await ready.wait()
        await generator.open()
        await generator.wait_matching()
        await generator.run()

    async def watchdog() -> None:
        nonlocal timed_out
        await asyncio.sleep(timeout_s)
        timed_out = True
        stop.set()

    daemon = asyncio.create_task(daemon_run, name=f"{name}-daemon")
    feeder = asyncio.create_task(feed(), name=f"{name}-generator")
    helpers = [feeder, asyncio.create_task(watchdog(), name=f"{name}-watchdog")]
    try:
        # until the daemon ends (the generator may publish on until it is told to stop, or
        # finish before the daemon does), or the generator fails first
        done, _ = await asyncio.wait([daemon, feeder], return_when=asyncio.FIRST_COMPLETED)
        if daemon not in done and feeder.exception() is not None:
            stop.set()  # the generator failed: stop the daemon, raise below
        summary = await daemon
    finally:
        stop.set()
        for task in helpers:
            task.cancel()
        await asyncio.gather(*helpers, return_exceptions=True)
        if not daemon.done():
            daemon.cancel()
            await asyncio.gather(daemon, return_exceptions=True)
        await generator.close()
    if feeder.done() and not feeder.cancelled() and feeder.exception() is not None:
        raise feeder.exception()  # type: ignore[misc]
    return summary, timed_out


async def run_demo(config: Config, *, pattern: str = DEFAULT_PATTERN, steps: int = DEFAULT_STEPS,
                   picture: str | os.PathLike[str] | None = DEFAULT_PICTURE,
                   out: TextIO | None = None, planner: Planner | None = None,
                   timeout_s: float | None = None,
                   stop: asyncio.Event | None = None) -> DemoResult:
    """Run the demo (see the module docstring) with ``config`` (its Δt, planner and Zenoh
    endpoints; the links are simulators whatever it says) on built-in ``pattern`` with
    ``steps`` locations. ``picture``: where to write the picture (None: nowhere). ``out``:
    where progress and the summary go (default stdout). ``planner``: a planner object
    instead of ``config.daemon.planner``. ``timeout_s``: give up after that long (default:
    three times the path's duration plus 10 s). ``stop``: set it to end the run early (the
    scan then counts as not completed)."""
    from scand.maps import MapCache
    from scand.patterns import builtin_paths, to_locations

    out = out if out is not None else sys.stdout
    cell = Cell.from_config(config.cell)
    paths = builtin_paths(cell.dt, steps)
    if pattern not in paths:
        raise ValueError(f"unknown pattern {pattern!r}; choose from {', '.join(paths)}")
    poses = paths[pattern]
    locations = to_locations(poses, path_id=f"demo-{pattern}", dt=cell.dt)
    if timeout_s is None:
        timeout_s = 3.0 * len(locations) * cell.dt + 10.0
    generator = ScanGenerator(client_zenoh_config(config.zenoh), config.key_prefix, locations,
                              cell.dt)
    trace = RunTrace()
    progress = _Progress(out)
    stop = stop if stop is not None else asyncio.Event()
    ready = asyncio.Event()

    def on_publish(kind: str, payload: dict[str, Any]) -> None:
        trace.add(kind, payload)
        if kind == "state":
            progress.record(payload)
        elif payload.get("kind") in ("path_done", "path_cut"):
            stop.set()

    def on_ready(_running: Running) -> None:
        ready.set()

    daemon_run = run_daemon(config, sim=True, stop_event=stop, planner=planner,
                            robot_q0_rad=start_pose(cell, poses), on_publish=on_publish,
                            on_ready=on_ready)
    try:
        summary, timed_out = await drive(daemon_run, generator, ready, stop, timeout_s,
                                         name="scand-demo")
    finally:
        progress.end()

    n = len(locations)
    completed = (summary.path_done and summary.measured + summary.not_measured == n
                 and not timed_out)
    written = None
    if picture is not None and trace.arrivals():
        maps = MapCache(cell, poses)
        values, valid = maps.grayscale(), maps.binary()
        written = _write_picture(picture, cell, values, valid, trace, pattern, summary.planner)
    result = DemoResult(summary, trace, n, generator.published, completed, written,
                        timed_out)
    _print_summary(out, result, cell)
    return result


def _write_picture(path: str | os.PathLike[str], cell: Cell, values: np.ndarray,
                   valid: np.ndarray, trace: RunTrace, pattern: str, planner: str) -> Path:
    from scand.pictures import map_figure, save_figure

    plan = trace.trace(cell, np.asarray(valid.any(axis=0), dtype=bool), f"{planner} (live run)")
    n = len(plan)
    fig = map_figure(values[:, :n], valid=valid[:, :n], plan=plan,
                     title=f"scand run --sim: {pattern}, {planner}, Δt = {cell.dt:g} s")
    return save_figure(fig, path, close=True)


def _print_summary(out: TextIO, result: DemoResult, cell: Cell) -> None:
    s = result.summary
    loop = s.loop
    kinds = result.trace.kinds()
    delays = [e for e in result.trace.events if e.get("kind") == "delay"]
    delay_s = sum(float(e.get("delay_s", 0.0)) for e in delays)
    jitter = loop.get("jitter_p99_ms")
    lines = [
        f"scan {'completed' if result.completed else 'NOT completed'}: "
        f"{s.measured} of {result.locations} locations measured, {s.not_measured} not measured"
        + (f", probe counted {s.probe_count}" if s.probe_count is not None else ""),
        f"  delays {len(delays)} ({delay_s:.2f} s), fallbacks {loop['fallbacks']}, "
        f"misses {loop['misses']}, partial answers {s.partial_answers}, planner cut off "
        f"{s.cut_offs}×, late ticks {loop['late']}, "
        f"skipped {loop['skipped']}",
        f"  max |ω| {loop['max_omega_deg_s']:.2f} deg/s (limit "
        f"{math.degrees(cell.omega_max):g}), max |α| {loop['max_alpha_deg_s2']:.2f} deg/s² "
        f"(limit {math.degrees(cell.alpha_max):g})",
        f"  {loop['ticks']} ticks at {1.0 / cell.dt:g} Hz, start jitter p99 "
        + ("-" if jitter is None else f"{jitter:.3f} ms")
        + f", max {loop['jitter_max_ms']:.3f} ms; CPU {s.cpu_percent:.0f}% of one core",
    ]
    if kinds.count("link_down"):
        lines.append(f"  link failures: {kinds.count('link_down')}")
    if result.timed_out:
        lines.append("  gave up: the scan did not end in time")
    if result.picture is not None:
        lines.append(f"  picture: {result.picture}")
    out.write("\n".join(lines) + "\n")
    out.flush()
