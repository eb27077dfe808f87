"""An asyncio frame stream over one pyserial port: no threads, no pyserial-asyncio.

:func:`open_serial` opens a port by pyserial URL (a device path such as
``/dev/ttyUSB0`` or a pty's ``/dev/pts/N``, or ``socket://host:port``) with
``timeout=0`` and watches its file descriptor with ``loop.add_reader``. Each chunk
read goes through the link's *framer* (:class:`Framer`: ``feed(bytes) -> frames``)
at once, so framing errors are counted the moment the bytes arrive; the complete
frames wait in a bounded queue for :meth:`SerialStream.read_frame`.

Writes go straight to the descriptor, holding the interpreter lock where the descriptor is
non-blocking (:mod:`scand.links.heldwrite`: no other thread slips in between a tick's
writes); what the kernel does not take at once is kept (at most :data:`MAX_WRITE_BUFFER`
bytes) and flushed with ``loop.add_writer``.
pyserial's own ``write`` is not used: with ``write_timeout=0`` it spins on
``EAGAIN``, with any other timeout it blocks the loop.

``loop://`` has no ``fileno()`` and cannot be watched; it is refused.

RS485: ``rs485=True`` asks the kernel driver for RS485 mode (RTS high while sending,
low while receiving). A port without kernel RS485 support (a pty, most USB
adapters without it) refuses; that becomes a :class:`~scand.links.errors.LinkError`
naming the port, and the port is closed again.

Errors: a port that cannot be opened, or fails or hangs up later, raises
:class:`~scand.links.errors.LinkDown` from every call until the link opens a new
stream. Nothing here raises anything outside :mod:`scand.links.errors`.

:class:`RequestLink` is the request/response machinery the table and probe links
share: one request in flight, a deadline of ``timeout_s`` for the whole request, stale
replies dropped and counted, requests prepared apart from their sending (:class:`Request`:
written in the call that sends it when the link is free), the flight recorder and the
``on_event`` callback; also the first request that checks a freshly opened port
(``RequestLink._open_checked``) and the factories' last step, :func:`open_with_simulator`.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import socket
from collections import deque
from collections.abc import Awaitable, Callable, Generator
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import serial
import serial.rs485
import structlog

from scand.links import heldwrite
from scand.links.errors import LinkDown, LinkError, LinkTimeout
from scand.links.recorder import FlightRecorder

__all__ = [
    "MAX_WRITE_BUFFER",
    "EventCallback",
    "Framer",
    "RejectedError",
    "Request",
    "SerialStream",
    "open_serial",
    "open_with_simulator",
]

F = TypeVar("F")
F_co = TypeVar("F_co", covariant=True)

EventCallback = Callable[[str, str], None]
"""``on_event(kind, reason)``, the same shape as the robot link's: ``kind`` is a short
name (``"link_down"``, ``"timeout"``, ``"dropped"`` …), ``reason`` human-readable."""

MAX_WRITE_BUFFER = 64 * 1024
"""Bytes the kernel has not taken yet beyond which the port counts as stuck (LinkDown)."""

_READ_CHUNK = 4096  # bytes per read call
_MAX_FRAMES = 64  # complete frames queued before the oldest is dropped


class RejectedError(LinkError):
    """The device answered and refused the request (a NAK); ``code`` names why."""

    def __init__(self, message: str, code: str) -> None:
        super().__init__(message)
        self.code = code


class Framer(Protocol[F_co]):
    """Turns received bytes into frames; never raises on any input."""

    def feed(self, data: bytes) -> list[F_co]:
        """Add received bytes; return the frames they complete, in stream order."""
        ...


class SerialStream(Generic[F]):
    """Frames in, bytes out, over one open pyserial port (see the module docstring).

    Belongs to the running asyncio loop it was opened on; not thread-safe.
    """

    def __init__(
        self,
        port: serial.SerialBase,
        url: str,
        framer: Framer[F],
        on_down: Callable[[str], None] | None = None,
    ) -> None:
        self.url = url
        self._port = port
        self._on_down = on_down  # called once with the reason when the port fails
        self._fd: int = port.fileno()
        self._write_fd = heldwrite.write if heldwrite.usable(self._fd) else os.write
        self._framer = framer
        self._loop = asyncio.get_running_loop()
        self._frames: deque[F] = deque()
        self._waiter: asyncio.Future[None] | None = None
        self._out = bytearray()
        self._down: str | None = None  # why the stream is down; None while open
        self.frames_overflowed = 0  # frames dropped because nobody read them
        self._loop.add_reader(self._fd, self._on_readable)

    @property
    def is_open(self) -> bool:
        """True until the stream is closed or the port failed."""
        return self._down is None

    @property
    def down_reason(self) -> str | None:
        """Why the stream is down (closed, read or write failure), or None while open."""
        return self._down

    # ------------------------------------------------------------------ reading

    def feed(self, data: bytes) -> None:
        """Pass received bytes through the framer and queue the frames they complete."""
        frames = self._framer.feed(data)
        if not frames:
            return
        self._frames.extend(frames)
        while len(self._frames) > _MAX_FRAMES:
            self._frames.popleft()
            self.frames_overflowed += 1
        self._wake()

    async def read_frame(self) -> F:
        """The next complete frame (waits for one); LinkDown once the stream is down."""
        while not self._frames:
            if self._down is not None:
                raise LinkDown(f"{self.url}: {self._down}")
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._frames.popleft()

    def discard_frames(self) -> int:
        """Drop every queued frame (stale answers); return how many were dropped."""
        n = len(self._frames)
        self._frames.clear()
        return n

    def _on_readable(self) -> None:
        try:
            data = self._port.read(_READ_CHUNK)
        except (serial.SerialException, OSError) as exc:
            self._fail(f"port failed: {exc}")
            return
        if data:
            self.feed(data)

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    # ------------------------------------------------------------------ writing

    def write(self, data: bytes) -> None:
        """Queue ``data`` for sending (sent at once where the kernel takes it)."""
        if self._down is not None:
            raise LinkDown(f"{self.url}: {self._down}")
        if self._out:  # keep order behind what is still waiting
            self._out += data
        else:
            n = self._os_write(data)
            if n is None:
                raise LinkDown(f"{self.url}: {self._down}")
            if n < len(data):
                self._out += data[n:]
                self._loop.add_writer(self._fd, self._on_writable)
        if len(self._out) > MAX_WRITE_BUFFER:
            self._fail(f"write stuck: {len(self._out)} bytes not taken by the port")
            raise LinkDown(f"{self.url}: {self._down}")

    def _on_writable(self) -> None:
        n = self._os_write(bytes(self._out))
        if n is None:
            return
        del self._out[:n]
        if not self._out:
            self._loop.remove_writer(self._fd)

    def _os_write(self, data: bytes) -> int | None:
        """Bytes the kernel took (0 when it would block); None after a failure."""
        try:
            return self._write_fd(self._fd, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            if exc.errno == errno.EINTR:
                return 0
            self._fail(f"write failed: {exc}")
            return None

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Stop watching the port and close it; idempotent (``on_down`` is not called)."""
        self._on_down = None
        self._fail("closed")

    def _fail(self, reason: str) -> None:
        """Mark the stream down, close the port, wake a reader; tell ``on_down`` once."""
        if self._down is not None:
            return
        self._down = reason
        self._loop.remove_reader(self._fd)
        self._loop.remove_writer(self._fd)
        self._out.clear()
        _close_port(self._port)
        self._wake()
        if self._on_down is not None:
            self._on_down(reason)


def open_serial(
    url: str,
    baudrate: int,
    *,
    rs485: bool = False,
    framer: Framer[F],
    on_down: Callable[[str], None] | None = None,
) -> SerialStream[F]:
    """Open ``url`` at ``baudrate`` (bit/s, 8N1) for the running loop; frames by ``framer``.

    ``on_down(reason)`` is called once if the port fails later (not on :meth:`close`).

    Raises :class:`LinkDown` when the port cannot be opened (missing device, busy,
    refused socket) or cannot be watched (``loop://``), and :class:`LinkError` when
    ``rs485`` is asked of a port that has no RS485 mode. Must be called with an
    asyncio loop running.
    """
    asyncio.get_running_loop()  # fail before opening anything
    try:
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise LinkDown(f"{url}: cannot open the port: {exc}") from exc
    try:
        if rs485:
            _enable_rs485(port, url)
        try:
            port.fileno()
        except (AttributeError, NotImplementedError, OSError, ValueError) as exc:
            raise LinkDown(f"{url}: the port has no file descriptor to watch ({exc})") from exc
        port.reset_input_buffer()  # bytes from before we opened belong to nobody
        return SerialStream(port, url, framer, on_down)
    except BaseException:
        port.close()
        raise


def _close_port(port: serial.SerialBase) -> None:
    """Close ``port`` without blocking the loop; errors are moot (the port is gone).

    pyserial's ``socket://`` ``close()`` sleeps 0.3 s "in case of quick reconnects",
    which would stall every link on the loop: its socket is closed here directly.
    """
    sock = getattr(port, "_socket", None)
    if isinstance(sock, socket.socket):
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_RDWR)
        sock.close()
        port._socket = None  # what pyserial's own close() leaves behind, minus the sleep
        port.is_open = False
        return
    with contextlib.suppress(serial.SerialException, OSError):
        port.close()


def _enable_rs485(port: serial.SerialBase, url: str) -> None:
    """Kernel RS485 mode: RTS asserted while transmitting, released for receiving."""
    try:
        port.rs485_mode = serial.rs485.RS485Settings(rts_level_for_tx=True, rts_level_for_rx=False)
    except (ValueError, OSError, serial.SerialException) as exc:
        raise LinkError(
            f"{url}: cannot enable RS485 mode ({exc}); the port needs a kernel driver with "
            "RS485 support, or set rs485 = false for a plain serial line"
        ) from exc


@dataclass
class RequestStats:
    """Counters of a request/response link (framing counters live beside these)."""

    frames_out: int = 0  # requests written
    stale_replies: int = 0  # good replies that answered no pending request
    timeouts: int = 0  # requests that got no usable reply within timeout_s
    naks: int = 0  # requests the device refused


class _Turn:
    """A FIFO mutex of one link whose free turn can be taken without awaiting.

    ``asyncio.Lock`` can only be taken by awaiting it; a :class:`Request` written in the
    call that sends it needs the turn there and then, or not at all. The turn passes
    to the waiters in the order they asked.
    """

    def __init__(self) -> None:
        self._held = False
        self._waiters: deque[asyncio.Future[None]] = deque()

    def try_take(self) -> bool:
        """Take the turn if it is free and nobody waits for it; True if taken."""
        if self._held or self._waiters:
            return False
        self._held = True
        return True

    async def take(self) -> None:
        """Wait for the turn and take it."""
        if self.try_take():
            return
        waiter = asyncio.get_running_loop().create_future()
        self._waiters.append(waiter)
        try:
            await waiter
        except asyncio.CancelledError:
            if waiter.done() and not waiter.cancelled():  # handed over, then cancelled
                self.give()
            else:
                with contextlib.suppress(ValueError):
                    self._waiters.remove(waiter)
            raise

    def give(self) -> None:
        """Give the turn back: to the first live waiter, else free."""
        while self._waiters:
            waiter = self._waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)  # the turn stays held: it is the waiter's now
                return
        self._held = False


R = TypeVar("R")


class Request(Generic[F, R]):
    """One request to a :class:`RequestLink`, checked and encoded, not yet written.

    :meth:`send` hands it to the link: when nothing else is in flight the bytes go to
    the OS in that very call (``written``), else when the link's turn comes. Awaiting
    the request (after :meth:`send`) gives its answer of type ``R``, or raises what went
    wrong: :class:`LinkDown`, :class:`LinkTimeout` (``timeout_s`` from :meth:`send`, for
    the turn, the write and the reply), or what the link's answer check raises. A link
    whose commands must go out together (the daemon's three each tick) prepares them
    all, then sends them back to back.
    """

    def __init__(
        self,
        link: RequestLink[F],
        data: bytes,
        what: str,
        accept: Callable[[F], bool],
        answer: Callable[[F, float], R],
        on_sent: Callable[[], None] | None = None,
    ) -> None:
        self._link = link
        self._data = data
        self.what = what  # names the request in messages ("SETPOINT seq 4")
        self._accept = accept  # takes the reply that answers this request
        self._answer = answer  # (reply, round trip in s) -> the request's answer
        self._on_sent = on_sent  # runs once the bytes are written
        self.written = False  # True once the bytes are handed to the OS
        self._t0 = 0.0  # s, loop time just before the write
        self._deadline = 0.0  # s, loop time by which the whole request must be done
        self._stream: SerialStream[F] | None = None  # the stream written to
        self._error: LinkDown | None = None  # a failed write in send()
        self._holds_turn = False
        self._task: asyncio.Task[R] | None = None

    def send(self) -> Request[F, R]:
        """Hand the request to the link (once); never raises: failures come with the answer."""
        if self._task is not None:
            raise RuntimeError(f"{self.what} sent twice")
        loop = asyncio.get_running_loop()
        self._deadline = loop.time() + self._link.timeout_s
        if self._link._turn.try_take():
            self._holds_turn = True
            try:
                self._write(loop)
            except LinkDown as exc:
                self._error = exc
        self._task = loop.create_task(self._finish(), name=f"{self._link.device} {self.what}")
        self._task.add_done_callback(self._release)  # before any awaiter's wake-up
        return self

    def __await__(self) -> Generator[Any, None, R]:
        if self._task is None:
            raise RuntimeError(f"{self.what} awaited before send()")
        return self._task.__await__()

    def _write(self, loop: asyncio.AbstractEventLoop) -> None:
        link = self._link
        stream = link._live_stream()
        if stale := stream.discard_frames():
            link._stale(stale, "left over before the request")
        self._t0 = loop.time()
        stream.write(self._data)
        self.written = True
        self._stream = stream
        link.recorder.record_out(self._data)
        link.stats.frames_out += 1
        if self._on_sent is not None:
            self._on_sent()

    async def _finish(self) -> R:
        link = self._link
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout_at(self._deadline):
                if self._error is not None:
                    raise self._error
                if not self._holds_turn:
                    await link._turn.take()
                    self._holds_turn = True
                    self._write(loop)
                stream = self._stream
                assert stream is not None
                while not self._accept(reply := await stream.read_frame()):
                    link._stale(1, f"{reply!r} while waiting for the reply to {self.what}")
                rtt = loop.time() - self._t0
        except TimeoutError:
            link.stats.timeouts += 1
            lost = "no reply to" if self.written else "link busy, not sent:"
            reason = f"{lost} {self.what} within {link.timeout_s:g} s"
            link.recorder.note(reason)
            link._event("timeout", reason)
            raise LinkTimeout(f"{link.device} {link.url}: {reason}") from None
        except LinkDown as exc:  # reported by _port_failed when the port failed
            link.recorder.note(str(exc))
            raise
        return self._answer(reply, rtt)

    def _release(self, task: asyncio.Task[R]) -> None:
        if self._holds_turn:
            self._holds_turn = False
            self._link._turn.give()
        if not task.cancelled():
            task.exception()  # marked retrieved: its failure is for whoever awaits it, if any


class RequestLink(Generic[F]):
    """One request in flight at a time over a :class:`SerialStream` (base of the links).

    ``device`` names the link in messages and the recorder (``"table"``, ``"probe"``);
    ``timeout_s`` bounds each whole request: waiting for the link, writing, the reply.
    A subclass opens its stream with :meth:`_open_stream`, prepares its requests with
    :meth:`_request` (a :class:`Request`: sent now or later, then awaited) and reports
    its framer's drops through :meth:`_dropped`.
    """

    def __init__(
        self,
        device: str,
        url: str,
        timeout_s: float,
        stats: RequestStats,
        *,
        on_event: EventCallback | None = None,
        recorder: FlightRecorder | None = None,
    ) -> None:
        self.device = device
        self.url = url
        self.timeout_s = timeout_s  # s, longest wait of one call
        self.stats = stats
        self.recorder = recorder if recorder is not None else FlightRecorder(device)
        self._on_event = on_event
        self._stream: SerialStream[F] | None = None
        self._turn = _Turn()  # one request in flight
        self._log = structlog.get_logger(f"scand.links.{device}").bind(url=url)

    @property
    def is_open(self) -> bool:
        """True between a successful ``open()`` and :meth:`close` or a port failure."""
        return self._stream is not None and self._stream.is_open

    def close(self) -> None:
        """Close the port; calls after this raise LinkDown until the link opens again."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def _open_stream(self, baudrate: int, framer: Framer[F], *, rs485: bool = False) -> None:
        self.close()
        self._stream = open_serial(
            self.url, baudrate, rs485=rs485, framer=framer, on_down=self._port_failed
        )

    async def _open_checked(
        self,
        baudrate: int,
        framer: Framer[F],
        check: Callable[[], Awaitable[object]],
        who: str,
        *,
        rs485: bool = False,
    ) -> None:
        """Open the stream and ask ``check()``, the device's first request; if that raises,
        close the port again and re-raise, else report ``"link_up"`` (``who`` answers)."""
        self._open_stream(baudrate, framer, rs485=rs485)
        try:
            await check()
        except BaseException:
            self.close()
            raise
        self._event("link_up", f"{who} on {self.url} answers")

    def _port_failed(self, reason: str) -> None:
        message = f"{self.device} {self.url}: {reason}"
        self.recorder.note(message)
        self._event("link_down", message)

    def _request(
        self,
        data: bytes,
        what: str,
        accept: Callable[[F], bool],
        answer: Callable[[F, float], R],
        *,
        on_sent: Callable[[], None] | None = None,
    ) -> Request[F, R]:
        """A request writing ``data``, answered by the first reply ``accept`` takes.

        Replies ``accept`` refuses are stale (dropped, counted). ``answer(reply, rtt)``
        turns the reply and the round trip (s) into the request's answer; ``on_sent``
        runs once the request is written.
        """
        return Request(self, data, what, accept, answer, on_sent)

    def _rejected(self, what: str, code: str) -> RejectedError:
        """Count and report a refusal; return the error to raise."""
        self.stats.naks += 1
        reason = f"{self.device} refused {what}: {code}"
        self.recorder.note(reason)
        self._event("nak", reason)
        return RejectedError(f"{self.device} {self.url}: {reason}", code)

    def _dropped(self, reason: str, raw: bytes) -> None:
        """What a framer dropped: into the recorder, out as a ``"dropped"`` event."""
        self.recorder.record_in(raw)
        self.recorder.note(f"dropped {reason}")
        self._event("dropped", f"{self.device}: dropped {reason}")

    def _live_stream(self) -> SerialStream[F]:
        if self._stream is None:
            raise LinkDown(f"{self.device} {self.url}: link not open")
        if not self._stream.is_open:
            raise LinkDown(f"{self.device} {self.url}: {self._stream.down_reason}")
        return self._stream

    def _stale(self, n: int, why: str) -> None:
        self.stats.stale_replies += n
        reason = f"{n} stale {self.device} repl{'y' if n == 1 else 'ies'} dropped: {why}"
        self.recorder.note(reason)
        self._event("stale", reason)

    def _event(self, kind: str, reason: str) -> None:
        if kind in ("timeout", "link_down", "nak"):
            self._log.warning(f"{self.device} link", kind=kind, reason=reason)
        if self._on_event is None:
            return
        try:
            self._on_event(kind, reason)
        except Exception:  # a broken callback must not take the link down
            self._log.exception(f"{self.device} link on_event callback failed", kind=kind)


class _Closable(Protocol):
    def close(self) -> None: ...


class _Openable(_Closable, Protocol):
    async def open(self) -> None: ...


_L = TypeVar("_L", bound=_Openable)
_S = TypeVar("_S", bound=_Closable)


async def open_with_simulator(link: _L, simulator: _S | None) -> tuple[_L, _S | None]:
    """Open ``link`` (an ``open_*_link`` factory's last step); return ``(link, simulator)``.

    If opening fails, close the link and the simulator (``None``: there is none) and re-raise.
    """
    try:
        await link.open()
    except BaseException:
        link.close()
        if simulator is not None:
            simulator.close()
        raise
    return link, simulator
