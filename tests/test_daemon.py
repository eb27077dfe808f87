"""The daemon end to end: real Zenoh sessions on loopback (free ports), real TCP to the robot
simulator, real ptys for the table and the probe simulators — no mock of any link.

Each test runs :func:`run_daemon` with a scan-path generator on its own Zenoh session
(:class:`~scand.daemon.demo.ScanGenerator`) and stops it when the path is done. An autouse
fixture fails a test that leaves an asyncio task or a thread behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, ClassVar

import msgspec
import pytest
import structlog
import zenoh
from test_realtime import has_pm_qos, needs_fifo, read_target_us

from scand.cell import Cell
from scand.config import Config, loads_config
from scand.daemon.daemon import DaemonSummary, Running, run_daemon
from scand.daemon.demo import RunTrace, ScanGenerator, client_zenoh_config, start_pose
from scand.daemon.zenoh_config import free_loopback_port as free_port
from scand.patterns import generate, to_locations
from scand.planning.fallback import rotate_out_of_range
from scand.planning.interface import StepContext, StepResult, TableState
from scand.toolpath import Location

pytestmark = pytest.mark.usefixtures("no_leaked_threads")

RATE_HZ = 25.0  # ticks per second in these tests
STEPS = 50  # locations of the test paths
WAIT_S = 20.0  # s, longest any run may take before the test fails

SPEC_FIELDS = {"tick", "t", "seq", "theta", "omega", "alpha", "theta_measured", "q",
               "q_measured", "planner", "fallback", "missed", "acks"}


def make_config(rate_hz: float = RATE_HZ) -> Config:
    """The default cell at ``rate_hz``, Zenoh on a free loopback port, simulated devices."""
    return loads_config(f"""
[cell]
dt = {1.0 / rate_hz!r}
[zenoh]
listen = ["tcp/127.0.0.1:{free_port()}"]
[daemon]
stall_timeout_s = 0.5
[devices.robot]
heartbeat_s = 0.1
timeout_s = 0.5
reconnect_max_s = 0.5
""", "test")


def hold_path(path_id: str, dt: float, steps: int = STEPS) -> list[Location]:
    """Eq. 12's pose turned by 40° about the table axis (reachable at θ = 0), held still."""
    return to_locations(generate("hold", steps=steps, yaw=40.0), path_id=path_id, dt=dt)


class Scan:
    """A daemon run with a generator session: collect records (in process and over Zenoh)."""

    def __init__(self, config: Config, *, stop_when: Callable[[RunTrace], bool]) -> None:
        self.config = config
        self.cell = Cell.from_config(config.cell)
        self.trace = RunTrace()
        self.stop = asyncio.Event()
        self.ready = asyncio.Event()
        self.running: Running | None = None
        self.stop_when = stop_when
        self.generator: ScanGenerator | None = None
        self.zenoh_states: list[dict[str, Any]] = []
        self.hooks: list[Callable[[str, dict[str, Any]], None]] = []

    def on_publish(self, kind: str, payload: dict[str, Any]) -> None:
        self.trace.add(kind, payload)
        for hook in self.hooks:
            hook(kind, payload)
        if self.stop_when(self.trace):
            self.stop.set()

    def on_ready(self, running: Running) -> None:
        self.running = running
        self.ready.set()

    async def run(self, feed: Callable[[ScanGenerator], Any], **kw: Any) -> DaemonSummary:
        prefix = self.config.key_prefix
        daemon = asyncio.create_task(run_daemon(
            self.config, sim=True, stop_event=self.stop, on_publish=self.on_publish,
            on_ready=self.on_ready, **kw))
        generator = ScanGenerator(client_zenoh_config(self.config.zenoh), prefix, [],
                                  self.cell.dt)
        self.generator = generator
        sub = None
        try:
            await asyncio.wait_for(self.ready.wait(), WAIT_S)
            await generator.open()
            assert generator.session is not None
            states = self.zenoh_states
            sub = generator.session.declare_subscriber(
                f"{prefix}/state", lambda s: states.append(msgspec.json.decode(
                    s.payload.to_bytes())))
            await generator.wait_matching()
            await asyncio.wait_for(feed(generator), WAIT_S)
            return await asyncio.wait_for(daemon, WAIT_S)
        finally:
            self.stop.set()
            if not daemon.done():
                await asyncio.wait_for(asyncio.gather(daemon, return_exceptions=True), WAIT_S)
            if sub is not None:
                sub.undeclare()
            await generator.close()


async def publish(generator: ScanGenerator, locations: list[Location]) -> None:
    generator.locations = locations
    generator.published = 0
    await generator.run()


def done(trace: RunTrace) -> bool:
    kinds = trace.kinds()
    return "path_done" in kinds or "path_cut" in kinds


def limits_ok(cell: Cell, records: list[dict[str, Any]]) -> None:
    w_max, a_max = math.degrees(cell.omega_max), math.degrees(cell.alpha_max)
    for r in records:
        assert abs(r["omega"]) <= w_max * (1 + 1e-9), r
        assert abs(r["alpha"]) <= a_max * (1 + 1e-6), r


# ------------------------------------------------------------------------ tests


async def test_a_whole_scan_end_to_end() -> None:
    config = make_config()
    scan = Scan(config, stop_when=done)
    path = hold_path("e2e", scan.cell.dt)
    summary = await scan.run(lambda g: publish(g, path),
                             robot_q0_rad=start_pose(scan.cell, generate("hold", steps=1,
                                                                         yaw=40.0)))
    kinds = scan.trace.kinds()
    assert "path_done" in kinds
    assert "path_cut" not in kinds
    assert "link_down" not in kinds
    assert summary.path_done
    problems = [e for e in scan.trace.events if e["kind"] in ("not_measured", "governor", "nak")]
    assert summary.measured == STEPS, (summary, problems)
    assert summary.not_measured == 0, (summary, problems)
    assert summary.probe_count == summary.measured  # the probe simulator counted each pulse
    assert summary.table_theta_deg is not None
    assert summary.last_theta_deg is not None
    assert abs(summary.table_theta_deg - summary.last_theta_deg) < 0.1  # deg, at rest there
    records = scan.trace.records
    assert [r["seq"] for r in records if r["seq"] is not None] == list(range(STEPS))
    assert all(r["acks"]["probe"] for r in records if r["seq"] is not None)
    assert all(r["acks"]["table"] for r in records[1:])
    targets = [r for r in records if r["acks"]["robot"] is not None]
    assert len(targets) >= STEPS
    assert all(r["acks"]["robot"] for r in targets)
    limits_ok(scan.cell, records)
    assert records[-1]["omega"] == 0.0
    # the same records went out on {prefix}/state
    got = scan.zenoh_states  # from when the subscriber matched (the daemon ticked before)
    assert got
    assert set(got[-1]) >= SPEC_FIELDS
    assert [r["tick"] for r in got] == [r["tick"] for r in records if r["tick"] >= got[0]["tick"]]
    assert got[0]["tick"] <= next(r["tick"] for r in records if r["seq"] == 0)
    by_tick = {r["tick"]: r for r in records}
    assert all(r == by_tick[r["tick"]] for r in got)  # JSON round-trips them exactly
    measured = [r for r in records if r["theta_measured"] is not None]
    assert len(measured) >= len(records) - 2
    assert max(abs(r["theta"] - r["theta_measured"]) for r in measured) < 1.0  # deg


class Sluggish:
    """rotate_oor that takes three ticks' worth of time on every fifth step."""

    name: ClassVar[str] = "sluggish"
    description: ClassVar[str] = "a slow test planner"

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.calls = 0
        self.release = threading.Event()

    def reset(self, state: TableState) -> None:
        pass

    def step(self, ctx: StepContext) -> StepResult:
        self.calls += 1
        if self.calls % 5 == 0:
            self.release.wait(3 * self.dt)
        return rotate_out_of_range(ctx)


async def test_deadline_misses_fall_back_within_limits() -> None:
    config = make_config()
    scan = Scan(config, stop_when=done)
    planner = Sluggish(scan.cell.dt)
    path = hold_path("slow", scan.cell.dt)
    try:
        summary = await scan.run(lambda g: publish(g, path), planner=planner,
                                 robot_q0_rad=start_pose(scan.cell,
                                                         generate("hold", steps=1, yaw=40.0)))
    finally:
        planner.release.set()
    records = scan.trace.records
    missed = [r for r in records if r["missed"]]
    assert missed
    assert all(r["fallback"] for r in missed)
    assert summary.loop["misses"] == len(missed)
    assert summary.late_answers >= 1
    assert sum(r["fallback"] for r in records) == summary.loop["fallbacks"]
    assert all(r["planner"] == "sluggish" for r in records)
    limits_ok(scan.cell, records)
    assert summary.path_done
    assert summary.measured + summary.not_measured == STEPS


@needs_fifo
async def test_the_loop_and_planner_threads_run_real_time_while_the_daemon_runs() -> None:
    cpu = max(os.sched_getaffinity(0))
    config = make_config()
    config = msgspec.structs.replace(config, daemon=msgspec.structs.replace(
        config.daemon, realtime_priority=12, cpu=cpu, wakeup_latency_us=-1))
    scan = Scan(config, stop_when=done)
    seen: dict[str, Any] = {}
    worker_tid: list[int] = []
    base_on_ready = scan.on_ready

    def on_ready(running: Running) -> None:
        base_on_ready(running)
        tid = running.runner.thread_id
        assert tid is not None
        worker_tid.append(tid)
        seen["loop"] = (os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK,
                        os.sched_getparam(0).sched_priority, os.sched_getaffinity(0))
        seen["planner"] = (os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK,
                           os.sched_getparam(tid).sched_priority, os.sched_getaffinity(tid))
        pair = {threading.get_native_id(), tid}
        tids = map(int, os.listdir("/proc/self/task"))
        seen["others"] = {t: os.sched_getaffinity(t) for t in tids if t not in pair}

    scan.on_ready = on_ready  # type: ignore[method-assign]
    allowed = os.sched_getaffinity(0)
    path = hold_path("rt", scan.cell.dt)
    summary = await scan.run(lambda g: publish(g, path),
                             robot_q0_rad=start_pose(scan.cell,
                                                     generate("hold", steps=1, yaw=40.0)))
    assert summary.path_done
    assert seen["loop"] == (os.SCHED_FIFO, 12, {cpu})
    assert seen["planner"] == (os.SCHED_FIFO, 11, {cpu})
    started = next(e for e in scan.trace.events if e.get("kind") == "started")
    others = seen["others"]
    assert others  # Zenoh's threads at least
    if len(allowed) > 1:  # every other thread was moved off the pair's CPU
        assert all(cpu not in cpus and cpus <= allowed for cpus in others.values()), others
        moved = ", other threads off CPU {cpu}"
    else:
        moved = ""
    assert started["scheduling"] == (f"loop SCHED_FIFO 12 on CPU {cpu}, planner SCHED_FIFO 11 "
                                     f"on CPU {cpu}" + moved.format(cpu=cpu))
    # the test's thread (the daemon's loop) is given back as it was, and so are the others
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert os.sched_getaffinity(0) == allowed
    for t in others:
        with contextlib.suppress(ProcessLookupError):  # ended since
            assert os.sched_getaffinity(t) == allowed


@has_pm_qos
async def test_the_cpu_wakeup_latency_is_held_while_the_daemon_runs() -> None:
    config = make_config()
    config = msgspec.structs.replace(config, daemon=msgspec.structs.replace(
        config.daemon, wakeup_latency_us=0))
    scan = Scan(config, stop_when=done)
    before = read_target_us()
    during: list[int] = []
    base_on_ready = scan.on_ready

    def on_ready(running: Running) -> None:
        base_on_ready(running)
        during.append(read_target_us())

    scan.on_ready = on_ready  # type: ignore[method-assign]
    path = hold_path("wakeup", scan.cell.dt)
    summary = await scan.run(lambda g: publish(g, path),
                             robot_q0_rad=start_pose(scan.cell,
                                                     generate("hold", steps=1, yaw=40.0)))
    assert summary.path_done
    assert during == [0]  # held from the start of the loop …
    started = next(e for e in scan.trace.events if e.get("kind") == "started")
    assert started["scheduling"].endswith(", CPU wake-up latency ≤ 0 µs")
    assert read_target_us() == before  # … and given back when the daemon returns


async def test_robot_link_dropped_mid_scan_cuts_the_path_and_goes_on() -> None:
    config = make_config()
    scan = Scan(config, stop_when=lambda t: "path_done" in t.kinds())
    dt = scan.cell.dt
    dropped: list[int] = []

    def drop(kind: str, payload: dict[str, Any]) -> None:
        if kind == "state" and payload["seq"] == 15 and not dropped:
            assert scan.running is not None
            assert scan.running.robot_sim is not None
            scan.running.robot_sim.drop_connections()
            dropped.append(payload["tick"])

    scan.hooks.append(drop)

    async def feed(generator: ScanGenerator) -> None:
        await publish(generator, hold_path("first", dt, 40))
        while "link_up" not in scan.trace.kinds():
            await asyncio.sleep(0.01)
        await publish(generator, hold_path("second", dt, 20))  # the daemon goes on

    summary = await scan.run(feed, robot_q0_rad=start_pose(scan.cell,
                                                           generate("hold", steps=1, yaw=40.0)))
    events = scan.trace.events
    kinds = scan.trace.kinds()
    down = kinds.index("link_down")
    assert events[down]["link"] == "robot"
    assert events[down]["reason"]
    assert kinds.index("path_cut") > down
    assert kinds.index("link_up") > down
    cut = events[kinds.index("path_cut")]
    assert "robot link down" in cut["reason"]
    # after the cut: the table brakes to rest within α_max, the arm gets no target, no pulse
    records = scan.trace.records
    cut_tick = cut["tick"]
    start_second = next(e["tick"] for e in events if e["kind"] == "path_start"
                        and e.get("path") == "second")
    between = [r for r in records if cut_tick < r["tick"] < start_second]
    assert between
    assert between[-1]["omega"] == 0.0
    assert all(r["seq"] is None for r in between)
    limits_ok(scan.cell, records)
    # the second path ran in full on the reconnected link
    assert summary.path_done
    assert kinds.count("path_done") == 1
    second = [r for r in records if r["tick"] >= start_second and r["seq"] is not None]
    assert [r["seq"] for r in second] == list(range(20))
    assert all(r["acks"]["robot"] for r in second)


async def test_a_silent_table_is_a_link_failure_until_it_answers_again() -> None:
    config = make_config()

    def found_and_on(t: Any) -> bool:  # the table found again, and 3 ticks run since
        found = [e["tick"] for e in t.events if e["kind"] == "table_found"]
        return bool(found) and bool(t.records) and t.records[-1]["tick"] >= found[0] + 3

    scan = Scan(config, stop_when=found_and_on)
    silenced: list[int] = []

    def silence(kind: str, payload: dict[str, Any]) -> None:
        if kind == "state" and payload["seq"] == 10 and not silenced:
            assert scan.running is not None
            sim = scan.running.table_sim
            assert sim is not None
            sim.set_silent(True)
            asyncio.get_running_loop().call_later(0.5, sim.set_silent, False)
            silenced.append(payload["tick"])

    scan.hooks.append(silence)
    await scan.run(lambda g: publish(g, hold_path("quiet", scan.cell.dt, 30)),
                   robot_q0_rad=start_pose(scan.cell, generate("hold", steps=1, yaw=40.0)))
    events = scan.trace.events
    kinds = scan.trace.kinds()
    down = events[kinds.index("link_down")]
    assert down["link"] == "table"
    assert "no reply" in down["reason"]
    cut = events[kinds.index("path_cut")]
    assert "table link down" in cut["reason"]
    up = events[kinds.index("link_up")]
    assert up["link"] == "table"
    assert kinds.index("link_down") < kinds.index("path_cut") < kinds.index("link_up")
    records = scan.trace.records
    quiet = [r["acks"]["table"] for r in records if down["tick"] - 5 < r["tick"] < up["tick"]]
    assert quiet.count(False) >= 5  # 0.5 s of silence at 25 Hz: ticks without an answer
    # the table lane read where the table is before its next setpoint, and said so
    found = events[kinds.index("table_found")]
    assert found["tick"] >= up["tick"]
    after = [r["acks"]["table"] for r in records if r["tick"] > found["tick"]]
    assert len(after) >= 3
    assert all(after)
    limits_ok(scan.cell, records)


async def test_plan_queryable_plans_with_registered_planners_only() -> None:
    config = make_config()
    scan = Scan(config, stop_when=lambda t: False)
    dt = scan.cell.dt
    replies: dict[str, Any] = {}

    async def query(generator: ScanGenerator) -> None:
        session = generator.session
        assert session is not None
        path = [msgspec.to_builtins(loc) for loc in hold_path("q", dt, 12)]
        for planner in ("rotate_oor", "nosuch", "os.system"):
            payload = msgspec.json.encode({"planner": planner, "toolpath": path})
            with ThreadPoolExecutor(1) as pool:  # Session.get blocks
                got = await asyncio.get_running_loop().run_in_executor(pool, lambda p=payload: list(
                    session.get(f"{config.key_prefix}/plan", payload=p, timeout=10.0,
                                encoding=zenoh.Encoding.APPLICATION_JSON)))
            assert len(got) == 1
            reply = got[0]
            replies[planner] = (msgspec.json.decode(reply.ok.payload.to_bytes()) if reply.ok
                                else msgspec.json.decode(reply.err.payload.to_bytes()))
        scan.stop.set()

    await scan.run(query)
    plan = replies["rotate_oor"]
    assert plan["format"] == "scand.plan/1"
    assert plan["planner"] == "rotate_oor"
    assert [s["k"] for s in plan["steps"]] == list(range(12))
    assert replies["nosuch"]["error"] == "refused"
    assert "nosuch" in replies["nosuch"]["reason"]
    assert replies["os.system"]["error"] == "bad_request"  # not even a plugin name


@pytest.fixture
def _structlog_reset() -> Iterator[None]:
    yield
    structlog.reset_defaults()  # the command configured logging for the whole process


@pytest.mark.usefixtures("_structlog_reset")
def test_scand_run_sim_demo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from scand.cli import main

    cfg = tmp_path / "scand.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    picture = tmp_path / "run.png"
    code = main(["run", "--sim", "--config", str(cfg), "--pattern", "hold", "--steps", "30",
                 "--rate", "40", "--picture", str(picture)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "scan completed: 30 of 30 locations measured" in out
    assert "jitter p99" in out
    assert "max |ω|" in out
    assert picture.stat().st_size > 10_000


def test_scand_run_daemon_stops_on_sigterm(tmp_path: Path) -> None:
    cfg = tmp_path / "scand.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')  # drivers: sim
    log = tmp_path / "stderr.log"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "scand.cli", "run", "--config", str(cfg)],
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + WAIT_S
        while '"event":"started"' not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(WAIT_S) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = [msgspec.json.decode(line) for line in log.read_text().splitlines() if line]
    events = [line["event"] for line in lines]  # JSON lines: stderr is not a terminal
    assert events.index("started") < events.index("stopped") < events.index("zenoh bus closed")


@pytest.mark.usefixtures("_structlog_reset")
def test_logging_json_lines_and_console() -> None:
    import io

    from scand.ops.logging import configure_logging, msgspec_dumps

    assert msgspec_dumps({"a": 1.5}, default=str, sort_keys=True) == '{"a":1.5}'
    out = io.StringIO()
    assert configure_logging("auto", stream=out) == "json"  # not a terminal
    structlog.get_logger("scand.test").warning("hello", x=0.1, where=Path("/p"))
    line = msgspec.json.decode(out.getvalue())
    assert line["event"] == "hello"
    assert line["level"] == "warning"
    assert line["logger"] == "scand.test"
    assert line["x"] == 0.1
    assert line["where"] == "/p"
    assert line["timestamp"].endswith("Z")
    out = io.StringIO()
    assert configure_logging("console", stream=out, level="warning") == "console"
    structlog.get_logger("scand.test").info("hidden")
    structlog.get_logger("scand.test").error("shown", k=2)
    text = out.getvalue()
    assert "hidden" not in text
    assert "shown" in text
    assert "k=2" in text


def test_scand_run_rejects_sim_options_without_sim(capsys: pytest.CaptureFixture[str]) -> None:
    from scand.cli import main

    assert main(["run", "--pattern", "hold"]) == 2
    assert "--pattern needs --sim" in capsys.readouterr().err

