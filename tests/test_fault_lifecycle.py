"""The daemon's life cycle as systemd drives it: the real ``scand run --config FILE`` process,
stopped by SIGTERM or SIGINT mid-scan, killed by SIGKILL and started again, and refused a bad
config — no mock of any link, of the bus or of the notify socket.

The devices live in the test process, outside the daemon: the table and probe simulators on
raw pseudo-terminals and the robot simulator on loopback TCP, named in a test-made config as
the "real" devices (``driver = "serial"`` / ``"tcp"``), so that the table's angle, the arm's
joints and the probe's count survive the daemon's death as real controllers' would. The test
is the scan-path generator and the observer: a Zenoh session on loopback that publishes the
toolpath and records the state records and the events. ``NOTIFY_SOCKET`` names a unix
datagram socket the test binds, and ``WATCHDOG_USEC`` is the unit's, so the daemon talks
sd_notify as under systemd.

Every wait is on a condition (a record, an event, a datagram, an exit) with a timeout.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from test_sdnotify import Listener

from scand.cell import Cell
from scand.commands.common import EXIT_CONFIG
from scand.config import Config, loads_config
from scand.daemon.demo import ScanGenerator, client_zenoh_config, start_pose
from scand.daemon.zenoh_config import free_loopback_port as free_port
from scand.links.sim.probe import ProbeSimulator
from scand.links.sim.robot import RobotSimulator
from scand.links.sim.table import TableSimulator
from scand.patterns import builtin_paths, to_locations
from scand.toolpath import Location

pytestmark = pytest.mark.fault

REPO = Path(__file__).resolve().parents[1]
RATE_HZ = 25.0  # ticks per second of these daemons
DT = 1.0 / RATE_HZ  # s
TURN_STEPS = 600  # locations of the whole cylindrical scan: once around in 24 s, 15 deg/s
STEPS = 120  # locations published of it (4.8 s at 25 Hz: the path is cut before its end)
WAIT_S = 20.0  # s, longest any one wait may take before the test fails
COUNT_DEG = 360.0 / 2**20  # deg, one count of the table simulator's encoder
ENCODER_TOL_DEG = 1e-6  # deg, float rounding of the encoder angle on its way through

# --------------------------------------------------------------------------- helpers


async def until(cond: Callable[[], Any], what: str, timeout_s: float = WAIT_S,
                check: Callable[[], None] | None = None) -> Any:
    """Poll ``cond`` every 10 ms until it is truthy (its value); fail naming ``what`` after
    ``timeout_s``. ``check`` runs at every poll (to fail early, e.g. on a dead process)."""
    deadline = time.monotonic() + timeout_s
    while not (value := cond()):
        if check is not None:
            check()
        assert time.monotonic() < deadline, f"timed out after {timeout_s:g} s waiting for {what}"
        await asyncio.sleep(0.01)
    return value


class Devices:
    """The cell's three controllers, simulated in the test process: they outlive a daemon."""

    def __init__(self, cell: Cell, poses: np.ndarray) -> None:
        self.cell = cell
        # The table starts at 0, where location 0 is out of reach: the path starts with the
        # table turning to it (a delay, the arm waiting on location 0, where a robot program
        # put it before the scan).
        self.table = TableSimulator(40.0, 30.0)
        self.probe = ProbeSimulator()
        self.robot = RobotSimulator(cell.arm, q0=start_pose(cell, poses), watchdog_s=1.0)
        self.table_url = ""
        self.probe_url = ""
        self.robot_port = 0

    async def start(self) -> None:
        """Serve the table and probe on ptys and the robot on a loopback port."""
        self.table_url = self.table.open_pty()
        self.probe_url = self.probe.open_pty()
        self.robot_port = await self.robot.start()

    async def close(self) -> None:
        """Stop serving all three."""
        await self.robot.stop()
        await self.table.aclose()
        await self.probe.aclose()

    def table_now(self) -> tuple[float, float]:
        """The table's encoder angle (deg) and speed (deg/s) now."""
        self.table.model.advance(time.monotonic())
        return self.table.encoder_deg(), math.degrees(self.table.model.omega_rad_s)


def daemon_config_text(devices: Devices, zenoh_port: int) -> str:
    """The daemon's config: Zenoh on a free loopback port, the test's devices as its own.
    The serial replies may take 1 s: the simulators are served by the test process, which a
    loaded 2-core machine may not schedule within the default 0.2 s."""
    return f"""
[cell]
dt = {DT!r}
[zenoh]
listen = ["tcp/127.0.0.1:{zenoh_port}"]
[daemon]
planner = "ray_shooting"
log_format = "json"
[devices.robot]
driver = "tcp"
host = "127.0.0.1"
port = {devices.robot_port}
heartbeat_s = 0.1
timeout_s = 0.5
reconnect_max_s = 0.5
[devices.table]
driver = "serial"
url = "{devices.table_url}"
timeout_s = 1.0
[devices.probe]
driver = "serial"
url = "{devices.probe_url}"
timeout_s = 1.0
"""


class Daemon:
    """One ``scand run --config FILE`` process, its stderr (JSON log lines) in a file, with
    ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` as systemd sets them."""

    def __init__(self, config_path: Path, log_path: Path, notify: str | None) -> None:
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        if notify is not None:
            env.update(NOTIFY_SOCKET=notify, WATCHDOG_USEC="2000000")
        self.log_path = log_path
        with log_path.open("w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "scand.cli", "run", "--config", str(config_path)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=env,
                cwd=REPO)

    def log(self) -> list[dict[str, Any]]:
        """The JSON log lines written so far (a line being written is left out)."""
        lines = []
        for line in self.log_path.read_text().splitlines():
            try:
                lines.append(msgspec.json.decode(line))
            except msgspec.DecodeError:
                continue
        return lines

    def logged(self, event: str) -> dict[str, Any] | None:
        """The first log line of ``event``, or None."""
        return next((line for line in self.log() if line.get("event") == event), None)

    def alive(self) -> None:
        """Fail, with the log, when the process has ended."""
        assert self.proc.poll() is None, self.log_path.read_text()

    async def exit_code(self) -> int:
        """Wait for the process to end; its exit code (negative: the signal that ended it)."""
        await until(lambda: self.proc.poll() is not None, "the daemon's exit")
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL, if still running, and reap."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(WAIT_S)


class Observer:
    """The generator and observer: a Zenoh session connected to the daemon, recording its state
    records and events (as they arrive, from Zenoh's threads) and publishing a toolpath."""

    def __init__(self, config: Config) -> None:
        self.prefix = config.key_prefix
        # The whole path at once (a generator replaying a planned scan): the planner sees its
        # whole lookahead from the start, and the table turns smoothly through the scan.
        self.generator = ScanGenerator(client_zenoh_config(config.zenoh), self.prefix, [], DT,
                                       lead=STEPS)
        self.records: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self._subs: list[Any] = []

    async def open(self) -> None:
        """Open the session, subscribe, and wait until the daemon's toolpath subscriber
        matches."""
        await self.generator.open()
        session = self.generator.session
        assert session is not None
        for key, into in (("state", self.records), ("events", self.events)):
            self._subs.append(session.declare_subscriber(
                f"{self.prefix}/{key}",
                lambda s, into=into: into.append(msgspec.json.decode(s.payload.to_bytes()))))
        await self.generator.wait_matching(WAIT_S)

    def event(self, kind: str, **match: Any) -> dict[str, Any] | None:
        """The first event of ``kind`` whose fields equal ``match``, or None."""
        return next((e for e in list(self.events) if e.get("kind") == kind
                     and all(e.get(k) == v for k, v in match.items())), None)

    async def publish(self, locations: list[Location]) -> asyncio.Task[None]:
        """Start publishing ``locations`` on the generator's schedule (a task)."""
        self.generator.locations = locations
        self.generator.published = 0
        return asyncio.create_task(self.generator.run(), name="generator")

    async def close(self) -> None:
        """Undeclare the subscribers and close the session; idempotent."""
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        await self.generator.close()


class Rig:
    """Everything a life-cycle test runs: the devices, the config file, the scan path, the
    notify socket; :meth:`start` starts a daemon and an observer on them."""

    def __init__(self, tmp_path: Path, devices: Devices, poses: np.ndarray,
                 notify: Listener) -> None:
        self.tmp_path = tmp_path
        self.devices = devices
        self.poses = poses
        self.notify = notify
        self.config_path = tmp_path / "scand.toml"
        text = daemon_config_text(devices, free_port())
        self.config_path.write_text(text)
        self.config = loads_config(text, str(self.config_path))
        self.daemons: list[Daemon] = []
        self.observers: list[Observer] = []

    async def start(self) -> tuple[Daemon, Observer]:
        """A new daemon process, up (READY=1 sent), with an observer connected to it."""
        n = len(self.daemons)
        ready_before = sum(t.startswith("READY=1") for t in self.notify.texts())
        daemon = Daemon(self.config_path, self.tmp_path / f"scand-{n}.log", self.notify.address)
        self.daemons.append(daemon)
        await until(lambda: sum(t.startswith("READY=1") for t in self.notify.texts())
                    > ready_before, f"READY=1 from daemon {n}", check=daemon.alive)
        observer = Observer(self.config)
        self.observers.append(observer)
        await observer.open()
        # A few records in: the observer's subscriptions match too.
        await until(lambda: len(observer.records) >= 3, "state records", check=daemon.alive)
        return daemon, observer

    async def close(self) -> None:
        """Close every observer and kill every daemon still running."""
        for observer in self.observers:
            await observer.close()
        for daemon in self.daemons:
            daemon.kill()

    def path(self, path_id: str, first: int = 0, count: int = STEPS) -> list[Location]:
        """Locations ``first … first + count − 1`` of the scan path, renumbered from seq 0."""
        return to_locations(self.poses[first:first + count], path_id=path_id, dt=DT)


@pytest.fixture
def notify() -> Iterator[Listener]:
    """The notify socket the daemons send to (an abstract name: no path-length limit)."""
    name = f"scand-lifecycle-{os.getpid()}-{uuid.uuid4().hex}"
    listener = Listener(f"@{name}", f"\0{name}")
    try:
        yield listener
    finally:
        listener.close()


@pytest.fixture
async def rig(tmp_path: Path, notify: Listener) -> AsyncIterator[Rig]:
    """The devices serving, the config written; everything closed at the end."""
    cell = Cell.from_config(loads_config(f"[cell]\ndt = {DT!r}\n").cell)
    poses = builtin_paths(DT, TURN_STEPS)["cylindrical"]
    devices = Devices(cell, poses)
    await devices.start()
    made = Rig(tmp_path, devices, poses, notify)
    try:
        yield made
    finally:
        await made.close()
        await devices.close()


def turning(observer: Observer, path_id: str, omega: float = 8.0) -> dict[str, Any] | None:
    """The latest record while path ``path_id`` runs with the table turning faster than
    ``omega`` deg/s (the path's first move reaches 17.5 deg/s)."""
    start = observer.event("path_start", path=path_id)
    if start is None or not observer.records:
        return None
    last = observer.records[-1]
    return last if last["tick"] > start["tick"] and abs(last["omega"]) > omega else None


def measured(observer: Observer, min_seq: int) -> dict[str, Any] | None:
    """The latest record once location ``min_seq`` or a later one was measured."""
    if not observer.records:
        return None
    last = observer.records[-1]
    return last if last["seq"] is not None and last["seq"] >= min_seq else None


def braking_checks(config: Config, records: list[dict[str, Any]], cut_tick: int) -> None:
    """From the cut on, the table brakes to rest within α_max, at once and without a pause."""
    a_max = config.cell.alpha_max
    w_max = config.cell.omega_max
    ticks = [r["tick"] for r in records]
    assert ticks == sorted(set(ticks)), "records lost or out of order"
    for r in records:
        assert abs(r["omega"]) <= w_max * (1 + 1e-9), r
        assert abs(r["alpha"]) <= a_max * (1 + 1e-6), r
    for a, b in itertools.pairwise(records):
        assert b["tick"] == a["tick"] + 1, (a, b)  # every tick's record came
        assert abs(b["omega"] - a["omega"]) <= a_max * DT * (1 + 1e-6), (a, b)
    braking = [r for r in records if r["tick"] >= cut_tick]
    assert braking, records[-3:]
    omega_cut = abs(braking[0]["omega"])
    assert braking[-1]["omega"] == 0.0, braking[-3:]
    speeds = [abs(r["omega"]) for r in braking]
    assert speeds == sorted(speeds, reverse=True), speeds  # never speeds up again
    assert all(r["seq"] is None for r in braking[1:])  # no location measured while braking
    # at α_max, not slower: rest within ⌈|ω| / (α_max Δt)⌉ ticks (one more for rounding)
    assert len(braking) - 1 <= math.ceil(omega_cut / (a_max * DT)) + 1, speeds


# ------------------------------------------------------------------ SIGTERM and SIGINT


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
async def test_a_stop_signal_mid_scan_brakes_to_rest_says_stopping_and_exits_0(
        rig: Rig, sig: signal.Signals) -> None:
    daemon, observer = await rig.start()
    generator = await observer.publish(rig.path("scan"))
    try:
        at_signal = await until(lambda: turning(observer, "scan"),
                                "the table turning while the path runs", check=daemon.alive)
        daemon.proc.send_signal(sig)
        assert await daemon.exit_code() == 0, daemon.log_path.read_text()
    finally:
        generator.cancel()
        await asyncio.gather(generator, return_exceptions=True)
    await until(lambda: observer.event("stopped"), "the stopped event")

    # sd_notify: READY first, watchdog pings while it ran, STOPPING=1 once, before the end
    texts = rig.notify.texts()
    assert texts[0].startswith("READY=1"), texts
    assert "WATCHDOG=1" in texts
    stopping = [i for i, t in enumerate(texts) if t.split("\n")[0] == "STOPPING=1"]
    assert len(stopping) == 1, texts
    assert stopping[0] > texts.index("WATCHDOG=1")

    # the path was cut mid-scan, then the table braked to rest within α_max
    cut = observer.event("path_cut")
    assert cut is not None, [(e["kind"], e.get("path"), e["reason"]) for e in observer.events]
    assert "scand is stopping" in cut["reason"]
    assert cut["tick"] >= at_signal["tick"]
    braking_checks(rig.config, observer.records, cut["tick"])
    last = observer.records[-1]
    kinds = [e["kind"] for e in observer.events]
    assert kinds.index("path_cut") < kinds.index("stopped")
    assert "path_done" not in kinds
    # the stop is logged, the arm was told to hold, the table controller came to rest there
    log = [line["event"] for line in daemon.log()]
    assert log.index("started") < log.index("stopped") < log.index("zenoh bus closed")
    assert rig.devices.robot.holding
    theta, _ = await until(lambda: (now := rig.devices.table_now())[1] == 0.0 and now,
                           "the table controller at rest", timeout_s=2.0)
    # Where the last record put it, to the drive's lag. A loop that stalled (deadlines
    # skipped on a loaded machine) let the drive run on its last feed-forward meanwhile.
    late = [e for e in observer.events if e["kind"] == "late"]
    tolerance = 5.0 if any(e.get("skipped") for e in late) else 0.5  # deg
    assert abs(theta - last["theta"]) < tolerance, (theta, last, late)


# ------------------------------------------------------------- SIGKILL and a restart


async def test_sigkill_and_restart_start_from_the_table_found_and_report_the_cut_path(
        rig: Rig) -> None:
    devices = rig.devices
    # 1. A scan, killed mid-scan (location 15 measured): nothing is braked, closed or said.
    first, observer = await rig.start()
    generator = await observer.publish(rig.path("scan"))
    try:
        await until(lambda: measured(observer, 15), "location 15 measured", check=first.alive)
        first.proc.kill()
        assert await first.exit_code() == -signal.SIGKILL
    finally:
        generator.cancel()
        await asyncio.gather(generator, return_exceptions=True)
    assert observer.event("path_cut") is None  # no chance to say anything
    assert first.logged("stopped") is None
    assert not any(t.startswith("STOPPING=1") for t in rig.notify.texts())
    await observer.close()
    measured_count, measured_last = devices.probe.count, devices.probe.last_seq
    assert measured_last >= 15

    # 2. What the devices do on their own: the table's watchdog stops it within its 1 s and
    # systemd restarts scand RestartSec=2 s later, so the restart comes after that trip.
    await until(lambda: devices.table_now() and devices.table.model.watchdog_tripped,
                "the table controller's watchdog", timeout_s=3.0)

    # 3. The restart: it reads the table where it is, starts at rest, reports the cut path.
    second, observer = await rig.start()
    started = second.logged("started")
    assert started is not None
    theta_found = started["theta_found"]
    table_deg, table_omega = devices.table_now()
    # It waited for the table to come to rest before READY, and holds it there since: the
    # drive only corrects the encoder's rounding (below a count) around the angle found.
    assert abs(table_omega) < 0.01
    assert abs(theta_found - table_deg) <= 2 * COUNT_DEG
    assert started["unclean_stop"] is True
    assert "WATCHDOG" in started["table_flags"]
    assert (started["probe_count"], started["probe_last_seq"]) == (measured_count,
                                                                   measured_last)
    reason = started["reason"]
    assert f"table found at {theta_found:.3f} deg" in reason
    assert "without a clean stop" in reason
    assert f"the last at seq {measured_last}" in reason
    warning = second.logged("previous run ended without a clean stop")
    assert warning is not None
    assert warning["level"] == "warning"
    # from rest, at the angle found, while no path runs
    assert all(r["omega"] == 0.0 and abs(r["theta"] - theta_found) <= ENCODER_TOL_DEG
               for r in observer.records), observer.records[:3]
    assert all(abs(r["theta_measured"] - theta_found) <= COUNT_DEG + ENCODER_TOL_DEG
               for r in observer.records if r["theta_measured"] is not None)

    # 4. The generator resumes after the last location measured: the first path_start is
    # followed by the report again (a generator that subscribed after the start hears it).
    resume = rig.path("scan-resumed", measured_last + 1, 30)
    generator = await observer.publish(resume)
    try:
        done = await until(lambda: observer.event("path_done") or observer.event("path_cut"),
                           "the resumed path's end", check=second.alive)
    finally:
        generator.cancel()
        await asyncio.gather(generator, return_exceptions=True)
    assert done["kind"] == "path_done", observer.events
    kinds = [e["kind"] for e in observer.events]
    assert kinds.index("path_start") + 1 == kinds.index("previous_run"), kinds
    previous = observer.event("previous_run")
    assert previous is not None
    assert previous["path"] == "scan-resumed"
    assert previous["unclean_stop"] is True
    assert previous["probe_last_seq"] == measured_last
    assert previous["theta_found"] == theta_found
    assert kinds.count("previous_run") == 1
    start_tick = observer.event("path_start")["tick"]  # type: ignore[index]
    ran = [r for r in observer.records if r["tick"] >= start_tick]
    a_max = rig.config.cell.alpha_max
    assert all(abs(r["alpha"]) <= a_max * (1 + 1e-6) for r in ran)
    assert abs(ran[0]["theta"] - theta_found) <= ENCODER_TOL_DEG  # planned from there

    # 5. A clean stop (SIGTERM), then a start that finds nothing wrong.
    second.proc.send_signal(signal.SIGTERM)
    assert await second.exit_code() == 0, second.log_path.read_text()
    await observer.close()
    third, observer = await rig.start()
    started = third.logged("started")
    assert started is not None
    assert started["unclean_stop"] is False
    assert "WATCHDOG" not in started["table_flags"]
    assert "without a clean stop" not in started["reason"]
    assert third.logged("previous run ended without a clean stop") is None
    third.proc.send_signal(signal.SIGTERM)
    assert await third.exit_code() == 0, third.log_path.read_text()


# ------------------------------------------------------------------ a config with errors


CONFIG_ERRORS = {
    "wrong type": ('[cell]\ndt = "fast"\n', "cell.dt", "expected float, got str"),
    "unknown key": ("[cell]\ntabel = 1\n", "cell.tabel", "did you mean 'table'?"),
    "out of range": ("[daemon]\ndeadline_fraction = 1.5\n", "daemon.deadline_fraction",
                     "must lie in (0, 1)"),
    "unparsable TOML": ("[cell\ndt = 0.1\n", "toml", "syntax error"),
    "missing file": (None, "file", "No such file"),
    "unknown ACL rule": (
        '[[zenoh.access_control.subjects]]\nid = "anyone"\n'
        '[[zenoh.access_control.policies]]\nrules = ["nosuch"]\nsubjects = ["anyone"]\n',
        "zenoh.access_control.policies[0].rules[0]", "no rule has the id 'nosuch'"),
    "key expression Zenoh refuses": (
        '[[zenoh.access_control.rules]]\nid = "r"\npermission = "deny"\nmessages = ["put"]\n'
        'key_exprs = ["scand/*x"]\n',
        "zenoh.access_control.rules[0].key_exprs[0]", "Zenoh refused the key expression"),
    "missing TLS file": (
        '[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\n[zenoh.tls]\ncert = "no.pem"\n'
        'key = "no.key"\n', "zenoh.tls.cert", "no such file"),
}


@pytest.mark.parametrize("case", list(CONFIG_ERRORS))
def test_a_config_error_is_one_line_naming_the_key_and_exit_78(tmp_path: Path,
                                                               case: str) -> None:
    text, key, reason = CONFIG_ERRORS[case]
    path = tmp_path / "scand.toml"
    if text is not None:
        path.write_text(text)
    result = subprocess.run(
        [sys.executable, "-m", "scand.cli", "run", "--config", str(path)],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=WAIT_S, cwd=REPO,
        env={k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"})
    assert result.returncode == EXIT_CONFIG, (result.returncode, result.stderr)
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"scand: {path}: {key}: "), lines
    assert reason in lines[0], lines
    assert result.stdout == ""
