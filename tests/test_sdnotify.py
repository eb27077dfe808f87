"""systemd notifications: real ``AF_UNIX`` datagram sockets made by the test (a path in
``tmp_path`` and an abstract name), ``NOTIFY_SOCKET`` set with ``monkeypatch`` — no mock of
the socket layer.

A :class:`Listener` thread receives the datagrams as they come (a unix datagram socket queues
only ``net.unix.max_dgram_qlen`` of them, 10 by default) and stamps them with
``time.monotonic()``, so a test can say what arrived while the event loop was blocked. The
end-to-end test runs the real daemon (``run_daemon(sim=True)``) with ``tests/test_daemon.py``'s
helpers.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog
from test_daemon import Scan, done, hold_path, make_config, publish
from test_deadline import WAIT_S, Gate, MemoryBus, _hold_cell

from scand.daemon.cycle import Cycle
from scand.daemon.deadline import PlannerRunner
from scand.daemon.demo import start_pose
from scand.daemon.loop import Links, Loop, RealClock, VirtualClock
from scand.ops.sdnotify import Heartbeat, Notifier
from scand.patterns import generate

RECV_S = 2.0  # s, longest wait for one datagram


class Listener:
    """A bound ``AF_UNIX`` datagram socket, read by a thread into ``got`` as
    ``(monotonic s, text)``; ``address`` is what ``NOTIFY_SOCKET`` says."""

    def __init__(self, address: str, bind_to: str) -> None:
        self.address = address
        self.got: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(bind_to)
        self._sock.settimeout(0.02)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="notify-listener", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                continue
            with self._cond:
                self.got.append((time.monotonic(), data.decode("utf-8")))
                self._cond.notify_all()

    def wait_for(self, n: int, timeout: float = RECV_S) -> list[str]:
        """The first ``n`` datagrams' texts (fails after ``timeout`` s)."""
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.got) >= n, timeout), self.texts()
            return [text for _, text in self.got[:n]]

    def texts(self) -> list[str]:
        with self._cond:
            return [text for _, text in self.got]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(WAIT_S)
        self._sock.close()


@pytest.fixture(params=["path", "abstract"])
def listener(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Listener]:
    """A notify socket the test owns: a file in ``tmp_path``, or an abstract ``@name``."""
    if request.param == "path":
        path = str(tmp_path / "notify.sock")
        made = Listener(path, path)
    else:
        name = f"scand-test-{os.getpid()}-{uuid.uuid4().hex}"
        made = Listener(f"@{name}", f"\0{name}")
    try:
        yield made
    finally:
        made.close()


@pytest.fixture
def env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """No systemd variables from the test's own environment."""
    for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def _notifier(env: pytest.MonkeyPatch, listener: Listener, watchdog_usec: int | None = None,
              watchdog_pid: int | None = None) -> Notifier:
    env.setenv("NOTIFY_SOCKET", listener.address)
    if watchdog_usec is not None:
        env.setenv("WATCHDOG_USEC", str(watchdog_usec))
    if watchdog_pid is not None:
        env.setenv("WATCHDOG_PID", str(watchdog_pid))
    return Notifier.from_env()


# ------------------------------------------------------------------------ the notifier


@pytest.mark.usefixtures("no_leaks")
def test_ready_status_watchdog_stopping_arrive(env: pytest.MonkeyPatch,
                                               listener: Listener) -> None:
    with _notifier(env, listener, watchdog_usec=2_000_000) as notifier:
        assert notifier.enabled
        assert notifier.watchdog_timeout_s == 2.0
        assert notifier.watchdog_interval_s == 1.0  # half: the usual ping period
        assert notifier.ready("running: planner x, Δt 40 ms")
        assert notifier.status("path p seq 3/9")
        assert notifier.watchdog()
        assert notifier.stopping()
        assert notifier.notify(STATUS="two\nlines", EXTEND_TIMEOUT_USEC=5_000_000, X_OK=True)
        assert notifier.ready()
    assert listener.wait_for(6) == [
        "READY=1\nSTATUS=running: planner x, Δt 40 ms",
        "STATUS=path p seq 3/9",
        "WATCHDOG=1",
        "STOPPING=1",
        "STATUS=two lines\nEXTEND_TIMEOUT_USEC=5000000\nX_OK=1",
        "READY=1",
    ]
    assert (notifier.sent, notifier.errors) == (6, 0)


@pytest.mark.usefixtures("no_leaks")
def test_watchdog_pid_of_another_process_disables_the_watchdog(env: pytest.MonkeyPatch,
                                                               listener: Listener) -> None:
    with _notifier(env, listener, watchdog_usec=1_000_000, watchdog_pid=os.getpid()) as ours:
        assert ours.watchdog_interval_s == 0.5
    with _notifier(env, listener, watchdog_usec=1_000_000,
                   watchdog_pid=os.getppid()) as theirs:
        assert theirs.enabled  # notifications still go out
        assert theirs.watchdog_timeout_s is None
        assert theirs.watchdog_interval_s is None
        assert not theirs.watchdog()
        assert theirs.status("marker")
    assert listener.wait_for(1) == ["STATUS=marker"]  # the WATCHDOG=1 never went out
    env.setenv("WATCHDOG_PID", "not-a-pid")
    assert Notifier.from_env().watchdog_interval_s is None
    env.setenv("WATCHDOG_PID", str(os.getpid()))
    env.setenv("WATCHDOG_USEC", "soon")
    assert Notifier.from_env().watchdog_interval_s is None
    env.setenv("WATCHDOG_USEC", "0")
    assert Notifier.from_env().watchdog_interval_s is None


@pytest.mark.usefixtures("no_leaks")
def test_without_notify_socket_everything_is_a_no_op(env: pytest.MonkeyPatch) -> None:
    env.setenv("WATCHDOG_USEC", "2000000")  # a watchdog without a socket is no watchdog
    with Notifier.from_env() as notifier:
        assert not notifier.enabled
        assert notifier.watchdog_interval_s is None
        assert not notifier.ready("x")
        assert not notifier.status("x")
        assert not notifier.watchdog()
        assert not notifier.stopping()
        assert not notifier.notify(READY=1)
        assert (notifier.sent, notifier.errors) == (0, 0)
        assert notifier._sock is None  # no socket was ever opened
    env.setenv("NOTIFY_SOCKET", "")
    assert not Notifier.from_env().enabled


@pytest.mark.usefixtures("no_leaks")
def test_a_send_error_is_counted_and_logged_once_never_raised(env: pytest.MonkeyPatch,
                                                              tmp_path: Path) -> None:
    env.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens.sock"))
    with structlog.testing.capture_logs() as logs, Notifier.from_env() as notifier:
        assert not notifier.ready()
        assert not notifier.status("x")
        assert (notifier.sent, notifier.errors) == (0, 2)
    warnings = [e for e in logs if e["log_level"] == "warning"]
    assert len(warnings) == 1
    assert "FileNotFoundError" in warnings[0]["error"]
    for bad in ("relative/notify.sock", "@"):  # neither a path nor @name
        with Notifier(bad) as notifier:
            assert notifier.enabled
            assert not notifier.ready()
            assert notifier.errors == 1


@pytest.mark.usefixtures("no_leaks")
def test_the_listener_going_away_mid_run_is_a_counted_error(env: pytest.MonkeyPatch,
                                                            tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    listener = Listener(str(path), str(path))
    try:
        notifier = _notifier(env, listener, watchdog_usec=1_000_000)
        assert notifier.watchdog()
        assert listener.wait_for(1) == ["WATCHDOG=1"]
    finally:
        listener.close()
    path.unlink()
    with notifier:
        assert not notifier.watchdog()  # ECONNREFUSED / ENOENT: counted
        assert (notifier.sent, notifier.errors) == (1, 1)


def test_field_names_must_be_upper_case_names() -> None:
    with Notifier("/nonexistent/notify.sock") as notifier, pytest.raises(ValueError,
                                                                         match="upper-case"):
        notifier.notify(ready=1)


# ------------------------------------------------------------------------ the heartbeat


@pytest.mark.usefixtures("no_leaks")
def test_heartbeat_throttles_pings_and_withholds_them_after_a_late_tick(
        env: pytest.MonkeyPatch, listener: Listener) -> None:
    dt = 0.01
    statuses = iter(["a", "a", "b"])
    with _notifier(env, listener, watchdog_usec=400_000) as notifier:  # ping every 0.1 s
        beat = Heartbeat(notifier, period_s=dt, status=lambda: next(statuses))
        assert beat.ping_every_s == pytest.approx(0.1)
        beat.tick(0.0, 0.0)  # ping, status "a"
        beat.tick(0.05, 0.0)  # nothing due
        beat.tick(0.10, 0.6 * dt)  # due, but late: withheld
        beat.tick(0.11, 0.0)  # on time: ping
        beat.tick(1.0, 0.0)  # ping; status due, still "a": not sent
        beat.stopping()
        beat.stopping()  # once
        beat.tick(2.0, 0.0)  # ping; status "b", said while stopping
    texts = listener.wait_for(7)
    assert texts == ["WATCHDOG=1", "STATUS=a", "WATCHDOG=1", "WATCHDOG=1",
                     "STOPPING=1\nSTATUS=stopping: bringing the table to rest",
                     "WATCHDOG=1", "STATUS=stopping; b"]
    assert (beat.pings, beat.withheld) == (4, 1)


@pytest.mark.usefixtures("no_leaks")
async def test_the_loop_withholds_the_ping_after_skipped_deadlines_and_says_stopping(
        env: pytest.MonkeyPatch, listener: Listener) -> None:
    dt = 0.05
    cell = _hold_cell(dt)
    clock = VirtualClock(0.0)
    runner = PlannerRunner(Gate(), 0.2)
    with _notifier(env, listener, watchdog_usec=200_000) as notifier:  # ping every 50 ms
        beat = Heartbeat(notifier, period_s=dt)
        loop = Loop(Cycle(cell, "gate"), runner, MemoryBus(), Links(), clock=clock,
                    heartbeat=beat)
        stop = asyncio.Event()
        try:
            assert await loop.tick(0.0, stop) == pytest.approx(dt)  # on time: ping
            clock.t = dt + 2.5 * dt  # the process stalled for 2.5 ticks
            due = await loop.tick(dt, stop)  # skips two deadlines: no ping
            assert due == pytest.approx(4 * dt)
            assert loop.stats.skipped == 2
            assert listener.wait_for(1) == ["WATCHDOG=1"]
            await clock.wait_until(due)
            stop.set()
            await loop.tick(due, stop)  # on time: the stop is seen, then the ping
        finally:
            await loop._shutdown()
            assert runner.close(WAIT_S)
    assert listener.wait_for(3) == [
        "WATCHDOG=1", "STOPPING=1\nSTATUS=stopping: bringing the table to rest", "WATCHDOG=1"]
    assert (beat.pings, beat.withheld) == (2, 1)


@pytest.mark.usefixtures("no_leaks")
async def test_a_blocked_event_loop_stops_the_pings_in_real_time(
        env: pytest.MonkeyPatch, listener: Listener) -> None:
    dt = 0.02
    stall_s = 0.3
    cell = _hold_cell(dt)
    runner = PlannerRunner(Gate(), 0.2)
    stalls: list[tuple[float, float]] = []

    def stall() -> None:  # what a hung tick or a blocking call does to the loop
        t0 = time.monotonic()
        time.sleep(stall_s)
        stalls.append((t0, time.monotonic()))

    with _notifier(env, listener, watchdog_usec=160_000) as notifier:  # ping every 40 ms
        beat = Heartbeat(notifier, period_s=dt)
        loop = Loop(Cycle(cell, "gate"), runner, MemoryBus(), Links(), clock=RealClock(),
                    heartbeat=beat)
        stop = asyncio.Event()
        aio = asyncio.get_running_loop()
        aio.call_later(0.3, stall)
        aio.call_later(1.0, stop.set)
        try:
            await asyncio.wait_for(loop.run(stop), WAIT_S)
        finally:
            assert runner.close(WAIT_S)
    pings = [t for t, text in listener.got if text == "WATCHDOG=1"]
    [(t0, t1)] = stalls
    # silent while the loop was blocked (a ping sent just before the stall may be stamped
    # just after its start: the listener thread needs the GIL to stamp it)
    assert [t - t0 for t in pings if t0 + 0.05 < t < t1] == []
    assert any(t < t0 for t in pings)
    assert any(t > t1 for t in pings)  # and pinging again once it ticked on time
    assert max(b - a for a, b in itertools.pairwise(pings)) >= stall_s
    assert beat.withheld >= 1  # the tick that ran late after the stall did not ping
    assert loop.stats.skipped >= int(stall_s / dt) - 2


# ------------------------------------------------------------------------ the daemon


@pytest.mark.usefixtures("no_leaked_tasks")
async def test_the_daemon_says_ready_then_pings_then_stopping(env: pytest.MonkeyPatch,
                                                              listener: Listener) -> None:
    env.setenv("NOTIFY_SOCKET", listener.address)
    env.setenv("WATCHDOG_USEC", "2000000")
    env.setenv("WATCHDOG_PID", str(os.getpid()))
    config = make_config()
    scan = Scan(config, stop_when=done)
    summary = await scan.run(lambda g: publish(g, hold_path("notified", scan.cell.dt, 10)),
                             robot_q0_rad=start_pose(scan.cell, generate("hold", steps=1,
                                                                         yaw=40.0)))
    assert summary.path_done
    texts = listener.texts()
    first = [next(i for i, t in enumerate(texts) if field in t.split("\n"))
             for field in ("READY=1", "WATCHDOG=1", "STOPPING=1")]
    assert first == sorted(first), texts  # READY=1, then WATCHDOG=1, then STOPPING=1
    assert first[0] == 0, texts  # nothing before READY=1
    assert texts[0].startswith("READY=1\nSTATUS=running: planner ray_shooting"), texts
    assert sum("READY=1" in t for t in texts) == 1
    assert sum("STOPPING=1" in t for t in texts) == 1
    statuses = [t for t in texts if t.startswith("STATUS=")]
    assert all("misses" in t and "fallbacks" in t for t in statuses), statuses
