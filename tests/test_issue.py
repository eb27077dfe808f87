"""The loop's issue of one tick's three commands, over the real links and simulators.

A tick's commands are checked and encoded first and then written back to back, probe, table,
robot, within the one plain call that issues them: no other callback of the event loop (a
reply, a Zenoh sample, another task) can run between the writes. No mocks: the links talk to
their simulators over a pty (table, probe) and loopback TCP (robot).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from linkutil import wait_until
from looputil import Fallback, MemoryBus

from scand.cell import default_cell
from scand.config import ProbeLinkConfig, RobotLinkConfig, TableLinkConfig
from scand.daemon.cycle import Commands, Cycle
from scand.daemon.deadline import PlannerRunner
from scand.daemon.loop import ISSUE_ORDER, Links, Loop, RealClock
from scand.links.probe import SerialProbeLink, open_probe_link
from scand.links.robot import TcpRobotLink, open_robot_link
from scand.links.sim.probe import ProbeSimulator
from scand.links.sim.robot import RobotSimulator
from scand.links.sim.table import TableSimulator
from scand.links.table import SerialTableLink, open_table_link

pytestmark = pytest.mark.usefixtures("no_leaks")  # conftest.py

CELL = default_cell()
Q_HOME = np.zeros(6)  # rad, inside every joint's limits


@dataclass
class Cell:
    loop: Loop
    table: SerialTableLink
    probe: SerialProbeLink
    robot: TcpRobotLink
    robot_sim: RobotSimulator
    table_sim: TableSimulator
    probe_sim: ProbeSimulator


@pytest.fixture
async def cell() -> AsyncIterator[Cell]:
    table, table_sim = await open_table_link(TableLinkConfig(driver="sim"))
    probe, probe_sim = await open_probe_link(ProbeLinkConfig(driver="sim"))
    robot, robot_sim = await open_robot_link(RobotLinkConfig(driver="sim"), CELL.arm)
    assert table_sim is not None
    assert probe_sim is not None
    assert robot_sim is not None
    runner = PlannerRunner(Fallback(), None)
    loop = Loop(Cycle(CELL, "fallback"), runner, MemoryBus(), Links(table, robot, probe),
                clock=RealClock())
    try:
        await probe.arm("p1", 10)
        yield Cell(loop, table, probe, robot, robot_sim, table_sim, probe_sim)
    finally:
        assert runner.close(5.0)
        await robot.close()
        await robot_sim.stop()
        table.close()
        table_sim.close()
        probe.close()
        probe_sim.close()


def _pend(loop: Loop, tick: int, q: np.ndarray | None = Q_HOME) -> None:
    loop._pending = (Commands(tick, math.radians(10.0), math.radians(2.0), 0.0, q, tick), {})


def _last_out(link: Any) -> Any:
    return [f for f in link.recorder.frames() if f.direction == "out"][-1]


async def test_the_three_commands_are_written_in_the_call_that_issues_them(cell: Cell) -> None:
    frames_before = (cell.table.stats.frames_out, cell.probe.stats.frames_out)
    _pend(cell.loop, 3)
    issue = cell.loop._issue(due=0.0)
    assert issue is not None
    # nothing awaited yet: every command is already in its link's OS buffer
    assert cell.table.stats.frames_out == frames_before[0] + 1
    assert cell.probe.stats.frames_out == frames_before[1] + 1
    assert cell.probe.sent == 1
    assert b'"target"' in _last_out(cell.robot).data
    writes = [_last_out(getattr(cell, name)).t_s for name in ISSUE_ORDER]
    assert writes == sorted(writes)  # probe, table, robot
    stamps = [issue.sent[name].issued_s for name in ISSUE_ORDER]  # type: ignore[union-attr]
    assert None not in stamps
    assert stamps == sorted(stamps)
    assert len(issue.tasks) == 2  # the serial links' answers; the robot's ack comes by itself
    await asyncio.gather(*issue.tasks)
    assert issue.sent["table"].ok  # type: ignore[union-attr]
    assert issue.sent["probe"].ok  # type: ignore[union-attr]
    assert issue.theta_measured is not None  # the encoder read after the setpoint
    assert cell.probe_sim.fired == [(3, 3)]
    await wait_until(lambda: cell.robot.ack_for(3) is not None, "the robot's ack of tick 3")
    ack = cell.robot.ack_for(3)
    assert ack is not None
    assert ack.ok


async def test_a_command_that_cannot_go_fails_alone_and_the_others_go(cell: Cell) -> None:
    q_beyond = Q_HOME.copy()
    q_beyond[1] = CELL.arm.limits[1, 1] + 0.1  # J2 past its upper limit
    _pend(cell.loop, 4, q_beyond)
    issue = cell.loop._issue(due=0.0)
    assert issue is not None
    robot = issue.sent["robot"]
    assert robot is not None
    assert robot.ok is False
    assert robot.issued_s is None
    assert "J2" in str(robot.error)
    assert cell.loop.stats.failures["robot"] == 1
    assert all(issue.sent[name].issued_s is not None  # type: ignore[union-attr]
               for name in ("probe", "table"))
    await asyncio.gather(*issue.tasks)
    assert issue.sent["table"].ok  # type: ignore[union-attr]
    assert cell.probe_sim.fired == [(4, 4)]


async def test_a_busy_link_is_skipped_and_the_others_go(cell: Cell) -> None:
    _pend(cell.loop, 5)
    first = cell.loop._issue(due=0.0)
    assert first is not None
    _pend(cell.loop, 6)  # the next tick's, before the table and probe answered
    second = cell.loop._issue(due=0.01)
    assert second is not None
    for name in ("table", "probe"):
        sent = second.sent[name]
        assert sent is not None
        assert (sent.ok, sent.error) == (False, "busy with an earlier command")
        assert cell.loop.stats.busy[name] == 1
    robot = second.sent["robot"]
    assert robot is not None
    assert robot.issued_s is not None  # the robot's lane was free
    await asyncio.gather(*first.tasks)
    assert cell.probe_sim.fired == [(5, 5)]


async def test_a_command_that_finds_its_link_taken_goes_when_the_link_is_free(cell: Cell) -> None:
    """A request outside the lanes (a reopen's first request) holds the table's turn: this
    tick's setpoint is not written in the issue (no spread counts it) but when the turn
    comes, and it is answered."""
    reading = asyncio.ensure_future(cell.table.encoder())
    await asyncio.sleep(0)  # its request is written: the turn is taken
    frames = cell.table.stats.frames_out
    _pend(cell.loop, 7)
    issue = cell.loop._issue(due=0.0)
    assert issue is not None
    table = issue.sent["table"]
    assert table is not None
    assert table.issued_s is None
    assert cell.table.stats.frames_out == frames  # not yet
    assert issue.sent["probe"].issued_s is not None  # type: ignore[union-attr]
    await reading
    await asyncio.gather(*issue.tasks)
    assert table.ok
    assert cell.table.stats.frames_out == frames + 2  # the setpoint, then the encoder read
