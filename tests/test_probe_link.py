"""The probe trigger link: checksummed lines, parser fuzzing, the link against its simulator.

No mocks: the link talks through real ptys opened by name with pyserial, to a
:class:`ProbeSimulator` or to the test itself on the master side, byte for byte.
Waits are on conditions with deadlines; a fixture run on every test (``no_leaks`` from
conftest.py) fails a test that leaves a task or a file descriptor behind.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import AsyncIterator
from functools import reduce

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from linkutil import Events, wait_until

from scand.config import ProbeLinkConfig
from scand.links import probe_wire as wire
from scand.links.errors import LinkDown, LinkError, LinkTimeout, ProtocolError
from scand.links.probe import ProbeLink, SerialProbeLink, open_probe_link
from scand.links.serialio import RejectedError
from scand.links.sim.probe import ProbeSimulator
from scand.links.sim.pty import open_raw_pty

pytestmark = pytest.mark.usefixtures("no_leaks")  # conftest.py

CFG = ProbeLinkConfig(timeout_s=0.1)


# ------------------------------------------------------------------------ helpers


@pytest.fixture
async def probe() -> AsyncIterator[tuple[SerialProbeLink, ProbeSimulator, Events]]:
    """A link opened on a pty served by a probe simulator."""
    sim = ProbeSimulator()
    events = Events()
    link = SerialProbeLink(CFG, sim.open_pty(), on_event=events)
    try:
        await link.open()
        yield link, sim, events
    finally:
        link.close()
        sim.close()


# ------------------------------------------------------------------ the lines


def test_checksum_known_answer() -> None:
    # C O U N T ? = 43 4F 55 4E 54 3F; 43^4F=0C, ^55=59, ^4E=17, ^54=43, ^3F=7C
    assert wire.checksum(b"COUNT?") == 0x7C
    assert wire.encode_line("COUNT?") == b"$COUNT?*7C\n"
    assert wire.encode_line("PULSE 17 812") == b"$PULSE 17 812*%02X\n" % reduce(
        lambda a, b: a ^ b, b"PULSE 17 812"
    )


def test_encode_rejects_what_cannot_go_on_the_wire() -> None:
    for body in ("", "a*b", "a$b", "tab\there", "é", "x" * (wire.MAX_BODY + 1)):
        with pytest.raises(ValueError, match="body"):
            wire.encode_line(body)


requests = st.one_of(
    st.builds(wire.Arm, st.from_regex(wire.PATH_ID_RE, fullmatch=True), st.integers(0, 10**9)),
    st.builds(wire.Pulse, st.integers(0, 10**12), st.integers(0, 10**12)),
    st.just(wire.CountQuery()),
    st.just(wire.Disarm()),
)
replies = st.one_of(
    st.just(wire.Ok()),
    st.builds(wire.PulseAck, st.integers(0, 10**12), st.integers(0, 10**12)),
    st.builds(wire.CountReply, st.integers(0, 10**12), st.integers(-1, 10**12)),
    st.builds(wire.DisarmReply, st.integers(0, 10**12)),
    st.builds(wire.ErrorReply, st.sampled_from(wire.ERROR_CODES), st.sampled_from(["PULSE", "?"])),
)


@settings(max_examples=300, deadline=None)
@given(requests, replies)
def test_message_round_trip(request: wire.Request, reply: wire.Reply) -> None:
    (body,) = wire.LineParser().feed(wire.request_line(request))
    assert wire.decode_request(body) == request
    (body,) = wire.LineParser().feed(wire.reply_line(reply))
    assert wire.decode_reply(body) == reply


def test_malformed_bodies_are_protocol_errors() -> None:
    for body in ("PULSE 1", "PULSE a b", "ARM bad/id 3", "COUNT? 1", "FIRE", "PULSE -1 2"):
        with pytest.raises(ProtocolError):
            wire.decode_request(body)
    for body in ("P 1", "COUNT -1 0", "OK x", "NOPE", "ERR CHECKSUM"):
        with pytest.raises(ProtocolError):
            wire.decode_reply(body)


lines = st.one_of(
    st.tuples(st.just("line"), replies),
    st.tuples(st.just("garbage"), st.binary(min_size=1, max_size=40)),
)


@settings(max_examples=500, deadline=None)
@given(st.lists(lines, max_size=12), st.integers(1, 30))
def test_parser_fuzz_recovers_every_line_in_garbage(
    parts: list[tuple[str, object]], chunk: int
) -> None:
    """On any byte stream the parser never raises, accounts for every byte, and returns
    every good line embedded in the garbage, in order."""
    embedded: list[str] = []
    stream = b""
    for kind, value in parts:
        if kind == "line":
            line = wire.reply_line(value)  # type: ignore[arg-type]
            embedded.append(line[1:-4].decode())
            stream += line
        else:
            assert isinstance(value, bytes)
            stream += value
    dropped: list[bytes] = []
    parser = wire.LineParser(on_drop=lambda _reason, raw: dropped.append(raw))
    out: list[str] = []
    for i in range(0, len(stream), chunk):
        out += parser.feed(stream[i : i + chunk])
    got = iter(out)
    assert all(body in got for body in embedded), "an embedded line was lost"
    good = sum(len(wire.encode_line(body)) for body in out)
    unaccounted = len(stream) - sum(map(len, dropped)) - good - parser.pending
    assert 0 <= unaccounted <= len(out)  # at most a tolerated '\r' per good line


def test_parser_counts_each_kind_of_bad_line() -> None:
    parser = wire.LineParser()
    good = wire.encode_line("OK")
    bad_sum = good.replace(b"*04", b"*05")
    no_star = b"$OK\n"
    cut = b"$COUNT 3"
    long = b"$" + b"x" * wire.MAX_LINE + b"\n"
    out = parser.feed(b"noise" + bad_sum + no_star + cut + good + long + b"\r" + good)
    assert out == ["OK", "OK"]
    stats = parser.stats
    assert (stats.bad_checksum, stats.bad_lines, stats.partial_lines) == (1, 2, 1)
    assert stats.garbage_bytes == len(b"noise") + len(long) - wire.MAX_LINE + 1


# ----------------------------------------------------------- the link over a pty


async def test_pulses_are_counted_over_a_pty(probe) -> None:
    link, sim, events = probe
    assert isinstance(link, ProbeLink)
    await link.arm("spiral-1", 5)
    assert (sim.armed, sim.path_id, sim.expected) == (True, "spiral-1", 5)
    for seq in range(5):
        result = await link.pulse(seq, 100 + seq)
        assert (result.seq, result.count, result.sent, result.missing) == (seq, seq + 1, seq + 1, 0)
    assert sim.fired == [(s, 100 + s) for s in range(5)]
    assert await link.count() == (await link.count())
    count = await link.count()
    assert (count.count, count.last_seq) == (5, 4)
    final = await link.disarm()
    assert (final.count, final.sent, final.expected, final.ok) == (5, 5, 5, True)
    assert not sim.armed
    assert events.kinds() == ["link_up"]
    assert link.stats.dropped_lines == 0


async def test_dropped_pulses_are_a_count_mismatch_the_link_reports(probe) -> None:
    link, sim, events = probe
    await link.arm("raster", 6)
    await link.pulse(0, 10)
    sim.drop_next(2)
    results = [await link.pulse(seq, 10 + seq) for seq in range(1, 6)]
    assert [r.missing for r in results] == [1, 2, 2, 2, 2]
    assert events.kinds().count("pulses_missing") == 2  # once per new missing pulse
    count = await link.count()
    assert (count.count, count.last_seq) == (4, 5)
    final = await link.disarm()
    assert (final.count, final.sent, final.missing, final.ok) == (4, 6, 2, False)
    assert "registered 4 of 6" in events.items[-1][1]
    assert len(sim.fired) == 6  # the pulses were fired; the probe missed two


async def test_a_prepared_pulse_goes_out_and_counts_as_sent_in_the_call_that_sends_it(
    probe,
) -> None:
    link, sim, _ = probe
    await link.arm("p", 2)
    request = link.prepare_pulse(0, 40)
    assert (link.sent, link.stats.frames_out) == (0, 2)  # COUNT? at open, ARM
    request.send()
    assert request.written
    assert (link.sent, link.stats.frames_out) == (1, 3)  # before any await
    assert link.recorder.frames()[-1].data.startswith(b"$PULSE 0 40*")
    result = await request
    assert (result.seq, result.count, result.sent) == (0, 1, 1)
    assert sim.fired == [(0, 40)]
    with pytest.raises(ValueError, match="seq"):
        link.prepare_pulse(-1, 41)
    assert link.sent == 1


async def test_count_before_any_pulse_has_no_last_seq(probe) -> None:
    link, _, _ = probe
    await link.arm("p", 0)
    count = await link.count()
    assert (count.count, count.last_seq) == (0, None)


async def test_reply_checksum_error_is_detected_dropped_and_recovered(probe) -> None:
    link, sim, events = probe
    await link.arm("p", 2)
    sim.corrupt_next_checksum()
    with pytest.raises(LinkTimeout, match="PULSE"):
        await link.pulse(0, 1)
    assert link.stats.bad_checksum == 1
    assert link.sent == 1  # it was written, so it counts as sent
    assert "dropped" in events.kinds()
    result = await link.pulse(1, 2)
    assert (result.count, result.sent) == (2, 2)


async def test_request_checksum_error_is_detected_by_the_probe() -> None:
    """The test plays the host: a request with a bad checksum gets ERR CHECKSUM ?."""
    sim = ProbeSimulator()
    name = sim.open_pty()
    fd = os.open(name, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        os.write(fd, b"$COUNT?*7D\n")
        data = b""

        def got_line() -> bool:
            nonlocal data
            with contextlib.suppress(BlockingIOError):
                data += os.read(fd, 256)
            return data.endswith(b"\n")

        await wait_until(got_line, "the probe's answer")
        assert data == wire.reply_line(wire.ErrorReply("CHECKSUM", "?"))
        assert sim.lines.bad_checksum == 1
    finally:
        os.close(fd)
        sim.close()


async def test_garbage_is_dropped_counted_and_the_link_works(probe) -> None:
    link, sim, _ = probe
    sim.send_garbage(b"\x00\xff\r\n$OK 1")  # 4 garbage bytes, then a line cut short
    await wait_until(lambda: link.stats.garbage_bytes == 4, "the garbage to arrive")
    await link.arm("p", 1)
    assert link.stats.partial_lines == 1
    assert "dropped partial line" in link.recorder.dump()


async def test_pulse_while_disarmed_is_refused(probe) -> None:
    link, _, events = probe
    with pytest.raises(RejectedError) as err:
        await link.pulse(0, 0)
    assert err.value.code == "NOTARMED"
    assert isinstance(err.value, LinkError)
    assert "nak" in events.kinds()


async def test_silence_times_out_within_timeout_s(probe) -> None:
    link, sim, _ = probe
    sim.set_silent(True)
    t0 = time.monotonic()
    with pytest.raises(LinkTimeout) as err:
        await link.arm("p", 3)
    elapsed = time.monotonic() - t0
    assert isinstance(err.value, TimeoutError)
    assert CFG.timeout_s * 0.9 <= elapsed < CFG.timeout_s + 0.1
    assert link.path_id is None  # not armed: the link does not pretend
    sim.set_silent(False)
    await link.arm("p", 3)
    assert link.path_id == "p"


async def test_invalid_arguments_never_reach_the_wire(probe) -> None:
    link, sim, _ = probe
    before = sim.lines.lines_in
    with pytest.raises(ValueError, match="path id"):
        await link.arm("has space", 1)
    with pytest.raises(ValueError, match="seq"):
        await link.pulse(-1, 0)
    assert sim.lines.lines_in == before


async def test_probe_gone_is_link_down(probe) -> None:
    link, sim, events = probe
    sim.close()
    await wait_until(lambda: not link.is_open, "the link to notice the hang-up")
    assert "link_down" in events.kinds()
    with pytest.raises(LinkDown):
        await link.count()


# ------------------------------------------------------------- opening, RS485


async def test_rs485_on_a_pty_is_a_clear_link_error_naming_the_port() -> None:
    sim = ProbeSimulator()
    name = sim.open_pty()
    link = SerialProbeLink(ProbeLinkConfig(rs485=True), name)
    try:
        with pytest.raises(LinkError, match="RS485") as err:
            await link.open()
        assert name in str(err.value)
        assert not link.is_open
    finally:
        link.close()
        sim.close()


async def test_factory_sim_driver_with_rs485_fails_and_stops_the_simulator() -> None:
    with pytest.raises(LinkError, match=r"/dev/pts/\d+.*RS485"):
        await open_probe_link(ProbeLinkConfig(driver="sim", rs485=True))
    # the no_leaks fixture checks that the simulator's pty was closed again


async def test_factory_sim_driver_uses_the_serial_code_on_a_pty() -> None:
    events = Events()
    link, sim = await open_probe_link(ProbeLinkConfig(driver="sim"), on_event=events)
    assert sim is not None
    try:
        assert link.url.startswith("/dev/pts/")
        await link.arm("p", 1)
        assert (await link.pulse(0, 0)).count == 1
    finally:
        link.close()
        sim.close()


async def test_factory_serial_driver_opens_the_url() -> None:
    master, slave, name = open_raw_pty()
    os.close(master)
    os.close(slave)  # the pty is gone: its name no longer opens
    with pytest.raises(LinkDown, match=name):
        await open_probe_link(ProbeLinkConfig(driver="serial", url=name))
    sim = ProbeSimulator()
    try:
        link, none = await open_probe_link(ProbeLinkConfig(driver="serial", url=sim.open_pty()))
        assert none is None
        await link.count()
        link.close()
    finally:
        sim.close()


async def test_socket_url_to_a_tcp_simulator() -> None:
    sim = ProbeSimulator()
    link = SerialProbeLink(CFG, await sim.serve_tcp())
    try:
        await link.open()
        await link.arm("tcp", 1)
        assert (await link.pulse(0, 0)).count == 1
    finally:
        link.close()
        await sim.aclose()
