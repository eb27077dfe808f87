"""The robot controller link against its simulator over real loopback TCP.

No mocks of the link: every test talks bytes through a socket to a
:class:`RobotSimulator`. Waits are on conditions with timeouts, never fixed sleeps;
the speed-limit test steps the simulator's clock by hand and the back-off tests
inject the link's sleep. Every test closes what it opened; a fixture run on every
test (``no_leaked_tasks`` from conftest.py) fails a test that leaves a task behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import random
import time
from collections.abc import AsyncIterator, Callable, Sequence

import msgspec
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from linkutil import Events, ManualClock, wait_until

from scand.config import RobotLinkConfig
from scand.kinematics import VIPER_S650_DH, VIPER_S650_SPEEDS, Arm, viper_s650
from scand.links import robot_wire as wire
from scand.links.errors import LinkDown, LinkError, LinkTimeout, ProtocolError
from scand.links.recorder import FlightRecorder, escape_bytes
from scand.links.robot import RobotLink, TcpRobotLink, check_target, open_robot_link
from scand.links.sim.robot import RobotSimulator

pytestmark = pytest.mark.usefixtures("no_leaked_tasks")  # conftest.py

ARM = viper_s650()
CFG = RobotLinkConfig(heartbeat_s=0.05, timeout_s=0.3, reconnect_max_s=0.4)
WAIT_S = 3.0  # s, longest any condition may take before the test fails


# ------------------------------------------------------------------------ helpers


async def until(cond: Callable[[], object], what: str, timeout_s: float = WAIT_S) -> None:
    """:func:`linkutil.wait_until` with this file's deadline, polling every 2 ms."""
    await wait_until(cond, what, timeout_s, poll_s=0.002)


@pytest.fixture
async def sim() -> AsyncIterator[RobotSimulator]:
    simulator = RobotSimulator(ARM, watchdog_s=None)
    await simulator.start()
    try:
        yield simulator
    finally:
        await simulator.stop()


def make_link(
    sim: RobotSimulator, events: Events | None = None, config: RobotLinkConfig = CFG, **kw: object
) -> TcpRobotLink:
    return TcpRobotLink(config, arm=kw.pop("arm", ARM), port=sim.port, on_event=events, **kw)


@pytest.fixture
async def link(sim: RobotSimulator) -> AsyncIterator[tuple[TcpRobotLink, Events]]:
    events = Events()
    lnk = make_link(sim, events)
    await lnk.connect()
    try:
        yield lnk, events
    finally:
        await lnk.close()


async def acked(lnk: TcpRobotLink, tick: int, q: Sequence[float], at_s: float = 0.0, **kw: float):
    """Send a target and wait for its ack."""
    await lnk.send_target(tick, q, at_s, **kw)
    await until(lambda: lnk.ack_for(tick) is not None, f"ack of tick {tick}")
    ack = lnk.ack_for(tick)
    assert ack is not None
    return ack


# ------------------------------------------------------------------------ session


async def test_hello_exchange(sim: RobotSimulator) -> None:
    q0 = (0.1, -0.2, 0.3, -0.4, 0.5, -0.6)
    await sim.stop()
    sim2 = RobotSimulator(ARM, q0=q0, controller_id="viper-1", watchdog_s=None)
    await sim2.start()
    events = Events()
    lnk = make_link(sim2, events, cell_id="cellA")
    assert isinstance(lnk, RobotLink)
    assert not lnk.connected
    try:
        await lnk.connect()
        assert lnk.connected
        assert lnk.controller_id == "viper-1"
        assert lnk.controller_version == wire.PROTOCOL_VERSION
        assert events.kinds() == ["link_up"]
        actual = lnk.actual_q()
        assert actual is not None
        np.testing.assert_allclose(actual.q_rad, q0, atol=1e-12)
        assert actual.age_s >= 0.0
        assert sim2.connected
        assert sim2.counts["hellos"] == 1
        sent = [f.data for f in lnk.recorder.frames() if f.direction == "out"]
        hello = wire.decode_pc(sent[0])
        assert isinstance(hello, wire.Hello)
        assert hello.cell == "cellA"
        assert hello.version == wire.PROTOCOL_VERSION
    finally:
        await lnk.close()
        await sim2.stop()
    assert not lnk.connected
    await lnk.close()  # idempotent


@pytest.mark.parametrize(
    ("accept_any", "match"),
    [(False, "refuses protocol"), (True, "major versions differ")],
    ids=["controller-refuses", "link-refuses"],
)
async def test_version_mismatch(accept_any: bool, match: str) -> None:
    sim = RobotSimulator(ARM, version="2.0", accept_any_version=accept_any, watchdog_s=None)
    await sim.start()
    events = Events()
    lnk = make_link(sim, events)
    try:
        with pytest.raises(ProtocolError, match=match):
            await lnk.connect()
        assert not lnk.connected
        assert "link_up" not in events.kinds()
    finally:
        await lnk.close()
        await sim.stop()


async def test_minor_version_difference_is_accepted() -> None:
    sim = RobotSimulator(ARM, version="1.7", watchdog_s=None)
    await sim.start()
    lnk = make_link(sim)
    try:
        await lnk.connect()
        assert lnk.controller_version == "1.7"
    finally:
        await lnk.close()
        await sim.stop()


async def test_connect_refused_raises_link_down(sim: RobotSimulator) -> None:
    await sim.refuse_connections(True)
    lnk = make_link(sim)
    with pytest.raises(LinkDown, match="connect to"):
        await lnk.connect()
    await lnk.close()


async def test_connect_without_hello_times_out(sim: RobotSimulator) -> None:
    sim.set_silent(True)
    lnk = make_link(sim)
    t0 = time.monotonic()
    with pytest.raises(LinkTimeout, match="no hello") as info:
        await lnk.connect()
    assert isinstance(info.value, TimeoutError)
    assert isinstance(info.value, LinkError)
    assert time.monotonic() - t0 >= CFG.timeout_s * 0.9
    await lnk.close()


# ------------------------------------------------------------------------ targets


async def test_targets_are_acked_with_tick_and_actual_joints(
    link: tuple[TcpRobotLink, Events], sim: RobotSimulator
) -> None:
    lnk, _ = link
    target = (0.2, -0.3, 0.4, 0.1, 0.2, 0.3)
    for tick in range(1, 6):
        await lnk.send_target(tick, target, at_s=tick * 0.1)
    await until(lambda: lnk.ack_for(5) is not None, "ack of tick 5")
    for tick in range(1, 6):
        ack = lnk.ack_for(tick)
        assert ack is not None
        assert ack.tick == tick
        assert ack.ok, ack.reason
        assert ack.reason == ""
        assert len(ack.q_actual_rad) == 6
        assert all(math.isfinite(v) for v in ack.q_actual_rad)
        assert ack.rtt_s is not None
        assert ack.rtt_s >= 0.0
    latest = lnk.latest_ack()
    assert latest is not None
    assert latest.tick == 5
    assert sim.last_at_s == pytest.approx(0.5)
    assert lnk.ack_for(99) is None
    await until(lambda: sim.q_rad() == pytest.approx(target, abs=1e-12), "arm at target")


async def test_joints_approach_target_within_speed_limits() -> None:
    clock = ManualClock(100.0)
    q0 = (0.0,) * 6
    sim = RobotSimulator(ARM, q0=q0, clock=clock, watchdog_s=None)
    await sim.start()
    lnk = make_link(sim)
    target = np.array([0.5, -0.5, 0.5, 1.0, -0.5, 2.0])  # rad
    vmax = np.asarray(ARM.speed_limits)
    dt = 0.01  # s
    try:
        await lnk.connect()
        ack = await acked(lnk, 1, target)
        np.testing.assert_allclose(ack.q_actual_rad, q0, atol=1e-12)  # no time has passed
        prev = np.array(q0)
        elapsed = 0.0
        for tick in range(2, 32):
            clock.advance(dt)
            elapsed += dt
            q = np.array((await acked(lnk, tick, target)).q_actual_rad)
            assert np.all(np.abs(q - prev) <= vmax * dt + 1e-9), (tick, q - prev)
            # Each joint moves at exactly its limit until it arrives, then stays.
            expected = np.sign(target) * np.minimum(np.abs(target), vmax * elapsed)
            np.testing.assert_allclose(q, expected, atol=1e-9)
            prev = q
        np.testing.assert_allclose(prev, target, atol=1e-12)  # 0.3 s: every joint arrived
        # Half the speed with speed_scale 0.5, back toward zero.
        back = np.zeros(6)
        start = prev
        await acked(lnk, 100, back, speed_scale=0.5)
        clock.advance(0.02)
        q = np.array((await acked(lnk, 101, back, speed_scale=0.5)).q_actual_rad)
        step = np.minimum(np.abs(start), 0.5 * vmax * 0.02)
        np.testing.assert_allclose(np.abs(start - q), step, atol=1e-9)
    finally:
        await lnk.close()
        await sim.stop()


async def test_bad_targets_never_reach_the_wire(
    link: tuple[TcpRobotLink, Events], sim: RobotSimulator
) -> None:
    lnk, _ = link
    good = [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
    j2_beyond = list(good)
    j2_beyond[1] = math.radians(45.001)
    bad: list[tuple[int, Sequence[float], float, float]] = [
        (1, [math.nan, 0, 0, 0, 0, 0], 0.0, 1.0),
        (1, [0, 0, 0, 0, math.inf, 0], 0.0, 1.0),
        (1, good[:5], 0.0, 1.0),
        (1, [*good, 0.0], 0.0, 1.0),
        (1, j2_beyond, 0.0, 1.0),
        (1, good, math.nan, 1.0),
        (1, good, 0.0, 0.0),
        (1, good, 0.0, 1.5),
        (-1, good, 0.0, 1.0),
    ]
    out_before = sum(f.direction == "out" for f in lnk.recorder.frames())
    for tick, q, at_s, scale in bad:
        with pytest.raises(ValueError, match=r"target"):
            await lnk.send_target(tick, q, at_s, speed_scale=scale)
    hb_sent = lambda: sum(  # noqa: E731 - heartbeats may go out meanwhile
        b'"hb"' in f.data for f in lnk.recorder.frames() if f.direction == "out"
    )
    out_now = sum(f.direction == "out" for f in lnk.recorder.frames())
    assert out_now - out_before <= hb_sent()
    assert not any(b'"target"' in f.data for f in lnk.recorder.frames())
    # Exactly on the limits is fine, rounding through degrees included.
    edge = tuple(float(v) for v in ARM.limits[:, 1])
    ack = await acked(lnk, 1, edge)
    assert ack.ok, ack.reason
    assert sim.counts["targets"] == 1


async def test_a_prepared_target_is_written_by_send_and_refused_while_down(
    link: tuple[TcpRobotLink, Events], sim: RobotSimulator
) -> None:
    lnk, _ = link
    q = (0.2, -0.3, 0.4, 0.1, 0.2, 0.3)
    with pytest.raises(ValueError, match="J1"):
        lnk.prepare_target(1, (math.nan, *q[1:]), 0.1)
    prepared = lnk.prepare_target(1, q, 0.1)
    assert not any(b'"target"' in f.data for f in lnk.recorder.frames())  # nothing yet
    prepared.send()
    assert b'"target"' in lnk.recorder.frames()[-1].data  # in the socket before any await
    await until(lambda: lnk.ack_for(1) is not None, "ack of tick 1")
    assert sim.counts["targets"] == 1
    late = lnk.prepare_target(2, q, 0.2)
    await lnk.close()
    with pytest.raises(LinkDown):
        late.send()


def test_check_target_clamps_rounding_only() -> None:
    hi = ARM.limits[:, 1]
    q = check_target(ARM, hi + 0.5e-9)
    assert q == tuple(hi.tolist())
    with pytest.raises(ValueError, match="J3"):
        check_target(ARM, [0, 0, float(hi[2]) + 1e-6, 0, 0, 0])


async def test_simulator_rejects_targets_outside_its_limits(sim: RobotSimulator) -> None:
    wide = Arm.from_dh(VIPER_S650_DH, np.zeros(6), [(-400.0, 400.0)] * 6, VIPER_S650_SPEEDS)
    lnk = make_link(sim, arm=wide)  # a link that believes in wider limits than the arm's
    try:
        await lnk.connect()
        ack = await acked(lnk, 1, [0, math.radians(50.0), 0, 0, 0, 0])
        assert not ack.ok
        assert "J2" in ack.reason
        assert "outside" in ack.reason
        assert sim.holding  # the arm kept its previous target
        assert (await acked(lnk, 5, [0.1] * 6)).ok
        stale = await acked(lnk, 3, [0.1] * 6)
        assert not stale.ok
        assert "not after" in stale.reason
    finally:
        await lnk.close()


async def test_hold_stops_the_arm(link: tuple[TcpRobotLink, Events], sim: RobotSimulator) -> None:
    lnk, _ = link
    await acked(lnk, 1, [1.0, -1.0, 1.0, 1.0, 1.0, 1.0])
    await lnk.hold("test")
    await until(lambda: sim.holding, "the simulator holding")
    assert sim.counts["holds"] == 1
    held = sim.target_rad
    assert held == sim.q_rad()


async def test_ack_delay(link: tuple[TcpRobotLink, Events], sim: RobotSimulator) -> None:
    lnk, _ = link
    sim.set_ack_delay(0.1)
    ack = await acked(lnk, 1, [0.1] * 6)
    assert ack.rtt_s is not None
    assert ack.rtt_s >= 0.09
    sim.set_ack_delay(0.0)
    with pytest.raises(ValueError, match="delay"):
        sim.set_ack_delay(-1.0)


# ------------------------------------------------------------------------ liveness


async def test_heartbeat_keeps_the_link_up(
    link: tuple[TcpRobotLink, Events], sim: RobotSimulator
) -> None:
    lnk, events = link
    t0 = time.monotonic()
    # Three timeouts' worth of heartbeats with nothing else on the line.
    n = math.ceil(3 * CFG.timeout_s / CFG.heartbeat_s)
    await until(lambda: sim.counts["heartbeats"] >= n, f"{n} heartbeats")
    assert time.monotonic() - t0 >= 3 * CFG.timeout_s * 0.8
    assert lnk.connected
    assert events.kinds() == ["link_up"]
    actual = lnk.actual_q()
    assert actual is not None


async def test_silence_brings_the_link_down_then_it_recovers(
    link: tuple[TcpRobotLink, Events], sim: RobotSimulator
) -> None:
    lnk, events = link
    t0 = time.monotonic()
    sim.set_silent(True)
    await until(lambda: "link_down" in events.kinds(), "link_down")
    down_after_s = time.monotonic() - t0
    assert CFG.timeout_s * 0.9 <= down_after_s <= CFG.timeout_s + 0.25
    reason = dict(events.items)["link_down"]
    assert "nothing heard" in reason
    assert not lnk.connected
    with pytest.raises(LinkDown):
        await lnk.send_target(1, [0.0] * 6, 0.0)
    sim.set_silent(False)
    await until(lambda: events.count("link_up") == 2, "link_up after silence")
    assert lnk.connected
    assert (await acked(lnk, 1, [0.1] * 6)).ok


async def test_drop_connections_reconnects(sim: RobotSimulator) -> None:
    events = Events()
    gate = asyncio.Event()
    delays: list[float] = []

    async def sleep(delay_s: float) -> None:
        delays.append(delay_s)
        await gate.wait()

    lnk = make_link(sim, events, sleep=sleep)
    try:
        await lnk.connect()
        assert (await acked(lnk, 1, [0.1] * 6)).ok
        sim.drop_connections()
        await until(lambda: delays, "a reconnect back-off")
        # Down, waiting out the back-off: nothing can be sent.
        assert events.kinds() == ["link_up", "link_down", "reconnect"]
        assert not lnk.connected
        with pytest.raises(LinkDown):
            await lnk.send_target(2, [0.1] * 6, 0.0)
        with pytest.raises(LinkDown):
            await lnk.hold()
        gate.set()
        await until(lambda: lnk.connected, "reconnected")
        assert events.kinds() == ["link_up", "link_down", "reconnect", "link_up"]
        assert delays == [pytest.approx(0.1)]
        assert sim.counts["hellos"] == 2  # hello again on reconnect
        assert (await acked(lnk, 2, [0.2] * 6)).ok
        assert "link down" in "\n".join(lnk.recorder.lines())
    finally:
        await lnk.close()


async def test_simulator_holds_when_the_session_is_lost(sim: RobotSimulator) -> None:
    lnk = make_link(sim)
    try:
        await lnk.connect()
        await lnk.send_target(1, [2.0, -1.0, 2.0, 2.0, 1.0, 3.0], 0.0)
        await until(lambda: not sim.holding, "the simulator moving")
    finally:
        await lnk.close()
    await until(lambda: sim.holding, "the simulator holding after the session ended")


async def test_refused_connections_back_off_bounded(sim: RobotSimulator) -> None:
    events = Events()
    gate = asyncio.Event()
    delays: list[float] = []
    n = 8

    async def sleep(delay_s: float) -> None:
        delays.append(delay_s)
        if len(delays) > n:
            await gate.wait()
        await asyncio.sleep(0)

    lnk = make_link(sim, events, sleep=sleep)
    try:
        await lnk.connect()
        await sim.refuse_connections(True)
        sim.drop_connections()
        await until(lambda: len(delays) > n, f"{n} refused reconnects")
        cap = CFG.reconnect_max_s
        assert delays[:n] == pytest.approx([0.1, 0.2, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4])
        assert all(b >= a for a, b in itertools.pairwise(delays))
        assert max(delays) == pytest.approx(cap)
        assert events.count("reconnect") == len(delays)
        assert events.count("link_up") == 1
        assert not lnk.connected
        await sim.refuse_connections(False)
        gate.set()
        await until(lambda: lnk.connected, "reconnected after refusals")
        assert events.kinds()[-1] == "link_up"
        assert (await acked(lnk, 1, [0.1] * 6)).ok
    finally:
        await lnk.close()


def test_backoff_jitter_is_bounded_and_deterministic() -> None:
    def delays(seed: int) -> list[float]:
        lnk = TcpRobotLink(CFG, arm=ARM, port=1, jitter=0.5, rng=random.Random(seed))
        return [lnk.backoff_s(k) for k in range(12)]

    first, again = delays(7), delays(7)
    assert first == again
    for k, d in enumerate(first):
        nominal = min(CFG.reconnect_max_s, 0.1 * 2**k)
        assert 0.5 * nominal <= d <= nominal
    with pytest.raises(ValueError, match="jitter"):
        TcpRobotLink(CFG, arm=ARM, jitter=1.0)


async def test_malformed_lines_from_the_peer(
    link: tuple[TcpRobotLink, Events], sim: RobotSimulator
) -> None:
    lnk, events = link
    bad = [
        b"garbage\n",
        b'{"type":"ack"}\n',
        b'{"type":"nope","x":1}\n',
        b'{"type":"ack","tick":1,"ok":true,"q":[1,2,3]}\n',
        b"x" * 5000 + b"\n",
        b"\xff\xfe\n",
    ]
    for data in bad:
        sim.inject_raw(data)
    await until(lambda: events.count("protocol_error") == len(bad), "one protocol_error each")
    sim.inject_raw(b'{"type":"hb",')  # a line split across writes is fine
    sim.inject_raw(b'"n":1}\n')
    assert lnk.connected
    assert (await acked(lnk, 1, [0.1] * 6)).ok
    assert events.count("protocol_error") == len(bad)
    assert "link_down" not in events.kinds()


async def test_callback_errors_do_not_break_the_link(sim: RobotSimulator) -> None:
    def boom(kind: str, reason: str) -> None:
        raise RuntimeError("callback bug")

    lnk = TcpRobotLink(CFG, arm=ARM, port=sim.port, on_event=boom)
    try:
        await lnk.connect()
        assert (await acked(lnk, 1, [0.1] * 6)).ok
    finally:
        await lnk.close()


@pytest.mark.parametrize("driver", ["sim", "tcp"])
async def test_open_robot_link(driver: str, sim: RobotSimulator) -> None:
    events = Events()
    config = msgspec.structs.replace(CFG, driver=driver, port=0 if driver == "sim" else sim.port)
    lnk, own_sim = await open_robot_link(config, ARM, events, q0_rad=[0.1] * 6)
    try:
        assert lnk.connected
        assert (own_sim is not None) == (driver == "sim")
        assert (await acked(lnk, 1, [0.2] * 6)).ok
        assert events.kinds() == ["link_up"]
    finally:
        await lnk.close()
        if own_sim is not None:
            await own_sim.stop()


# ------------------------------------------------------------------------ wire format


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=6000))
@example(b"[" * 5000)
@example(b'{"type":"target","tick":1,"q":[1e999,0,0,0,0,0],"at":0}')
@example(b'{"type":"target","tick":1,"q":[NaN,0,0,0,0,0],"at":0}')
@example(b'{"type":"hello","version":"99999999.1","controller":"x","q":[0,0,0,0,0,0]}')
def test_parsers_raise_only_protocol_error(data: bytes) -> None:
    for decode in (wire.decode_controller, wire.decode_pc):
        with contextlib.suppress(ProtocolError):  # anything else fails the test
            decode(data)


_json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8)
_json = st.recursive(
    _json_scalars,
    lambda inner: st.lists(inner, max_size=7) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=20,
)
_fields = st.fixed_dictionaries(
    {"type": st.sampled_from(["hello", "target", "hold", "hb", "ack", "state", "error", "x"])},
    optional={
        k: _json | st.lists(st.floats(), min_size=6, max_size=6)
        for k in ("tick", "q", "at", "ok", "reason", "n", "version", "controller", "cell", "code")
    },
)


@settings(max_examples=200, deadline=None)
@given(_fields)
def test_parsers_on_json_shaped_input(obj: dict[str, object]) -> None:
    line = msgspec.json.encode(obj)
    for decode in (wire.decode_controller, wire.decode_pc):
        try:
            msg = decode(line)
        except ProtocolError:
            continue
        assert decode(wire.encode(msg)) == msg  # what decodes re-encodes to the same


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=20), st.integers(8, 200))
def test_framer_never_raises_and_bounds_lines(chunks: list[bytes], max_line: int) -> None:
    framer = wire.LineFramer(max_line)
    out = [item for chunk in chunks for item in framer.feed(chunk)]
    for item in out:
        assert isinstance(item, bytes | ProtocolError)
        if isinstance(item, bytes):
            assert len(item) + 1 <= max_line
            assert b"\n" not in item
    assert framer.pending < max_line


@given(
    st.integers(0, 2**53),
    st.lists(st.floats(-1e6, 1e6), min_size=6, max_size=6),
    st.floats(-1e9, 1e9),
    st.floats(1e-6, 1.0),
)
def test_target_round_trip(tick: int, q: list[float], at: float, scale: float) -> None:
    msg = wire.Target(tick=tick, q=tuple(q), at=at, speed_scale=scale)  # type: ignore[arg-type]
    line = wire.encode(msg)
    assert line.endswith(b"\n")
    assert line.count(b"\n") == 1
    assert wire.decode_pc(line) == msg


def test_messages_refuse_values_that_must_not_go_on_the_wire() -> None:
    with pytest.raises(ValueError, match="finite"):
        wire.Target(tick=1, q=(math.nan, 0, 0, 0, 0, 0), at=0.0)
    with pytest.raises(ValueError, match="6 joint"):
        wire.Ack(tick=1, ok=True, q=(0.0,) * 5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"MAJOR\.MINOR"):
        wire.Hello(version="1", cell="c")
    with pytest.raises(ValueError, match="bytes"):
        wire.encode(wire.Hold(reason="x" * 5000))


# ------------------------------------------------------------------------ recorder


def test_recorder_ring_and_dump() -> None:
    clock = ManualClock(1.5)
    rec = FlightRecorder("robot", capacity=3, clock=clock, max_frame_bytes=8)
    rec.record_out(b'{"a":1}\n')
    clock.advance(0.25)
    rec.record_in(b"\x00\xff\\ok\r")
    rec.note("link down: test")
    rec.record_in(b"0123456789abcdef")
    assert len(rec) == 3
    assert rec.total == 4
    lines = rec.lines()
    assert lines[0] == "1.750000 robot < \\x00\\xff\\\\ok\\r"
    assert lines[1] == "1.750000 robot ! link dow... (15 bytes)"
    assert lines[2] == "1.750000 robot < 01234567... (16 bytes)"
    dump = rec.dump()
    assert dump.splitlines()[0] == "# robot: last 3 frames (1 older dropped)"
    assert all("\n" not in line for line in lines)
    rec.clear()
    assert rec.frames() == []
    assert escape_bytes(b"a\tb\n") == "a\\tb\\n"
    with pytest.raises(ValueError, match="capacity"):
        FlightRecorder("x", capacity=0)
