"""Recording and replaying a ``{prefix}/toolpath`` stream over Zenoh, in real time.

:func:`record_stream` subscribes to the key and writes every sample it receives, with its
arrival time, to a recording (:mod:`scand.replay.format`), until told to stop, after a
duration, after a number of samples, or after a path's end location. :func:`replay_stream`
publishes a recording back on the key with the recorded timing (or faster, ``speed``; or as
fast as possible, ``speed = 0``), each sample with its own encoding and payload bytes.

Both open their own Zenoh session with :func:`session_config`: by default a peer that
connects to where the config's daemon listens (and connects), listening nowhere itself.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import IO, Any, TypeVar

import msgspec
import numpy as np
import zenoh

from scand.config import ZenohConfig
from scand.daemon.demo import client_zenoh_config
from scand.daemon.zenoh_config import build_zenoh_config
from scand.replay.format import (
    RecordedSample,
    Recording,
    RecordingHeader,
    RecordingWriter,
    replay_offsets,
)
from scand.toolpath import DEFAULT_DT, Location, decode_payload

__all__ = [
    "RecordReport",
    "ReplayReport",
    "in_thread",
    "matching",
    "open_session",
    "record_stream",
    "replay_stream",
    "session_config",
]

T = TypeVar("T")

_SPIN_S = 1e-3  # s, the replay spins (in short kernel sleeps) this long before each put
_POLL_S = 0.01  # s, poll interval while waiting for a matching subscriber


def session_config(zcfg: ZenohConfig, *, connect: Sequence[str] | None = None,
                   listen: Sequence[str] | None = None, mode: str | None = None) -> ZenohConfig:
    """The ``[zenoh]`` settings of a recorder or replayer session.

    Default: a peer that connects to where the daemon of ``zcfg`` listens and connects,
    listening nowhere (:func:`scand.daemon.demo.client_zenoh_config`). ``listen``: listen on
    these endpoints instead (and connect nowhere unless ``connect`` is given); ``connect``:
    connect to these endpoints instead; ``mode``: ``peer`` or ``client``. Scouting stays off.
    """
    out = client_zenoh_config(zcfg)
    if listen is not None:
        out = msgspec.structs.replace(out, listen=tuple(listen),
                                      connect=() if connect is None else tuple(connect))
    elif connect is not None:
        out = msgspec.structs.replace(out, connect=tuple(connect))
    if mode is not None:
        out = msgspec.structs.replace(out, mode=mode)
    return out


def open_session(zcfg: ZenohConfig) -> zenoh.Session:
    """Open a Zenoh session with ``zcfg`` (blocks: call it in a worker thread).

    With multicast and gossip scouting off there is nobody to scout for, so
    ``scouting/delay`` is 0: ``zenoh.open`` then returns without waiting up to 500 ms for
    peers. A publisher waits for a matching subscriber before its first put instead."""
    config = build_zenoh_config(zcfg)
    if not (zcfg.multicast_scouting or zcfg.gossip_scouting):
        config.insert_json5("scouting/delay", "0")
    return zenoh.open(config)


async def in_thread(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a thread of its own, ended before this returns."""
    with ThreadPoolExecutor(1, thread_name_prefix="scand-replay-zenoh") as pool:
        return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)


def matching(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``pub`` now (zenoh-python 1.x returns a status object
    with a ``matching`` flag, whatever its stub says)."""
    status: Any = pub.matching_status
    return bool(getattr(status, "matching", status))


# ---------------------------------------------------------------------------- recording


@dataclass
class RecordReport:
    """What :func:`record_stream` recorded."""

    samples: int  # samples written
    payload_bytes: int  # bytes of their payloads
    duration_s: float  # s, from the first sample to the last
    wall_s: float  # s, from the subscription to the stop
    stopped_by: str  # "stop" (signal), "duration", "end" (a path's end location), "count"

    def line(self) -> str:
        """One human line."""
        why = _STOPPED_BY.get(self.stopped_by, self.stopped_by)
        return (f"{self.samples} sample{'s' if self.samples != 1 else ''} "
                f"({self.payload_bytes} bytes) over {self.duration_s:.3f} s, recorded for "
                f"{self.wall_s:.3f} s; stopped by {why}")


_STOPPED_BY = {"stop": "a stop request (a signal)", "duration": "its duration",
               "end": "a path's end location", "count": "its sample count"}


def _has_end(sample: RecordedSample, dt: float | None) -> bool:
    """Whether ``sample`` carries a valid location with ``end: true``."""
    if sample.kind != "put":
        return False
    return any(isinstance(item, Location) and item.end
               for item in decode_payload(sample.payload, sample.encoding, dt=dt))


async def record_stream(
    zcfg: ZenohConfig,
    key: str,
    out: IO[bytes],
    header: RecordingHeader,
    *,
    stop: asyncio.Event | None = None,
    duration_s: float | None = None,
    until_end: bool = False,
    max_samples: int | None = None,
    dt: float | None = DEFAULT_DT,
    on_ready: Callable[[], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> RecordReport:
    """Record the samples on ``key`` to ``out`` (binary) under ``header``.

    Stops when ``stop`` is set (what arrived until then is written), after ``duration_s``
    (s, from the subscription), after ``max_samples`` samples, or (``until_end``) right
    after a sample holding a valid location with ``end: true`` (validated with Δt ``dt``, s).
    Every sample is stored as it came, bad ones included. ``on_ready()`` is called once the
    subscriber is declared. ``clock`` (s, monotonic) stamps the samples in Zenoh's thread.
    """
    loop = asyncio.get_running_loop()
    stop = stop if stop is not None else asyncio.Event()
    inbox: collections.deque[RecordedSample] = collections.deque()
    lock = threading.Lock()
    wake = asyncio.Event()

    def wake_up() -> None:
        wake.set()

    def on_sample(sample: zenoh.Sample) -> None:  # Zenoh's thread
        t = clock()
        delete = sample.kind == zenoh.SampleKind.DELETE
        data = b"" if delete else sample.payload.to_bytes()
        item = RecordedSample(t, str(sample.encoding), data, "delete" if delete else "put")
        with lock:
            inbox.append(item)
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody to tell
            loop.call_soon_threadsafe(wake_up)

    writer = RecordingWriter(out, header)
    session = await in_thread(open_session, zcfg)
    sub: zenoh.Subscriber[None] | None = None
    t_first: float | None = None
    last_t = 0.0
    stopped_by = "stop"
    start = clock()

    def write(items: list[RecordedSample]) -> str | None:
        nonlocal t_first, last_t
        for item in items:
            if t_first is None:
                t_first = item.t
            last_t = max(last_t, item.t - t_first)
            writer.write(RecordedSample(last_t, item.encoding, item.payload, item.kind))
            if until_end and _has_end(item, dt):
                return "end"
            if max_samples is not None and writer.samples >= max_samples:
                return "count"
        return None

    def take() -> list[RecordedSample]:
        with lock:
            items = list(inbox)
            inbox.clear()
        return items

    try:
        sub = session.declare_subscriber(key, on_sample)
        if on_ready is not None:
            on_ready()
        stopper = asyncio.ensure_future(stop.wait())
        try:
            while True:
                if (why := write(take())) is not None:
                    stopped_by = why
                    break
                if stop.is_set():
                    break
                timeout = None if duration_s is None else start + duration_s - clock()
                if timeout is not None and timeout <= 0:
                    stopped_by = "duration"
                    break
                wake.clear()
                if inbox:
                    continue
                waiter = asyncio.ensure_future(wake.wait())
                try:
                    await asyncio.wait([waiter, stopper], timeout=timeout,
                                       return_when=asyncio.FIRST_COMPLETED)
                finally:
                    waiter.cancel()
        finally:
            stopper.cancel()
        sub.undeclare()
        sub = None
        if stopped_by in ("stop", "duration"):
            write(take())  # what arrived before the stop
    finally:
        if sub is not None:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        await in_thread(session.close)
    return RecordReport(writer.samples, writer.payload_bytes, last_t, clock() - start,
                        stopped_by)


# ---------------------------------------------------------------------------- replaying


@dataclass
class ReplayReport:
    """What :func:`replay_stream` sent."""

    key: str
    samples: int  # samples put (or deleted)
    payload_bytes: int  # bytes of their payloads
    recorded_s: float  # s, the recording's span (first to last sample)
    wall_s: float  # s, from the first put to the last
    speed: float  # the factor asked for (0: as fast as possible)
    lateness_ms: tuple[float, float, float]  # ms, p50 / p99 / max of put time − schedule

    def line(self) -> str:
        """One human line."""
        p50, p99, worst = self.lateness_ms
        speed = "as fast as possible" if self.speed == 0 else f"speed {self.speed:g}"
        return (f"replayed {self.samples} sample{'s' if self.samples != 1 else ''} "
                f"({self.payload_bytes} bytes) to {self.key} in {self.wall_s:.3f} s "
                f"(recorded {self.recorded_s:.3f} s, {speed}); lateness p50 {p50:.3f} ms, "
                f"p99 {p99:.3f} ms, max {worst:.3f} ms")


def _put(pub: zenoh.Publisher, sample: RecordedSample) -> None:
    if sample.kind == "delete":
        pub.delete()
    elif sample.encoding:
        pub.put(sample.payload, encoding=zenoh.Encoding(sample.encoding))
    else:
        pub.put(sample.payload)


async def _wait_until(due: float) -> None:
    """Return at ``due`` (s, ``perf_counter``): asyncio until ``_SPIN_S`` before, then short
    kernel sleeps (the event loop is held for at most ``_SPIN_S``)."""
    delay = due - time.perf_counter() - _SPIN_S
    if delay > 0:
        await asyncio.sleep(delay)
    while (rest := due - time.perf_counter()) > 0:
        time.sleep(min(rest, 1e-4))


async def replay_stream(
    recording: Recording,
    zcfg: ZenohConfig,
    key: str,
    *,
    speed: float = 1.0,
    wait_s: float = 10.0,
    on_sent: Callable[[int, RecordedSample], None] | None = None,
) -> ReplayReport:
    """Publish ``recording``'s samples on ``key`` with their recorded timing divided by
    ``speed`` (0: back to back, as fast as possible), each with its own Zenoh encoding and
    payload bytes (a ``delete`` sample as a delete).

    First waits up to ``wait_s`` (s) for a matching subscriber (0: not at all; a put before
    a subscriber matches reaches nobody) and raises ``TimeoutError`` when none comes. The
    publisher uses congestion control BLOCK: a burst is slowed down, never dropped.
    ``on_sent(i, sample)`` is called after each put. Times are on ``time.perf_counter``.
    """
    offsets = replay_offsets(recording.samples, speed)
    session = await in_thread(open_session, zcfg)
    pub: zenoh.Publisher | None = None
    late: list[float] = []
    sent_at: list[float] = []
    try:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        if wait_s > 0:
            deadline = time.perf_counter() + wait_s
            while not matching(pub):
                if time.perf_counter() >= deadline:
                    raise TimeoutError(f"no subscriber of {key} matched within {wait_s:g} s")
                await asyncio.sleep(_POLL_S)
        t0 = time.perf_counter()
        for i, (offset, sample) in enumerate(zip(offsets, recording.samples, strict=True)):
            due = t0 + offset
            if speed > 0:
                await _wait_until(due)
            _put(pub, sample)
            now = time.perf_counter()
            sent_at.append(now)
            late.append(max(0.0, now - due))
            if on_sent is not None:
                on_sent(i, sample)
            if speed == 0 and i % 64 == 63:
                await asyncio.sleep(0)  # a long burst lets the event loop breathe
    finally:
        if pub is not None:
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        await in_thread(session.close)
    lateness = np.array(late, dtype=float) * 1e3
    stats = ((float(np.percentile(lateness, 50)), float(np.percentile(lateness, 99)),
              float(lateness.max())) if lateness.size else (0.0, 0.0, 0.0))
    wall = sent_at[-1] - sent_at[0] if sent_at else 0.0
    return ReplayReport(key, len(sent_at), recording.payload_bytes, recording.duration_s, wall,
                        speed, stats)
