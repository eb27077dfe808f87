"""A flight recorder for device links: the last N frames in and out, with timestamps.

Every link keeps one :class:`FlightRecorder`. Recording is cheap (a monotonic
timestamp and a reference to the bytes, appended to a bounded ring); formatting
happens only when something fails and the ring is dumped as text lines::

    12.503114 robot > {"type":"target","tick":812,...}
    12.503402 robot < {"type":"ack","tick":812,"ok":true,...}
    13.504000 robot ! link down: nothing heard for 1 s

``>`` is a frame sent by scand, ``<`` a frame received, ``!`` a note (an event the
link wants next to its frames). Bytes are shown as ASCII, anything else escaped
(``\\n``, ``\\r``, ``\\t``, ``\\\\``, ``\\xNN``), so a dump is one line per frame
whatever the peer sent. Frames longer than ``max_frame_bytes`` keep their head and
say how long they were.

The recorder belongs to one asyncio loop and is not thread-safe.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Literal, NamedTuple

__all__ = ["Direction", "FlightRecorder", "RecordedFrame", "escape_bytes"]

Direction = Literal["in", "out", "note"]
"""``"in"``: received from the peer; ``"out"``: sent to it; ``"note"``: text by the link."""

_ARROWS: dict[str, str] = {"in": "<", "out": ">", "note": "!"}
_NAMED = {0x5C: "\\\\", 0x0A: "\\n", 0x0D: "\\r", 0x09: "\\t"}
_ESCAPES: tuple[str, ...] = tuple(
    _NAMED.get(b, chr(b) if 0x20 <= b < 0x7F else f"\\x{b:02x}") for b in range(256)
)


def escape_bytes(data: bytes) -> str:
    """``data`` as one printable ASCII line: printable ASCII kept, the rest escaped."""
    return "".join(_ESCAPES[b] for b in data)


class RecordedFrame(NamedTuple):
    """One frame in the ring."""

    t_s: float  # s, the recorder's clock (monotonic) when recorded
    direction: Direction  # "in", "out" or "note"
    data: bytes  # the frame's bytes (its head, if it was longer than max_frame_bytes)
    size: int  # bytes, the frame's full length

    def line(self, name: str = "") -> str:
        """The frame as one text line: ``"<t_s> <name> <arrow> <escaped bytes>"``."""
        text = escape_bytes(self.data)
        if self.size > len(self.data):
            text += f"... ({self.size} bytes)"
        prefix = f"{self.t_s:.6f} {name} " if name else f"{self.t_s:.6f} "
        return f"{prefix}{_ARROWS[self.direction]} {text}"


class FlightRecorder:
    """The last ``capacity`` frames of one link, oldest first.

    ``name`` labels the dump lines (``"robot"``, ``"table"``); ``clock`` gives the
    timestamps (s, monotonic; default ``time.monotonic``); ``max_frame_bytes`` bounds
    the bytes kept per frame.
    """

    def __init__(
        self,
        name: str,
        capacity: int = 256,
        *,
        clock: Callable[[], float] | None = None,
        max_frame_bytes: int = 512,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"FlightRecorder capacity must be >= 1, got {capacity}")
        if max_frame_bytes < 1:
            raise ValueError(f"FlightRecorder max_frame_bytes must be >= 1, got {max_frame_bytes}")
        self.name = name
        self.capacity = capacity
        self.max_frame_bytes = max_frame_bytes
        self._clock = clock or time.monotonic
        self._ring: deque[RecordedFrame] = deque(maxlen=capacity)
        self._total = 0

    def record(self, direction: Direction, data: bytes | str) -> None:
        """Append one frame (str is stored UTF-8 encoded); the oldest drops out when full."""
        raw = data.encode("utf-8", "backslashreplace") if isinstance(data, str) else bytes(data)
        head = raw if len(raw) <= self.max_frame_bytes else raw[: self.max_frame_bytes]
        self._ring.append(RecordedFrame(self._clock(), direction, head, len(raw)))
        self._total += 1

    def record_in(self, data: bytes | str) -> None:
        """Record a frame received from the peer."""
        self.record("in", data)

    def record_out(self, data: bytes | str) -> None:
        """Record a frame sent to the peer."""
        self.record("out", data)

    def note(self, text: str) -> None:
        """Record a note of the link's own (an event, a reason) between the frames."""
        self.record("note", text)

    @property
    def total(self) -> int:
        """Frames recorded since creation (or the last :meth:`clear`), dropped ones included."""
        return self._total

    def frames(self) -> list[RecordedFrame]:
        """The frames still in the ring, oldest first."""
        return list(self._ring)

    def lines(self) -> list[str]:
        """The frames as text lines, oldest first (see the module docstring)."""
        return [frame.line(self.name) for frame in self._ring]

    def dump(self) -> str:
        """All lines joined with newlines, headed by how many frames were dropped."""
        dropped = self._total - len(self._ring)
        head = f"# {self.name}: last {len(self._ring)} frames"
        if dropped:
            head += f" ({dropped} older dropped)"
        return "\n".join([head, *self.lines()])

    def clear(self) -> None:
        """Forget every frame."""
        self._ring.clear()
        self._total = 0

    def __len__(self) -> int:
        return len(self._ring)

    def __iter__(self) -> Iterator[RecordedFrame]:
        return iter(self._ring)
