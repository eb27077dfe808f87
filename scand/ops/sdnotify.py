"""systemd's service notification protocol (``sd_notify``) in plain Python, and the daemon's
heartbeat on top of it.

Under a ``Type=notify`` unit systemd passes the service:

- ``NOTIFY_SOCKET``: a unix datagram socket, a file-system path (``/run/systemd/notify``) or,
  with a leading ``@``, a name in the abstract namespace. A notification is one datagram of
  ``KEY=value`` lines: ``READY=1`` (start-up done), ``STATUS=text`` (shown by
  ``systemctl status``), ``WATCHDOG=1`` (a keep-alive ping), ``STOPPING=1`` (shutting down);
- ``WATCHDOG_USEC``: the watchdog timeout (µs, from ``WatchdogSec=``): a service that sends
  no ``WATCHDOG=1`` for that long is killed (SIGABRT) and, under ``Restart=on-failure``,
  restarted. It applies to this process only when ``WATCHDOG_PID`` is unset or our pid.

:class:`Notifier` sends those datagrams. It is a no-op when ``NOTIFY_SOCKET`` is unset (a
terminal, a test, a container without systemd), and it never raises into the daemon on a
send error: a failed send is counted (:attr:`Notifier.errors`), logged once, and the caller
goes on. One non-blocking socket is opened at the first send and kept until
:meth:`Notifier.close`; each notification costs one ``sendto`` system call.

:class:`Heartbeat` is what the fixed-rate loop calls once a tick (no system call unless one
is due): ``WATCHDOG=1`` at most every half ping period, and only after a tick that ran on
time, so a stalled loop stops pinging and systemd's watchdog fires; ``STATUS=`` with live
figures at most once a second (and only when the text changed). See docs/deployment.md.
"""

from __future__ import annotations

import math
import os
import re
import socket
from collections.abc import Callable, Mapping
from typing import Self

import structlog

__all__ = ["Heartbeat", "Notifier"]

_FIELD_RE = re.compile(r"^[A-Z][A-Z0-9_]*$")  # sd_notify's variable names, as in the env


def _sockaddr(address: str) -> str:
    """The ``AF_UNIX`` address of ``NOTIFY_SOCKET``'s value: a path, or ``@name`` → the
    abstract name (a leading NUL). ``ValueError`` for anything else (as ``sd_notify``)."""
    if address.startswith("@") and len(address) > 1:
        return "\0" + address[1:]
    if address.startswith("/"):
        return address
    raise ValueError(f"NOTIFY_SOCKET {address!r} is neither an absolute path nor @name")


class Notifier:
    """Sends ``sd_notify`` datagrams to ``address`` (``NOTIFY_SOCKET``'s value; None:
    every call is a no-op). ``watchdog_usec``: the watchdog timeout (µs) that applies to
    this process, None or ≤ 0 when there is none.

    Use :meth:`from_env` under systemd. Not thread-safe: call it from one thread (the
    loop's). Every send method returns whether a datagram went out.
    """

    def __init__(self, address: str | None = None, *, watchdog_usec: int | None = None) -> None:
        self.address = address or None  # NOTIFY_SOCKET as given ("/path" or "@name")
        self.watchdog_usec = watchdog_usec if watchdog_usec and watchdog_usec > 0 else None
        self.sent = 0  # datagrams sent
        self.errors = 0  # sends that failed (the socket is gone, full, refused …)
        self._sock: socket.socket | None = None
        self._logged = False  # the first error has been logged
        self._log = structlog.get_logger("scand.ops.sdnotify")
        self._addr: str | None = None
        self._bad: str | None = None  # why address cannot be used
        if self.address is not None:
            try:
                self._addr = _sockaddr(self.address)
            except ValueError as exc:
                self._bad = str(exc)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, *,
                 pid: int | None = None) -> Notifier:
        """The notifier systemd asked for: ``NOTIFY_SOCKET``, and ``WATCHDOG_USEC`` when
        ``WATCHDOG_PID`` is unset or equals ``pid`` (default ``os.getpid()``). A malformed
        ``WATCHDOG_USEC`` or ``WATCHDOG_PID`` means no watchdog (as ``sd_watchdog_enabled``).
        ``environ`` defaults to ``os.environ``; nothing is removed from it."""
        env = os.environ if environ is None else environ
        pid = os.getpid() if pid is None else pid
        usec: int | None = None
        try:
            usec = int(env.get("WATCHDOG_USEC", "") or 0) or None
            watchdog_pid = env.get("WATCHDOG_PID", "")
            if watchdog_pid and int(watchdog_pid) != pid:
                usec = None  # the watchdog is another process's (our parent's, a wrapper's)
        except ValueError:
            usec = None
        return cls(env.get("NOTIFY_SOCKET") or None, watchdog_usec=usec)

    # ------------------------------------------------------------------ state

    @property
    def enabled(self) -> bool:
        """Whether notifications go anywhere (``NOTIFY_SOCKET`` was given)."""
        return self.address is not None

    @property
    def watchdog_timeout_s(self) -> float | None:
        """The watchdog timeout (s, ``WATCHDOG_USEC``), None without a watchdog for us."""
        return None if self.watchdog_usec is None or not self.enabled \
            else self.watchdog_usec / 1e6

    @property
    def watchdog_interval_s(self) -> float | None:
        """The usual ping period (s): half the watchdog timeout; None without a watchdog."""
        timeout = self.watchdog_timeout_s
        return None if timeout is None else timeout / 2.0

    # ------------------------------------------------------------------ sending

    def notify(self, **fields: object) -> bool:
        """Send one datagram of ``KEY=value`` lines, in the order given (``READY=1``:
        ``notify(READY=1)``). ``True`` → ``1``, ``False`` → ``0``; a newline in a value
        becomes a space (one field a line). ``ValueError`` for a key that is not
        ``[A-Z][A-Z0-9_]*`` (a programming error); a send error never raises."""
        lines = []
        for key, value in fields.items():
            if not _FIELD_RE.match(key):
                raise ValueError(f"sd_notify field {key!r} is not an upper-case name")
            text = ("1" if value else "0") if isinstance(value, bool) else str(value)
            lines.append(f"{key}={text.replace(chr(10), ' ')}")
        if not self.enabled or not lines:
            return False
        return self._send("\n".join(lines).encode("utf-8"))

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (start-up is complete), with ``STATUS=`` when ``status`` is given."""
        return self.notify(READY=1) if status is None else self.notify(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        """``STATUS=text``: one line shown by ``systemctl status``."""
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        """``WATCHDOG=1``, a keep-alive; sent only when a watchdog applies to us."""
        if self.watchdog_usec is None:
            return False
        return self.notify(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1`` (shutting down), with ``STATUS=`` when ``status`` is given."""
        return self.notify(STOPPING=1) if status is None \
            else self.notify(STOPPING=1, STATUS=status)

    def _send(self, data: bytes) -> bool:
        try:
            if self._bad is not None:
                raise ValueError(self._bad)
            assert self._addr is not None
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                sock.setblocking(False)  # a full socket is an error, never a stalled loop
                self._sock = sock
            self._sock.sendto(data, self._addr)
        except (OSError, ValueError) as exc:
            self.errors += 1
            if not self._logged:
                self._logged = True
                self._log.warning("sd_notify failed (said once; later failures are counted)",
                                  socket=self.address, error=f"{type(exc).__name__}: {exc}")
            return False
        self.sent += 1
        return True

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Close the socket (a later send opens a new one)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class Heartbeat:
    """The loop's notifications: throttled ``WATCHDOG=1`` and ``STATUS=``, ``STOPPING=1``.

    ``period_s`` is the loop's tick period Δt (s). :meth:`tick` is called at the end of
    every tick with its start time ``now`` (s, the loop's monotonic clock) and how late it
    started (``late_s``, s). It pings when half the notifier's ping period has passed since
    the last ping *and* the tick ran on time (started less than ``late_limit_s``, default
    Δt/2, after its deadline): a loop that stalls, or falls a tick behind, stops pinging, and
    systemd kills it after ``WatchdogSec``. ``status()`` gives the live ``STATUS=`` text,
    sent at most every ``status_every_s`` (s) and only when it changed. Nothing here makes a
    system call unless a notification is due.
    """

    def __init__(self, notifier: Notifier, *, period_s: float,
                 status: Callable[[], str] | None = None, status_every_s: float = 1.0,
                 late_limit_s: float | None = None) -> None:
        self.notifier = notifier
        self.period_s = period_s  # s, the loop's Δt
        self.late_limit_s = 0.5 * period_s if late_limit_s is None else late_limit_s  # s
        self.status_every_s = status_every_s  # s, least interval between two STATUS=
        self._status = status
        interval = notifier.watchdog_interval_s
        self.ping_every_s = None if interval is None else interval / 2.0  # s
        self.pings = 0  # WATCHDOG=1 sent
        self.withheld = 0  # pings that were due but withheld: the tick was late
        self.stopped = False  # STOPPING=1 was sent
        self._next_ping = -math.inf if self.ping_every_s is not None else math.inf  # s
        self._next_status = -math.inf if notifier.enabled and status else math.inf  # s
        self._last_status: str | None = None
        timeout = notifier.watchdog_timeout_s
        if timeout is not None and 2.0 * period_s > timeout:
            structlog.get_logger("scand.ops.sdnotify").warning(
                "the systemd watchdog timeout is short for the tick period: give WatchdogSec "
                "at least four ticks", watchdog_s=timeout, dt_s=period_s)

    def tick(self, now: float, late_s: float) -> None:
        """A tick that started at ``now`` (s), ``late_s`` (s) after its deadline, is done."""
        if now >= self._next_ping:
            if late_s <= self.late_limit_s:
                self.notifier.watchdog()
                self.pings += 1
                assert self.ping_every_s is not None
                self._next_ping = now + self.ping_every_s
            else:
                self.withheld += 1  # the next tick on time pings
        if now >= self._next_status:
            self._next_status = now + self.status_every_s
            assert self._status is not None
            text = self._status()
            if self.stopped:
                text = f"stopping; {text}"
            if text != self._last_status:
                self._last_status = text
                self.notifier.status(text)

    def ready(self, status: str | None = None) -> None:
        """``READY=1`` (with ``status``): the daemon is up and about to tick."""
        self.notifier.ready(status)

    def stopping(self, status: str = "stopping: bringing the table to rest") -> None:
        """``STOPPING=1`` with ``status``, once (later calls do nothing)."""
        if not self.stopped:
            self.stopped = True
            self.notifier.stopping(status)
