"""The log writer the daemon uses: lines handed to a thread, never waited on, never lost
silently."""

from __future__ import annotations

import io
import threading

from scand.ops.logging import BackgroundWriter

WAIT_S = 5.0


class SlowStream(io.StringIO):
    """A stream whose writes block until ``release`` is set (a pipe nobody reads)."""

    def __init__(self) -> None:
        super().__init__()
        self.release = threading.Event()
        self.entered = threading.Event()

    def write(self, text: str) -> int:
        self.entered.set()
        assert self.release.wait(WAIT_S), "the test never released the stream"
        return super().write(text)


def test_lines_arrive_in_order_and_flush_waits_for_them() -> None:
    out = io.StringIO()
    writer = BackgroundWriter(out)
    for i in range(100):
        writer.write(f"line {i}\n")
    writer.flush()
    assert out.getvalue() == "".join(f"line {i}\n" for i in range(100))


def test_a_blocked_stream_never_blocks_the_writer_and_drops_are_said() -> None:
    out = SlowStream()
    writer = BackgroundWriter(out, max_lines=5)
    writer.write("first\n")
    assert out.entered.wait(WAIT_S)  # the thread is stuck writing "first"
    for i in range(20):  # the caller goes on at once: 5 are queued, 15 dropped
        assert writer.write(f"more {i}\n") == len(f"more {i}\n")
    out.release.set()
    writer.flush()
    text = out.getvalue()
    assert text.startswith("first\n")
    assert "scand: 15 log lines dropped (the log stream was too slow)\n" in text
    assert [ln for ln in text.splitlines() if ln.startswith("more")] == [
        f"more {i}" for i in range(5)]
