"""The rotary-table link: frames, CRC, parser fuzzing, and the link against its simulator.

No mocks: the link talks through real ptys (``os.openpty``) opened by name with
pyserial, to a :class:`TableSimulator` or to the test itself playing the controller
on the master side, byte for byte. Time-dependent checks drive the simulator's
clock by hand; waits are on conditions with deadlines, never fixed sleeps. A fixture
run on every test (``no_leaks`` from conftest.py) fails a test that leaves a task or a
file descriptor behind.
"""

from __future__ import annotations

import asyncio
import gc
import itertools
import math
import os
import random
import time
from collections.abc import AsyncIterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from linkutil import WAIT_S, Events, ManualClock, wait_until

from scand.config import TableLinkConfig
from scand.links import table_wire as wire
from scand.links.errors import LinkDown, LinkError, LinkTimeout, ProtocolError
from scand.links.serialio import RejectedError, open_serial
from scand.links.sim.pty import open_raw_pty
from scand.links.sim.table import TableModel, TableSimulator
from scand.links.table import SerialTableLink, TableFlags, TableLink, open_table_link
from scand.links.table_wire import Cmd

pytestmark = pytest.mark.usefixtures("no_leaks")  # conftest.py

CFG = TableLinkConfig(timeout_s=0.1, omega_max=40.0, alpha_max=30.0)
RAD = math.radians


# ------------------------------------------------------------------------ helpers


def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE the slow way, bit by bit (independent of binascii)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


@pytest.fixture
async def table() -> AsyncIterator[tuple[SerialTableLink, TableSimulator, ManualClock, Events]]:
    """A link opened on a pty served by a simulator on a manual clock (no watchdog)."""
    clock = ManualClock()
    sim = TableSimulator(CFG.omega_max, CFG.alpha_max, clock=clock, watchdog_s=None)
    events = Events()
    link = SerialTableLink(CFG, sim.open_pty(), on_event=events)
    try:
        await link.open()
        yield link, sim, clock, events
    finally:
        link.close()
        sim.close()


# -------------------------------------------------------------- frames and CRC


def test_crc_known_answer() -> None:
    assert wire.crc16(b"123456789") == 0x29B1  # the catalogue check value of CCITT-FALSE
    assert crc16_bitwise(b"123456789") == 0x29B1


def test_ping_frame_hand_computed() -> None:
    # 7E | LEN 02 | CMD 01 | SEQ 00 | CRC over 02 01 00 = 0x91CD, high byte first
    assert crc16_bitwise(bytes.fromhex("020100")) == 0x91CD
    assert wire.encode_frame(Cmd.PING, 0) == bytes.fromhex("7e 02 01 00 91 cd")


def test_setpoint_frame_with_stuffing() -> None:
    """The example frame of docs/protocols.md: seq 0x7E is sent stuffed as 7D 5E."""
    payload = wire.SETPOINT.pack(812, 43.1, 4.2, -1.5)
    frame = wire.encode_frame(Cmd.SETPOINT, 0x7E, payload)
    expected = bytes.fromhex(
        "7e 1e 02 7d 5e 00 00 03 2c 40 45 8c cc cc cc cc cd 40 10 cc cc cc cc cc cd"
        " bf f8 00 00 00 00 00 00 e1 91"
    )
    assert frame == expected
    body = bytes.fromhex("1e 02 7e") + payload
    assert crc16_bitwise(body) == 0xE191
    (decoded,) = wire.FrameParser().feed(frame)
    assert (decoded.cmd, decoded.seq, decoded.raw) == (Cmd.SETPOINT, 0x7E, frame)
    assert wire.unpack(wire.SETPOINT, decoded.payload, "setpoint") == (812, 43.1, 4.2, -1.5)


def test_unpack_rejects_wrong_length_and_non_finite() -> None:
    with pytest.raises(ProtocolError, match="expected 17"):
        wire.unpack(wire.ENCODER_REPLY, b"\x00" * 16, "ENCODER reply")
    with pytest.raises(ProtocolError, match="non-finite"):
        wire.unpack(wire.ENCODER_REPLY, wire.ENCODER_REPLY.pack(math.nan, 0.0, 0), "ENCODER")


def test_encode_rejects_what_cannot_go_on_the_wire() -> None:
    with pytest.raises(ValueError, match="exceeds"):
        wire.encode_frame(Cmd.PING, 0, bytes(wire.MAX_PAYLOAD + 1))
    with pytest.raises(ValueError, match="bytes"):
        wire.encode_frame(Cmd.PING, 256)


frames = st.tuples(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=wire.MAX_PAYLOAD))


@settings(max_examples=300, deadline=None)
@given(st.lists(frames, max_size=8), st.integers(1, 40))
def test_frame_round_trip(items: list[tuple[int, int, bytes]], chunk: int) -> None:
    """Frames encoded back to back decode to the same frames, in any chunking."""
    stream = b"".join(wire.encode_frame(*item) for item in items)
    parser = wire.FrameParser()
    out = []
    for i in range(0, len(stream), chunk):
        out += parser.feed(stream[i : i + chunk])
    assert [(f.cmd, f.seq, f.payload) for f in out] == items
    assert parser.stats.dropped_frames == 0
    assert parser.stats.garbage_bytes == 0
    assert parser.pending == 0


segments = st.one_of(
    st.tuples(st.just("frame"), frames),
    st.tuples(st.just("garbage"), st.binary(min_size=1, max_size=60)),
)


@settings(max_examples=500, deadline=None)
@given(st.lists(segments, max_size=12), st.lists(st.integers(1, 50), min_size=1, max_size=8))
def test_parser_fuzz_recovers_every_frame_in_garbage(
    parts: list[tuple[str, object]], chunks: list[int]
) -> None:
    """On any byte stream the parser never raises, accounts for every byte, and returns
    every valid frame embedded in the garbage, in order (garbage may add frames of
    its own only by forging a CRC)."""
    embedded: list[tuple[int, int, bytes]] = []
    stream = b""
    for kind, value in parts:
        if kind == "frame":
            assert isinstance(value, tuple)
            embedded.append(value)
            stream += wire.encode_frame(*value)
        else:
            assert isinstance(value, bytes)
            stream += value
    dropped: list[bytes] = []
    parser = wire.FrameParser(on_drop=lambda _reason, raw: dropped.append(raw))
    out: list[wire.Frame] = []
    i = 0
    for n in (chunks * (len(stream) // sum(chunks) + 1))[: len(stream) + 1]:
        out += parser.feed(stream[i : i + n])
        i += n
    out += parser.feed(stream[i:])
    got = iter((f.cmd, f.seq, f.payload) for f in out)
    assert all(item in got for item in embedded), "an embedded frame was lost"
    accounted = sum(map(len, dropped)) + sum(len(f.raw) for f in out) + parser.pending
    assert accounted == len(stream)


# -------------------------------------------------------------- the table model


def _sample(model: TableModel, t_end: float, dt: float) -> list[tuple[float, float, float]]:
    """(t, θ, ω) every ``dt`` up to ``t_end`` on the model's clock."""
    out = [(model.t_s, model.theta_rad, model.omega_rad_s)]
    while model.t_s < t_end - 1e-12:
        model.advance(min(t_end, model.t_s + dt))
        out.append((model.t_s, model.theta_rad, model.omega_rad_s))
    return out


def _assert_within_limits(samples: list[tuple[float, float, float]], model: TableModel) -> None:
    for (t0, _, w0), (t1, _, w1) in itertools.pairwise(samples):
        assert abs(w1) <= model.omega_max * (1 + 1e-12), f"|ω| {w1} > ω_max at t={t1}"
        accel = abs(w1 - w0) / (t1 - t0)
        assert accel <= model.alpha_max * (1 + 1e-9), f"|α| {accel} > α_max at t={t1}"


def test_model_never_exceeds_its_limits_on_random_setpoints() -> None:
    """Seeded random setpoint streams (jumps, feed-forward beyond the limits, reversals):
    sampled every 10 ms, |ω| ≤ ω_max and |Δω/Δt| ≤ α_max throughout."""
    rng = random.Random(20240613)
    for _ in range(12):
        w_max, a_max = RAD(rng.uniform(5, 60)), RAD(rng.uniform(5, 60))
        model = TableModel(w_max, a_max, watchdog_s=None)
        samples = [(0.0, 0.0, 0.0)]
        for _ in range(15):
            model.setpoint(
                model.t_s,
                RAD(rng.uniform(-720, 720)),
                RAD(rng.uniform(-100, 100)),
                RAD(rng.uniform(-100, 100)),
            )
            samples += _sample(model, model.t_s + rng.uniform(0.05, 0.6), 0.01)[1:]
            if rng.random() < 0.2:
                model.stop(model.t_s)
        _assert_within_limits(samples, model)


def test_model_converges_to_a_setpoint_without_overshoot() -> None:
    model = TableModel(RAD(40), RAD(30), watchdog_s=None)
    model.setpoint(0.0, RAD(90), 0.0, 0.0)
    samples = _sample(model, 8.0, 0.01)
    _assert_within_limits(samples, model)
    assert max(theta for _, theta, _ in samples) <= RAD(90) + 1e-9  # no overshoot
    assert abs(model.theta_rad - RAD(90)) < 1e-6
    assert abs(model.omega_rad_s) < 1e-6
    reached = next(t for t, theta, _ in samples if abs(theta - RAD(90)) < RAD(0.01))
    # time-optimal is 90/40 + 40/30 = 3.6 s; braking at α_max/2 and the linear tail cost more
    assert 3.6 <= reached < 6.0


def test_model_tracks_a_moving_reference() -> None:
    """Setpoints every 0.1 s of θ = 20 deg/s · t with feed-forward: tracked to 0.01 deg."""
    model = TableModel(RAD(40), RAD(30), watchdog_s=None)
    errors = []
    for k in range(60):
        t = 0.1 * k
        model.advance(t)
        errors.append(abs(model.theta_rad - RAD(20) * t))
        model.setpoint(t, RAD(20) * t, RAD(20), 0.0)
    assert max(errors[30:]) < RAD(0.01)


def test_model_stop_decelerates_at_alpha_max_to_rest() -> None:
    model = TableModel(RAD(40), RAD(30), watchdog_s=None)
    model.setpoint(0.0, 0.0, RAD(40), 0.0)
    for k in range(1, 40):  # a moving reference at ω_max: the table reaches it
        model.setpoint(0.1 * k, RAD(40) * 0.1 * k, RAD(40), 0.0)
    model.advance(4.0)
    assert model.omega_rad_s == pytest.approx(RAD(40), rel=1e-6)
    theta0 = model.theta_rad
    model.stop(4.0)
    assert model.flags() & TableFlags.STOPPING
    samples = _sample(model, 6.0, 0.01)
    _assert_within_limits(samples, model)
    t_rest = next(t for t, _, w in samples if w == 0.0)
    assert t_rest - 4.0 == pytest.approx(40 / 30, abs=0.011)  # ω/α_max
    assert model.theta_rad - theta0 == pytest.approx(RAD(40) ** 2 / (2 * RAD(30)), rel=1e-3)
    assert not model.flags() & (TableFlags.MOVING | TableFlags.STOPPING)


def test_model_watchdog_stops_a_table_left_without_setpoints() -> None:
    model = TableModel(RAD(40), RAD(30), watchdog_s=0.5)
    model.setpoint(0.0, 0.0, RAD(20), 0.0)
    for k in range(1, 20):
        model.setpoint(0.1 * k, RAD(20) * 0.1 * k, RAD(20), 0.0)
    model.advance(2.0)
    assert model.moving
    samples = _sample(model, 4.0, 0.01)  # last setpoint at 1.9 s: the watchdog trips at 2.4 s
    _assert_within_limits(samples, model)
    assert not model.moving
    assert model.flags() & TableFlags.WATCHDOG
    assert next(t for t, _, w in samples if w == 0.0) == pytest.approx(2.4 + 20 / 30, abs=0.011)


# ---------------------------------------------------------- the link over a pty


async def test_setpoint_and_encoder_over_a_pty(table) -> None:
    link, sim, clock, events = table
    assert isinstance(link, TableLink)
    assert link.protocol_version == wire.PROTOCOL_VERSION
    ack = await link.setpoint(7, RAD(30.0), RAD(1.5), RAD(-0.5))
    assert ack.tick == 7
    assert sim.last_setpoint == (7, pytest.approx(30.0), pytest.approx(1.5), pytest.approx(-0.5))
    await link.setpoint(8, RAD(30.0), 0.0, 0.0)
    readings = []
    for _ in range(60):  # 6 s on the simulator's clock
        clock.advance(0.1)
        readings.append(await link.encoder())
    last = readings[-1]
    count = 360.0 / 2**20  # deg, one encoder count
    assert math.degrees(last.theta_rad) == pytest.approx(30.0, abs=count)
    assert last.omega_rad_s == pytest.approx(0.0, abs=1e-5)
    assert not last.flags & TableFlags.MOVING
    assert readings[3].flags & TableFlags.MOVING
    assert max(abs(r.omega_rad_s) for r in readings) <= RAD(CFG.omega_max)
    assert 0.0 <= last.age_s < 0.05
    assert last.age_at(last.t_s + 1.0) == pytest.approx(1.0)
    assert link.stats.dropped_frames == 0
    assert link.stats.frames_in == link.stats.frames_out == sim.requests.total()
    assert events.kinds() == ["link_up"]


async def test_encoder_is_quantised_to_counts(table) -> None:
    link, sim, clock, _ = table
    await link.setpoint(0, RAD(12.3456789), 0.0, 0.0)
    clock.advance(10.0)
    reading = await link.encoder()
    counts = math.degrees(reading.theta_rad) * 2**20 / 360.0
    assert counts == pytest.approx(round(counts), abs=1e-6)
    assert sim.model.theta_rad - reading.theta_rad < RAD(360 / 2**20)


async def test_stop_decelerates_to_rest_within_alpha_max(table) -> None:
    link, sim, clock, _ = table
    for k in range(40):  # run up to 30 deg/s, following setpoints every 0.1 s
        await link.setpoint(k, RAD(30.0 * 0.1 * k), RAD(30.0), 0.0)
        clock.advance(0.1)
    before = await link.encoder()
    assert before.omega_rad_s == pytest.approx(RAD(30.0), rel=1e-3)
    ack = await link.stop()
    assert ack.flags & TableFlags.STOPPING
    speeds = [before.omega_rad_s]
    while True:
        clock.advance(0.05)
        reading = await link.encoder()
        speeds.append(reading.omega_rad_s)
        if not reading.flags & TableFlags.MOVING:
            break
        assert reading.flags & TableFlags.STOPPING
        assert len(speeds) < 100, "the table never came to rest"
    decel = [(a - b) / 0.05 for a, b in itertools.pairwise(speeds)]
    assert all(0.0 <= d <= RAD(CFG.alpha_max) * (1 + 1e-9) for d in decel)
    assert speeds[-1] == 0.0
    assert (len(speeds) - 1) * 0.05 == pytest.approx(30.0 / CFG.alpha_max, abs=0.051)
    resume = await link.setpoint(99, sim.model.theta_rad, 0.0, 0.0)  # a setpoint resumes
    assert not resume.flags & TableFlags.STOPPING


async def test_garbage_from_the_controller_is_dropped_and_counted(table) -> None:
    link, sim, _, events = table
    sim.send_garbage(b"\x00\xffjunk\x7e\x05\x01")  # 6 bytes of garbage, then a false start
    await wait_until(lambda: link.stats.garbage_bytes == 6, "the garbage to arrive")
    reading = await link.encoder()  # the reply's start byte ends the false frame
    assert reading.flags is not None
    assert link.stats.partial_frames == 1
    assert "dropped" in events.kinds()
    assert "dropped 6 garbage bytes" in link.recorder.dump()


async def test_bad_checksum_is_dropped_counted_and_the_link_recovers(table) -> None:
    link, sim, _, events = table
    sim.corrupt_next_checksum()
    with pytest.raises(LinkTimeout, match="ENCODER"):
        await link.encoder()
    assert link.stats.bad_crc == 1
    assert link.stats.timeouts == 1
    assert "timeout" in events.kinds()
    await link.setpoint(1, RAD(1.0), 0.0, 0.0)  # the link keeps working
    assert link.stats.bad_crc == 1


async def test_partial_frame_is_dropped_counted_and_the_link_recovers(table) -> None:
    link, sim, _, _ = table
    sim.truncate_next_frame()
    with pytest.raises(LinkTimeout):
        await link.encoder()
    await link.encoder()  # its start byte abandons the half frame
    assert link.stats.partial_frames == 1
    assert link.stats.bad_crc == 0


async def test_a_frame_in_two_pieces_is_joined(table) -> None:
    link, sim, _, _ = table
    sim.split_next_frame()
    await link.encoder()
    assert link.stats.dropped_frames == 0


async def test_silence_times_out_within_timeout_s(table) -> None:
    link, sim, _, events = table
    sim.set_silent(True)
    t0 = time.monotonic()
    with pytest.raises(LinkTimeout) as err:
        await link.setpoint(3, 0.0, 0.0, 0.0)
    elapsed = time.monotonic() - t0
    assert isinstance(err.value, TimeoutError)
    assert CFG.timeout_s * 0.9 <= elapsed < CFG.timeout_s + 0.1
    assert events.kinds()[-1] == "timeout"
    sim.set_silent(False)
    assert (await link.setpoint(4, 0.0, 0.0, 0.0)).tick == 4


async def test_fault_is_a_nak_and_stop_still_works(table) -> None:
    link, sim, _, events = table
    sim.set_fault(True)
    with pytest.raises(RejectedError) as err:
        await link.setpoint(5, RAD(10.0), 0.0, 0.0)
    assert err.value.code == "FAULT"
    assert isinstance(err.value, LinkError)
    assert link.stats.naks == 1
    assert "nak" in events.kinds()
    assert (await link.stop()).flags & TableFlags.FAULT
    assert (await link.encoder()).flags & TableFlags.FAULT


async def test_concurrent_requests_are_serialised(table) -> None:
    link, _, _, _ = table
    readings = await asyncio.gather(*(link.encoder() for _ in range(20)))
    assert len(readings) == 20
    assert link.stats.stale_replies == 0


async def test_invalid_setpoints_never_reach_the_wire(table) -> None:
    link, sim, _, _ = table
    before = sim.requests.total()
    with pytest.raises(ValueError, match="finite"):
        await link.setpoint(1, math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="tick"):
        await link.setpoint(-1, 0.0, 0.0, 0.0)
    assert sim.requests.total() == before


async def test_controller_gone_is_link_down(table) -> None:
    link, sim, _, events = table
    sim.close()  # the master side closes: the port hangs up
    await wait_until(lambda: not link.is_open, "the link to notice the hang-up")
    assert "link_down" in events.kinds()
    with pytest.raises(LinkDown):
        await link.encoder()


# ---------------------------------------------- the test plays the controller


@pytest.fixture
async def raw_controller() -> AsyncIterator[tuple[SerialTableLink, int]]:
    """A link on a pty whose master side the test drives by hand (fd, non-blocking)."""
    master, slave, name = open_raw_pty()
    link = SerialTableLink(CFG, name)
    try:
        yield link, master
    finally:
        link.close()
        os.close(master)
        os.close(slave)


async def _read_request(master: int) -> bytes:
    data = b""
    parser = wire.FrameParser()
    deadline = time.monotonic() + WAIT_S
    while not parser.feed(chunk := _read_some(master)):
        data += chunk
        assert time.monotonic() < deadline, "no request arrived"
        await asyncio.sleep(0.001)
    return data + chunk


def _read_some(master: int) -> bytes:
    try:
        return os.read(master, 4096)
    except BlockingIOError:
        return b""


async def test_request_bytes_and_stale_replies(raw_controller) -> None:
    """The PING on the wire is the hand-computed frame; a reply with another seq is
    stale (dropped, counted) and the one with the right seq answers."""
    link, master = raw_controller
    opening = asyncio.create_task(link.open())
    assert await _read_request(master) == bytes.fromhex("7e 02 01 00 91 cd")
    stale = wire.encode_frame(0x81, 0xF3, wire.PING_REPLY.pack(1, 0))
    good = wire.encode_frame(0x81, 0x00, wire.PING_REPLY.pack(1, TableFlags.MOVING))
    os.write(master, stale + good)
    await opening
    assert link.stats.stale_replies == 1
    assert link.is_open


async def test_wrong_reply_is_a_protocol_error(raw_controller) -> None:
    link, master = raw_controller
    opening = asyncio.create_task(link.open())
    await _read_request(master)
    os.write(master, wire.encode_frame(0x83, 0x00, b""))  # an ENCODER reply to a PING
    with pytest.raises(ProtocolError, match="PING"):
        await opening
    assert not link.is_open  # a failed open closes the port again


async def test_other_protocol_version_is_refused(raw_controller) -> None:
    link, master = raw_controller
    opening = asyncio.create_task(link.open())
    await _read_request(master)
    os.write(master, wire.encode_frame(0x81, 0x00, wire.PING_REPLY.pack(9, 0)))
    with pytest.raises(ProtocolError, match="protocol 9"):
        await opening


# ------------------------------------------ prepared requests and the link's turn


async def _open_raw(link: SerialTableLink, master: int) -> None:
    """Open ``link`` with the test answering its PING on ``master``."""
    opening = asyncio.create_task(link.open())
    await _read_request(master)
    os.write(master, wire.encode_frame(0x81, 0x00, wire.PING_REPLY.pack(1, 0)))
    await opening


def _setpoint_reply(seq: int, tick: int) -> bytes:
    return wire.encode_frame(wire.reply_cmd(Cmd.SETPOINT), seq, wire.SETPOINT_REPLY.pack(tick, 0))


async def test_a_prepared_setpoint_is_written_in_the_call_that_sends_it(raw_controller) -> None:
    """prepare_setpoint puts nothing on the wire; send() writes the frame before it
    returns (no await between: the daemon's three commands go out back to back)."""
    link, master = raw_controller
    await _open_raw(link, master)
    request = link.prepare_setpoint(7, RAD(12.5), RAD(3.0), 0.0)
    assert _read_some(master) == b""
    assert not request.written
    assert request.send() is request
    assert request.written
    frame = wire.FrameParser().feed(_read_some(master))  # read at once: already written
    assert [(f.cmd, f.seq) for f in frame] == [(Cmd.SETPOINT, 1)]
    tick, theta, omega, alpha = wire.SETPOINT.unpack(frame[0].payload)
    assert (tick, alpha) == (7, 0.0)
    assert theta == pytest.approx(12.5)
    assert omega == pytest.approx(3.0)
    os.write(master, _setpoint_reply(1, 7))
    ack = await request
    assert (ack.seq, ack.tick) == (1, 7)
    assert link.stats.frames_out == 2  # the PING and the setpoint


async def test_a_request_sent_while_another_is_in_flight_waits_its_turn(raw_controller) -> None:
    link, master = raw_controller
    await _open_raw(link, master)
    first = link.prepare_setpoint(1, 0.0, 0.0, 0.0).send()
    second = link.prepare_setpoint(2, 0.0, 0.0, 0.0).send()
    assert first.written
    assert not second.written
    await asyncio.sleep(0.01)
    assert [f.seq for f in wire.FrameParser().feed(_read_some(master))] == [1]
    os.write(master, _setpoint_reply(1, 1))
    assert (await first).tick == 1
    assert [f.seq for f in wire.FrameParser().feed(await _read_request(master))] == [2]
    assert second.written
    os.write(master, _setpoint_reply(2, 2))
    assert (await second).tick == 2


async def test_a_request_waiting_for_its_turn_times_out_unsent(raw_controller) -> None:
    """timeout_s counts from send(), the wait for the turn included: a request queued
    behind a slow one times out "link busy, not sent", and the turn is not lost."""
    link, master = raw_controller
    await _open_raw(link, master)
    link.timeout_s = 5.0
    first = link.prepare_setpoint(1, 0.0, 0.0, 0.0).send()
    link.timeout_s = 0.05
    queued = link.prepare_setpoint(2, 0.0, 0.0, 0.0).send()
    with pytest.raises(LinkTimeout, match="link busy, not sent: SETPOINT seq 2"):
        await queued
    assert not queued.written
    assert link.stats.timeouts == 1
    os.write(master, _setpoint_reply(1, 1))
    assert (await first).tick == 1
    assert [f.seq for f in wire.FrameParser().feed(_read_some(master))] == [1]  # never seq 2
    third = link.prepare_encoder().send()
    assert third.written  # the turn is free again
    os.write(master, wire.encode_frame(0x83, 3, wire.ENCODER_REPLY.pack(1.0, 0.0, 0)))
    assert math.degrees((await third).theta_rad) == pytest.approx(1.0)


@pytest.mark.parametrize("when", ["while it waits", "as its turn comes"])
async def test_a_cancelled_request_passes_the_turn_on(raw_controller, when: str) -> None:
    """A request cancelled while it waits for the turn, or once the turn was handed to it
    but before it ran, passes the turn on to the next request instead of keeping it."""
    link, master = raw_controller
    await _open_raw(link, master)
    first, middle, third = [link.prepare_setpoint(t, 0.0, 0.0, 0.0).send() for t in (1, 2, 3)]
    waiter = asyncio.create_task(_await(middle))
    await asyncio.sleep(0)
    _read_some(master)
    if when == "while it waits":
        waiter.cancel()
    os.write(master, _setpoint_reply(1, 1))
    assert (await first).tick == 1
    if when == "as its turn comes":  # the turn went to `middle`, which has not run yet
        assert not middle.written
        waiter.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiter
    assert not middle.written
    assert [f.seq for f in wire.FrameParser().feed(await _read_request(master))] == [3]
    os.write(master, _setpoint_reply(3, 3))
    assert (await third).tick == 3


async def _await(request: object) -> object:
    return await request  # type: ignore[misc]


async def test_a_request_is_sent_once_and_awaited_after_sending(raw_controller) -> None:
    link, master = raw_controller
    await _open_raw(link, master)
    request = link.prepare_encoder()
    with pytest.raises(RuntimeError, match="before send"):
        await request
    request.send()
    with pytest.raises(RuntimeError, match="sent twice"):
        request.send()
    os.write(master, wire.encode_frame(0x83, 1, wire.ENCODER_REPLY.pack(0.0, 0.0, 0)))
    await request


async def test_a_request_sent_on_a_closed_link_raises_link_down_when_awaited(
    raw_controller,
) -> None:
    link, master = raw_controller
    await _open_raw(link, master)
    link.close()
    request = link.prepare_setpoint(1, 0.0, 0.0, 0.0).send()  # send() itself never raises
    assert not request.written
    with pytest.raises(LinkDown, match="not open"):
        await request
    assert link.stats.frames_out == 1  # the PING only


async def test_a_failed_request_nobody_awaits_is_not_an_unretrieved_task_error(
    raw_controller,
) -> None:
    """A request whose awaiter went away (a cancelled lane) fails quietly: asyncio does
    not log "Task exception was never retrieved" for it."""
    link, master = raw_controller
    await _open_raw(link, master)
    link.close()
    reported: list[dict[str, object]] = []
    loop = asyncio.get_running_loop()
    loop.set_exception_handler(lambda _loop, context: reported.append(context))
    try:
        request = link.prepare_encoder().send()
        await asyncio.sleep(0.01)  # its task ran and failed (LinkDown)
        del request
        gc.collect()
        await asyncio.sleep(0)
    finally:
        loop.set_exception_handler(None)
    assert reported == []


# ----------------------------------------------------------- opening and URLs


async def test_factory_sim_driver_uses_the_serial_code_on_a_pty() -> None:
    events = Events()
    link, sim = await open_table_link(TableLinkConfig(driver="sim"), on_event=events)
    assert sim is not None
    try:
        assert link.url.startswith("/dev/pts/")
        assert sim.model.omega_max == pytest.approx(RAD(40.0))
        assert (await link.setpoint(0, 0.0, 0.0, 0.0)).tick == 0
        assert events.kinds() == ["link_up"]
    finally:
        link.close()
        sim.close()


async def test_factory_serial_driver_opens_the_url() -> None:
    sim = TableSimulator()
    try:
        link, none = await open_table_link(TableLinkConfig(driver="serial", url=sim.open_pty()))
        assert none is None
        await link.encoder()
        link.close()
    finally:
        sim.close()


async def test_socket_url_to_a_tcp_simulator() -> None:
    sim = TableSimulator(clock=ManualClock(), watchdog_s=None)
    url = await sim.serve_tcp()
    link = SerialTableLink(CFG, url)
    try:
        await link.open()
        await link.setpoint(1, RAD(5.0), 0.0, 0.0)
        sim.clock.advance(5.0)  # type: ignore[attr-defined]
        reading = await link.encoder()
        assert math.degrees(reading.theta_rad) == pytest.approx(5.0, abs=1e-3)
    finally:
        link.close()
        await sim.aclose()


async def test_missing_port_is_link_down_naming_it() -> None:
    link = SerialTableLink(CFG, "/dev/does-not-exist")
    with pytest.raises(LinkDown, match="/dev/does-not-exist"):
        await link.open()
    with pytest.raises(LinkDown, match="not open"):
        await link.encoder()


async def test_loop_url_without_fileno_is_refused() -> None:
    with pytest.raises(LinkDown, match="file descriptor"):
        open_serial("loop://", 115200, framer=wire.FrameParser())


async def test_rs485_on_a_pty_is_a_clear_link_error_naming_the_port() -> None:
    master, slave, name = open_raw_pty()
    try:
        with pytest.raises(LinkError, match="RS485") as err:
            open_serial(name, 115200, rs485=True, framer=wire.FrameParser())
        assert name in str(err.value)
        assert not isinstance(err.value, LinkDown)
    finally:
        os.close(master)
        os.close(slave)
