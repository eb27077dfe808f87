"""Writes that keep the interpreter lock: ``write(2)`` and ``send(2)`` called through
:class:`ctypes.PyDLL`, which, unlike ``os.write`` and ``socket.send``, does not let go of
the GIL for the call.

Why: the loop writes a tick's three commands back to back (docs/daemon.md, "The three
links in step"). ``os.write`` and ``socket.send`` release the interpreter lock around the
system call, and a thread that was waiting for it takes it there: Zenoh's thread with a
sample for the bus, whose callback runs 0.05 ms at the median, 0.12 ms at p99 (longer
when its CPU is taken from it). The loop's thread then waits for it between two writes.
Measured on the benchmark (docs/benchmarks.md, "Writes that keep the interpreter lock"),
the writes' window was 0.23 ms at the median in the ticks a callback overlapped, against
0.10 ms in the others, and nine of the ten widest windows were such ticks. Holding the lock
for the call closes that door: the callback runs once the loop lets go after the writes.

Only for descriptors in non-blocking mode (:func:`usable` says whether one is): a call
that holds the lock must never wait. Both functions behave as their ``os`` and ``socket``
counterparts do on such a descriptor: they return the bytes the kernel took, raise
``BlockingIOError`` when it took none, and ``OSError`` (with its errno) on any other
failure; ``EINTR`` is raised too (the caller retries later, as for ``EAGAIN``), not
retried here. Where the C library's functions cannot be found (not a POSIX system),
:data:`AVAILABLE` is False and the callers use ``os.write`` and ``socket.send``.
"""

from __future__ import annotations

import ctypes
import os
import socket
from collections.abc import Callable

__all__ = ["AVAILABLE", "send", "usable", "write"]

_MSG_FLAGS = getattr(socket, "MSG_NOSIGNAL", 0) | getattr(socket, "MSG_DONTWAIT", 0)


def _load() -> tuple[Callable[..., int] | None, Callable[..., int] | None]:
    if not hasattr(os, "get_blocking"):  # what usable() reads a descriptor's mode with
        return None, None
    try:
        libc = ctypes.PyDLL(None, use_errno=True)  # the process's own symbols: libc's
        c_write, c_send = libc.write, libc.send
    except (OSError, AttributeError, TypeError):
        return None, None
    c_write.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t]
    c_write.restype = ctypes.c_ssize_t
    c_send.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int]
    c_send.restype = ctypes.c_ssize_t
    return c_write, c_send


_C_WRITE, _C_SEND = _load()

AVAILABLE: bool = _C_WRITE is not None and _C_SEND is not None
"""Whether :func:`write` and :func:`send` can be used here."""


def usable(fd: int) -> bool:
    """Whether :func:`write` and :func:`send` may be used on descriptor ``fd``: they are
    available here, and ``fd`` is open (≥ 0) and non-blocking (``O_NONBLOCK``)."""
    return AVAILABLE and fd >= 0 and not os.get_blocking(fd)


def _result(n: int) -> int:
    if n < 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code))  # EAGAIN becomes BlockingIOError
    return n


def write(fd: int, data: bytes) -> int:
    """``write(2)`` of ``data`` to the non-blocking descriptor ``fd``, holding the GIL;
    the bytes taken (see the module docstring for the errors)."""
    assert _C_WRITE is not None, "heldwrite.write is not available here (AVAILABLE)"
    return _result(_C_WRITE(fd, bytes(data), len(data)))


def send(fd: int, data: bytes) -> int:
    """``send(2)`` of ``data`` on the stream socket ``fd`` (``MSG_DONTWAIT``, no
    ``SIGPIPE``), holding the GIL; the bytes taken (see the module docstring for the
    errors)."""
    assert _C_SEND is not None, "heldwrite.send is not available here (AVAILABLE)"
    return _result(_C_SEND(fd, bytes(data), len(data), _MSG_FLAGS))
