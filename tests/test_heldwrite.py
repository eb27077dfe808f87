"""The writes that keep the interpreter lock (scand.links.heldwrite) and the links' use of
them: the same results and errors as ``os.write`` / ``socket.send`` on non-blocking
descriptors, and no byte lost or reordered where the kernel takes only part."""

from __future__ import annotations

import asyncio
import errno
import fcntl
import os
import socket

import pytest
import serial

from scand.links import heldwrite, table_wire
from scand.links import robot_wire as wire
from scand.links.robot import _Session
from scand.links.serialio import SerialStream

pytestmark = pytest.mark.skipif(not heldwrite.AVAILABLE, reason="no C library here")


def _non_blocking_pipe() -> tuple[int, int]:
    r, w = os.pipe()
    os.set_blocking(w, False)
    return r, w


def test_write_puts_the_bytes_on_the_descriptor() -> None:
    r, w = _non_blocking_pipe()
    try:
        assert heldwrite.write(w, b"hello\n") == 6
        assert os.read(r, 100) == b"hello\n"
    finally:
        os.close(r)
        os.close(w)


def test_write_to_a_full_pipe_takes_what_fits_then_says_it_would_block() -> None:
    r, w = _non_blocking_pipe()
    try:
        size = fcntl.fcntl(w, fcntl.F_GETPIPE_SZ)
        data = bytes(range(256)) * (2 * size // 256)
        n = heldwrite.write(w, data)
        assert 0 < n < len(data)
        with pytest.raises(BlockingIOError):
            heldwrite.write(w, b"x")
        got = b""
        while len(got) < n:
            got += os.read(r, n - len(got))
        assert got == data[:n]
    finally:
        os.close(r)
        os.close(w)


def test_write_to_a_closed_descriptor_raises_its_errno() -> None:
    r, w = _non_blocking_pipe()
    os.close(r)
    os.close(w)
    with pytest.raises(OSError, match="Bad file descriptor") as info:
        heldwrite.write(w, b"x")
    assert info.value.errno == errno.EBADF


def test_send_delivers_and_a_closed_peer_is_an_error_not_a_signal() -> None:
    a, b = socket.socketpair()
    try:
        a.setblocking(False)
        assert heldwrite.send(a.fileno(), b"ping\n") == 5
        assert b.recv(100) == b"ping\n"
        b.close()
        with pytest.raises(OSError, match=r"Broken pipe|reset") as info:  # not SIGPIPE
            heldwrite.send(a.fileno(), b"x")
        assert info.value.errno in (errno.EPIPE, errno.ECONNRESET)
    finally:
        a.close()
        b.close()


def test_usable_needs_a_non_blocking_descriptor() -> None:
    r, w = os.pipe()
    try:
        assert not heldwrite.usable(w)
        os.set_blocking(w, False)
        assert heldwrite.usable(w)
        assert not heldwrite.usable(-1)  # a closed socket's fileno()
    finally:
        os.close(r)
        os.close(w)


@pytest.mark.parametrize("blocking", [False, True], ids=["non-blocking", "blocking"])
async def test_a_serial_stream_holds_the_lock_only_on_a_non_blocking_descriptor(
        blocking: bool) -> None:
    """pyserial opens ports non-blocking: the stream then writes holding the lock; on a
    descriptor made blocking it uses ``os.write`` (a call holding the lock must never
    wait). The bytes arrive either way."""
    master, slave = os.openpty()
    port = serial.serial_for_url(os.ttyname(slave), baudrate=115200, timeout=0)
    try:
        if blocking:
            os.set_blocking(port.fileno(), True)
        stream = SerialStream(port, "pty", table_wire.FrameParser())
        try:
            assert stream._write_fd is (os.write if blocking else heldwrite.write)
            stream.write(b"\x7eabc\x7e")
            assert os.read(master, 100) == b"\x7eabc\x7e"
        finally:
            stream.close()
    finally:
        os.close(master)
        os.close(slave)


async def test_a_robot_session_loses_and_reorders_nothing_when_the_socket_fills() -> None:
    """Writes far beyond the socket's buffers, the event loop running between them (the
    peer reads, the transport flushes): the kernel takes part of a write, the transport
    queues the rest, and later writes queue behind it even when the kernel has room again;
    the peer gets every byte in order."""
    got = bytearray()
    done = asyncio.Event()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while chunk := await reader.read(8192):  # slower than the client writes
            got.extend(chunk)
        writer.close()
        done.set()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    server.sockets[0].setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8192)  # accepted: too
    port = server.sockets[0].getsockname()[1]
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 8192)
    session = _Session(reader, writer, wire.LineFramer(), None)  # type: ignore[arg-type]
    assert session._fd is not None  # the held send is the one in use
    chunks = [bytes([i % 251]) * 65536 for i in range(64)]  # 4 MiB
    queued = 0
    for chunk in chunks:
        session.write(chunk)
        queued = max(queued, writer.transport.get_write_buffer_size())
        await asyncio.sleep(0)
    assert queued > 0  # the kernel did not take it all at once
    await writer.drain()
    writer.close()
    await writer.wait_closed()
    await asyncio.wait_for(done.wait(), 10.0)
    server.close()
    await server.wait_closed()
    assert bytes(got) == b"".join(chunks)
