"""Serving a simulated serial device: on a raw pty, or on a loopback TCP socket.

:func:`open_raw_pty` makes a pseudo-terminal pair with the slave in raw mode (no
echo, no line editing, no CR/LF translation): the slave's name (``/dev/pts/N``) is
a real tty that pyserial opens like any serial port, and the simulator plays the
device on the master descriptor. :class:`SimulatedDevice` is the base of the
simulators: it serves itself on a pty (:meth:`~SimulatedDevice.open_pty`) or on
``socket://127.0.0.1:PORT`` (:meth:`~SimulatedDevice.serve_tcp`), one peer at a
time, and carries the fault injection every device shares (garbage, silence, a pulled
cable, a hang-up).

A subclass implements :meth:`~SimulatedDevice.data_received` and answers with
:meth:`~SimulatedDevice.send`. Everything runs on the asyncio loop that opened it.
"""

from __future__ import annotations

import asyncio
import os
import tty
from collections.abc import Callable
from typing import Any

__all__ = ["PtyEndpoint", "SimulatedDevice", "open_raw_pty"]

_READ_CHUNK = 4096  # bytes per read
_MAX_BACKLOG = 64 * 1024  # bytes unsent to the peer beyond which a UART would overrun: dropped


def open_raw_pty() -> tuple[int, int, str]:
    """A new pty pair: ``(master_fd, slave_fd, slave_name)``, slave raw, master non-blocking."""
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        os.set_blocking(master, False)
        return master, slave, os.ttyname(slave)
    except BaseException:
        os.close(master)
        os.close(slave)
        raise


class PtyEndpoint:
    """The master side of a raw pty, watched on the running loop.

    The slave descriptor stays open here until :meth:`close`, so the pty lives (and
    keeps its raw settings) while no port is open on it; a port opened by name sees
    EOF/EIO once this endpoint closes, as with a cable pulled.
    """

    def __init__(self, on_data: Callable[[bytes], None]) -> None:
        self._loop = asyncio.get_running_loop()
        self._master, self._slave, self.name = open_raw_pty()
        self._on_data = on_data
        self._out = bytearray()
        self._closed = False
        self._loop.add_reader(self._master, self._on_readable)

    def write(self, data: bytes) -> None:
        """Send ``data`` to the slave side; bytes beyond the backlog are lost, like a UART's."""
        if self._closed:
            return
        if not self._out:
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                n = 0
            data = data[n:]
            if not data:
                return
            self._loop.add_writer(self._master, self._on_writable)
        self._out += data[: max(0, _MAX_BACKLOG - len(self._out))]

    def _on_writable(self) -> None:
        try:
            n = os.write(self._master, self._out)
        except BlockingIOError:
            return
        del self._out[:n]
        if not self._out:
            self._loop.remove_writer(self._master)

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, _READ_CHUNK)
        except BlockingIOError:
            return
        except OSError:  # EIO: no slave side open (cannot happen while we hold it)
            return
        if data:
            self._on_data(data)

    def close(self) -> None:
        """Stop serving and close both descriptors; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._loop.remove_reader(self._master)
        self._loop.remove_writer(self._master)
        os.close(self._master)
        os.close(self._slave)


class _TcpEndpoint:
    """A loopback TCP listener for ``socket://`` URLs; the newest peer replaces the last."""

    def __init__(self, on_data: Callable[[bytes], None]) -> None:
        self._on_data = on_data
        self._server: asyncio.Server | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self.url = ""

    async def start(self, host: str, port: int) -> str:
        self._server = await asyncio.start_server(self._serve, host, port)
        bound_host, bound_port = self._server.sockets[0].getsockname()[:2]
        self.url = f"socket://{bound_host}:{bound_port}"
        return self.url

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        if self._writer is not None:
            self._writer.close()
        self._writer = writer
        try:
            while data := await reader.read(_READ_CHUNK):
                self._on_data(data)
        except (ConnectionError, OSError):
            pass
        finally:
            if task is not None:
                self._tasks.discard(task)
            if self._writer is writer:
                self._writer = None
            writer.close()

    def write(self, data: bytes) -> None:
        if self._writer is not None and not self._writer.is_closing():
            self._writer.write(data)

    def hang_up(self) -> bool:
        """Close the connection of the current peer (it sees EOF); the listener stays, so
        the peer may connect again. False when no peer is connected."""
        writer, self._writer = self._writer, None
        if writer is None:
            return False
        writer.close()
        return True

    async def aclose(self) -> None:
        """Stop listening and hang up on the peer; its serving task ends on the EOF."""
        if self._server is not None:
            self._server.close()
        if self._writer is not None:
            self._writer.close()
        if self._tasks:
            await asyncio.wait(list(self._tasks))
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None


class SimulatedDevice:
    """Base of the serial device simulators: transport, garbage and silence.

    Fault injection shared by every device: :meth:`send_garbage` writes raw bytes to
    the peer now; :meth:`set_silent` makes the device swallow requests without
    answering (a dead controller on a live cable: it still acts on what it reads);
    :meth:`set_unplugged` loses every byte both ways (a pulled cable: the device
    neither hears nor answers, and acts on nothing); :meth:`hang_up` ends the
    connection (on TCP the peer sees EOF and may connect again; a pty is closed for
    good, as a device that vanished).
    """

    def __init__(self) -> None:
        self._pty: PtyEndpoint | None = None
        self._tcp: _TcpEndpoint | None = None
        self._timers: set[asyncio.TimerHandle] = set()  # delayed sends not yet done
        self.silent = False  # True: requests are read and ignored, nothing is answered
        self.unplugged = False  # True: every byte is lost, both ways (a pulled cable)
        self.hang_ups = 0  # connections ended by hang_up()
        self.bytes_in = 0  # bytes received from the peer
        self.bytes_out = 0  # bytes sent to the peer, garbage included

    def open_pty(self) -> str:
        """Serve on a fresh raw pty; return the slave's name for pyserial (``/dev/pts/N``)."""
        if self._pty is None:
            self._pty = PtyEndpoint(self._receive)
        return self._pty.name

    async def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Serve on a loopback TCP port (0 = any free one); return its ``socket://`` URL."""
        if self._tcp is None:
            self._tcp = _TcpEndpoint(self._receive)
            await self._tcp.start(host, port)
        return self._tcp.url

    def send_garbage(self, data: bytes) -> None:
        """Write ``data`` to the peer as is, outside any frame or line."""
        self._write(data)

    def set_silent(self, silent: bool = True) -> None:
        """True: read requests and answer nothing, until set back to False."""
        self.silent = silent

    def set_unplugged(self, unplugged: bool = True) -> None:
        """True: the cable is pulled — bytes from the peer are lost before the device reads
        them and bytes to it are lost too (replies, garbage), until set back to False.
        Unlike :meth:`set_silent`, the device does not act on requests meanwhile."""
        self.unplugged = unplugged

    def hang_up(self) -> None:
        """End the connection now. On TCP (:meth:`serve_tcp`) the current peer sees EOF
        and the listener stays up, so the peer can connect again (a serial-over-TCP
        server restarting); on a pty, the pty is closed for good (the port's reads fail
        with EIO, a reopen finds no device). Counted in :attr:`hang_ups`."""
        self.hang_ups += 1
        if self._tcp is not None:
            self._tcp.hang_up()
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    def send(self, data: bytes) -> None:
        """Send one reply (unless silent)."""
        if not self.silent:
            self._write(data)

    def send_split(self, data: bytes, cut: int, pause_s: float) -> None:
        """Send ``data[:cut]`` now and the rest ``pause_s`` s later (a frame in two pieces)."""
        if self.silent:
            return
        self._write(data[:cut])
        loop = asyncio.get_running_loop()
        handle: asyncio.TimerHandle

        def rest() -> None:
            self._timers.discard(handle)
            self._write(data[cut:])

        handle = loop.call_later(pause_s, rest)
        self._timers.add(handle)

    def data_received(self, data: bytes) -> None:
        """Bytes from the peer (a subclass parses and answers them)."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop serving on the pty (a TCP listener needs :meth:`aclose`); idempotent."""
        for handle in self._timers:
            handle.cancel()
        self._timers.clear()
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    async def aclose(self) -> None:
        """Stop serving on the pty and the TCP listener; idempotent."""
        self.close()
        if self._tcp is not None:
            await self._tcp.aclose()
            self._tcp = None

    def _receive(self, data: bytes) -> None:
        if self.unplugged:
            return  # lost on the pulled cable
        self.bytes_in += len(data)
        self.data_received(data)

    def _write(self, data: bytes) -> None:
        if self.unplugged:
            return
        self.bytes_out += len(data)
        if self._pty is not None:
            self._pty.write(data)
        if self._tcp is not None:
            self._tcp.write(data)
