"""Logging set-up: structlog, JSON lines for journald or a readable console.

:func:`configure_logging` is called once by the command line, never by the library:
``log_format = "json"`` writes one JSON object a line (what journald and log shippers
read), ``"console"`` a readable line (coloured on a terminal), and ``"auto"`` picks JSON
unless both stdout and the log stream are terminals. JSON is encoded by msgspec (fast,
full-precision floats, any value it cannot encode written with ``str``) through
:func:`msgspec_dumps`, which takes and ignores the extra keywords structlog's
``JSONRenderer`` passes its serializer.

Every line carries ``timestamp`` (ISO 8601, UTC), ``level``, ``logger`` (when one was named)
and ``event``; exceptions are rendered into the line (``exception``), so one line is one
record. Logs go to stderr: stdout stays free for a command's own output.
"""

from __future__ import annotations

import atexit
import collections
import logging
import sys
import threading
from typing import Any, Literal, TextIO

import msgspec
import structlog

__all__ = ["LogFormat", "configure_logging", "msgspec_dumps", "resolve_format"]

LogFormat = Literal["auto", "json", "console"]

_ENCODER = msgspec.json.Encoder(enc_hook=str)


def msgspec_dumps(obj: Any, **_ignored: Any) -> str:
    """``obj`` as one line of JSON (msgspec; unknown types via ``str``). Extra keywords
    (structlog passes ``default=``) are accepted and ignored."""
    return _ENCODER.encode(obj).decode("utf-8")


def _isatty(stream: object) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(callable(isatty) and isatty())
    except (OSError, ValueError):  # a closed or detached stream
        return False


def resolve_format(log_format: LogFormat, stream: TextIO) -> Literal["json", "console"]:
    """``"auto"`` → ``"console"`` when stdout and ``stream`` are both terminals, else
    ``"json"`` (under journald neither is); ``"json"`` and ``"console"`` as they are."""
    if log_format == "auto":
        return "console" if _isatty(sys.stdout) and _isatty(stream) else "json"
    return log_format


def _logger_name(logger: Any, _method: str, event_dict: dict[str, Any]) -> dict[str, Any]:
    """Add ``logger``: the name given to ``structlog.get_logger(name)``, if any."""
    name = getattr(logger, "name", None)
    if name and "logger" not in event_dict:
        event_dict["logger"] = name
    return event_dict


def configure_logging(log_format: LogFormat = "auto", *, level: str | int = "info",
                      stream: TextIO | None = None,
                      background: bool = False) -> Literal["json", "console"]:
    """Configure structlog for the whole process; return the format chosen.

    ``level``: the least level written (``"debug"``, ``"info"``, ``"warning"`` …);
    ``stream``: where lines go (default: ``sys.stderr``, looked up at every line).
    ``background``: lines are handed to a writer thread (:class:`BackgroundWriter`), so
    a slow reader of the stream (a pipe, journald) never holds up the caller: the daemon's
    loop logs without ever waiting on the write.
    """
    out: TextIO = stream if stream is not None else _Stderr()  # type: ignore[assignment]
    if background:
        out = BackgroundWriter(out)  # type: ignore[assignment]
    fmt = resolve_format(log_format, out)
    min_level = logging.getLevelName(level.upper()) if isinstance(level, str) else level
    if not isinstance(min_level, int):
        raise ValueError(f"unknown log level {level!r}")
    shared: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        _logger_name,
        structlog.processors.StackInfoRenderer(),
    ]
    renderer: Any
    if fmt == "json":
        shared.append(structlog.processors.format_exc_info)
        renderer = structlog.processors.JSONRenderer(serializer=msgspec_dumps)
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=_isatty(out))
    structlog.configure(
        processors=[*shared, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(min_level),
        logger_factory=_NamedPrintLoggerFactory(out),
        cache_logger_on_first_use=False,
    )
    return fmt


class BackgroundWriter:
    """A text stream whose writes are queued and written by one daemon thread.

    At most ``max_lines`` pieces wait; beyond that they are dropped and counted, and a line
    saying how many were dropped is written once the queue has room again (the caller is
    never held up, and memory stays bounded). :meth:`flush` waits (at most ``timeout_s``)
    until everything queued is written, then flushes the stream; it is registered to run at
    exit.
    """

    def __init__(self, stream: TextIO, max_lines: int = 10_000, timeout_s: float = 2.0) -> None:
        self._stream = stream
        self._max = max_lines
        self._timeout_s = timeout_s
        self._cond = threading.Condition()
        self._pending: collections.deque[str] = collections.deque()
        self._busy = False
        self._dropped = 0
        self._thread = threading.Thread(target=self._run, name="scand-log", daemon=True)
        self._thread.start()
        atexit.register(self.flush)

    def write(self, text: str) -> int:
        with self._cond:
            if len(self._pending) >= self._max:
                self._dropped += 1
            else:
                self._pending.append(text)
                self._cond.notify()
        return len(text)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending:
                    self._busy = False
                    self._cond.notify_all()
                    self._cond.wait()
                self._busy = True
                batch, self._pending = self._pending, collections.deque()
                dropped, self._dropped = self._dropped, 0
            try:
                if dropped:
                    self._stream.write(f"scand: {dropped} log lines dropped (the log stream was "
                                       "too slow)\n")
                self._stream.write("".join(batch))
                self._stream.flush()
            except (OSError, ValueError):  # the stream is gone (closed at exit): nothing to do
                pass

    def flush(self) -> None:
        with self._cond:
            self._cond.wait_for(lambda: not self._pending and not self._busy, self._timeout_s)

    def isatty(self) -> bool:
        return bool(getattr(self._stream, "isatty", lambda: False)())


class _Stderr:
    """Whatever ``sys.stderr`` is when a line is written (it may be replaced later)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()


class _NamedPrintLogger(structlog.PrintLogger):
    """A ``PrintLogger`` that knows the name it was asked for."""

    def __init__(self, file: TextIO, name: str | None) -> None:
        super().__init__(file)
        self.name = name


class _NamedPrintLoggerFactory:
    """Makes :class:`_NamedPrintLogger` on ``stream`` (``get_logger(name)`` names it)."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream

    def __call__(self, *args: Any) -> _NamedPrintLogger:
        return _NamedPrintLogger(self._stream, str(args[0]) if args else None)
